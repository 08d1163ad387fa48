"""What a finished run folder says about its tracks, read for the batch pass: every stored recognition per track
(:func:`load_evidence`, from ``tracks.db``), the tracks' spans in the CSVs (:func:`read_csv_tracks`) and how well
exposed a stored thumbnail is (:func:`thumbnail_exposure`, for ranking them)."""

import csv
import sqlite3
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxface.pose import pose_from_5_batch, pose_frontalness
from jaxface.quality import FRONTALNESS, face_quality, size_term
from jaxface.rundir import CSV_COLUMNS, CSV_FIELDS, RunFolderError, csv_fields
from jaxface.trackstore import StoreError, store_meta, thumbnail_header_problem

# thumbnail ranking only: a crop whose face (its central 80 x 80 of 112 x 112) has a mean grey level below
# EXPOSURE_DARK or above 255 - EXPOSURE_BRIGHT ranks lower, in proportion
EXPOSURE_DARK = 70.0
EXPOSURE_BRIGHT = 35.0


class BatchError(RunFolderError):
    """A run folder cannot be relabelled as asked (names the file or the label and the problem)."""


def thumbnail_exposure(jpeg: bytes) -> float:
    """How well exposed a stored thumbnail's face is, in [0, 1]: 1 for a mean grey level of the central 80 x 80
    px (the face box inside the 1.4x crop) between EXPOSURE_DARK and 255 - EXPOSURE_BRIGHT, falling linearly to 0
    at black or white; 0 for bytes that do not decode, or whose header declares more pixels than jaxface stores
    (never decoded: a tiny JPEG can declare gigapixels)."""
    import cv2

    if thumbnail_header_problem(jpeg) is not None:
        return 0.0
    try:
        grey = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    except (cv2.error, TypeError, ValueError):
        return 0.0
    if grey is None or grey.size == 0:
        return 0.0
    h, w = grey.shape
    m = float(grey[round(h / 7) : h - round(h / 7), round(w / 7) : w - round(w / 7)].mean())
    return float(
        np.clip(m / EXPOSURE_DARK, 0.0, 1.0) * np.clip((255.0 - m) / EXPOSURE_BRIGHT, 0.0, 1.0)
    )


# ---- evidence ------------------------------------------------------------------------------------------------------
@dataclass
class TrackEvidence:
    camera: str
    track_id: int
    steps: list = field(default_factory=list)
    frames: list = field(default_factory=list)
    quality: list = field(default_factory=list)
    embeddings: list = field(default_factory=list)
    # head yaw of each face in degrees (jaxface.pose.pose_from_5 of its stored points; NaN: unknown)
    yaw: list = field(default_factory=list)

    def template(self, weighted: bool = True) -> np.ndarray:
        """Quality-weighted mean of the unit embeddings, normalised (uniform weights when every quality is 0, or
        with ``weighted=False``)."""
        emb = np.stack(self.embeddings).astype(np.float64)
        emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        w = np.asarray(self.quality, np.float64)
        if not weighted or not w.sum() > 0:
            w = np.ones_like(w)
        mean = (w[:, None] * emb).sum(0)
        return mean / max(np.linalg.norm(mean), 1e-12)

    def unit_embeddings(self) -> np.ndarray:
        emb = np.stack(self.embeddings).astype(np.float64)
        return emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)

    def medoid(self) -> np.ndarray:
        """The stored unit embedding with the largest summed cosine to the track's others (ties: the first)."""
        emb = self.unit_embeddings()
        return emb[int(np.argmax((emb @ emb.T).sum(1)))]


def load_evidence(
    db: sqlite3.Connection, frontalness: str | None = None
) -> dict[tuple[str, int], TrackEvidence]:
    """Every stored recognition, per (camera, track id), in step order, with each face's head yaw and its quality
    recomputed from the stored detection score, size and five points with ``frontalness`` (a
    jaxface.trackstore.FRONTALNESS_METHODS name, default FRONTALNESS), so that a store written before the
    pose-based frontalness is judged like a new one. A row without usable points (none stored) keeps its stored
    quality and an unknown (NaN) yaw."""

    method = FRONTALNESS if frontalness is None else frontalness
    try:
        size = int(store_meta(db).get("embedding_size", 0))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"the track store's embedding_size is not a number ({exc})") from None
    out: dict[tuple[str, int], TrackEvidence] = {}
    rows = db.execute(
        "SELECT camera, track_id, step, frame, quality, embedding, det_score, face_px, landmarks "
        "FROM recognitions ORDER BY camera, track_id, step"
    ).fetchall()
    points, where, extra = [], [], []
    for cam, tid, step, frame, quality, blob, score, face_px, lmk in rows:
        what = f"the track store's recognition of camera {cam!r} track {tid!r} step {step!r}"
        if not isinstance(blob, bytes) or not isinstance(cam, str):
            raise StoreError(f"{what}: its embedding is not the float32 bytes jaxface stores")
        if not all(isinstance(v, (int, float)) for v in (tid, step, frame)) or not all(
            v is None or isinstance(v, (int, float)) for v in (quality, score, face_px)
        ):
            raise StoreError(f"{what}: text or another type where jaxface stores numbers")
        if lmk is not None and not isinstance(lmk, bytes):
            raise StoreError(f"{what}: its landmarks are not the float32 bytes jaxface stores")
        if len(blob) % 4:
            raise StoreError(f"{what}: its embedding is {len(blob)} bytes, not float32 values")
        vec = np.frombuffer(blob, "<f4")
        if size and vec.shape[0] != size:
            raise StoreError(f"a stored embedding has {vec.shape[0]} values, the store says {size}")
        ev = out.setdefault((cam, int(tid)), TrackEvidence(cam, int(tid)))
        ev.steps.append(int(step))
        ev.frames.append(int(frame))
        ev.quality.append(float(quality) if quality is not None else 0.0)
        ev.embeddings.append(vec)
        ev.yaw.append(float("nan"))
        if lmk is not None and len(lmk) == 40 and score is not None and face_px is not None:
            points.append(np.frombuffer(lmk, "<f4").reshape(5, 2))
            where.append((ev, len(ev.yaw) - 1))
            extra.append((float(score), float(face_px)))
    if points:
        pts = np.stack(points).astype(np.float64)
        angles = pose_from_5_batch(pts)
        yaw = angles[:, 1]
        score, face_px = np.asarray(extra, np.float64).T
        if (
            method == "pose"
        ):  # the pose is already there: face_quality's 'pose' without solving again
            quality = np.clip(score, 0, 1) * size_term(face_px) * pose_frontalness(angles)
        else:
            quality = face_quality(score, face_px, pts, method)
        for (ev, i), y, q in zip(where, yaw, quality):
            ev.yaw[i] = float(y)
            ev.quality[i] = float(q)
    return out


@dataclass
class CsvTracks:
    """What the CSVs say about the tracks: span and rows per track, and which tracks shared a frame."""

    first: dict = field(default_factory=dict)  # (camera, tid) -> first frame
    last: dict = field(default_factory=dict)
    rows: dict = field(default_factory=lambda: defaultdict(int))
    together: set = field(default_factory=set)  # {((cam, a), (cam, b))} with a < b


def parse_csv_line(line: str, path: Path, number: int) -> list[str]:
    """The 12 fields of one CSV line (the identity column may be quoted, RFC 4180)."""
    fields = csv_fields(line)
    if fields is None:
        found = len(next(csv.reader([line.rstrip("\n")]), []))
        raise BatchError(
            f"{path} line {number}: expected {CSV_FIELDS} comma-separated columns ({CSV_COLUMNS}), found {found}"
        )
    return fields


def read_csv_tracks(out_dir: Path, cameras: dict) -> CsvTracks:
    out = CsvTracks()
    for cam, info in cameras.items():
        path = out_dir / info["csv"]
        if not path.is_file():
            raise BatchError(f"{path}: the CSV of camera {cam} listed in summary.json is missing")
        frame_ids: dict[int, list[int]] = defaultdict(list)
        with open(path, encoding="utf-8") as f:
            for number, line in enumerate(f, 1):
                fields = parse_csv_line(line, path, number)
                try:
                    frame, tid = int(fields[0]), int(fields[1])
                except ValueError as exc:
                    raise BatchError(
                        f"{path} line {number}: frame and track id must be integers"
                    ) from exc
                key = (cam, tid)
                out.first.setdefault(key, frame)
                out.last[key] = max(out.last.get(key, frame), frame)
                out.first[key] = min(out.first[key], frame)
                out.rows[key] += 1
                frame_ids[frame].append(tid)
        for ids in frame_ids.values():
            ids = sorted(set(ids))
            for i, a in enumerate(ids):
                for b in ids[i + 1 :]:
                    out.together.add(((cam, a), (cam, b)))
    return out
