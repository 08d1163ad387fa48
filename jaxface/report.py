"""The documented name of the report page's API (docs/api.md): re-exports :mod:`jaxface.batch.report`."""

from jaxface.batch.report import (
    REPORT_NAME,
    Report,
    ReportError,
    build_report,
    write_report,
)

__all__ = ["REPORT_NAME", "Report", "ReportError", "build_report", "write_report"]
