"""The run folder's report page: ``OUTDIR/report.html``, one self-contained file.

``write_report(out_dir)`` reads only ``OUTDIR/summary.json`` (required) and ``OUTDIR/tracks.db``
(optional: without it the page has no face thumbnails and counts tracks from the summary) and
writes ``OUTDIR/report.html`` atomically (a temporary file in the same folder, then a rename).

The page is plain HTML with inline CSS and no JavaScript at all, so it reads the same with
scripting off; a Content-Security-Policy meta tag forbids every fetch except ``data:`` images, so
it never touches the network and a string that slipped through escaping still could not run.
Every string taken from the data (names, camera names, paths, errors, metadata) goes through
:func:`jaxface.batch.report_page._esc`.

Layout: the run (status, metadata, errors, problems met while reading), a table of cameras
(frames, duration, tracks, people and groups seen, errors), then one card per gallery person, per
group of unenrolled people (``unknown-<k>``) and for the faces left ``unknown``: total time,
cameras, face thumbnails and a timeline with one lane per camera and one bar per time range
(``time_ranges_s``), on one axis for the whole page.

Bounded size, whatever the length of the footage or the number of tracks:

* thumbnails: at most ``MAX_THUMBS_PER_LABEL`` per card (the best crop of each track first, by
  rank then quality, so several tracks and cameras come before a second crop of one track), each
  at most ``MAX_THUMB_BYTES`` of JPEG, and at most ``THUMB_BUDGET_BYTES`` of JPEG on the page:
  every card gets its first crop (in page order) before any card gets a second, and a card cut
  short by the budget says so;
* timelines: ranges closer than 1/``TIMELINE_BINS`` of the axis are drawn as one bar, so a lane
  has at most ``TIMELINE_BINS + 1`` bars (about 65 bytes each);
* track ids: at most ``MAX_TRACK_IDS`` listed per card and camera, then a count.

So the page grows with the number of labels times cameras (lanes), plus at most
``THUMB_BUDGET_BYTES * 4 / 3`` of embedded images.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from jaxface._fs import write_text_atomically
from jaxface._text import displayable
from jaxface.batch.report_data import (
    MAX_THUMB_BYTES,
    MAX_THUMBS_PER_LABEL,
    REPORT_NAME,
    STORE_NAME,
    SUMMARY_NAME,
    THUMB_BUDGET_BYTES,
    CameraSpan,
    Entry,
    Report,
    ReportError,
    Store,
    Thumb,
    load_summary,
    read_store,
    thumbnail_problem,
)
from jaxface.batch.report_page import MAX_PROBLEMS_SHOWN, MAX_TRACK_IDS, TIMELINE_BINS, render
from jaxface.trackstore import MAX_THUMB_PIXELS, thumbnail_header_problem

__all__ = [
    "MAX_PROBLEMS_SHOWN",
    "MAX_THUMB_BYTES",
    "MAX_THUMB_PIXELS",
    "MAX_THUMBS_PER_LABEL",
    "MAX_TRACK_IDS",
    "REPORT_NAME",
    "STORE_NAME",
    "SUMMARY_NAME",
    "THUMB_BUDGET_BYTES",
    "TIMELINE_BINS",
    "CameraSpan",
    "Entry",
    "Report",
    "ReportError",
    "Store",
    "Thumb",
    "build_report",
    "load_summary",
    "render",
    "thumbnail_header_problem",
    "thumbnail_problem",
    "write_report",
]


def build_report(out_dir) -> Report:
    """Reads OUTDIR's summary.json and tracks.db and returns the page with the problems met.

    Raises:
        ReportError: summary.json is missing, unreadable or not a JSON object.
    """
    out = Path(out_dir)
    summary = load_summary(out / SUMMARY_NAME)
    problems: list[str] = []
    notes: list[str] = []
    store = read_store(out / STORE_NAME, problems, notes)
    try:
        page = render(summary, store, problems, notes, title=f"jaxface run: {out.resolve().name}")
    finally:
        if store is not None and store.con is not None:
            store.con.close()
    return Report(page, problems, notes)


def write_report(out_dir, *, problems: list[str] | None = None, warn=True) -> Path:
    """Writes ``OUTDIR/report.html`` atomically and returns its path.

    Problems in the data (a malformed entry, a corrupt tracks.db, a thumbnail that is not a JPEG)
    do not stop the page: they are listed at its top, printed on stderr as warnings
    (``warn=True``) and appended to ``problems`` when a list is given (each as
    ``OUTDIR/<file>: <what was expected, what arrived>``), so the caller can turn them into its
    exit code.

    Raises:
        ReportError: summary.json is missing or unusable, or the page could not be written (nothing
            half-written is left behind: the temporary file is removed).
    """
    out = Path(out_dir)
    report = build_report(out)
    # each problem starts with the name of its file in OUTDIR: say which OUTDIR
    located = [f"{out}{os.sep}{p}" for p in report.problems]
    if problems is not None:
        problems.extend(located)
    if warn:
        for p in located:
            print(displayable(f"warning: report: {p}"), file=sys.stderr)  # a path may hold controls
    target = out / REPORT_NAME
    try:
        write_text_atomically(target, report.html)
    except OSError as exc:
        raise ReportError(f"{target}: cannot be written: {exc.strerror or exc}") from exc
    return target
