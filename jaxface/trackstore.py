"""The track store: ``OUTDIR/tracks.db``, one SQLite file written by the job next to its CSVs (schema in
docs/batch.md).

During the job every recognition the job makes (a track's birth, then every ``recognize_every`` frames) is appended
to ``recognitions`` with its step, embedding, detection score, box, landmarks and face quality, and a face crop is
JPEG-encoded whenever it is among the best few of its track so far (``thumbnails``, unranked until the end). The
rows are committed at each checkpoint of the job; ``--resume`` deletes every row whose step is at or after the
checkpoint's step, so a resumed run holds exactly the rows of an uninterrupted one. At the end of a complete job
:func:`jaxface.batch.finalize` decides the final names from the whole tracks, groups the unnamed tracks and fills
``tracks``.

This module is the store's half of the run-folder contract: the schema, opening and creating it. The job writes it
through :class:`jaxface.job.store_sink.StoreSink`; the batch pass and the report read it through here.
"""

import sqlite3
from pathlib import Path

import numpy as np

from jaxface._sqlite import sqlite_uri
from jaxface.images import image_header
from jaxface.rundir import STORE_FILE, RunFolderError, member

SCHEMA_VERSION = "1"
THUMBNAILS_PER_TRACK = 3
THUMBNAIL_SIZE = 112  # px, square
# boxes of tracks before they are reported (SORT min_hits): the batch pass adds those of confirmed tracks
TENTATIVE_TABLE = "tentative"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS cameras (
    camera TEXT PRIMARY KEY, camera_index INTEGER, path TEXT, fps REAL, width INTEGER, height INTEGER,
    scale_x REAL, scale_y REAL
);
CREATE TABLE IF NOT EXISTS recognitions (
    camera TEXT NOT NULL, track_id INTEGER NOT NULL, step INTEGER NOT NULL, frame INTEGER NOT NULL,
    det_score REAL, x1 REAL, y1 REAL, x2 REAL, y2 REAL, face_px REAL, landmarks BLOB, frontal REAL,
    quality REAL, embedding BLOB NOT NULL
);
CREATE INDEX IF NOT EXISTS recognitions_track ON recognitions (camera, track_id, step);
CREATE TABLE IF NOT EXISTS thumbnails (
    camera TEXT NOT NULL, track_id INTEGER NOT NULL, rank INTEGER NOT NULL, frame INTEGER NOT NULL,
    quality REAL NOT NULL, jpeg BLOB NOT NULL, step INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS tentative (
    camera TEXT NOT NULL, track_id INTEGER NOT NULL, step INTEGER NOT NULL, frame INTEGER NOT NULL,
    det_score REAL, x1 REAL, y1 REAL, x2 REAL, y2 REAL
);
CREATE TABLE IF NOT EXISTS tracks (
    camera TEXT, track_id INTEGER, first_frame INTEGER, last_frame INTEGER, num_rows INTEGER,
    online_identity TEXT, identity TEXT, similarity REAL, num_recognitions INTEGER, best_quality REAL,
    PRIMARY KEY (camera, track_id)
);
"""


class StoreError(RunFolderError):
    """A track store is missing, from another version or unusable."""


# ---- thumbnails --------------------------------------------------------------------------------------------------
def thumbnail_jpeg(frame, box_xyxy, size: int = THUMBNAIL_SIZE) -> bytes:
    """A square crop around the box (1.4 x its larger side, black outside the frame), resized to size x size."""
    import cv2

    x1, y1, x2, y2 = (float(v) for v in box_xyxy)
    side = max(x2 - x1, y2 - y1, 1.0) * 1.4
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    s = size / side
    matrix = np.array([[s, 0, size / 2 - s * cx], [0, s, size / 2 - s * cy]], np.float64)
    crop = cv2.warpAffine(
        np.ascontiguousarray(frame), matrix, (size, size), flags=cv2.INTER_AREA, borderValue=0
    )
    ok, data = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise ValueError("JPEG encoding of a thumbnail failed")
    return data.tobytes()


# the most pixels a stored thumbnail's JPEG header may declare before it is decoded: jaxface writes THUMBNAIL_SIZE
# (112) px square crops; 4 times that on a side is room enough (a 2 KB JPEG can declare 23000 x 23000, which decodes
# into gigabytes). Every reader of a stored thumbnail (the batch pass, the report) checks this first.
MAX_THUMB_PIXELS = (4 * 112) ** 2
THUMBNAIL_DECLARES = "its JPEG header declares"


def thumbnail_header_problem(data) -> str | None:
    """None when ``data`` may be decoded as a thumbnail: JPEG whose header (read without decoding, by the photo
    reader's parser, :func:`jaxface.images.image_header`) declares 1 to MAX_THUMB_PIXELS pixels; else why not
    (``'not JPEG data...'``, ``'its JPEG header declares W x H pixels...'``). Call it before any decode of a
    stored thumbnail."""
    if not isinstance(data, bytes) or len(data) < 4 or data[:3] != b"\xff\xd8\xff":
        return "not JPEG data"
    header = image_header(data)
    if header is None or header.format != "JPEG":
        return "not JPEG data (no frame header)"
    w, h = header.width, header.height
    if w < 1 or h < 1 or w * h > MAX_THUMB_PIXELS:
        return (
            f"{THUMBNAIL_DECLARES} {w} x {h} pixels, not 1 to {MAX_THUMB_PIXELS} "
            f"(jaxface stores 112 x 112 crops; refused without decoding)"
        )
    return None


# ---- opening ---------------------------------------------------------------------------------------------------
def connect(path: Path) -> sqlite3.Connection:
    db = sqlite3.connect(sqlite_uri(path, "rwc"), uri=True)
    db.execute("PRAGMA journal_mode=DELETE")
    return db


def create_store(path: Path, meta: dict) -> sqlite3.Connection:
    """A new, empty store at ``path`` (an older file there is replaced) with these ``meta`` rows."""
    for suffix in ("", "-journal", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    db = connect(path)
    with db:
        db.executescript(_SCHEMA)
        db.executemany("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", meta.items())
    return db


def open_store(out_dir: str | Path, write: bool = False) -> sqlite3.Connection:
    """The store of a finished run folder, checked: StoreError naming the folder and the problem otherwise."""
    if not Path(out_dir).is_dir():
        raise StoreError(f"{out_dir} is not a run folder (no such folder)")
    try:
        path = member(
            out_dir, STORE_FILE, "track store"
        )  # a link to another run's store is refused
    except RunFolderError as exc:
        raise StoreError(str(exc)) from None
    if not path.is_file():
        raise StoreError(
            f"{out_dir} has no {STORE_FILE}: it was written by a jaxface older than the track store or with "
            "--no-store; run `jaxface track` again to make one"
        )
    try:
        db = sqlite3.connect(sqlite_uri(path, "rw" if write else "ro"), uri=True)
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"{path} is not a jaxface track store ({exc})") from exc
    if not {"meta", "recognitions", "tracks", "thumbnails"} <= tables:
        db.close()
        raise StoreError(
            f"{path} is not a jaxface track store: expected tables meta, recognitions, tracks, thumbnails; "
            f"found {sorted(tables) or 'none'}"
        )
    meta = dict(db.execute("SELECT key, value FROM meta"))
    if meta.get("schema_version") != SCHEMA_VERSION:
        db.close()
        raise StoreError(
            f"{path}: track store schema version {meta.get('schema_version')!r}, this jaxface reads "
            f"{SCHEMA_VERSION!r}; run `jaxface track` again"
        )
    return db


def store_meta(db: sqlite3.Connection) -> dict:
    return dict(db.execute("SELECT key, value FROM meta"))


# ---- the sink ------------------------------------------------------------------------------------------------
