"""Enrolment from a run (docs/batch.md, ``jaxface enroll --from-run``): the best stored faces of a group of a
finished run added to a gallery under a person's name."""

import math
from pathlib import Path

import numpy as np

from jaxface.batch.evidence import BatchError
from jaxface.batch.final import recover
from jaxface.batch.relabelling import check_run, store_identity
from jaxface.gallery import GROUP_PREFIX, Gallery, GalleryError, check_name
from jaxface.trackstore import STORE_FILE, open_store, store_meta

FACES_FROM_RUN = 5  # the best faces (by quality) of a group that --from-run enrols


def _number(value) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def enroll_from_run(
    out_dir: str | Path, group: str, name: str, gallery: str | Path, faces: int = FACES_FROM_RUN
) -> dict:
    """Add the best ``faces`` recognitions (by face quality) of the tracks labelled ``group`` in a finished run to
    ``gallery`` as ``name`` (created for the run's recogniser when missing), all in one transaction: every chosen
    face is checked first (its stored embedding, box and score), and a face that is unusable raises naming its
    camera, track and frame, with nothing added (a gallery this call created is removed again). Returns
    {'added', 'already_enrolled', 'tracks'}. ``name`` must be a usable person name
    (:func:`jaxface.gallery.check_name`; group labels are reserved). Raises BatchError, StoreError (run folder),
    GalleryError."""
    name = check_name(name)
    out_dir = Path(out_dir)
    check_run(out_dir)
    recover(out_dir)
    identity = store_identity(out_dir)
    existed = Path(gallery).exists()
    if existed:  # another recogniser's gallery is refused before anything else
        Gallery.open(gallery, identity).close()
    db = open_store(out_dir)
    try:
        tracks = list(
            db.execute("SELECT camera, track_id FROM tracks WHERE identity = ?", (group,))
        )
        if not tracks:
            labels = sorted(
                (str(r[0]) for r in db.execute("SELECT DISTINCT identity FROM tracks")),
                key=lambda s: (not s.startswith(GROUP_PREFIX), len(s), s),
            )
            raise BatchError(
                f"{out_dir}: no track is labelled {group!r}; labels in this run: {', '.join(labels) or 'none'}"
            )
        rows = []
        for cam, tid in tracks:
            rows += db.execute(
                "SELECT camera, track_id, frame, quality, det_score, x1, y1, x2, y2, embedding FROM recognitions "
                "WHERE camera = ? AND track_id = ?",
                (cam, tid),
            ).fetchall()
        run_id = store_meta(db).get("started", "")
    finally:
        db.close()
    # best first; a quality that is not a number (a damaged store) sorts last
    rows.sort(key=lambda r: math.inf if _number(r[3]) is None else -_number(r[3]))
    chosen = rows[:faces]
    size = int(identity["embedding_size"])
    photos = []
    for k, (cam, tid, frame, _q, score, *box, blob) in enumerate(chosen, 1):
        where = (
            f"{out_dir / STORE_FILE}: face {k} of {len(chosen)} to enrol (camera {cam!r}, track {tid}, "
            f"frame {frame})"
        )
        if not isinstance(blob, bytes) or len(blob) != 4 * size:
            got = f"{len(blob)} bytes" if isinstance(blob, bytes) else type(blob).__name__
            problem = f"its embedding has {got}, expected {size} float32 values ({4 * size} bytes)"
        elif not np.all(np.isfinite(np.frombuffer(blob, "<f4"))):
            problem = "its embedding holds non-finite values (NaN or infinity)"
        elif any(_number(v) is None for v in box) or (score is not None and _number(score) is None):
            problem = f"its box {box!r} or detection score {score!r} is not a finite number"
        else:
            problem = None
        if problem is not None:
            raise BatchError(f"{where}: {problem}; nothing was added to {gallery}")
        photos.append(
            (
                np.frombuffer(blob, "<f4"),
                f"{out_dir.resolve()}/{cam}.csv#track={tid}&frame={frame}",
                f"run:{run_id}:{cam}:{tid}:{frame}",
                box,
                score,
                where,
            )
        )
    g = Gallery.open_or_create(gallery, identity)
    added, ok = 0, False
    try:
        with g.transaction():
            for emb, source, key, box, score, where in photos:
                try:
                    added += g.add_photo(name, emb, source, key, box, score)
                except GalleryError as exc:
                    raise GalleryError(f"{where}: {exc}; nothing was added to {gallery}") from exc
        ok = True
    finally:
        g.close()
        if not ok and not existed:
            Path(gallery).unlink(missing_ok=True)
    return {"added": added, "already_enrolled": len(chosen) - added, "tracks": len(tracks)}
