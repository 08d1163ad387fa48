"""The batch pass over a finished run: final names from whole tracks, unenrolled people grouped across cameras,
relabelling against a changed gallery and enrolment from a run (docs/batch.md).

Everything here reads the run folder only (``tracks.db``, the CSVs, ``summary.json``): no frame is decoded and no
network runs, so it takes seconds for hours of footage.

* **Final names** (:func:`decide_name`): every stored recognition of a track is matched against the gallery; each
  match above the threshold votes for its person with its similarity; the person with the largest vote names the
  whole track, every row of it. ``weighted=True`` multiplies each vote by the face's quality (detection score x
  size x frontalness, :func:`jaxface.trackstore.face_quality`): measured, it removed no false name and cost a
  little recall at 1/3 scale (docs/batch.md), so it is off by default. Faces turned beyond ``VOTE_MAX_YAW`` (60
  degrees of five-point yaw) cast no vote: that removed the false names of a profile face (docs/batch.md).
* **Groups** (:func:`group_tracks`): the tracks left without a name are clustered over all cameras by their
  quality-weighted mean embedding with SciPy's average-linkage hierarchical clustering (cosine distance), cut at
  ``1 - group_threshold``; two tracks seen in the same frame of the same camera get an infinite distance
  (cannot-link), so they never share a group. Groups are labelled ``unknown-1``, ``unknown-2``, ... in order of first
  appearance; plain ``unknown`` is left for a track with no recognition at all.
* **Writing** (:func:`finalize`): new CSVs and ``summary.json`` are written into ``.jaxface_batch/``, then the
  ``tracks`` table and the batch id commit in one SQLite transaction (the commit point), then the files are moved
  into place. An interrupted pass is rolled forward (committed) or back (not committed) by the next one, so the
  CSVs, the summary and the store always agree.
"""

import csv
import hashlib
import json
import math
import os
import shutil
import sqlite3
import sys
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxface.gallery import (
    GROUP_PREFIX,
    UNKNOWN,
    Gallery,
    GalleryError,
    check_name,
    default_threshold,
)
from jaxface.pose import pose_from_5_batch, pose_frontalness
from jaxface.quality import FRONTALNESS, face_quality, size_term
from jaxface.report import thumbnail_header_problem, write_report
from jaxface.rundir import (
    BATCH_PLAN,
    CSV_COLUMNS,
    CSV_FIELDS,
    FINAL_MANIFEST,
    ONLINE_DIR,
    PENDING_DIR,
    SUMMARY_FILE,
    RunFolderError,
    SummaryBuilder,
    TrackRow,
    csv_fields,
    file_digest,
    format_row,
    load_summary,
    member,
    read_json,
    record_outputs,
    summary_cameras,
    summary_text,
    with_identity,
)
from jaxface.trackstore import (
    STORE_FILE,
    TENTATIVE_TABLE,
    THUMBNAILS_PER_TRACK,
    StoreError,
    open_store,
    store_meta,
)

# average linkage can never bring a cluster pair holding such a pair under the cut
CANNOT_LINK_DISTANCE = 1e9
# A track is grouped only when one of its faces reaches this quality (else it has no usable face and stays
# 'unknown'): a perfectly frontal, surely detected face of 22 px reaches 0.19, and faces of 11-22 px were found to be
# rarely recognisable (docs/identity_eval.md, the 1/3-scale experiment). Set from that, not tuned (docs/batch.md).
MIN_GROUP_QUALITY = 0.2
# Name votes of faces turned further than this (|yaw| degrees, five-point pose: jaxface.pose.VOTE_MAX_YAW_DEG) do
# not count (decide_name); None: every face votes. Measured in docs/batch.md ("Face quality from head pose"): 45 and
# 60 both removed the false names of a profile face (five-point yaw 65-75) at no recall cost on the identity
# evaluation; 45 also silenced a correctly enrolled three-quarter face (Aaron_Guiel's first frames, five-point yaw
# 47-69, tests/test_job_hardening.py), so the gate sits at 60.
VOTE_MAX_YAW = 60.0
# A group close to the tracks of a person the gallery named in the same run takes that name (name_groups_from_run):
# on by default because it was measured to keep precision (experiments/eval_grouping.py: no wrong name added on
# the identity evaluation's footage, on the grouping cases with half of the people enrolled, and the hamilton
# clip's group of Lin-Manuel Miranda's first frames takes his name; docs/batch.md).
NAME_GROUPS = True
# thumbnail ranking only: a crop whose face (its central 80 x 80 of 112 x 112) has a mean grey level below
# EXPOSURE_DARK or above 255 - EXPOSURE_BRIGHT ranks lower, in proportion
EXPOSURE_DARK = 70.0
EXPOSURE_BRIGHT = 35.0


class BatchError(RunFolderError):
    """A run folder cannot be relabelled as asked (names the file or the label and the problem)."""


def default_group_threshold(variant: str) -> float:
    """The grouping cut, as a cosine similarity: the recogniser's gallery threshold (calibrated on the photos of
    ../shared/data/identities by experiments/eval_recognition.py), i.e. two tracks' mean faces must be as similar
    as a photo must be to an enrolled one to be named."""

    return float(default_threshold(variant))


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


def _parse(line: str, path: Path, number: int) -> list[str]:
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
                fields = _parse(line, path, number)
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


# ---- names ---------------------------------------------------------------------------------------------------------
def decide_name(
    names,
    similarity,
    known,
    quality,
    weighted: bool = True,
    min_share: float = 0.0,
    yaw=None,
    max_yaw: float | None = None,
) -> tuple[str | None, float]:
    """The final name of one track from all its recognitions (in step order): every known match votes for its
    person with ``weight x similarity`` (weight = face quality, or 1 with ``weighted=False`` or when every quality
    is 0); the largest vote wins (ties: the person voted first). Returns (name or None, weighted mean similarity
    of the winner's votes). With ``max_yaw`` (degrees) a face whose ``yaw`` is known and beyond it casts no vote
    (an unknown, NaN, yaw votes); a track left with no vote gets None (it is grouped, or stays unknown without a
    usable face). With ``min_share`` > 0 the winner also needs that share of the track's total weight
    (an experiment option, off by default: eval_grouping --names measures it)."""
    q = np.asarray(quality, np.float64)
    w = q if (weighted and q.sum() > 0) else np.ones_like(q)
    if max_yaw is not None and yaw is not None:
        y = np.abs(np.asarray(yaw, np.float64))
        if y.shape != w.shape:
            raise ValueError(f"yaw has {y.shape} values for {w.shape} recognitions")
        w = np.where(y > max_yaw, 0.0, w)  # NaN > max_yaw is False: an unknown pose votes
    votes: dict[str, float] = {}
    weights: dict[str, float] = {}
    for n, s, k, wi in zip(names, similarity, known, w):
        if k and wi > 0:
            votes[n] = votes.get(n, 0.0) + float(wi) * float(s)
            weights[n] = weights.get(n, 0.0) + float(wi)
    if not votes:
        return None, -1.0
    best = max(votes, key=votes.get)
    if weights[best] < min_share * float(
        w.sum()
    ):  # too little of the track's (weighted) faces say so
        return None, -1.0
    return best, votes[best] / weights[best]


def online_name(names, similarity, known) -> tuple[str, float]:
    """The online rule of ``jaxface.job.identities.TrackIdentities`` over the whole track (similarity summed per name)."""
    name, sim = decide_name(names, similarity, known, np.ones(len(names)), weighted=False)
    if name is None:
        return UNKNOWN, float(similarity[-1]) if len(similarity) else -1.0
    return name, sim


# ---- groups --------------------------------------------------------------------------------------------------------
# How a track is compared with another (docs/batch.md, "Groups"; measured by experiments/eval_grouping.py):
# 'mean': cosine of the quality-weighted mean templates (default); 'medoid': cosine of each track's medoid
# embedding; 'exemplars': the mean of the EXEMPLAR_PAIRS largest cosines between the two tracks' stored embeddings.
TEMPLATE_MODES = ("mean", "medoid", "exemplars")
EXEMPLAR_PAIRS = 3
# complete linkage keeps cannot-link exactly as average does (a cluster pair's distance is at least the pair's);
# single linkage would not (one close pair merges two clusters whatever else they hold), so it is not offered
LINKAGES = ("average", "complete")


def track_similarity(
    tracks: list, template: str = "mean", weighted: bool = True, pairs: int = EXEMPLAR_PAIRS
) -> np.ndarray:
    """(N, N) cosine similarity between tracks (TrackEvidence) by ``template`` (one of TEMPLATE_MODES)."""
    if template not in TEMPLATE_MODES:
        raise ValueError(f"template must be one of {', '.join(TEMPLATE_MODES)}, got {template!r}")
    if template in ("mean", "medoid"):
        t = np.stack([e.template(weighted) if template == "mean" else e.medoid() for e in tracks])
        return t @ t.T if len(tracks) else np.zeros((0, 0))
    emb = [e.unit_embeddings() for e in tracks]
    n = len(emb)
    sim = np.ones((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            s = (emb[i] @ emb[j].T).ravel()
            k = min(pairs, s.size)
            sim[i, j] = sim[j, i] = float(np.partition(s, s.size - k)[s.size - k :].mean())
    return sim


def group_tracks(
    templates: np.ndarray | None,
    cannot_link,
    threshold: float,
    method: str = "average",
    similarity: np.ndarray | None = None,
) -> np.ndarray:
    """Cluster unit templates (N, D) (or a precomputed (N, N) cosine ``similarity``) by hierarchical clustering
    on cosine distance (SciPy; ``method`` average or complete linkage), cut at distance ``1 - threshold``; pairs
    (i, j) in ``cannot_link`` never end in one cluster. Returns (N,) cluster indices 0..K-1 (arbitrary order)."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    if method not in LINKAGES:
        raise ValueError(f"linkage must be one of {', '.join(LINKAGES)}, got {method!r}")
    if similarity is None:
        t = np.asarray(templates, np.float64)
        similarity = t @ t.T if len(t) else np.zeros((0, 0))
    n = len(similarity)
    if n == 0:
        return np.zeros((0,), np.int64)
    if n == 1:
        return np.zeros((1,), np.int64)
    dist = np.clip(1.0 - np.asarray(similarity, np.float64), 0.0, 2.0)
    for i, j in cannot_link:
        dist[i, j] = dist[j, i] = CANNOT_LINK_DISTANCE
    np.fill_diagonal(dist, 0.0)
    z = linkage(squareform(dist, checks=False), method=method)
    labels = fcluster(z, t=1.0 - threshold, criterion="distance")
    return labels.astype(np.int64) - 1


def name_groups_from_run(groups: dict, named: dict, similarity, together, threshold: float) -> dict:
    """Which groups take the name of a person named (by the gallery) on other tracks of the same run.

    ``groups``: label -> [track index]; ``named``: name -> [track index]; ``similarity``: (N, N) track cosine
    similarity over those indices; ``together``: set of (i, j) index pairs seen in one frame of one camera.
    A group takes name N when the average-linkage similarity between its tracks and N's tracks (the mean of the
    pairs' cosines, as grouping compares clusters) reaches ``threshold`` (the grouping cut: the group would have
    been merged with N's tracks had they been unnamed), no track of the group was seen in a frame together with
    one of N's tracks (then they are different people), and no other name also reaches the cut (ambiguous: no
    name). Returns label -> (name, that mean similarity)."""
    out = {}
    for label, members in groups.items():
        hits = []
        for name, tracks in named.items():
            if any((a, b) in together or (b, a) in together for a in members for b in tracks):
                continue
            s = float(np.mean([similarity[a][b] for a in members for b in tracks]))
            if s >= threshold:
                hits.append((s, name))
        if len(hits) == 1:
            out[label] = (hits[0][1], hits[0][0])
    return out


# ---- the pass ------------------------------------------------------------------------------------------------------
@dataclass
class Decision:
    identity: str
    similarity: float
    online_identity: str
    online_similarity: float
    named_from_run: bool = (
        False  # a group that took the name of a person named elsewhere in the run
    )


def decide(
    evidence: dict,
    csv_tracks: CsvTracks,
    gallery,
    threshold: float,
    group_threshold: float,
    camera_order: list[str],
    weighted: bool = False,
    min_group_quality: float = 0.0,
    min_share: float = 0.0,
    weighted_templates: bool = True,
    template: str = "mean",
    linkage: str = "average",
    name_groups: bool = False,
    max_yaw: float | None = VOTE_MAX_YAW,
) -> dict[tuple[str, int], Decision]:
    """Final label of every reported track (a gallery name, ``unknown-<k>`` or ``unknown``). An unnamed track
    whose best face quality is below ``min_group_quality`` has no usable face: it stays ``unknown``. Groups are
    formed by ``template`` similarity (TEMPLATE_MODES) and ``linkage`` (LINKAGES); with ``name_groups`` a group
    close to the tracks of one person named in this run takes that name (:func:`name_groups_from_run`). With
    ``max_yaw`` (default VOTE_MAX_YAW) faces turned further cast no name vote; a track left without a vote is
    treated as unnamed: grouped when it has a usable face, else ``unknown``."""
    keys = sorted(csv_tracks.rows, key=lambda k: (camera_order.index(k[0]), k[1]))
    out: dict[tuple[str, int], Decision] = {}
    unnamed = []
    for key in keys:
        ev = evidence.get(key)
        if ev is None:
            out[key] = Decision(UNKNOWN, -1.0, UNKNOWN, -1.0)
            continue
        if gallery is not None:
            m = gallery.match(np.stack(ev.embeddings), threshold)
            sims, known, names = m.similarity, m.known, m.names
            on_name, on_sim = online_name(names, sims, known)
            yaw = ev.yaw if len(ev.yaw) == len(ev.quality) else None
            name, sim = decide_name(
                names, sims, known, ev.quality, weighted, min_share, yaw, max_yaw
            )
        else:
            on_name, on_sim, name, sim = UNKNOWN, -1.0, None, -1.0
        if name is None:
            best = -1.0
            if gallery is not None:
                best = float(gallery.match(ev.template()[None], threshold).similarity[0])
            usable = max(ev.quality) >= min_group_quality
            out[key] = Decision("" if usable else UNKNOWN, best, on_name, on_sim)
            if usable:
                unnamed.append(key)
        else:
            out[key] = Decision(name, sim, on_name, on_sim)
    if unnamed:
        # the named tracks join the similarity matrix only when groups may take their names
        named = [
            k
            for k in keys
            if name_groups and k in evidence and out[k].identity not in ("", UNKNOWN)
        ]
        every = unnamed + named
        index = {k: i for i, k in enumerate(every)}
        together = {
            (index[a], index[b]) for a, b in csv_tracks.together if a in index and b in index
        }
        sim = track_similarity([evidence[k] for k in every], template, weighted_templates)
        n = len(unnamed)
        links = [(i, j) for i, j in together if i < n and j < n]
        labels = group_tracks(None, links, group_threshold, linkage, similarity=sim[:n, :n])
        taken = {}
        if named:
            groups = defaultdict(list)
            for i, lab in enumerate(labels):
                groups[int(lab)].append(i)
            people = defaultdict(list)
            for k in named:
                people[out[k].identity].append(index[k])
            taken = name_groups_from_run(groups, people, sim, together, group_threshold)
        first_seen = {}
        for k, lab in zip(unnamed, labels):
            if int(lab) in taken:
                d = out[k]
                d.identity, d.similarity = taken[int(lab)]
                d.named_from_run = True
                continue
            order = (csv_tracks.first[k], camera_order.index(k[0]), k[1])
            first_seen[lab] = min(first_seen.get(lab, order), order)
        rank = {lab: r + 1 for r, lab in enumerate(sorted(first_seen, key=first_seen.get))}
        for k, lab in zip(unnamed, labels):
            if lab in rank:
                out[k].identity = f"{GROUP_PREFIX}{rank[lab]}"
    return out


class _Row:
    __slots__ = ("frame", "track_id", "identity")

    def __init__(self, frame, track_id, identity):
        self.frame, self.track_id, self.identity = frame, track_id, identity


def _fsync_write(path: Path, data: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def recover(out_dir: str | Path) -> str | None:
    """Finish or undo an interrupted batch pass: roll forward when its batch id was committed in the store, else
    remove its pending files. Returns 'rolled forward', 'rolled back' or None (nothing pending)."""
    out_dir = Path(out_dir)
    pending = out_dir / PENDING_DIR
    if not pending.exists():
        return None
    committed = None
    if (out_dir / STORE_FILE).is_file():
        db = open_store(out_dir)
        committed = store_meta(db).get("batch_id")
        db.close()
    if pending.is_symlink() or not pending.is_dir():
        raise BatchError(
            f"{pending}: an interrupted batch pass's folder is a link or not a folder; jaxface leaves it alone "
            "(remove it to go on)"
        )
    try:
        plan = read_json(member(pending, BATCH_PLAN, "batch pass's plan"), what="batch pass's plan")
    except (OSError, RunFolderError):
        plan = None
    if isinstance(plan, dict) and plan.get("id") == committed:
        files = plan.get("files")
        if not isinstance(files, list):
            raise BatchError(f"{pending / BATCH_PLAN}: 'files' should be a list of file names")
        # every name is checked before anything moves: a plan naming a path outside the folder changes nothing
        moves = [
            (member(pending, n, "file of the batch pass"), member(out_dir, n, "file of the run"))
            for n in files
        ]
        for src, dst in moves:
            if src.exists():
                os.replace(src, dst)
        shutil.rmtree(pending)
        return "rolled forward"
    shutil.rmtree(pending)
    return "rolled back"


# ---- the rows before a track was confirmed (the store's tentative table) ----------------------------------------
def load_tentative(db: sqlite3.Connection) -> dict[str, list[tuple]]:
    """The store's tentative boxes per camera, [(frame, track id, x1, y1, x2, y2, detection score)] in frame and
    track id order; {} for a store written before the table existed."""
    tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if TENTATIVE_TABLE not in tables:
        return {}
    out: dict[str, list[tuple]] = defaultdict(list)
    for cam, frame, tid, x1, y1, x2, y2, score in db.execute(
        f"SELECT camera, frame, track_id, x1, y1, x2, y2, det_score FROM {TENTATIVE_TABLE} "
        "ORDER BY camera, frame, track_id"
    ):
        out[cam].append((int(frame), int(tid), x1, y1, x2, y2, score))
    return dict(out)


def collect_early_rows(
    db: sqlite3.Connection, out_dir: Path, cameras: dict, csv_tracks: CsvTracks
) -> dict[str, dict[int, list[str]]]:
    """The rows SORT held back while a track was not yet confirmed (its first ``min_hits - 1`` matched frames, and
    those after a re-acquisition), for the tracks the CSVs report: per camera, frame -> CSV lines (placeholder
    identity; the batch pass writes the track's final name). Boxes already in a CSV (a run whose batch pass added
    them) are not added twice, so relabelling gives what the first pass gave. ``csv_tracks`` is extended with the
    added rows (span, row count, and which tracks share a frame), so names, groups and the ``tracks`` table see the
    tracks as the rewritten CSVs hold them. Tracks never reported get nothing, as in SORT."""

    tentative = load_tentative(db)
    out: dict[str, dict[int, list[str]]] = {}
    for cam, info in cameras.items():
        rows = tentative.get(cam)
        if not rows:
            continue
        path = out_dir / info["csv"]
        on_frame: dict[int, set[int]] = defaultdict(set)  # frame -> track ids with a row
        with open(path, encoding="utf-8") as f:
            for number, line in enumerate(f, 1):
                head = line.split(",", 2)
                try:
                    on_frame[int(head[0])].add(int(head[1]))
                except (ValueError, IndexError) as exc:
                    raise BatchError(
                        f"{path} line {number}: frame and track id must be integers"
                    ) from exc
        added: dict[int, list[str]] = defaultdict(list)
        for frame, tid, x1, y1, x2, y2, score in rows:
            key = (cam, tid)
            if key not in csv_tracks.rows or tid in on_frame[frame]:
                continue
            for other in on_frame[frame]:
                a, b = sorted((other, tid))
                csv_tracks.together.add(((cam, a), (cam, b)))
            on_frame[frame].add(tid)
            csv_tracks.first[key] = min(csv_tracks.first[key], frame)
            csv_tracks.last[key] = max(csv_tracks.last[key], frame)
            csv_tracks.rows[key] += 1
            added[frame].append(
                format_row(TrackRow(frame, tid, (x1, y1, x2, y2), float(score), UNKNOWN, -1.0))
            )
        if added:
            out[cam] = dict(added)
    return out


def with_early_rows(lines, early: dict[int, list[str]] | None):
    """(line number, line) of a CSV's lines (in frame order, as the job writes them) with each frame's early rows
    after that frame's own rows (in track id order); early rows get line number 0."""
    pending = sorted(early or {})
    k = 0
    for number, line in enumerate(lines, 1):
        try:
            frame = int(line.split(",", 1)[0]) if k < len(pending) else None
        except ValueError:  # the caller's parser names the line
            frame = None
        while frame is not None and k < len(pending) and pending[k] < frame:
            for extra in early[pending[k]]:
                yield 0, extra
            k += 1
        yield number, line
    for f in pending[k:]:
        for extra in early[f]:
            yield 0, extra


def finalize(
    out_dir: str | Path,
    gallery=None,
    threshold: float | None = None,
    online: bool = False,
    group_threshold: float | None = None,
    weighted: bool = False,
    min_group_quality: float = MIN_GROUP_QUALITY,
    keep_online: bool = False,
    early_rows: bool = True,
    name_groups: bool | None = None,
    max_yaw: float | None = VOTE_MAX_YAW,
) -> dict:
    """Decide every track's label from the store, write the ``tracks`` table and rewrite the CSVs and
    ``summary.json`` with the final labels (atomically as a whole; see the module docstring). With
    ``online=True`` only the ``tracks`` table is written, with the online names. ``name_groups`` (default
    NAME_GROUPS): a group close to the tracks of a person the gallery named in this run takes that name
    (:func:`name_groups_from_run`). Returns what it did."""
    t0 = time.perf_counter()
    name_groups = NAME_GROUPS if name_groups is None else bool(name_groups)
    out_dir = Path(out_dir)
    recover(out_dir)
    summary_path = out_dir / SUMMARY_FILE
    try:
        summary = load_summary(out_dir)
    except OSError as exc:
        raise BatchError(f"{summary_path}: cannot read the run's summary ({exc})") from exc
    cameras = summary_cameras(summary, out_dir)
    db = open_store(out_dir, write=True)
    try:
        meta = store_meta(db)
        if gallery is not None:
            gallery.check_compatible(json.loads(meta["recognizer_identity"]))
        if threshold is None:
            threshold = gallery.threshold if gallery is not None else float(meta["threshold"])
        if group_threshold is None:
            group_threshold = float(meta["group_threshold"])
        evidence = load_evidence(db)
        csv_tracks = read_csv_tracks(out_dir, cameras)
        # final names: the rows SORT held back before a track was confirmed join it (docs/batch.md)
        early = (
            collect_early_rows(db, out_dir, cameras, csv_tracks)
            if early_rows and not online
            else {}
        )
        order = list(cameras)
        decisions = decide(
            evidence,
            csv_tracks,
            gallery,
            threshold,
            group_threshold,
            order,
            weighted,
            min_group_quality,
            name_groups=name_groups,
            max_yaw=max_yaw,
        )
        if online:
            for d in decisions.values():
                d.identity, d.similarity = d.online_identity, d.online_similarity
        batch_id = uuid.uuid4().hex
        files = []
        pending = out_dir / PENDING_DIR
        if not online and keep_online:
            _keep_online(out_dir, [info["csv"] for info in cameras.values()])
        if not online:
            pending.mkdir()
            files += _write_final_csvs(out_dir, cameras, decisions, early, summary, keep_online)
        info = {
            "names": "online" if online else "final",
            "id": batch_id,
            "gallery": None if gallery is None else str(Path(gallery.path).resolve()),
            "threshold": threshold,
            "group_threshold": group_threshold,
            "names_quality_weighted": weighted,
            "templates_quality_weighted": True,
            "min_group_quality": min_group_quality,
            "frontalness": FRONTALNESS,
            "vote_max_yaw_deg": max_yaw,
            "clustering": "scipy.cluster.hierarchy average linkage, cosine distance, cannot-link by co-occurrence",
            "groups_take_names_from_run": name_groups,
            **_decision_counts(decisions, evidence, early),
            "elapsed_s": round(time.perf_counter() - t0, 3),
        }
        if not online:
            summary.setdefault("run", {})["batch"] = info
            _fsync_write(pending / SUMMARY_FILE, summary_text(summary))
            files.append(SUMMARY_FILE)
            _fsync_write(pending / BATCH_PLAN, json.dumps({"id": batch_id, "files": files}))
        _commit_store(db, decisions, evidence, csv_tracks, batch_id, info)
    finally:
        db.close()
    if not online:
        recover(out_dir)  # moves the committed files into place
    _write_report(out_dir)
    record_outputs(out_dir)  # the final files: what a later --force may delete
    return info


def _write_final_csvs(out_dir, cameras, decisions, early, summary, keep_online) -> list[str]:
    """Each camera's CSV with the final labels (and the early rows) into PENDING_DIR, and the summary's
    identities and groups from them; returns the files written there (the batch pass's plan)."""
    pending = out_dir / PENDING_DIR
    files, final_sha = [], {}
    builder = SummaryBuilder()
    for cam, info in cameras.items():
        src = out_dir / info["csv"]
        lines = []
        with open(src, encoding="utf-8") as f:
            for number, line in with_early_rows(f, early.get(cam)):
                fields = _parse(line, src, number)
                d = decisions[(cam, int(fields[1]))]
                lines.append(with_identity(fields, d.identity, d.similarity))
                builder.add(
                    cam, info.get("fps") or 25.0, _Row(int(fields[0]), int(fields[1]), d.identity)
                )
        text = "".join(lines)
        _fsync_write(pending / info["csv"], text)
        files.append(info["csv"])
        final_sha[info["csv"]] = hashlib.sha256(text.encode("utf-8")).hexdigest()
    if keep_online:  # which final CSVs may be swapped back on --resume (not ones edited since)
        _fsync_write(out_dir / ONLINE_DIR / FINAL_MANIFEST, json.dumps(final_sha))
    people = builder.to_json({c: i.get("fps") or 25.0 for c, i in cameras.items()})
    summary["identities"] = {k: v for k, v in people.items() if not k.startswith(GROUP_PREFIX)}
    summary["groups"] = {
        k: v
        for k, v in sorted(
            people.items(),
            key=lambda kv: int(kv[0][len(GROUP_PREFIX) :]) if kv[0].startswith(GROUP_PREFIX) else 0,
        )
        if k.startswith(GROUP_PREFIX)
    }
    return files


def _decision_counts(decisions, evidence, early) -> dict:
    """The counts of the batch pass's report: tracks, names, groups, recognitions, early rows."""
    return {
        "tracks_named_from_run": sum(d.named_from_run for d in decisions.values()),
        "tracks": len(decisions),
        "named_tracks": sum(
            1
            for d in decisions.values()
            if d.identity not in ("", UNKNOWN) and not d.identity.startswith(GROUP_PREFIX)
        ),
        "groups": len(
            {d.identity for d in decisions.values() if d.identity.startswith(GROUP_PREFIX)}
        ),
        "recognitions": sum(len(e.steps) for e in evidence.values()),
        "early_rows": sum(len(v) for rows in early.values() for v in rows.values()),
    }


def _commit_store(db, decisions, evidence, csv_tracks, batch_id: str, info: dict) -> None:
    """The store's commit point: the ``tracks`` table, each track's best thumbnails ranked (the rest dropped) and
    the batch id that makes the pending files final (:func:`recover`)."""
    # best first by face quality x exposure (a dark crop shows little even of a good face; the names and groups
    # never use exposure)
    thumbs = sorted(
        db.execute("SELECT rowid, camera, track_id, quality, step, jpeg FROM thumbnails"),
        key=lambda r: (
            r[1],
            r[2],
            -float(r[3] or 0.0) * max(thumbnail_exposure(r[5]), 0.01),
            r[4],
        ),
    )
    with db:  # the commit point
        db.execute("DELETE FROM tracks")
        db.executemany(
            "INSERT INTO tracks VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (
                    cam,
                    tid,
                    csv_tracks.first[(cam, tid)],
                    csv_tracks.last[(cam, tid)],
                    csv_tracks.rows[(cam, tid)],
                    d.online_identity,
                    d.identity,
                    d.similarity,
                    len(evidence[(cam, tid)].steps) if (cam, tid) in evidence else 0,
                    max(evidence[(cam, tid)].quality) if (cam, tid) in evidence else None,
                )
                for (cam, tid), d in decisions.items()
            ],
        )
        ranks, drop, seen = [], [], defaultdict(int)
        for rowid, cam, tid, *_ in thumbs:
            r = seen[(cam, tid)]
            seen[(cam, tid)] += 1
            if r < THUMBNAILS_PER_TRACK and (cam, tid) in decisions:
                ranks.append((r, rowid))
            else:
                drop.append((rowid,))
        db.executemany("UPDATE thumbnails SET rank = ? WHERE rowid = ?", ranks)
        db.executemany("DELETE FROM thumbnails WHERE rowid = ?", drop)
        db.executemany(
            "INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)",
            [("batch_id", batch_id), ("batch", json.dumps(info))],
        )


def _keep_online(out_dir: Path, csvs: list[str]) -> None:
    keep = out_dir / ONLINE_DIR
    if keep.exists():
        shutil.rmtree(keep)
    keep.mkdir()
    for name in csvs:
        try:
            os.link(out_dir / name, keep / name)
        except OSError:  # a file system without hard links
            shutil.copy2(out_dir / name, keep / name)


def _sha256(path: Path) -> str | None:
    try:
        return file_digest(path)
    except OSError:
        return None


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def restore_online(out_dir: str | Path):
    """Put the job's own CSVs back (after finishing or undoing a pending batch pass), so that ``--resume`` of a
    finished run sees the files its checkpoint recorded. Returns None when there were none, else ``undo()`` (puts
    the final CSVs back: the resume was refused) and ``done()`` (forget the final ones) functions."""
    out_dir = Path(out_dir)
    keep = out_dir / ONLINE_DIR
    if keep.is_symlink() or not keep.is_dir():
        return None  # a link is never followed: the job's check of the CSVs then decides
    try:
        recover(out_dir)
    except StoreError:
        shutil.rmtree(out_dir / PENDING_DIR, ignore_errors=True)
    try:
        manifest = read_json(keep / FINAL_MANIFEST, what="manifest of the final CSVs")
    except (OSError, RunFolderError):
        manifest = None
    if not isinstance(manifest, dict):
        manifest = None
    names = sorted(f.name for f in keep.iterdir() if f.name != FINAL_MANIFEST)
    if any((keep / n).is_symlink() or not (keep / n).is_file() for n in names):
        return None  # not the job's own CSVs as the batch pass kept them
    for (
        n
    ) in names:  # a CSV edited since the batch pass wrote it is left for the job's check to refuse
        if manifest is None or manifest.get(n) != _sha256(out_dir / n):
            return None
    aside = out_dir / f"{ONLINE_DIR}.final"
    if aside.exists():
        shutil.rmtree(aside)
    aside.mkdir()
    for n in names:
        if (out_dir / n).exists():
            _link(out_dir / n, aside / n)
        os.replace(keep / n, out_dir / n)

    def undo():
        for n in names:
            _link(out_dir / n, keep / n)
            if (aside / n).exists():
                os.replace(aside / n, out_dir / n)
        shutil.rmtree(aside, ignore_errors=True)

    def done():
        shutil.rmtree(aside, ignore_errors=True)
        shutil.rmtree(keep, ignore_errors=True)

    return undo, done


def _write_report(out_dir: Path) -> None:
    try:
        write_report(out_dir)
    except Exception as exc:  # the report is a view; a failure there must not undo the names
        print(f"warning: writing the report page failed: {exc}", file=sys.stderr)


# ---- relabel and enrol from a run ------------------------------------------------------------------------------
def _check_run(out_dir: Path) -> dict:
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
    _check_run(out_dir)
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
    _check_run(out_dir)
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
