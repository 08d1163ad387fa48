"""Relabelling a finished run (docs/batch.md): its stored embeddings matched against another (or its own) gallery,
regrouped and its outputs rewritten, without decoding a frame; and the checks every pass over a finished run makes
first (:func:`check_run`, :func:`store_identity`)."""

import json
from pathlib import Path

from jaxface.batch.evidence import BatchError
from jaxface.batch.final import finalize, recover
from jaxface.gallery import Gallery
from jaxface.rundir import load_summary, summary_cameras
from jaxface.trackstore import open_store, store_meta


def check_run(out_dir: Path) -> dict:
    if not out_dir.is_dir():
        raise BatchError(f"{out_dir} is not a run folder (no such folder)")
    try:
        summary = load_summary(out_dir)
    except OSError as exc:
        raise BatchError(
            f"{out_dir} is not a run folder: no readable summary.json ({exc.strerror})"
        ) from exc
    summary_cameras(summary, out_dir)
    if summary.get("status") != "complete":
        raise BatchError(
            f"{out_dir}: the run's status is {summary.get('status')!r}, not 'complete'; finish it with "
            "`jaxface track ... --resume` first"
        )
    return summary


def store_identity(out_dir: str | Path) -> dict:
    db = open_store(out_dir)
    try:
        return json.loads(store_meta(db)["recognizer_identity"])
    finally:
        db.close()


def relabel(
    out_dir: str | Path,
    gallery: str | Path | None = None,
    threshold: float | None = None,
    no_gallery: bool = False,
    group_threshold: float | None = None,
    name_groups: bool | None = None,
) -> dict:
    """Re-match a finished run's stored embeddings against ``gallery`` (default: the run's own gallery), regroup and
    rewrite its outputs; what a fresh run with that gallery would write, without decoding a frame. ``name_groups``
    as :func:`finalize` (default NAME_GROUPS)."""

    out_dir = Path(out_dir)
    check_run(out_dir)
    recover(out_dir)
    identity = store_identity(out_dir)
    if threshold is not None and not -1.0 <= threshold <= 1.0:
        raise BatchError(f"threshold must be a cosine similarity in [-1, 1], got {threshold}")
    if group_threshold is not None and not -1.0 <= group_threshold <= 1.0:
        raise BatchError(
            f"group threshold must be a cosine similarity in [-1, 1], got {group_threshold}"
        )
    g = None
    if not no_gallery:
        if gallery is None:
            db = open_store(out_dir)
            gallery = store_meta(db).get("gallery") or None
            db.close()
        if gallery is not None:
            g = Gallery.open(gallery, identity)
    try:
        return finalize(
            out_dir, g, threshold, group_threshold=group_threshold, name_groups=name_groups
        )
    finally:
        if g is not None:
            g.close()
