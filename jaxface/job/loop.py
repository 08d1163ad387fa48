"""The loop of the online pass: read, step, recognise, identities, write, checkpoint (:func:`run_job`)."""

import math
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import jaxface
import tracking
from jaxface.detector import letterbox
from jaxface.job.cameras import (
    Cameras,
    merge_states,
    open_cameras,
    resize_frame,
    scatter_cameras,
    slice_state,
    warn_memory,
)
from jaxface.job.checkpoint import job_fingerprint, pipeline_metadata
from jaxface.job.config import EMBED_HOLD_STEPS
from jaxface.job.embedding_queue import EmbeddingQueue
from jaxface.job.progress import Progress
from jaxface.job.sinks import Sink
from jaxface.rundir import (
    JobError,
)
from jaxface.video import (
    CameraReader,
    camera_names,
    check_camera_names,
)

if TYPE_CHECKING:  # the job loop is driven by the facade and never imports it
    from jaxface.job.engine import Engine
    from jaxface.job.identities import TrackIdentities


class _InterruptGuard:
    """SIGINT during the job, handled so that it never lands inside XLA or a decoder: the first sets a flag that the
    loop checks between steps (the job then stops cleanly, status interrupted); a second aborts the process at once
    (exit 130, even when the main thread is busy inside a compiled call: a watcher thread sees the signal through
    ``signal.set_wakeup_fd``). Outside the main thread (where handlers cannot be set) it does nothing."""

    def __init__(self):
        self.flag = threading.Event()
        self._active = False

    def __enter__(self):
        if self._active or threading.current_thread() is not threading.main_thread():
            return self
        try:
            self._old_handler = signal.signal(signal.SIGINT, self._on_signal)
        except (ValueError, OSError):
            return self
        self._active = True
        self._rsock, self._wsock = socket.socketpair()
        self._wsock.setblocking(False)
        try:
            self._old_fd = signal.set_wakeup_fd(self._wsock.fileno(), warn_on_full_buffer=False)
        except (ValueError, OSError):
            self._old_fd = None
        self._watcher = threading.Thread(target=self._watch, daemon=True, name="jaxface-sigint")
        self._watcher.start()
        return self

    def _on_signal(self, signum, frame):
        if not self.flag.is_set():
            self.flag.set()
            print(
                "\ninterrupt: stopping after this step (press Ctrl-C again to abort at once)",
                file=sys.stderr,
                flush=True,
            )

    def _watch(self):
        seen = 0
        while True:
            try:
                data = self._rsock.recv(64)
            except OSError:
                return
            if not data:
                return
            seen += data.count(bytes([signal.SIGINT]))
            if seen >= 1:
                self.flag.set()
            if seen >= 2:
                os.write(
                    2,
                    b"\naborted by a second interrupt; continue with --resume from the last checkpoint\n",
                )
                os._exit(130)

    def is_set(self) -> bool:
        return self.flag.is_set()

    def __exit__(self, *exc):
        if not self._active:
            return False
        self._active = False
        if self._old_fd is not None:
            signal.set_wakeup_fd(self._old_fd)
        signal.signal(signal.SIGINT, self._old_handler)
        self._wsock.close()
        self._watcher.join(timeout=5.0)
        self._rsock.close()
        return False


class _GroupIdentities:
    """The job's TrackIdentities seen with a group's camera numbers (group camera k is job camera ``cams[k]``), so
    that evidence, checkpoints and the store keep job cameras."""

    def __init__(self, inner: "TrackIdentities", cams: list[int]):
        self._inner, self._cams = inner, cams

    def add(self, camera, *args, **kwargs):
        return self._inner.add(self._cams[camera], *args, **kwargs)

    def add_appearance(self, camera, *args, **kwargs):
        return self._inner.add_appearance(self._cams[camera], *args, **kwargs)

    def identity(self, camera, *args, **kwargs):
        return self._inner.identity(self._cams[camera], *args, **kwargs)

    def has(self, camera, *args, **kwargs):
        return self._inner.has(self._cams[camera], *args, **kwargs)

    def expect(self, camera, *args, **kwargs):
        return self._inner.expect(self._cams[camera], *args, **kwargs)

    def is_known(self, camera, *args, **kwargs):
        return self._inner.is_known(self._cams[camera], *args, **kwargs)

    def forget_dead(self, camera, *args, **kwargs):
        return self._inner.forget_dead(self._cams[camera], *args, **kwargs)

    def __getattr__(self, name):  # step, tracks, ... of the job's
        return getattr(self._inner, name)


def _group_callbacks(sink, cams: list[int], num: int):
    """The sink's ``add_recognitions``, ``add_tentative`` and ``add_faces`` (None where it has none) for one camera
    group's recognise / rows_for_step / queued faces: they get job camera indices and job-wide arrays, as with one
    batch of all cameras."""
    rec = getattr(sink, "add_recognitions", None)
    tent = getattr(sink, "add_tentative", None)
    faces = getattr(sink, "add_faces", None)
    if cams == list(range(num)):
        return rec, tent, faces
    group_rec = group_tent = group_faces = None

    def job_keys(keys):  # group camera k is job camera cams[k]
        return [(cams[c], t, d) for c, t, d in keys]

    if rec is not None:

        def group_rec(step, keys, emb, dets):
            return rec(step, job_keys(keys), emb, scatter_cameras(dets, cams, num))

    if tent is not None:

        def group_tent(step, rows):
            full = [[] for _ in range(num)]
            for k, r in enumerate(rows):
                full[cams[k]] = r
            return tent(step, full)

    if faces is not None:

        def group_faces(step, keys, dets):
            return faces(step, job_keys(keys), scatter_cameras(dets, cams, num))

    return group_rec, group_tent, group_faces


class _HeldStep(NamedTuple):
    """One group's step in the default mode, waiting for its faces' embeddings (:meth:`_Loop.flush`): what the
    per-step path would have finished at once."""

    step: int
    group: int
    tracks: object  # host TrackOutputs
    detections: object  # host FaceDetections
    flat: list  # [(camera, slot, detection index)] of the faces queued, in queue order
    numbers: np.ndarray
    valid: np.ndarray


def _job_meta(pipe, inputs, names, fps, cams: Cameras) -> dict:
    """The run metadata the sink records (versions, models, processing) with the job's fingerprint."""
    fingerprint = job_fingerprint(pipe, inputs, names, fps)
    fingerprint["scales"] = {i.name: sc for i, sc in zip(cams.infos, cams.scales)}
    return {
        "jaxface": jaxface.__version__,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": jax.local_device_count(),  # the camera axis is split over them (jaxface.camera_sharding)
        **pipeline_metadata(pipe),
        "processing": cams.processing,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "fingerprint": fingerprint,
    }


def _announce(pipe, sink, cams: Cameras) -> None:
    """What the user should know before the first step: memory, notes, automatic scales, unopenable cameras."""
    warn_memory(cams.infos)
    for info in cams.infos:
        if getattr(info, "note", None):
            print(f"note: {info.note}", file=sys.stderr)
    for info, sc in zip(cams.infos, cams.scales):
        if sc != 1.0 and pipe.config.scale is None:
            why = cams.processing["cameras"][info.name]["rule"].removeprefix("auto: ")
            print(
                f"note: {info.name}: processed at scale {sc:g} ({why}; --scale fixes it)",
                file=sys.stderr,
            )
    for name, message in cams.open_errors:
        print(f"error: {message}", file=sys.stderr)
        sink.error(name, message, True)


class _Loop:
    """The steps of one job, as named stages: **read** (the next frame of every camera, decoded ahead by the
    readers and letterboxed per canvas group), **step** (the compiled detect + SORT, or the Kalman prediction, of
    every group, dispatched one step ahead so the device works while the host writes), **recognise** (align and
    embed the tracks that need a name, match them, feed the identities), **write** (each camera's rows to the
    sink) and the periodic checkpoint. Tracking never depends on recognition, so dispatching ahead changes no row."""

    def __init__(self, pipe, sink, cams: Cameras, restored, progress, max_frames):
        self.pipe, self.sink, self.cams, self.max_frames = pipe, sink, cams, max_frames
        self.num = num = len(cams.sources)
        self.mean = pipe.detector.model_config.mean_bgr
        self.start = 0
        state = pipe.init_state(num)
        self.identities = pipe.new_identities()
        if restored is not None:
            ck, arrays = restored
            self.start = int(ck["step"])
            state = tracking.SortState(**{k: jnp.asarray(arrays[k]) for k in state._fields})
            self.identities = pipe.restore_identities(ck["identities"])
        self.initial_state = state
        self.fresh = (
            restored is None
        )  # a fresh run checkpoints its step 0 (--resume after an early stop)
        groups = cams.groups
        # one tracker state per group (job-wide again for checkpoints), identities seen with group camera numbers
        self.states = [slice_state(state, g_cams) for _, g_cams in groups]
        self.views = [_GroupIdentities(self.identities, g_cams) for _, g_cams in groups]
        # the sink's optional add_recognitions / add_tentative (the track store's), per group in job cameras
        self.callbacks = [_group_callbacks(sink, g_cams, num) for _, g_cams in groups]
        self.committed = list(self.states)  # the states after the last step processed to the end
        # the default mode: faces aligned at their step, embedded in batches; the steps wait here until then
        self.queue = EmbeddingQueue(pipe) if pipe.batches_embeddings(sink) else None
        self.held: list[_HeldStep] = []
        self.held_embeddings: np.ndarray | None = (
            None  # taken from the queue, not yet used by every held step
        )
        self.readers = [
            CameraReader(s, start=self.start, transform=self._resizer(c))
            for c, s in enumerate(cams.sources)
        ]
        self.active = [True] * num
        self.failed_cameras: set[int] = set()
        total = max((i.num_frames or 0) for i in cams.infos) or None
        self.camera_frames = 0
        self.step_index = self.start
        self.first_step_s = None
        self.recognised = 0
        self.t_start = time.perf_counter()
        enabled = sys.stderr.isatty() if progress is None else progress
        self.bar = Progress(total, enabled, unit="step", start=self.start)

    def _resizer(self, c):
        cams = self.cams
        if cams.proc_hw[c] == (cams.infos[c].height, cams.infos[c].width):
            return None
        hw = cams.proc_hw[c]
        return lambda f: resize_frame(f, hw)

    # ---- read ----
    def read(self):
        """The next step's frames: per group its canvas and sizes, and per camera its frame number, validity and
        frame. Problems are collected with the batch and reported when it is processed, so a checkpoint never
        holds an error of a step it does not contain."""
        num, cams = self.num, self.cams
        frames, numbers, valid, raw = (
            [],
            np.zeros(num, np.int64),
            np.zeros(num, bool),
            [None] * num,
        )
        problems = []
        for c, r in enumerate(self.readers):
            frame = None
            if self.active[c]:
                item = r.next()
                if item is None:
                    self.active[c] = False
                else:
                    index, frame, error = item
                    if frame is not None and frame.shape != (*cams.proc_hw[c], 3):
                        # the readers check sizes already; this guard keeps any odd frame off the canvas
                        error = f"{cams.infos[c].path} frame {index + 1}: shape {frame.shape}, expected {(*cams.proc_hw[c], 3)}; skipped"
                        frame = None
                    if error is not None:
                        problems.append((c, error, frame is None and index < 0))
                    if frame is not None:
                        numbers[c] = index + 1
                        valid[c] = True
            frames.append(frame if frame is not None else np.zeros((1, 1, 3), np.uint8))
            raw[c] = frame
        canvases = [
            letterbox([frames[c] for c in g_cams], hw, self.mean) for hw, g_cams in cams.groups
        ]
        return canvases, numbers, valid, raw, problems

    def report_problems(self, problems) -> None:
        for c, error, fatal in problems:
            print(f"warning: {error}", file=sys.stderr)
            self.sink.error(self.cams.infos[c].name, error, fatal)
            if "decoding stopped" in error or fatal:
                self.failed_cameras.add(c)

    # ---- step ----
    def launch(self, at_step, canvases, valid):
        """Dispatch step ``at_step``'s compiled detect + SORT (or Kalman prediction) for every group with a frame;
        advances ``states``. Returns (group, device frames, tracks, detections) per launched group."""
        pipe, out = self.pipe, []
        for g, ((_, g_cams), (canvas, sizes)) in enumerate(zip(self.cams.groups, canvases)):
            group_valid = valid[g_cams]
            if not group_valid.any():
                continue  # a group whose cameras all ended or all lost this frame costs nothing
            if at_step % pipe.config.detect_every == 0:
                frames_device = pipe.frames_to_device(canvas)
                self.states[g], o = pipe._detect_track(
                    frames_device, jnp.asarray(sizes), jnp.asarray(group_valid), self.states[g]
                )
                out.append((g, frames_device, o.tracks, o.detections))
            else:
                # prediction only: nothing reads the frames (recognise needs a detection step)
                self.states[g], tracks_dev = pipe._predict_track(self.states[g], group_valid)
                out.append((g, None, tracks_dev, None))
        return out

    # ---- recognise and write ----
    def recognise_and_write(self, step, fetched, numbers, valid, raw, detector_ran) -> None:
        """Per launched group: the faces that need recognition embedded and matched, the rows of every camera
        with a frame written to the sink. In the default mode (``self.queue``) the faces are aligned and queued
        and the rest waits for :meth:`flush`."""
        if self.queue is not None:
            self.hold(step, fetched, numbers, valid, raw, detector_ran)
            return
        pipe, cams = self.pipe, self.cams
        self.identities.step = step
        for g, frames_device, tracks, dets in fetched:
            g_cams = cams.groups[g][1]
            group_valid = valid[g_cams]
            on_rec, on_tent, _ = self.callbacks[g]
            self.recognised += pipe.recognise(
                frames_device,
                step,
                tracks,
                dets,
                self.views[g],
                group_valid,
                detector_ran,
                on_recognition=on_rec,
            )
            self.write_rows(g, step, tracks, dets, numbers, valid, raw)

    def write_rows(self, g, step, tracks, dets, numbers, valid, raw) -> None:
        """One group's rows of one step to the sink (``raw``: the frames, None in the default mode's flush)."""
        cams = self.cams
        g_cams = cams.groups[g][1]
        rows = self.pipe.rows_for_step(
            tracks,
            dets,
            self.views[g],
            numbers[g_cams],
            valid[g_cams],
            cams.scale_back[g_cams],
            on_tentative=self.callbacks[g][1],
        )
        for k, c in enumerate(g_cams):
            if valid[c]:
                frame = None if raw is None else raw[c]
                self.sink.write(c, rows[k], frame, 1.0 / float(cams.scale_back[c][0]))

    def hold(self, step, fetched, numbers, valid, raw, detector_ran) -> None:
        """The default mode's step: choose the faces as the per-step path does, align and queue them, record their
        boxes and quality and cut their thumbnails now (the frames are not kept), and hold the rest of the step
        (names, recognitions, rows) until the batch is embedded."""
        pipe, cams = self.pipe, self.cams
        for g, frames_device, tracks, dets in fetched:
            g_cams = cams.groups[g][1]
            group_valid = valid[g_cams]
            view = self.views[g]
            _, flat = pipe.wanted_faces(step, tracks, view, group_valid, detector_ran, True)
            if flat:
                self.queue.add(frames_device, flat, dets)
                self.recognised += len(flat)
                for c, slot, _ in flat:
                    view.expect(c, int(tracks.ids[c, slot]))
                # the sink defers recognitions (Engine.batches_embeddings), so it has add_faces and frame
                self.callbacks[g][2](
                    step, [(c, int(tracks.ids[c, slot]), d) for c, slot, d in flat], dets
                )
            for k, c in enumerate(g_cams):
                if valid[c]:  # the frame of the camera's rows, if it has any, as write() would pass
                    reported = bool((tracks.reported[k] & tracks.alive[k]).any())
                    self.sink.frame(c, raw[c], int(numbers[c]) if reported else None)
            # numbers and valid are this step's own arrays (read() makes new ones every step)
            self.held.append(_HeldStep(step, g, tracks, dets, flat, numbers, valid))
        if self.queue.full() or len(self.held) >= EMBED_HOLD_STEPS * len(self.cams.groups):
            self.flush()

    def flush(self) -> None:
        """Embed the queued faces and finish the held steps in order: recognitions to the store, names to the
        identities, rows to the sink; as the per-step path would have at each step."""
        if self.queue is None or not self.held:
            return
        if self.held_embeddings is None:
            self.held_embeddings = self.queue.take()
        while self.held:
            held = self.held[0]
            n = len(held.flat)
            emb, rest = self.held_embeddings[:n], self.held_embeddings[n:]
            self.identities.step = held.step
            if n:
                self.sink.add_embeddings(held.step, emb)
                self.pipe.name_faces(held.flat, held.tracks, emb, self.views[held.group])
            self.held_embeddings = rest
            self.held.pop(0)
            self.write_rows(
                held.group, held.step, held.tracks, held.detections, held.numbers, held.valid, None
            )
        self.held_embeddings = None

    def run(self, guard) -> tuple[str, bool]:
        """Every step until the cameras end, ``max_frames`` or an interrupt; returns (status, clean stop). The
        held steps of the default mode are finished before it returns, also when a step raised (best effort)."""
        try:
            result = self._steps(guard)
        except BaseException:
            self._flush_after_failure()
            raise
        self.flush()
        return result

    def _flush_after_failure(self) -> None:
        if not self.held:
            return
        first, last = self.held[0].step, self.held[-1].step
        try:
            self.flush()
        except Exception as exc:  # the job's own error is reported by the caller
            print(
                f"warning: the rows of steps {first + 1}-{last + 1} could not be finished "
                f"({type(exc).__name__}: {exc}); --resume restarts from the last checkpoint",
                file=sys.stderr,
            )

    def _steps(self, guard) -> tuple[str, bool]:
        pipe, sink, max_frames = self.pipe, self.sink, self.max_frames
        status, clean_stop = "complete", False
        if self.fresh:
            sink.checkpoint(self.step_index, self.initial_state, self.identities)  # step 0
        ahead = None  # (step, launched) dispatched early
        batch = self.read()
        while any(self.active) and (max_frames is None or self.step_index < max_frames):
            step = self.step_index
            if guard.is_set():
                return "interrupted", True
            canvases, numbers, valid, raw, problems = batch
            self.report_problems(problems)
            if not valid.any():
                if not any(self.active):
                    break
                batch = self.read()
                self.step_index += 1
                continue
            t0 = time.perf_counter()
            detector_ran = step % pipe.config.detect_every == 0
            launched = ahead[1] if ahead is not None and ahead[0] == step else None
            if launched is None:
                launched = self.launch(step, canvases, valid)
            ahead = None
            self.committed = list(self.states)  # (futures of) the states after this step
            batch = self.read()  # decode/assemble the next step while the device works
            next_valid = batch[2]
            if next_valid.any() and (max_frames is None or step + 1 < max_frames):
                ahead = (step + 1, self.launch(step + 1, batch[0], next_valid))
            fetched = [
                (g, frames_device, jax.device_get(t), None if d is None else jax.device_get(d))
                for g, frames_device, t, d in launched
            ]
            pipe.timings["detect_track_s"] += time.perf_counter() - t0
            self.recognise_and_write(step, fetched, numbers, valid, raw, detector_ran)
            self.camera_frames += int(valid.sum())
            if self.first_step_s is None:
                self.first_step_s = time.perf_counter() - self.t_start
            self.step_index += 1
            rate = self.camera_frames / max(time.perf_counter() - self.t_start, 1e-9)
            self.bar.update(self.step_index, f"{rate:.1f} camera-frames/s")
            if self.step_index % getattr(sink, "checkpoint_every", 10**12) == 0:
                self.flush()
                sink.checkpoint(
                    self.step_index,
                    merge_states(self.committed, self.cams.groups, self.num),
                    self.identities,
                )
        if guard.is_set():  # came during the last step
            return "interrupted", True
        return status, clean_stop

    def close(self) -> None:
        for r in self.readers:
            r.close()
        self.bar.close()

    def report(self, status: str, elapsed: float, state) -> dict:
        """run_job's report (and the summary's run fields)."""
        steady = elapsed - (self.first_step_s or 0.0)
        num, frames = self.num, self.camera_frames
        return {
            "status": status,
            "steps": self.step_index,
            "camera_frames": frames,
            "faces_embedded": self.recognised,
            "elapsed_s": round(elapsed, 3),
            "first_step_s": round(self.first_step_s or 0.0, 3),
            "camera_frames_per_s": round(frames / elapsed, 2) if elapsed > 0 else None,
            "steady_camera_frames_per_s": round((frames - num) / steady, 2)
            if steady > 0 and frames > num
            else None,
            "timings_s": {k: round(v, 3) for k, v in self.pipe.timings.items()},
            "errors": len(getattr(self.sink, "errors", [])),
            "failed_cameras": sorted(self.cams.infos[c].name for c in self.failed_cameras)
            + [n for n, _ in self.cams.open_errors],
            "tracker_dropped_detections": int(np.asarray(state.dropped_detections).sum()),
            "ended": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }


def run_job(
    pipe: "Engine",
    inputs: list,
    sink: Sink,
    names: list[str] | None = None,
    fps: float | None = None,
    progress: bool | None = None,
    resume: bool = False,
    max_frames: int | None = None,
    scales: list[float] | None = None,
) -> dict:
    """Process all cameras together, one frame of each per step. Returns a report dict (frames, errors, timings).

    Each camera runs at its own processed size (``scales``, one per input, else the config's scale, else chosen
    per camera by :func:`camera_scales`); cameras of one canvas bucket share one compiled step, and every step
    advances every camera by one frame. A camera's rows are those it gets alone (``tests/job/test_camera_groups.py``).
    Time segments of one camera should decide the scale once (``camera_scales``) and pass it here.

    Cameras that cannot be opened are reported and left out; the others run. A camera that fails mid-way or a bad
    frame is reported and the remaining cameras continue.

    Raises JobError (a ValueError) before anything is opened when an input is given twice, ``names`` are not
    unique file-system-safe names (see ``jaxface.video.check_camera_names``), ``fps`` is not a positive finite
    number or ``max_frames`` is not an integer >= 1; and what ``sink.begin`` raises (OutputError, ResumeError).
    SIGINT while it runs stops it after the current step with status ``interrupted`` (main thread only).
    """
    check_job_arguments(inputs, names, fps, max_frames)
    if scales is not None and (
        len(scales) != len(inputs)
        or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.05 <= v <= 4.0
            for v in scales
        )
    ):
        raise JobError(f"scales: expected one factor in [0.05, 4] per input, got {scales!r}")
    names = names or camera_names(
        [str(i) if isinstance(i, (str, Path)) else f"camera{k}" for k, i in enumerate(inputs)]
    )
    cams = open_cameras(pipe, inputs, names, fps, scales)
    meta = _job_meta(pipe, inputs, names, fps, cams)
    guard = _InterruptGuard().__enter__()  # from here on, Ctrl-C only sets the flag
    try:
        restored = sink.begin(cams.infos, meta, resume)  # meta: each camera's processing size
    except BaseException:
        guard.__exit__(None, None, None)
        raise
    _announce(pipe, sink, cams)
    if not cams.sources:
        try:
            sink.finish("failed", {"frames": 0})
        finally:
            guard.__exit__(None, None, None)
        return {"steps": 0, "camera_frames": 0, "errors": len(cams.open_errors), "status": "failed"}
    try:  # until the loop below owns the guard
        loop = _Loop(pipe, sink, cams, restored, progress, max_frames)
    except BaseException:
        guard.__exit__(None, None, None)
        raise
    status, clean_stop = "complete", False
    # the SIGINT handler stays until the summary is written, and goes whatever happens
    with guard:
        try:
            status, clean_stop = loop.run(guard)
        except KeyboardInterrupt:  # outside the main thread, or raised by a callee: may be mid-step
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
            message = f"processing failed at step {loop.step_index}: {type(exc).__name__}: {exc}"
            print(f"error: {message}", file=sys.stderr)
            sink.error("*", message, True)
        finally:
            loop.close()
        elapsed = time.perf_counter() - loop.t_start
        # a clean stop is resumable from exactly here; an exception mid-step may leave that step half written, and
        # --resume restarts from the last periodic checkpoint instead
        state = merge_states(loop.committed, cams.groups, loop.num)
        if status == "complete" or clean_stop:
            try:
                sink.checkpoint(loop.step_index, state, loop.identities)
            except OSError as exc:
                status = "failed"
                message = f"writing the checkpoint failed: {exc}"
                print(f"error: {message}", file=sys.stderr)
                sink.error("*", message, True)
        if (
            status == "complete" and guard.is_set()
        ):  # during the final checkpoint: still an interrupt
            status = "interrupted"
        report = loop.report(status, elapsed, state)
        try:
            sink.finish(status, report)
        except OSError as exc:
            print(f"error: could not write the summary: {exc}", file=sys.stderr)
            report["status"] = "failed"
        if status == "interrupted":
            print(f"interrupted after {loop.step_index} steps", file=sys.stderr)
        return report


# frames one camera holds at once: the reader's queue (CameraReader, 8), the step's batch and the writer's


def check_job_arguments(inputs, names, fps, max_frames) -> None:
    if not isinstance(inputs, (list, tuple)) or not inputs:
        raise JobError(f"inputs: expected a non-empty list of cameras, got {inputs!r}")
    if fps is not None and (
        isinstance(fps, bool)
        or not isinstance(fps, (int, float))
        or not (math.isfinite(fps) and 0 < fps <= 1000)
    ):
        raise JobError(f"fps must be a number in (0, 1000], got {fps!r}")
    if max_frames is not None and (
        isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1
    ):
        raise JobError(
            f"max_frames must be an integer >= 1 (or None for all frames), got {max_frames!r}"
        )
    seen: dict[str, int] = {}
    for k, item in enumerate(inputs):
        if isinstance(item, (str, Path)):
            key = os.path.normcase(os.path.realpath(str(item)))
            if key in seen:
                raise JobError(
                    f"input {item} is given twice (inputs {seen[key] + 1} and {k + 1}); each camera must be a "
                    "different file or folder"
                )
            seen[key] = k
    if names is not None:
        try:
            check_camera_names(list(names), len(inputs))
        except ValueError as exc:
            raise JobError(str(exc)) from exc
