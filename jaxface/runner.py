"""The stateful shell of the multi-camera job: readers in, compiled steps, writers out, checkpoints for --resume.

Output folder layout (documented in the README):

* ``<camera>.csv``: MOTChallenge rows ``frame,track_id,left,top,width,height,score,-1,-1,-1,identity,similarity``
  (no header; score -1 where the box is a Kalman prediction on a frame without detection), appended and flushed as the
  job runs;
* ``summary.json``: per identity the cameras, frame counts and time ranges where it appeared, per camera its frames
  and errors, and the run metadata (weights, thresholds, versions, timings), with ``status`` complete / interrupted /
  failed;
* ``<camera>.mp4`` with ``--video``: annotated frames;
* ``.jaxface_checkpoint/``: tracker state, identity evidence and the CSV byte offsets of the last checkpoint, which
  ``--resume`` continues from.
"""

import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from jaxface.pipeline import FacePipeline, TrackIdentities, TrackRow, pipeline_metadata
from jaxface.video import CameraReader, SourceError, camera_names, open_source

CHECKPOINT_DIR = ".jaxface_checkpoint"


class OutputError(OSError):
    """The output folder cannot be used or written."""


class SummaryBuilder:
    """Who appeared where and when, accumulated row by row (constant memory per identity and camera segment)."""

    def __init__(self, gap_s: float = 1.0):
        self.gap_s = gap_s
        self.data: dict = {}

    def add(self, camera: str, fps: float, row: TrackRow) -> None:
        ident = self.data.setdefault(row.identity, {})
        cam = ident.setdefault(
            camera,
            {
                "frames": 0,
                "first_frame": row.frame,
                "last_frame": row.frame,
                "segments": [],
                "tracks": [],
            },
        )
        # frames counts distinct frames where this identity is on this camera
        if cam.get("_last_counted") != row.frame:
            cam["frames"] += 1
            cam["_last_counted"] = row.frame
        cam["first_frame"] = min(cam["first_frame"], row.frame)
        cam["last_frame"] = max(cam["last_frame"], row.frame)
        t = (row.frame - 1) / fps
        segs = cam["segments"]
        if segs and t - segs[-1][1] <= self.gap_s:
            segs[-1][1] = t
        else:
            segs.append([t, t])
        if row.track_id not in cam["tracks"]:
            cam["tracks"].append(row.track_id)

    def to_json(self, fps_by_camera: dict[str, float]) -> dict:
        out = {}
        for name, cams in sorted(self.data.items()):
            entry = {"cameras": {}, "total_frames": 0}
            for cam, d in sorted(cams.items()):
                fps = fps_by_camera.get(cam, 25.0)
                entry["cameras"][cam] = {
                    "frames": d["frames"],
                    "first_frame": d["first_frame"],
                    "last_frame": d["last_frame"],
                    "first_time_s": round((d["first_frame"] - 1) / fps, 3),
                    "last_time_s": round((d["last_frame"] - 1) / fps, 3),
                    "time_ranges_s": [
                        [round(a, 3), round(b + 1 / fps, 3)] for a, b in d["segments"]
                    ],
                    "track_ids": sorted(d["tracks"]),
                }
                entry["total_frames"] += d["frames"]
            out[name] = entry
        return out

    def state(self) -> dict:
        return self.data

    def restore(self, data: dict) -> None:
        self.data = data


class MemorySink:
    """Keeps every row in memory (the Python API on arrays)."""

    def __init__(self):
        self.rows: list[list[TrackRow]] = []
        self.errors: list[dict] = []
        self.summary = SummaryBuilder()
        self.infos = []

    def begin(self, infos, meta, resume: bool):
        self.infos = infos
        self.rows = [[] for _ in infos]
        return None

    def write(self, c: int, rows: list[TrackRow], frame=None, scale: float = 1.0):
        self.rows[c].extend(rows)
        for r in rows:
            self.summary.add(self.infos[c].name, self.infos[c].fps, r)

    def error(self, camera: str, message: str, fatal: bool):
        self.errors.append({"camera": camera, "error": message, "fatal": fatal})

    def checkpoint(self, step, state, identities):
        pass

    def finish(self, status: str, report: dict):
        self.report = report


def format_row(r: TrackRow) -> str:
    x1, y1, x2, y2 = r.box_xyxy
    name = r.identity.replace(",", "_")
    return (
        f"{r.frame},{r.track_id},{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},{r.score:.4f},-1,-1,-1,"
        f"{name},{r.similarity:.4f}\n"
    )


class DirectorySink:
    """Writes the output folder incrementally; see the module docstring for the layout."""

    def __init__(self, out_dir: str | Path, video: bool = False, checkpoint_every: int = 100):
        self.out_dir = Path(out_dir)
        self.video = video
        self.checkpoint_every = checkpoint_every
        self.summary = SummaryBuilder()
        self.errors: list[dict] = []
        self._files = []
        self._writers = []
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise OutputError(f"output folder {self.out_dir} exists and is a file")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            probe = self.out_dir / ".jaxface_write_test"
            probe.write_text("ok")
            probe.unlink()
        except OSError as exc:
            raise OutputError(
                f"cannot write to output folder {self.out_dir}: {exc.strerror or exc}"
            ) from exc

    # -- checkpoint files --
    @property
    def ckpt_dir(self) -> Path:
        return self.out_dir / CHECKPOINT_DIR

    def load_checkpoint(self):
        meta_path = self.ckpt_dir / "checkpoint.json"
        if not meta_path.is_file():
            return None
        meta = json.loads(meta_path.read_text())
        with np.load(self.ckpt_dir / "tracker.npz", allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        return meta, arrays

    def begin(self, infos, meta, resume: bool):
        self.infos = infos
        self.meta = meta
        self.started = time.time()
        restored = None
        if not resume and self.ckpt_dir.exists():
            # a fresh run replaces the folder's outputs: a checkpoint of an earlier run must not be resumed into them
            shutil.rmtree(self.ckpt_dir)
        if resume:
            restored = self.load_checkpoint()
            if restored is None:
                print(
                    f"note: no checkpoint in {self.out_dir}; starting from the beginning",
                    file=sys.stderr,
                )
            else:
                ck, _ = restored
                if ck["cameras"] != [i.path for i in infos]:
                    raise OutputError(
                        f"--resume: {self.out_dir} was made from cameras {ck['cameras']}, not {[i.path for i in infos]}"
                    )
                self.summary.restore(ck["summary"])
                self.errors = ck.get("errors", [])
        self._files = []
        for c, info in enumerate(infos):
            path = self.out_dir / f"{info.name}.csv"
            if restored is not None:
                offset = restored[0]["csv_offsets"][c]
                with open(path, "ab") as f:
                    f.truncate(
                        offset
                    )  # drop rows written after the last checkpoint: they are recomputed
                self._files.append(open(path, "a", encoding="utf-8"))
            else:
                self._files.append(open(path, "w", encoding="utf-8"))
        self._writers = [None] * len(infos)
        self._write_summary("running")
        return restored

    def _video_writer(self, c: int, frame, fps: float):
        import cv2

        suffix = (
            "" if not (self.ckpt_dir / "checkpoint.json").exists() else f".from{int(time.time())}"
        )
        path = self.out_dir / f"{self.infos[c].name}{suffix}.mp4"
        writer = cv2.VideoWriter(
            str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frame.shape[1], frame.shape[0])
        )
        if not writer.isOpened():
            raise OutputError(f"cannot open video writer for {path}")
        return writer

    def write(self, c: int, rows: list[TrackRow], frame=None, scale: float = 1.0):
        f = self._files[c]
        for r in rows:
            f.write(format_row(r))
            self.summary.add(self.infos[c].name, self.infos[c].fps, r)
        if self.video and frame is not None:
            if self._writers[c] is None:
                self._writers[c] = self._video_writer(c, frame, self.infos[c].fps)
            self._writers[c].write(annotate(frame, rows, scale))

    def error(self, camera: str, message: str, fatal: bool):
        self.errors.append({"camera": camera, "error": message, "fatal": fatal})

    def checkpoint(self, step: int, state, identities: TrackIdentities):
        offsets = []
        for f in self._files:
            f.flush()
            os.fsync(f.fileno())
            offsets.append(f.tell())
        self.ckpt_dir.mkdir(exist_ok=True)
        arrays = {k: np.asarray(v) for k, v in state._asdict().items()}
        tmp = self.ckpt_dir / "tracker.tmp.npz"
        np.savez(tmp, **arrays)
        meta = {
            "step": step,
            "cameras": [i.path for i in self.infos],
            "csv_offsets": offsets,
            "identities": identities.to_json(),
            "summary": self.summary.state(),
            "errors": self.errors,
        }
        tmp_meta = self.ckpt_dir / "checkpoint.tmp.json"
        tmp_meta.write_text(json.dumps(meta))
        os.replace(tmp, self.ckpt_dir / "tracker.npz")
        os.replace(tmp_meta, self.ckpt_dir / "checkpoint.json")
        self._write_summary("running")

    def _write_summary(self, status: str, report: dict | None = None):
        payload = {
            "status": status,
            "cameras": {
                i.name: {
                    "path": i.path,
                    "kind": i.kind,
                    "fps": i.fps,
                    "frames_expected": i.num_frames,
                    "size": [i.width, i.height],
                    "csv": f"{i.name}.csv",
                }
                for i in self.infos
            },
            "identities": self.summary.to_json({i.name: i.fps for i in self.infos}),
            "errors": self.errors,
            "run": {**self.meta, **(report or {})},
        }
        tmp = self.out_dir / "summary.json.partial"
        tmp.write_text(json.dumps(payload, indent=2, default=str))
        os.replace(tmp, self.out_dir / "summary.json")

    def finish(self, status: str, report: dict):
        for f in self._files:
            try:
                f.close()
            except OSError as exc:
                self.errors.append(
                    {"camera": "*", "error": f"closing {f.name}: {exc}", "fatal": True}
                )
        for w in self._writers:
            if w is not None:
                w.release()
        self._write_summary(status, report)


def annotate(frame, rows: list[TrackRow], scale: float = 1.0):
    import cv2

    out = frame.copy()
    for r in rows:
        x1, y1, x2, y2 = (int(round(v * scale)) for v in r.box_xyxy)
        colour = (0, 200, 0) if r.identity != "unknown" else (0, 165, 255)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        label = f"#{r.track_id} {r.identity} {r.similarity:.2f}"
        cv2.putText(
            out, label, (x1, max(12, y1 - 5)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA
        )
    return out


class Progress:
    def __init__(self, total: int | None, enabled: bool):
        self.total = total
        self.enabled = enabled
        self.start = time.perf_counter()
        self.last = 0.0

    def update(self, done: int, camera_frames: int, force: bool = False):
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self.last < 0.5:
            return
        self.last = now
        elapsed = max(now - self.start, 1e-9)
        fps = camera_frames / elapsed
        text = (
            f"\rframes {done}"
            + (f"/{self.total}" if self.total else "")
            + f"  {fps:.1f} camera-frames/s"
        )
        if self.total and done:
            eta = (self.total - done) * elapsed / done
            text += f"  ETA {int(eta // 60)}:{int(eta % 60):02d}"
        sys.stderr.write(text + "   ")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def run_job(
    pipe: FacePipeline,
    inputs: list,
    sink,
    names: list[str] | None = None,
    fps: float | None = None,
    progress: bool | None = None,
    resume: bool = False,
    max_frames: int | None = None,
) -> dict:
    """Process all cameras together, one frame of each per step. Returns a report dict (frames, errors, timings).

    Cameras that cannot be opened are reported and left out; the others run. A camera that fails mid-way or a bad
    frame is reported and the remaining cameras continue.
    """
    import cv2
    import jax
    import jax.numpy as jnp

    import tracking
    from jaxface import __version__
    from jaxface.detector import letterbox
    from jaxface.pipeline import predict_track_step

    cfg = pipe.config
    names = names or camera_names(
        [str(i) if isinstance(i, (str, Path)) else f"camera{k}" for k, i in enumerate(inputs)]
    )
    sources = []
    open_errors = []
    for item, name in zip(inputs, names):
        try:
            sources.append(open_source(item, name, fps))
        except SourceError as exc:
            open_errors.append((name, str(exc)))
    infos = [s.info for s in sources]
    meta = {
        "jaxface": __version__,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        **pipeline_metadata(pipe),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    restored = sink.begin(infos, meta, resume)
    for name, message in open_errors:
        print(f"error: {message}", file=sys.stderr)
        sink.error(name, message, True)
    if not sources:
        sink.finish("failed", {"frames": 0})
        return {"steps": 0, "camera_frames": 0, "errors": len(open_errors), "status": "failed"}

    num = len(sources)
    scale = cfg.scale
    proc_hw = [(max(1, round(i.height * scale)), max(1, round(i.width * scale))) for i in infos]
    canvas_hw = (
        max(h for h, _ in proc_hw),
        max(w for _, w in proc_hw),
    )  # exact: fixed for the whole run
    mean = pipe.detector.model_config.mean_bgr

    def resizer(hw):
        if scale == 1.0:
            return None
        return lambda f: cv2.resize(f, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)

    start = 0
    state = pipe.init_state(num)
    identities = pipe.new_identities()
    if restored is not None:
        ck, arrays = restored
        start = int(ck["step"])
        state = tracking.SortState(**{k: jnp.asarray(arrays[k]) for k in state._fields})
        identities = TrackIdentities.from_json(ck["identities"])
    readers = [
        CameraReader(s, start=start, transform=resizer(hw)) for s, hw in zip(sources, proc_hw)
    ]
    # boxes are computed on resized frames; outputs go back to input pixels
    scale_back = np.array(
        [
            [i.width / w, i.height / h, i.width / w, i.height / h]
            for i, (h, w) in zip(infos, proc_hw)
        ],
        np.float32,
    )
    active = [True] * num
    failed_cameras = set()
    total = max((i.num_frames or 0) for i in infos) or None
    bar = Progress(total, sys.stderr.isatty() if progress is None else progress)
    camera_frames = 0
    step = start
    status = "complete"
    t_start = time.perf_counter()
    first_step_s = None
    recognised = 0

    def gather():
        frames, numbers, valid, raw = [], np.zeros(num, np.int64), np.zeros(num, bool), [None] * num
        for c, r in enumerate(readers):
            frame = None
            if active[c]:
                item = r.next()
                if item is None:
                    active[c] = False
                else:
                    index, frame, error = item
                    if error is not None:
                        fatal = frame is None and index < 0
                        print(f"warning: {error}", file=sys.stderr)
                        sink.error(infos[c].name, error, fatal)
                        if "decoding stopped" in error or fatal:
                            failed_cameras.add(c)
                    if frame is not None:
                        numbers[c] = index + 1
                        valid[c] = True
            frames.append(frame if frame is not None else np.zeros((1, 1, 3), np.uint8))
            raw[c] = frame
        canvas, sizes = letterbox(frames, canvas_hw, mean)
        return canvas, sizes, numbers, valid, raw

    try:
        batch = gather()
        while any(active) and (max_frames is None or step < max_frames):
            canvas, sizes, numbers, valid, raw = batch
            if not valid.any():
                if not any(active):
                    break
                batch = gather()
                step += 1
                continue
            t0 = time.perf_counter()
            frames_device = jnp.asarray(canvas)
            detector_ran = step % cfg.detect_every == 0
            if detector_ran:
                state, out = pipe._detect_track(
                    frames_device, jnp.asarray(sizes), jnp.asarray(valid), state
                )
                tracks_dev, det_dev = out.tracks, out.detections
            else:
                state, tracks_dev = predict_track_step(state, sort_config=pipe.sort_config)
                det_dev = None
            batch = gather()  # decode/assemble the next step while the device works
            tracks = jax.device_get(tracks_dev)
            dets = jax.device_get(det_dev) if det_dev is not None else None
            pipe.timings["detect_track_s"] += time.perf_counter() - t0
            identities.step = step
            recognised += pipe.recognise(
                frames_device, step, tracks, dets, identities, valid, detector_ran
            )
            rows = pipe.rows_for_step(tracks, dets, identities, numbers, valid, scale_back)
            for c in range(num):
                if valid[c]:
                    sink.write(c, rows[c], raw[c], 1.0 / float(scale_back[c][0]))
            camera_frames += int(valid.sum())
            if first_step_s is None:
                first_step_s = time.perf_counter() - t_start
            step += 1
            bar.update(step, camera_frames)
            if step % getattr(sink, "checkpoint_every", 10**12) == 0:
                sink.checkpoint(step, state, identities)
    except KeyboardInterrupt:
        status = "interrupted"
    except OSError as exc:
        status = "failed"
        message = f"writing outputs failed: {exc}"
        print(f"error: {message}", file=sys.stderr)
        sink.error("*", message, True)
    except (
        Exception
    ) as exc:  # keep what was written and say what happened, then let the caller see it
        status = "failed"
        message = f"processing failed at step {step}: {type(exc).__name__}: {exc}"
        print(f"error: {message}", file=sys.stderr)
        sink.error("*", message, True)
    finally:
        for r in readers:
            r.close()
        bar.close()
    elapsed = time.perf_counter() - t_start
    # an interrupted step may be half written: --resume restarts from the last periodic checkpoint instead
    if status == "complete":
        try:
            sink.checkpoint(step, state, identities)
        except OSError as exc:
            status = "failed"
            sink.error("*", f"writing the checkpoint failed: {exc}", True)
    steady = elapsed - (first_step_s or 0.0)
    report = {
        "status": status,
        "steps": step,
        "camera_frames": camera_frames,
        "faces_embedded": recognised,
        "elapsed_s": round(elapsed, 3),
        "first_step_s": round(first_step_s or 0.0, 3),
        "camera_frames_per_s": round(camera_frames / elapsed, 2) if elapsed > 0 else None,
        "steady_camera_frames_per_s": round((camera_frames - num) / steady, 2)
        if steady > 0 and camera_frames > num
        else None,
        "timings_s": {k: round(v, 3) for k, v in pipe.timings.items()},
        "errors": len(getattr(sink, "errors", [])),
        "failed_cameras": sorted(infos[c].name for c in failed_cameras)
        + [n for n, _ in open_errors],
        "tracker_dropped_detections": int(np.asarray(state.dropped_detections).sum()),
        "ended": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    try:
        sink.finish(status, report)
    except OSError as exc:
        print(f"error: could not write the summary: {exc}", file=sys.stderr)
        report["status"] = "failed"
    return report


def run_to_directory(
    pipe: FacePipeline,
    inputs: list,
    out_dir,
    *,
    video: bool = False,
    resume: bool = False,
    progress: bool | None = None,
    fps: float | None = None,
    checkpoint_every: int = 100,
    max_frames: int | None = None,
) -> dict:
    sink = DirectorySink(out_dir, video=video, checkpoint_every=checkpoint_every)
    return run_job(
        pipe, inputs, sink, fps=fps, progress=progress, resume=resume, max_frames=max_frames
    )
