"""Time segments: a long camera input cut into segments of N frames, each processed on its own (by this process or
by a worker), and stitched into one run's outputs (docs/scale.md, "Time segments").

* :func:`plan_segments`: the segments of every camera. Segment ``k`` of a camera *owns* the frames
  ``[k N, (k + 1) N)`` (the last one also the rest of the camera, and a tail shorter than the overlap is added to
  the segment before it) and decodes from ``overlap`` frames earlier, rounded down to a multiple of ``align`` (the
  job's ``lcm(detect_every, recognize_every)``, so that the detector and the periodic recognition run on the same
  frames as in one run of the whole camera).
* :func:`run_segment`: one segment with :func:`jaxface.job.loop.run_job` into ``OUTDIR/.jaxface_segments/<camera>/
  <index>`` (absolute frame numbers in the rows, the track store written, online names), then an atomic ``DONE.json``
  with the job's and the segment's fingerprint and the sha256 of its files (:func:`is_done` checks all of it).
* :func:`merge_segments`: per camera, consecutive segments' tracks are matched over the frames both decoded
  (:func:`tracking.stitch.chain_parts`), ids are made consistent per camera, each segment's own rows are kept, the
  track stores are merged (each segment's recognitions of its own frames, under the merged ids: the identity
  evidence of a stitched track is that of all its parts), and OUTDIR gets the CSVs, ``summary.json`` and
  ``tracks.db`` of a single run; then the batch pass (final names, groups) and the report page run once.
* :func:`run_segmented`: the in-process sequential driver (``jaxface track --segment-frames N --overlap K``). The
  cameras' segments of one frame range run together, batched, as one task (:mod:`jaxface.scale.tasks`); every
  segment keeps its own folder and ``DONE.json``.

Videos are read frame-exactly without seeking: frames before a segment's start are decoded and dropped
(``cv2.VideoCapture.grab``, no colour conversion), because container seeks land on key frames and raw streams
(``.h265``) have no index. Frame folders are exact by construction (one file per frame, natural name order).
"""

import json
import math
import shutil
import sqlite3
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from jaxface._fs import write_text_atomically
from jaxface._sqlite import sqlite_uri
from jaxface.batch import BatchError, finalize
from jaxface.gallery import Gallery
from jaxface.job.cameras import camera_scales
from jaxface.job.checkpoint import describe_input, job_fingerprint
from jaxface.job.loop import check_job_arguments, run_job
from jaxface.job.sinks import DirectorySink
from jaxface.job.store_sink import attach_store
from jaxface.rundir import (
    CSV_COLUMNS,
    CSV_FIELDS,
    DONE_FILE,
    IDENTITY_FIELD,
    SEGMENTS_DIR,
    STORE_FILE,
    SUMMARY_FILE,
    JobError,
    OutputError,
    RunFolderError,
    SummaryBuilder,
    SummaryRow,
    csv_fields,
    csv_name,
    file_digest,
    load_summary,
    member,
    read_json,
    record_outputs,
    strict_json,
    summary_text,
    with_track_id,
)
from jaxface.trackstore import StoreError, create_store
from jaxface.video import FrameSource, SourceError, camera_names, open_source
from tracking.stitch import IOU_THRESHOLD, MIN_FRAMES, Part, TrackRows, chain_parts

DONE_FORMAT = 1
DEFAULT_OVERLAP = 25  # frames: 1 s at 25 fps; tracks are confirmed after min_hits (3) of them


@dataclass(frozen=True)
class SegmentOptions:
    """How a run is cut into time segments and merged again (``jaxface track --segment-frames/--overlap/
    --cameras-per-task``; docs/scale.md). ``segment_frames`` None: whole cameras (the Ray driver's default).
    ``iou_threshold`` / ``min_frames``: the stitching of tracks across a cut (None: tracking.stitch's defaults)."""

    segment_frames: int | None = None
    overlap: int | None = DEFAULT_OVERLAP
    cameras_per_task: int | None = None
    iou_threshold: float | None = None
    min_frames: int | None = None

    @property
    def frames_of_overlap(self) -> int:
        return DEFAULT_OVERLAP if self.overlap is None else self.overlap


_STORE_TABLES = (
    "recognitions",
    "thumbnails",
    "tentative",
)  # per-row tables with (track_id, step, frame)
_RUN_META = (
    "jaxface",
    "jax",
    "backend",
    "config",
    "threshold",
    "detector",
    "recognizer",
    "gallery",
    "started",
)


@dataclass(frozen=True)
class Segment:
    camera: str  # the job's camera name (jaxface.video.camera_names), unique
    camera_index: int  # position of the camera in the job's inputs
    source: str  # the input path (video file or frame folder)
    index: int  # 0, 1, ... within the camera
    start: int  # first frame decoded (0-based), includes the leading overlap
    stop: int  # one past the last frame decoded
    own_start: (
        int  # the frames [own_start, own_stop) this segment contributes to the merged outputs
    )
    own_stop: int


# ---- planning ------------------------------------------------------------------------------------------------------
def _check_int(name: str, value, low: int, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise JobError(f"{name} must be an integer >= {low}, got {value!r}")


def count_frames(source: FrameSource) -> int:
    """The number of frames of an opened source: the folder's files, or a video decoded to its end (grab, no
    conversion) when the container states no usable count."""
    if source.info.num_frames is not None:
        return int(source.info.num_frames)
    import cv2

    cap = cv2.VideoCapture(str(source.info.path))
    try:
        n = 0
        while cap.grab():
            n += 1
    finally:
        cap.release()
    return n


def plan_segments(
    inputs,
    names,
    segment_frames: int | None,
    overlap: int,
    fps=None,
    *,
    align: int = 1,
    errors: list | None = None,
) -> list[Segment]:
    """The segments of every camera, camera by camera in input order (see the module docstring).

    ``segment_frames`` None: one segment per camera. Raises JobError for ``overlap >= segment_frames``, negative or
    non-integer values, inputs given twice, unusable names, or a segment length that leaves no room for the overlap
    after the alignment. A camera that cannot be opened raises JobError too, unless ``errors`` is a list: then
    ``(camera, message)`` is appended to it and the camera gets no segment (the rest of the job runs)."""
    _check_int("overlap", overlap, 0)
    _check_int("segment_frames", segment_frames, 1, allow_none=True)
    _check_int("align", align, 1)
    if segment_frames is not None and overlap >= segment_frames:
        raise JobError(
            f"overlap ({overlap} frames) must be shorter than a segment (segment_frames {segment_frames}): each "
            "segment must own frames beyond the ones it shares with the segment before it"
        )
    inputs = list(inputs)
    check_job_arguments(inputs, names, fps, None)
    names = list(names) if names is not None else camera_names([str(i) for i in inputs])
    out: list[Segment] = []
    for c, (item, name) in enumerate(zip(inputs, names)):
        try:
            source = open_source(item, name, fps)
            total = count_frames(source)
            source.close()
        except SourceError as exc:
            if errors is None:
                raise JobError(str(exc)) from exc
            errors.append((name, str(exc)))
            continue
        if total < 1:
            message = f"{item}: no frame could be decoded"
            if errors is None:
                raise JobError(message)
            errors.append((name, message))
            continue
        if segment_frames is None or total <= segment_frames:
            out.append(Segment(name, c, str(item), 0, 0, total, 0, total))
            continue
        bounds = list(range(0, total, segment_frames)) + [total]
        if len(bounds) > 2 and bounds[-1] - bounds[-2] <= overlap:
            del bounds[-2]  # a tail not longer than the overlap goes to the segment before it
        for k in range(len(bounds) - 1):
            own_start, own_stop = bounds[k], bounds[k + 1]
            start = 0 if k == 0 else (own_start - overlap) // align * align
            if k > 0 and start < bounds[k - 1]:
                raise JobError(
                    f"segment_frames {segment_frames} with overlap {overlap}: segment {k} of {name} would start at "
                    f"frame {start + 1}, before the segment it overlaps (frame {bounds[k - 1] + 1}); the start is "
                    f"aligned to a multiple of {align} frames (lcm of detect_every and recognize_every), so segments "
                    f"must be longer than the overlap plus {align - 1}"
                )
            out.append(Segment(name, c, str(item), k, start, own_stop, own_start, own_stop))
    return out


def job_alignment(config) -> int:
    """The frame multiple a segment's start is aligned to: the detector and the full re-recognition then run on
    the frames they run on in one run of the whole camera."""
    return math.lcm(int(config.detect_every), int(config.recognize_every))


# ---- a frame range as a source ----------------------------------------------------------------------------------
class RangeSource(FrameSource):
    """Frames ``[start, stop)`` of an opened source (``stop`` None: to its end), yielded with their own (absolute)
    indices, so the job's rows carry the camera's frame numbers. The camera's size is its first frame's, as in a
    run of the whole camera."""

    def __init__(self, inner: FrameSource, start: int, stop: int | None, segment: Segment):
        self.inner = inner
        self.start, self.stop = start, stop
        self.segment = segment
        self.info = inner.info

    def frames(self, start: int = 0, stop: int | None = None):
        # ``start`` counts steps of the job (a resume); they are frames of this range
        end = self.stop
        if stop is not None:
            end = self.start + stop if end is None else min(end, self.start + stop)
        yield from self.inner.frames(self.start + start, end)

    def describe(self, index: int) -> str:
        return self.inner.describe(index)

    def fingerprint(self, name: str) -> dict:
        return {**describe_input(self.segment.source, name), "range": [self.start, self.stop]}

    def close(self) -> None:
        self.inner.close()


# ---- one segment -------------------------------------------------------------------------------------------------
def segment_dir(out_dir, seg: Segment) -> Path:
    """``OUTDIR/.jaxface_segments/<camera>/<index:05d>``; OutputError when a part of it is a link (a segment's
    folder is deleted and rewritten: never through a link)."""
    try:
        return member(out_dir, f"{SEGMENTS_DIR}/{seg.camera}/{seg.index:05d}", "segment folder")
    except RunFolderError as exc:
        raise OutputError(str(exc)) from None


def write_interrupted_summary(out_dir, run: dict) -> None:
    """``OUTDIR/summary.json`` of a segmented run stopped before its merge (``run``: what is planned and done)."""
    note = "continue with the same command and --resume: finished segments are kept"
    payload = {
        "status": "interrupted",
        "cameras": {},
        "identities": {},
        "errors": [],
        "run": {**run, "note": note},
    }
    write_text_atomically(Path(out_dir) / SUMMARY_FILE, summary_text(payload))


def segment_fingerprints(pipe, segments, fps=None) -> dict:
    """Per segment ``(camera, index)``: what its DONE record must hold (its camera's job fingerprint, computed once
    per camera, and the segment)."""
    per_camera: dict = {}
    out = {}
    for s in segments:
        if s.camera not in per_camera:
            per_camera[s.camera] = segment_fingerprint(pipe, s, fps)["job"]
        out[(s.camera, s.index)] = {"job": per_camera[s.camera], "segment": asdict(s)}
    return out


def interrupted_report(**extra) -> dict:
    """What a segmented driver (in process or on Ray) returns when it stopped before the merge: nothing was merged,
    finished segments are kept for ``--resume``."""
    return {
        "status": "interrupted",
        "steps": 0,
        "camera_frames": 0,
        "camera_frames_per_s": None,
        "errors": 0,
        "failed_cameras": [],
        **extra,
    }


def segment_fingerprint(pipe, seg: Segment, fps=None) -> dict:
    """What decides a segment's outputs: the job's fingerprint for its camera (input, config, gallery, weights,
    version) and the segment itself."""

    return {
        "job": json.loads(json.dumps(job_fingerprint(pipe, [seg.source], [seg.camera], fps))),
        "segment": asdict(seg),
    }


def _segment_files(seg: Segment) -> list[str]:
    return [csv_name(seg.camera), SUMMARY_FILE, STORE_FILE]


def read_done(out_dir, seg: Segment) -> dict | None:
    """The segment's DONE record when the segment is complete and its files are the ones it recorded, else None."""
    folder = segment_dir(out_dir, seg)
    try:
        done = read_json(folder / DONE_FILE, what="segment's DONE record")
    except (OSError, RunFolderError):
        return None
    if not isinstance(done, dict) or done.get("format") != DONE_FORMAT:
        return None
    if done.get("segment") != asdict(seg):
        return None
    files = done.get("files")
    if not isinstance(files, dict) or set(files) != set(_segment_files(seg)):
        return None
    for name, digest in files.items():
        try:
            if file_digest(folder / name) != digest:
                return None
        except OSError:
            return None
    return done


def is_done(out_dir, seg: Segment, fingerprint: dict | None = None) -> bool:
    """A complete, verified segment: its atomic DONE marker names this segment (and, when given, this
    ``fingerprint``), and its CSV, summary and track store have the sha256 it recorded."""
    done = read_done(out_dir, seg)
    if done is None:
        return False
    return fingerprint is None or done.get("fingerprint") == json.loads(json.dumps(fingerprint))


def _camera_scale(pipe, seg: Segment, fps=None) -> float | None:
    """With the automatic scale (``config.scale`` None) the job decides a camera's scale from its first frames
    (``jaxface.job.cameras.camera_scales``); a segment would probe its own first frames instead, so the camera's scale is
    decided here from the camera's first frames and the segment runs at it. None when the scale is fixed."""
    if getattr(pipe.config, "scale", 1.0) is not None:
        return None
    try:
        source = open_source(seg.source, seg.camera, fps)
    except SourceError:
        return None  # run_job reports it
    try:
        return float(camera_scales(pipe, [source])[0][0])
    finally:
        source.close()


def run_segment(
    pipe,
    seg: Segment,
    out_dir,
    fps=None,
    fingerprint: dict | None = None,
    progress: bool | None = False,
) -> dict:
    """Process frames ``[seg.start, seg.stop)`` of one camera with :func:`jaxface.job.loop.run_job` into
    :func:`segment_dir` (absolute frame numbers, the track store, online names; no batch pass), then write
    ``DONE.json`` when it completed. Returns run_job's report. Re-running a segment replaces its folder."""

    folder = segment_dir(out_dir, seg)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    if fingerprint is None:
        fingerprint = segment_fingerprint(pipe, seg, fps)
    try:
        inner = open_source(seg.source, seg.camera, fps)
        # the last segment of a camera reads to the end: a container's frame count can be short
        last = inner.info.num_frames is None or seg.stop >= inner.info.num_frames
        item = RangeSource(inner, seg.start, None if last else seg.stop, seg)
    except SourceError:
        item = seg.source  # run_job reports why it cannot be opened, in the segment's summary
    sink = DirectorySink(folder, checkpoint_every=10**9, force=True)
    # embeddings batched as a plain run's (per_step=False)
    store = attach_store(pipe, sink, online=True, per_step=False)
    store.enabled = False  # names and groups are decided once, over the merged run (merge_segments)
    pinned, saved = _camera_scale(pipe, seg, fps), pipe.config
    # every segment of a camera at the scale one run of the camera would choose
    if pinned is not None:
        pipe.config = replace(saved, scale=pinned)
    try:
        report = run_job(pipe, [item], store, names=[seg.camera], fps=fps, progress=progress)
    finally:
        pipe.config = saved
    if pinned is not None:
        report["camera_scale"] = {"scale": pinned, "rule": "auto, from the camera's first frames"}
    if report.get("status") == "complete":
        done = {
            "format": DONE_FORMAT,
            "segment": asdict(seg),
            "fingerprint": json.loads(json.dumps(fingerprint)),
            "files": {n: file_digest(folder / n) for n in _segment_files(seg)},
            "report": strict_json(report),
        }
        write_text_atomically(folder / DONE_FILE, json.dumps(done, indent=1, allow_nan=False))
    return report


# ---- merging -------------------------------------------------------------------------------------------------------
def _read_segment_csv(path: Path):
    """(lines, frames, ids, boxes xyxy, identities) of a segment's CSV."""
    lines, frames, ids, boxes, names = [], [], [], [], []
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            fields = csv_fields(line)
            if fields is None:
                raise OutputError(
                    f"{path} line {number}: expected the {CSV_FIELDS} columns of a jaxface CSV ({CSV_COLUMNS}; a "
                    "segment's CSV is damaged)"
                )
            left, top, w, h = (float(v) for v in fields[2:6])
            lines.append(line if line.endswith("\n") else line + "\n")
            frames.append(int(fields[0]))
            ids.append(int(fields[1]))
            boxes.append((left, top, left + w, top + h))
            names.append(fields[IDENTITY_FIELD])
    return lines, frames, ids, boxes, names


def _own(frame: int, seg: Segment, last: bool) -> bool:
    """Is 1-based ``frame`` among the segment's own frames?"""
    return frame > seg.own_start and (last or frame <= seg.own_stop)


@dataclass
class _Merged:
    """What the merge gathers from the segment folders, camera after camera, before OUTDIR is written."""

    errors: list  # the run's errors (dicts of summary.json)
    failed_cameras: list
    cameras_json: dict = field(default_factory=dict)  # camera -> its summary.json entry
    run_meta: dict = field(default_factory=dict)
    store_meta_rows: dict | None = None
    camera_rows: list = field(default_factory=list)  # the store's cameras table
    rows: dict = field(default_factory=dict)  # camera -> [(line, frame, id, identity)]
    store_out: dict = field(default_factory=lambda: {t: [] for t in _STORE_TABLES})
    seg_reports: list = field(default_factory=list)
    boundaries: list = field(default_factory=list)
    camera_frames: int = 0


def _segment_errors(summary: dict | None, cam: str, merged: _Merged) -> None:
    """A segment's errors into the run's (a bad frame in an overlap is reported by both segments: once)."""
    seg_errors = (summary or {}).get("errors")
    for e in seg_errors if isinstance(seg_errors, list) else []:
        if not isinstance(e, dict):
            continue
        entry = {
            "camera": e.get("camera", cam),
            "error": e.get("error"),
            "fatal": bool(e.get("fatal")),
        }
        if entry not in merged.errors:
            merged.errors.append(entry)


def _load_segment(out: Path, cam: str, seg: Segment, last: bool, merged: _Merged):
    """One segment of camera ``cam``: (its stitching part, its CSV rows, its store tables), or three Nones when it
    did not complete (reported in ``merged.errors``)."""
    folder = segment_dir(out, seg)
    done = read_done(out, seg)
    summary = None
    try:
        summary = load_summary(folder)
    except (OSError, RunFolderError):
        pass
    _segment_errors(summary, cam, merged)
    if done is None:
        status = (summary or {}).get("status", "not run")
        merged.errors.append(
            {
                "camera": cam,
                "error": f"{cam}: segment {seg.index} (frames {seg.own_start + 1}-{seg.own_stop}) did "
                f"not complete (status {status}; {folder}); its frames are missing from the outputs",
                "fatal": False,
            }
        )
        merged.seg_reports.append({**asdict(seg), "status": status})
        return None, None, None
    lines, frames, ids, boxes, names = _read_segment_csv(folder / csv_name(cam))
    rows = TrackRows.of(frames, ids, np.asarray(boxes, np.float64).reshape(-1, 4))
    part = Part(rows, seg.start + 1, seg.own_start + 1, None if last else seg.own_stop + 1)
    rep = done.get("report", {})
    merged.seg_reports.append(
        {
            **asdict(seg),
            "status": "complete",
            "camera_frames": rep.get("camera_frames"),
            "elapsed_s": rep.get("elapsed_s"),
        }
    )
    # frames processed minus the leading overlap (owned by the segment before)
    merged.camera_frames += max(0, int(rep.get("camera_frames") or 0) - (seg.own_start - seg.start))
    if summary is not None:
        if cam in summary.get("cameras", {}) and cam not in merged.cameras_json:
            merged.cameras_json[cam] = summary["cameras"][cam]
        if not merged.run_meta:
            merged.run_meta = {
                key: v for key, v in summary.get("run", {}).items() if key in _RUN_META
            }
    db = sqlite3.connect(sqlite_uri(folder / STORE_FILE, "ro"), uri=True)
    try:
        if merged.store_meta_rows is None:
            merged.store_meta_rows = dict(db.execute("SELECT key, value FROM meta"))
        for row in db.execute("SELECT * FROM cameras"):
            if not any(r[0] == row[0] for r in merged.camera_rows):
                merged.camera_rows.append((row[0], seg.camera_index, *row[2:]))
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        got = {}
        for table in _STORE_TABLES:
            if table in tables:
                cols = [r[1] for r in db.execute(f"PRAGMA table_info({table})")]
                got[table] = (cols, db.execute(f"SELECT * FROM {table}").fetchall())
    finally:
        db.close()
    return part, (lines, frames, ids, names), got


def _merge_camera(
    out: Path, cam: str, segs: list[Segment], merged: _Merged, iou_threshold, min_frames
):
    """Stitch one camera's segments: its rows (own frames, ids merged) and its store rows into ``merged``."""
    parts, loaded, stores = [], [], []
    for k, seg in enumerate(segs):
        part, rows, got = _load_segment(out, cam, seg, k == len(segs) - 1, merged)
        parts.append(part)
        loaded.append(rows)
        stores.append(got)
    chain = chain_parts(parts, iou_threshold=iou_threshold, min_frames=min_frames)
    for b in chain.boundaries:
        merged.boundaries.append({"camera": cam, **b, "frame": b["frame"]})
    lines_out = []
    for k, (seg, got) in enumerate(zip(segs, loaded)):
        if got is None:
            continue
        mapping, last = chain.id_maps[k], k == len(segs) - 1
        for line, f, i, n in zip(*got):
            if _own(f, seg, last):
                lines_out.append((with_track_id(line, f, mapping[i]), f, mapping[i], n))
        # the store: this segment's rows of its own frames, steps and frames absolute, ids merged (the
        # jaxface.trackstore sink numbers frames from the job's steps, which start at the segment's start)
        for table, (cols, rows) in stores[k].items():
            ci, ti, si, fi = (cols.index(x) for x in ("camera", "track_id", "step", "frame"))
            # the boxes held back before a track was confirmed (the batch pass adds those of reported tracks)
            # are kept in the overlap too for a new track (one that continues none of the segment before):
            # born there and confirmed after the boundary, its early rows are only here. Not after a gap (the
            # missing segment's frames stay empty) and not for continued tracks (the earlier part has them).
            warm = table == "tentative" and k > 0 and loaded[k - 1] is not None
            continued = set(chain.stitches[k].mapping) if chain.stitches[k] is not None else set()
            new = []
            for row in rows:
                row = list(row)
                step = int(row[si]) + seg.start
                if step < seg.own_start:
                    inside = warm and row[ti] not in continued
                else:
                    inside = last or step < seg.own_stop
                if row[ci] != cam or not inside or row[ti] not in mapping:
                    continue
                row[si], row[fi], row[ti] = step, step + 1, mapping[row[ti]]
                new.append(tuple(row))
            merged.store_out[table].append((cols, new))
    merged.rows[cam] = lines_out


def _write_merged_store(out: Path, merged: _Merged) -> None:
    db = create_store(out / STORE_FILE, merged.store_meta_rows)
    try:
        with db:
            db.executemany(
                "INSERT OR REPLACE INTO cameras VALUES (?, ?, ?, ?, ?, ?, ?, ?)", merged.camera_rows
            )
            existing = {
                r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
            for table in _STORE_TABLES:
                if table not in existing:
                    continue
                for cols, rows in merged.store_out[table]:
                    if rows:
                        db.executemany(
                            f"INSERT INTO {table} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                            rows,
                        )
    finally:
        db.close()


def _merged_batch_pass(
    out: Path, pipe_meta: dict, gallery, final_names: bool, report, merged
) -> bool:
    """The batch pass over the merged run (``final_names``; else the online names stay), with the job's gallery.
    Returns whether it ran (it then recorded the final files in the manifest)."""
    g, opened = gallery, None
    try:
        if g is None and pipe_meta.get("gallery"):
            g = opened = Gallery.open(
                pipe_meta["gallery"], pipe_meta.get("recognizer"), read_only=True
            )
        report["batch"] = finalize(
            out, gallery=g, threshold=pipe_meta.get("threshold"), online=not final_names
        )
        return True
    except (BatchError, StoreError, OSError, sqlite3.Error, ValueError) as exc:
        message = f"the batch pass (final names, groups) failed: {exc}"
        print(f"error: {message}; the outputs keep the online names", file=sys.stderr)
        merged.errors.append({"camera": "*", "error": message, "fatal": False})
        report["errors"] = len(merged.errors)
        return False
    finally:
        if opened is not None:
            opened.close()


def merge_segments(
    pipe_meta: dict,
    segments: list[Segment],
    out_dir,
    final_names: bool = True,
    *,
    errors: list | None = None,
    gallery=None,
    iou_threshold: float | None = None,
    min_frames: int | None = None,
    extra: dict | None = None,
) -> dict:
    """Stitch every camera's segments and write OUTDIR as one run would (CSVs, ``summary.json``, ``tracks.db``), then
    the batch pass (``final_names``; else the online names stay) and the report page. ``pipe_meta`` is
    :func:`jaxface.job.checkpoint.pipeline_metadata` of the pipeline that ran the segments (threshold, gallery path,
    recogniser identity); ``gallery`` an opened Gallery to use instead of opening ``pipe_meta['gallery']``.
    ``errors``: (camera, message) of cameras that could not be opened. A segment that is not done (failed, missing)
    is reported and its camera's other segments are kept (ids start afresh after the gap). Returns a report dict
    (status, camera_frames, errors, failed_cameras, segments, boundaries, batch)."""

    t0 = time.perf_counter()
    out = Path(out_dir)
    iou_threshold = IOU_THRESHOLD if iou_threshold is None else iou_threshold
    min_frames = MIN_FRAMES if min_frames is None else min_frames
    merged = _Merged(
        errors=[
            {"camera": name, "error": message, "fatal": True} for name, message in (errors or [])
        ],
        failed_cameras=sorted({name for name, _ in (errors or [])}),
    )
    by_camera: dict[str, list[Segment]] = {}
    for seg in sorted(segments, key=lambda s: (s.camera_index, s.index)):
        by_camera.setdefault(seg.camera, []).append(seg)
    for cam, segs in by_camera.items():
        _merge_camera(out, cam, segs, merged, iou_threshold, min_frames)
    # -- write OUTDIR --
    summaries = SummaryBuilder()
    for cam, rows in merged.rows.items():
        write_text_atomically(out / csv_name(cam), "".join(line for line, *_ in rows))
        fps = merged.cameras_json.get(cam, {}).get("fps") or 25.0
        for _line, f, i, n in rows:
            summaries.add(cam, fps, SummaryRow(f, i, n))
    for cam in by_camera:
        if cam not in merged.cameras_json:
            merged.failed_cameras.append(cam)
    status = "complete"
    report = {
        "status": status,
        "segments": merged.seg_reports,
        "boundaries": merged.boundaries,
        "camera_frames": merged.camera_frames,
        "elapsed_s": round(sum(float(r.get("elapsed_s") or 0) for r in merged.seg_reports), 3),
        "errors": len(merged.errors),
        "failed_cameras": sorted(set(merged.failed_cameras)),
        "stitching": {"iou_threshold": iou_threshold, "min_frames": min_frames},
        **(extra or {}),
    }
    if merged.store_meta_rows is not None:
        _write_merged_store(out, merged)
    fps_by_camera = {c: (merged.cameras_json.get(c, {}).get("fps") or 25.0) for c in merged.rows}
    payload = {
        "status": status,
        "cameras": {c: merged.cameras_json[c] for c in by_camera if c in merged.cameras_json},
        "identities": summaries.to_json(fps_by_camera),
        "errors": merged.errors,
        "run": {**merged.run_meta, **report, "merge_s": round(time.perf_counter() - t0, 3)},
    }
    write_text_atomically(out / SUMMARY_FILE, summary_text(payload))
    recorded = merged.store_meta_rows is not None and _merged_batch_pass(
        out, pipe_meta, gallery, final_names, report, merged
    )
    report["merge_s"] = round(time.perf_counter() - t0, 3)
    if not recorded:
        record_outputs(out)  # the merged files: what a later --force may delete
    return report
