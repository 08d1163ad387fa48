"""Multi-camera tasks for the segment engines (docs/scale.md, "Tasks"): several cameras' segments of the same
frame range run together in ONE :func:`jaxface.job.loop.run_job` call (one compiled step, the cameras batched as in a
plain run), and every camera's outputs land in its own segment folder (:func:`jaxface.scale.segments.segment_dir`: its
CSV, its track store, its ``DONE.json`` with that segment's fingerprint), so that ``is_done``, ``--resume`` and
``merge_segments`` are unchanged and resume stays per segment.

* :func:`plan_tasks`, the rule: segments are keyed by their frame range: a camera's only segment (a whole camera,
  or a camera shorter than ``--segment-frames``) is keyed ``whole``, any other by its ``(start, stop)``. Segments
  of one key go into one task, in camera input order. When there are fewer keys than workers, each key's segments
  are split into ``ceil(workers / keys)`` tasks of about equal size (so 4 whole cameras on 2 workers are 2 tasks of
  2 cameras, 4 cameras x 8 time segments are 8 tasks of 4 cameras). ``cameras_per_task`` caps a task's size (1: one
  camera per task, the engines' behaviour before tasks). A job of one camera gets one segment per task, run by
  :func:`jaxface.scale.segments.run_segment` exactly as before.
* :func:`run_task`: the task's run_job with a :class:`TaskSink`, which forwards each camera's begin / write / error /
  checkpoint / finish and the track store's ``add_recognitions`` / ``add_tentative`` (camera indices remapped) to
  that camera's own DirectorySink + track store, then writes each completed camera's ``DONE.json``.
  Each camera runs at the scale one run of the whole camera chooses (``_camera_scale`` of jaxface.scale.segments,
  decided for the task's cameras in one batched probe). A camera that cannot be opened gets a failed segment (no
  ``DONE.json``); a bad frame or a camera whose decoding stops is reported in that camera's segment, as with one
  camera per segment; the other cameras complete.
"""

import json
import math
import shutil
from collections import defaultdict, deque
from dataclasses import asdict, dataclass, replace

import numpy as np

from jaxface._fs import write_text_atomically
from jaxface.job.cameras import camera_scales, slice_state
from jaxface.job.loop import run_job
from jaxface.job.sinks import DirectorySink
from jaxface.job.store_sink import attach_store
from jaxface.rundir import file_digest, strict_json
from jaxface.scale.segments import (
    DONE_FILE,
    DONE_FORMAT,
    RangeSource,
    Segment,
    _segment_files,
    run_segment,
    segment_dir,
    segment_fingerprint,
)
from jaxface.video import SourceError, open_source

WHOLE = "whole"  # the key of a camera's only segment


@dataclass(frozen=True)
class Task:
    index: int  # 0, 1, ... in planning order
    key: tuple | str  # (start, stop) of its segments, or WHOLE
    segments: tuple[Segment, ...]  # distinct cameras, in camera input order

    def describe(self) -> str:
        cams = ", ".join(f"{s.camera} {s.index}" for s in self.segments)
        frames = "whole cameras" if self.key == WHOLE else f"frames {self.key[0] + 1}-{self.key[1]}"
        return f"task {self.index} ({frames}: {cams})"


def _split(items: list, parts: int) -> list[list]:
    """``items`` in ``parts`` contiguous chunks of about equal size (the first ones one larger)."""
    parts = max(1, min(parts, len(items)))
    size, extra = divmod(len(items), parts)
    out, at = [], 0
    for k in range(parts):
        n = size + (1 if k < extra else 0)
        out.append(items[at : at + n])
        at += n
    return out


def plan_tasks(
    segments: list[Segment],
    workers: int = 1,
    cameras_per_task: int | None = None,
    plan: list[Segment] | None = None,
) -> list[Task]:
    """Group ``segments`` (those still to run) into tasks by the rule of the module docstring. ``plan``: the job's
    whole plan (default ``segments``), which tells a camera's only segment. Every segment is in exactly one task; a
    task never holds two segments of one camera."""
    if cameras_per_task is not None and (
        isinstance(cameras_per_task, bool)
        or not isinstance(cameras_per_task, int)
        or cameras_per_task < 1
    ):
        raise ValueError(
            f"cameras_per_task must be an integer >= 1 or None, got {cameras_per_task!r}"
        )
    per_camera: dict[str, int] = defaultdict(int)
    for s in segments if plan is None else plan:
        per_camera[s.camera] += 1
    groups: dict = {}
    for s in sorted(segments, key=lambda s: (s.start, s.stop, s.camera_index, s.index)):
        whole = per_camera[s.camera] == 1 and _is_only(s)
        groups.setdefault(WHOLE if whole else (s.start, s.stop), []).append(s)
    split = max(1, math.ceil(max(1, int(workers)) / max(1, len(groups))))
    tasks: list[Task] = []
    # whole cameras first (input order), then time segments by start
    for key in sorted(groups, key=lambda k: (-1, -1) if k == WHOLE else k):
        segs = sorted(groups[key], key=lambda s: s.camera_index)
        chunks = _split(segs, split)
        if cameras_per_task is not None:
            chunks = [
                c[i : i + cameras_per_task]
                for c in chunks
                for i in range(0, len(c), cameras_per_task)
            ]
        for chunk in chunks:
            tasks.append(Task(len(tasks), key, tuple(chunk)))
    return tasks


def _is_only(seg: Segment) -> bool:
    """A segment that is its camera's whole planned range (index 0, owning every frame it decodes)."""
    return seg.start == 0 and seg.own_start == 0 and seg.own_stop == seg.stop


# ---- the routing sink ----------------------------------------------------------------------------------------
def _camera_slice(value, c: int):
    """Camera ``c`` of a (cameras, ...) array or named tuple of them, as a batch of one."""
    if isinstance(value, tuple):
        return type(value)(*(_camera_slice(v, c) for v in value))
    return np.asarray(value)[c : c + 1]


def _camera_identities(identities, c: int):
    """The identity evidence of camera ``c`` alone, as camera 0 (what a one-camera checkpoint holds)."""
    view = type(identities).__new__(type(identities))
    view.__dict__.update(identities.__dict__)
    view.tracks = {(0, t): e for (cc, t), e in identities.tracks.items() if cc == c}
    view.lost = defaultdict(list)
    if c in identities.lost:
        view.lost[0] = identities.lost[c]
    return view


class TaskSink:
    """run_job's sink for a task: camera ``k`` of the task goes to ``stores[k]`` (a StoreSink around the camera's
    own DirectorySink, in the camera's segment folder), as if it ran alone."""

    checkpoint_every = 10**9  # a segment writes its checkpoint at the start and the end only

    def __init__(self, pipe, segments, stores, scales=None):
        self.pipe = pipe
        self.segments = list(segments)
        self.stores = list(stores)
        self.by_name = {s.camera: k for k, s in enumerate(self.segments)}
        self.scales = scales  # per task camera, the scale it runs at (None: the config's)
        self.opened: list = []  # per job camera (run_job's index): its store
        self.opened_k: list[int] = []  # per job camera: its task index
        self.frames: list[int] = [0] * len(self.segments)
        self.began = [False] * len(self.segments)
        self.meta: dict = {}
        # per add_faces call not completed yet, oldest first: job camera -> its faces' positions
        self._picks: deque[dict[int, list[int]]] = deque()

    @property
    def errors(self) -> list:
        return [e for s in self.stores for e in s.inner.errors]

    def _meta_for(self, meta: dict, k: int) -> dict:
        """The job's metadata as a one-camera run of camera ``k`` records it."""
        name = self.segments[k].camera
        out = dict(meta)
        pin = None if self.scales is None else self.scales[k]
        processing = meta.get("processing")
        if isinstance(processing, dict):
            cams = processing.get("cameras", {})
            out["processing"] = {
                **processing,
                "cameras": {name: cams[name]} if name in cams else {},
                "groups": [[name]] if name in cams else [],
            }
        fp = meta.get("fingerprint")
        if isinstance(fp, dict):
            fp = dict(fp)
            inputs = fp.get("inputs")
            if isinstance(inputs, list) and len(inputs) == len(self.segments):
                fp["inputs"] = [inputs[k]]
            if isinstance(fp.get("scales"), dict):
                fp["scales"] = {n: v for n, v in fp["scales"].items() if n == name}
            out["fingerprint"] = fp
        if pin is not None:
            for key in ("config",):
                if isinstance(out.get(key), dict):
                    out[key] = {**out[key], "scale": pin}
            if isinstance(out.get("fingerprint"), dict) and isinstance(
                out["fingerprint"].get("config"), dict
            ):
                out["fingerprint"]["config"] = {**out["fingerprint"]["config"], "scale": pin}
        return out

    # -- the sink interface --
    def begin(self, infos, meta, resume: bool):
        if resume:
            raise ValueError("a task's segments are run afresh (resume is per segment)")
        self.meta = meta
        for info in infos:
            k = self.by_name[info.name]
            # the camera's store sizes its boxes from its processing size in the metadata, as in a one-camera
            # segment
            self.stores[k].begin([info], self._meta_for(meta, k), False)
            self.began[k] = True
            self.opened.append(self.stores[k])
            self.opened_k.append(k)
        for k, store in enumerate(self.stores):
            if not self.began[k]:  # could not be opened: run_job reports it (error, then finish)
                store.begin([], self._meta_for(meta, k), False)
                self.began[k] = True
        return None

    def add_recognitions(self, step, keys, embeddings, detections) -> None:
        """The Sink method: each camera's recognitions go to its own store, in its own camera index 0."""
        self.add_faces(step, keys, detections)
        self.add_embeddings(step, embeddings)

    @property
    def defers_recognitions(self) -> bool:
        """The StoreSink property: true when every camera's store takes recognitions in two halves."""
        return all(getattr(s, "defers_recognitions", False) for s in self.stores)

    def add_faces(self, step, keys, detections) -> None:
        """The StoreSink method, per camera (its own camera index 0); the embeddings follow in the same order."""
        by_camera: dict[int, list[int]] = defaultdict(list)
        for n, (c, _t, _d) in enumerate(keys):
            by_camera[c].append(n)
        for c, picks in by_camera.items():
            self.opened[c].add_faces(
                step, [(0, keys[n][1], keys[n][2]) for n in picks], _camera_slice(detections, c)
            )
        self._picks.append(by_camera)

    def add_embeddings(self, step, embeddings) -> None:
        emb = np.asarray(embeddings)
        for c, picks in self._picks.popleft().items():
            self.opened[c].add_embeddings(step, emb[picks])

    def frame(self, c: int, frame, rows_frame=None) -> None:
        self.opened[c].frame(0, frame, rows_frame)

    def add_tentative(self, step, rows) -> None:
        """The Sink method: each camera's tentative boxes go to its own store."""
        for c, cam_rows in enumerate(rows):
            if c < len(self.opened):
                self.opened[c].add_tentative(step, [cam_rows])

    def write(self, c: int, rows, frame=None, scale: float = 1.0):
        self.frames[self.opened_k[c]] += 1
        self.opened[c].write(0, rows, frame, scale)

    def error(self, camera: str, message: str, fatal: bool):
        k = self.by_name.get(camera)
        if k is not None:
            self.stores[k].error(camera, message, fatal)
        else:  # the job's own problems ('*'): every camera's segment has them
            for s in self.stores:
                s.error(camera, message, fatal)

    def checkpoint(self, step: int, state, identities):

        for c, store in enumerate(self.opened):
            store.checkpoint(step, slice_state(state, [c]), _camera_identities(identities, c))

    def camera_report(self, report: dict, k: int) -> dict:
        """run_job's report as a one-camera run of task camera ``k`` reports it."""
        name = self.segments[k].camera
        frames, total = self.frames[k], sum(self.frames)
        elapsed = float(report.get("elapsed_s") or 0)
        # its share of the task's time by camera-frames: the segments' times add up to the task's
        share = elapsed * frames / total if total else elapsed / len(self.segments)
        opened = k in self.opened_k
        out = {
            **report,
            "status": report.get("status") if opened else "failed",
            "camera_frames": frames,
            "elapsed_s": round(share, 3),
            "task_elapsed_s": report.get("elapsed_s"),
            "camera_frames_per_s": round(frames / share, 2) if share > 0 else None,
            "errors": len(self.stores[k].inner.errors),
            "failed_cameras": [n for n in report.get("failed_cameras", []) if n == name],
            "task_cameras": [s.camera for s in self.segments],
            "task_camera_frames": report.get("camera_frames"),
        }
        out.pop("steady_camera_frames_per_s", None)
        return out

    def finish(self, status: str, report: dict):
        self.reports = []
        first_error = None
        for k, store in enumerate(self.stores):
            rep = self.camera_report({**report, "status": status}, k)
            try:
                store.finish(rep["status"], rep)
            except OSError as exc:  # one camera's summary: the others still finish
                rep["status"] = "failed"
                first_error = first_error or exc
            self.reports.append(rep)
        if first_error is not None:
            raise first_error


def _task_scales(pipe, segments, fps=None) -> list | None:
    """Each camera's scale as one run of the whole camera chooses it (the cameras probed together, from their
    first frames), None for a camera that cannot be opened; None when the scale is fixed."""
    if getattr(pipe.config, "scale", 1.0) is not None:
        return None

    sources, where = [], []
    for k, seg in enumerate(segments):
        try:
            sources.append(open_source(seg.source, seg.camera, fps))
            where.append(k)
        except SourceError:
            pass  # run_job reports it
    out: list = [None] * len(segments)
    try:
        if sources:
            for k, sc in zip(where, camera_scales(pipe, sources)[0]):
                out[k] = float(sc)
    finally:
        for s in sources:
            s.close()
    return out


def run_task(
    pipe,
    segments,
    out_dir,
    fps=None,
    fingerprints: list | None = None,
    progress: bool | None = False,
) -> dict:
    """Run a task's segments (distinct cameras, one frame range each) in one run_job into their own segment
    folders, then write each completed segment's ``DONE.json``. Returns ``{"status", "segments": [report per
    segment], ...}``; a segment's report is what its own run_job would report (its status, camera_frames, errors).
    Re-running replaces the task's segment folders."""

    segments = list(segments)
    if len({s.camera for s in segments}) != len(segments):
        raise ValueError("a task holds at most one segment of each camera")
    if fingerprints is None:
        fingerprints = [segment_fingerprint(pipe, s, fps) for s in segments]
    stores, items = [], []
    for seg in segments:
        folder = segment_dir(out_dir, seg)
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        store = attach_store(
            pipe,
            DirectorySink(folder, checkpoint_every=10**9, force=True),
            online=True,
            per_step=False,  # embeddings batched as a plain run's
        )
        store.enabled = (
            False  # names and groups are decided once, over the merged run (merge_segments)
        )
        stores.append(store)
        try:
            inner = open_source(seg.source, seg.camera, fps)
            last = inner.info.num_frames is None or seg.stop >= inner.info.num_frames
            items.append(RangeSource(inner, seg.start, None if last else seg.stop, seg))
        except SourceError:
            items.append(
                seg.source
            )  # run_job reports why it cannot be opened, in the segment's summary
    pins = _task_scales(pipe, segments, fps)
    saved, scales = pipe.config, None
    known = sorted({p for p in pins or [] if p is not None})
    if pins is not None and len(known) == 1:
        pipe.config = replace(saved, scale=known[0])  # as a one-camera segment runs
    elif pins is not None and known:
        scales = [1.0 if p is None else p for p in pins]  # each camera at its own scale
    sink = TaskSink(pipe, segments, stores, scales=None if pins is None else pins)
    try:
        report = run_job(
            pipe,
            items,
            sink,
            names=[s.camera for s in segments],
            fps=fps,
            progress=progress,
            scales=scales,
        )
    finally:
        pipe.config = saved
    reports = getattr(sink, "reports", None) or [
        sink.camera_report(report, k) for k in range(len(segments))
    ]
    for k, (seg, rep) in enumerate(zip(segments, reports)):
        if pins is not None and pins[k] is not None:
            rep["camera_scale"] = {"scale": pins[k], "rule": "auto, from the camera's first frames"}
        if rep.get("status") == "complete":
            folder = segment_dir(out_dir, seg)
            done = {
                "format": DONE_FORMAT,
                "segment": asdict(seg),
                "fingerprint": json.loads(json.dumps(fingerprints[k])),
                "files": {n: file_digest(folder / n) for n in _segment_files(seg)},
                "report": strict_json(rep),
            }
            write_text_atomically(folder / DONE_FILE, json.dumps(done, indent=1, allow_nan=False))
    statuses = [r.get("status") for r in reports]
    status = (
        "interrupted"
        if "interrupted" in statuses
        else "complete"
        if all(s == "complete" for s in statuses)
        else "partial"
    )
    return {
        "status": status,
        "segments": reports,
        "task_report": report,
        "steps": report.get("steps"),
        "camera_frames": report.get("camera_frames"),
        "elapsed_s": report.get("elapsed_s"),
    }


def run_tasks_in_process(pipe, tasks, out_dir, fps, fingerprints: dict, progress=None):
    """Yield (task, per-segment reports) for every task, one after another in this process: a task of one segment
    runs through :func:`jaxface.scale.segments.run_segment` (the one-camera path, unchanged)."""

    for task in tasks:
        fps_list = [fingerprints[(s.camera, s.index)] for s in task.segments]
        if len(task.segments) == 1:
            seg = task.segments[0]
            yield task, [run_segment(pipe, seg, out_dir, fps, fps_list[0], progress=progress)]
        else:
            yield task, run_task(pipe, task.segments, out_dir, fps, fps_list, progress)["segments"]
