"""The job's cameras: each at its own size and scale, grouped by canvas, and the tracker state per group."""

import os
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxface.detector import letterbox
from jaxface.video import (
    SourceError,
    open_source,
)

if TYPE_CHECKING:  # the job loop is driven by the facade and never imports it
    from jaxface.job.engine import Engine


# ---- each camera at its own size, and its processing scale ----------------------------------------------------------
# Canvas buckets: every processed frame size is rounded up to a multiple of 8 (RetinaFace's finest stride, so the
# stride-8..32 maps are no larger than the frame's own), and cameras with the same bucket run as one batch of one
# compiled step. Detection is border-exact (docs/speed.md), so a camera's rows do not depend on the bucket's padding
# or on its companions; a camera alone gets the same bucket, hence the same program.
CANVAS_MULTIPLE = 8
# The automatic scale (PipelineConfig.scale None; docs/speed.md "Each camera at its own size and scale"): the median
# height of the faces RetinaFace finds (score >= min_face_score) in a camera's first AUTO_SCALE_PROBE_FRAMES frames at
# scale 1 decides it. Faces of at least AUTO_SCALE_FACE_PX keep scale 1 (large faces are never shrunk); smaller ones
# are enlarged by the smallest step of AUTO_SCALE_STEPS that brings them there (the largest step when none does), as
# long as the processed frame stays within AUTO_SCALE_MAX_PIXELS. 32 px: the larger anchor of RetinaFace's finest
# level (anchors 16 and 32 px at stride 8), where a face spans 4 stride-8 cells and its eyes are ~13 px apart for the
# 112 x 112 alignment; below it the smallest anchor and 1-2 cells per face are all the detector has. Not tuned on the
# identity evaluation. A camera where no face is found at scale 1 is probed once more at scale 2 (if that fits).
AUTO_SCALE_FACE_PX = 32.0
AUTO_SCALE_STEPS = (1.0, 1.5, 2.0, 3.0, 4.0)
AUTO_SCALE_PROBE_FRAMES = 8
AUTO_SCALE_MAX_PIXELS = 1920 * 1080


def processed_hw(height: int, width: int, scale: float) -> tuple[int, int]:
    """The size a camera's frames are processed at (``scale`` x input size, at least 1 x 1)."""
    return max(1, round(height * scale)), max(1, round(width * scale))


def resize_frame(frame: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A camera frame at its processed size: INTER_AREA when shrinking (averages, no aliasing), INTER_LINEAR when
    enlarging, as OpenCV's documentation advises (its INTER_AREA enlarges like INTER_NEAREST: blocks of pixels,
    which cost the identity evaluation 75 wrong names at 3x; docs/speed.md)."""
    import cv2

    if frame.shape[:2] == tuple(hw):
        return frame
    shrink = hw[0] * hw[1] < frame.shape[0] * frame.shape[1]
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(frame, (hw[1], hw[0]), interpolation=interpolation)


def canvas_bucket(hw: tuple[int, int], multiple: int = CANVAS_MULTIPLE) -> tuple[int, int]:
    """The canvas of a processed frame size: each side rounded up to a multiple of ``multiple``."""
    return tuple(-(-int(v) // multiple) * multiple for v in hw)


def camera_groups(proc_hw: list[tuple[int, int]]) -> list[tuple[tuple[int, int], list[int]]]:
    """Cameras grouped by canvas bucket: [(canvas_hw, [camera indices in order])], in order of first camera."""
    groups: dict[tuple[int, int], list[int]] = {}
    for c, hw in enumerate(proc_hw):
        groups.setdefault(canvas_bucket(hw), []).append(c)
    return list(groups.items())


def choose_scale(face_heights, frame_hw: tuple[int, int]) -> tuple[float, str]:
    """The automatic processing scale of a camera (the rule above) from the face heights found at scale 1, with
    the reason in words."""
    heights = np.asarray(face_heights, np.float64).reshape(-1)
    heights = heights[np.isfinite(heights) & (heights > 0)]
    if heights.size == 0:
        return 1.0, "no face found in the probe frames: scale 1"
    median = float(np.median(heights))
    if median >= AUTO_SCALE_FACE_PX:
        return 1.0, f"median face {median:.1f} px >= {AUTO_SCALE_FACE_PX:g} px: scale 1"
    fits = [s for s in AUTO_SCALE_STEPS if median * s >= AUTO_SCALE_FACE_PX]
    scale = fits[0] if fits else AUTO_SCALE_STEPS[-1]
    why = f"median face {median:.1f} px < {AUTO_SCALE_FACE_PX:g} px"
    h, w = frame_hw
    while scale > 1.0 and h * w * scale * scale > AUTO_SCALE_MAX_PIXELS:
        scale = max(s for s in AUTO_SCALE_STEPS if s < scale)
        why += f" (capped at {AUTO_SCALE_MAX_PIXELS} processed pixels)"
    return scale, f"{why}: scale {scale:g}"


def probe_face_heights(pipe: "Engine", sources, scale: float = 1.0) -> list[np.ndarray]:
    """Per source, the heights (input pixels) of the faces the job's own compiled step finds on its first
    AUTO_SCALE_PROBE_FRAMES frames at ``scale``. ``sources`` of one canvas bucket run as one batch with a throwaway
    tracker state, so cameras that keep this scale reuse the program. Unreadable frames are left out (the job reports
    them); a camera whose frames cannot be read at all gives no heights."""
    hws = [processed_hw(s.info.height, s.info.width, scale) for s in sources]
    canvas_hw = (max(canvas_bucket(hw)[0] for hw in hws), max(canvas_bucket(hw)[1] for hw in hws))
    mean = pipe.detector.model_config.mean_bgr
    heights: list[list[float]] = [[] for _ in sources]
    streams = []
    for s in sources:
        try:
            streams.append(iter(s.frames(0, AUTO_SCALE_PROBE_FRAMES)))
        except Exception:
            streams.append(iter(()))
    for _ in range(AUTO_SCALE_PROBE_FRAMES):
        frames, valid = [], np.zeros(len(sources), bool)
        for k, (s, it, hw) in enumerate(zip(sources, streams, hws)):
            try:
                _index, frame, _error = next(it, (None, None, None))
            except Exception:  # a decoder that fails here fails again in the job, which reports it
                frame, streams[k] = None, iter(())
            if frame is not None and frame.shape == (s.info.height, s.info.width, 3):
                if hw != frame.shape[:2]:
                    frame = resize_frame(frame, hw)
                valid[k] = True
            else:
                frame = np.zeros((1, 1, 3), np.uint8)
            frames.append(frame)
        if not valid.any():
            break
        canvas, sizes = letterbox(frames, canvas_hw, mean)
        _, out = pipe._detect_track(
            jnp.asarray(canvas),
            jnp.asarray(sizes),
            jnp.asarray(valid),
            pipe.init_state(len(sources)),
        )
        det = jax.device_get(out.detections)
        for k, (s, hw) in enumerate(zip(sources, hws)):
            keep = det.valid[k] & valid[k]
            h = (det.boxes[k, keep, 3] - det.boxes[k, keep, 1]) * (s.info.height / hw[0])
            heights[k].extend(float(v) for v in h)
    return [np.asarray(h, np.float64) for h in heights]


def camera_scales(pipe: "Engine", sources) -> tuple[list[float], dict]:
    """Each camera's processing scale (the config's when it is a number, else :func:`choose_scale` on a probe at
    scale 1, cameras of one canvas bucket probed together) and what was decided, per camera name, for summary.json."""
    fixed = pipe.config.scale
    t0 = time.perf_counter()
    if fixed is not None:
        notes = {s.info.name: {"scale": float(fixed), "rule": "fixed (--scale)"} for s in sources}
        return [float(fixed)] * len(sources), {"cameras": notes}
    heights: list = [None] * len(sources)
    probed_at = [1.0] * len(sources)
    for _, cams in camera_groups([(s.info.height, s.info.width) for s in sources]):
        for c, h in zip(cams, probe_face_heights(pipe, [sources[c] for c in cams], 1.0)):
            heights[c] = h
    for c, s in enumerate(
        sources
    ):  # nothing found at scale 1: one more look at scale 2, if that fits
        if heights[c].size == 0 and s.info.height * s.info.width * 4 <= AUTO_SCALE_MAX_PIXELS:
            heights[c], probed_at[c] = probe_face_heights(pipe, [s], 2.0)[0], 2.0
    scales, notes = [], {}
    for s, h, at in zip(sources, heights, probed_at):
        scale, why = choose_scale(h, (s.info.height, s.info.width))
        scales.append(scale)
        notes[s.info.name] = {
            "scale": scale,
            "rule": f"auto: {why}",
            "probe_faces": int(h.size),
            "probe_scale": at,
            "median_face_px": round(float(np.median(h)), 2) if h.size else None,
        }
    return scales, {"cameras": notes, "probe_s": round(time.perf_counter() - t0, 3)}


def slice_state(state, cams: list[int]):
    """The tracker state of cameras ``cams`` (every leaf has the stream axis first), on the host (indexing device
    arrays eagerly would compile a small program per leaf); all cameras in order: the state itself."""
    if list(cams) == list(range(len(state[0]))):
        return state
    index = np.asarray(cams)
    return type(state)(*(np.asarray(leaf)[index] for leaf in state))


def merge_states(states, groups, num: int):
    """One job-wide tracker state (cameras in job order) from the groups' states: what checkpoints hold, so a
    checkpoint does not depend on how cameras were grouped."""
    first = states[0]
    leaves = []
    for k in range(len(first)):
        sample = np.asarray(first[k])
        out = np.zeros((num, *sample.shape[1:]), sample.dtype)
        for st, (_, cams) in zip(states, groups):
            out[np.asarray(cams)] = np.asarray(st[k])
        leaves.append(out)
    return type(first)(*leaves)


def scatter_cameras(value, cams: list[int], num: int):
    """A (group cameras, ...) array or named tuple of them placed at the job's camera indices (zeros elsewhere)."""
    if isinstance(value, tuple):
        return type(value)(*(scatter_cameras(v, cams, num) for v in value))
    arr = np.asarray(value)
    out = np.zeros((num, *arr.shape[1:]), arr.dtype)
    out[np.asarray(cams)] = arr
    return out


@dataclass
class Cameras:
    """The job's opened cameras and how each is processed (decided before the sink begins: the fingerprint and
    the run metadata hold them)."""

    sources: list
    open_errors: list  # (name, message) of the inputs that could not be opened
    infos: list
    scales: list[float]
    processing: (
        dict  # run metadata: each camera's scale, its rule, processed size and canvas; the groups
    )
    proc_hw: list  # each camera's processed (height, width)
    groups: list  # (canvas hw, [camera index]) per canvas group (camera_groups)
    scale_back: np.ndarray  # (C, 4) processed -> input pixels, for the rows' boxes


def open_cameras(pipe, inputs, names, fps, scales) -> Cameras:
    """Open every input (those that cannot be opened are kept as errors), choose each camera's scale (probed when
    automatic) and group the cameras by canvas."""
    sources, open_errors = [], []
    for item, name in zip(inputs, names):
        try:
            sources.append(open_source(item, name, fps))
        except SourceError as exc:
            open_errors.append((name, str(exc)))
    infos = [s.info for s in sources]
    if scales is None:
        scales, processing = camera_scales(pipe, sources)
    else:
        opened = {s.info.name for s in sources}
        scales = [float(sc) for sc, n in zip(scales, names) if n in opened]
        processing = {
            "cameras": {
                s.info.name: {"scale": sc, "rule": "given"} for s, sc in zip(sources, scales)
            }
        }
    proc_hw = [processed_hw(i.height, i.width, sc) for i, sc in zip(infos, scales)]
    groups = camera_groups(proc_hw)
    for i, hw in zip(infos, proc_hw):
        processing["cameras"][i.name].update(processed_size=[hw[1], hw[0]])
        processing["cameras"][i.name].update(canvas=list(canvas_bucket(hw))[::-1])
    processing["groups"] = [[infos[c].name for c in cams] for _, cams in groups]
    # boxes are computed on resized frames; outputs go back to input pixels
    scale_back = np.array(
        [
            [i.width / w, i.height / h, i.width / w, i.height / h]
            for i, (h, w) in zip(infos, proc_hw)
        ],
        np.float32,
    ).reshape(-1, 4)
    return Cameras(sources, open_errors, infos, scales, processing, proc_hw, groups, scale_back)


FRAMES_HELD_PER_CAMERA = 10


def warn_memory(infos) -> None:
    """Say so before the first step when the cameras' frames alone would take more than half of this machine's
    memory (every camera of a step is decoded, queued and batched at once: docs/scale.md for other ways)."""
    need = sum(FRAMES_HELD_PER_CAMERA * i.height * i.width * 3 for i in infos)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return
    if need > total / 2:
        print(
            f"warning: {len(infos)} cameras: their frames alone take about {need / 2**30:.1f} GiB, more than half "
            f"of this machine's {total / 2**30:.1f} GiB; run fewer cameras per job, or segments with "
            "--cameras-per-task (docs/scale.md)",
            file=sys.stderr,
        )
