"""Batched RetinaFace detection: a pure jitted ``detect_faces`` and the thin ``FaceDetector`` shell around it.

Everything from the uint8 frames to the final boxes (normalisation, network, prior decoding, score filter, top-k,
NMS, keep) runs inside one compiled function over a batch of frames. Shapes are static: the batch size, the canvas
size, ``pre_nms_topk`` candidates and ``max_faces`` outputs per frame. The number of faces is carried by a validity
mask, so it never causes a recompile. Image files are read and checked by :mod:`jaxface.images`; this module takes
the arrays it gives.
"""

from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxface.exported import cached_jit
from jaxface.images import (
    PHOTO_MAX_PIXELS,
    ImageError,
    Photo,
    _join_notes,
    as_bgr_frame,
    load_photo,
)
from jaxface.models.retinaface import RetinaFace, RetinaFaceConfig, prior_boxes, valid_prior_mask
from jaxface.ops.boxes import decode_boxes, decode_landmarks
from jaxface.ops.conv import ConvImpl
from jaxface.ops.nms import nms_fixed
from jaxface.weights import default_weights_dir, load_model


@dataclass(frozen=True)
class DetectorConfig:
    """Post-processing settings. ``min_score``/``nms_iou`` are traced scalars (changing them never recompiles);
    ``pre_nms_topk``/``max_faces`` are static capacities."""

    min_score: float = 0.5
    nms_iou: float = 0.4  # upstream detect.py
    pre_nms_topk: int = 512
    max_faces: int = 64
    canvas_multiple: int = (
        128  # canvas sizes are rounded up to this, so photos of nearby sizes share one compile
    )

    def __post_init__(self):
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"min_score must be in [0, 1], got {self.min_score}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"nms_iou must be in (0, 1], got {self.nms_iou}")
        if self.pre_nms_topk < 1 or self.max_faces < 1 or self.max_faces > self.pre_nms_topk:
            raise ValueError(
                f"need 1 <= max_faces <= pre_nms_topk, got max_faces={self.max_faces}, pre_nms_topk={self.pre_nms_topk}"
            )
        if self.canvas_multiple < 1 or self.canvas_multiple % 32:
            raise ValueError(
                f"canvas_multiple must be a positive multiple of 32, got {self.canvas_multiple}"
            )

    @classmethod
    def reference(cls, **override) -> "DetectorConfig":
        """The upstream detect.py post-processing (score > 0.02, NMS 0.4), with capacities large enough for crowds."""
        return cls(
            **{
                "min_score": 0.02,
                "nms_iou": 0.4,
                "pre_nms_topk": 2048,
                "max_faces": 750,
                **override,
            }
        )


class FaceDetections(NamedTuple):
    """Per frame, fixed capacity K = max_faces, sorted by descending score; entries with valid False are padding."""

    boxes: jax.Array  # (N, K, 4) float32, x1 y1 x2 y2 in pixels of the original frame
    scores: jax.Array  # (N, K) float32
    landmarks: (
        jax.Array
    )  # (N, K, 5, 2) float32 pixels: left eye, right eye, nose, left mouth, right mouth
    valid: jax.Array  # (N, K) bool
    num_candidates: (
        jax.Array
    )  # (N,) int32 anchors above min_score (more than pre_nms_topk means truncation)
    num_kept: jax.Array  # (N,) int32 boxes after NMS (more than max_faces means truncation)


def _postprocess_one(
    loc,
    conf,
    landms,
    priors,
    canvas_wh,
    prior_ok,
    min_score,
    nms_iou,
    *,
    variances,
    pre_nms_topk,
    max_faces,
):
    """One frame: ``prior_ok`` (P,) marks the priors of the frame's valid feature maps (the others see padding)."""
    scores = conf[:, 1]
    candidate = (scores > min_score) & prior_ok
    masked = jnp.where(candidate, scores, -1.0)
    top_scores, top_idx = jax.lax.top_k(masked, pre_nms_topk)
    top_valid = top_scores > min_score
    scale = jnp.concatenate([canvas_wh, canvas_wh])
    boxes = decode_boxes(loc[top_idx], priors[top_idx], variances) * scale
    lmk = decode_landmarks(landms[top_idx], priors[top_idx], variances) * canvas_wh
    keep = nms_fixed(boxes, top_scores, top_valid, nms_iou)
    rank = jnp.where(keep, jnp.arange(pre_nms_topk), pre_nms_topk + jnp.arange(pre_nms_topk))
    order = jnp.argsort(rank)[:max_faces]
    return (
        boxes[order],
        jnp.where(keep[order], top_scores[order], 0.0),
        lmk[order],
        keep[order],
        jnp.sum(candidate).astype(jnp.int32),
        jnp.sum(keep).astype(jnp.int32),
    )


@cached_jit(static_argnames=("model_config", "pre_nms_topk", "max_faces", "impl"))
def detect_faces(
    params,
    frames_uint8,
    image_hw,
    min_score,
    nms_iou,
    *,
    model_config: RetinaFaceConfig,
    pre_nms_topk: int = 512,
    max_faces: int = 64,
    impl: ConvImpl = ConvImpl(),
) -> FaceDetections:
    """Detect faces in a batch of BGR frames.

    Args:
        params: converted RetinaFace params (the ``params`` collection).
        frames_uint8: (N, H, W, 3) uint8 BGR canvases; frames smaller than the canvas sit in the top-left corner
            (padded with anything: the network sees zeros outside each frame, as the frame alone would).
        image_hw: (N, 2) int32 real height and width of each frame inside its canvas.
        min_score, nms_iou: scalars.
        impl: how the convolutions are computed (static; ops.conv.ConvImpl).

    A frame gives the same detections on any canvas as alone (up to float32 rounding): the network zeroes the
    activations outside each frame's valid region before every convolution wider than 1x1, and only the priors of
    the frame's valid feature maps are candidates (tests/ops/test_border_exact.py).
    """
    x = frames_uint8.astype(jnp.float32) - jnp.asarray(model_config.mean_bgr, jnp.float32)
    image_hw = jnp.asarray(image_hw, jnp.int32)
    heads, _ = RetinaFace(model_config, impl).apply({"params": params}, x, valid_hw=image_hw)
    return detections_from_heads(
        heads["loc"],
        heads["conf"],
        heads["landms"],
        image_hw,
        min_score,
        nms_iou,
        canvas_hw=frames_uint8.shape[1:3],
        model_config=model_config,
        pre_nms_topk=pre_nms_topk,
        max_faces=max_faces,
    )


def detections_from_heads(
    loc,
    conf,
    landms,
    image_hw,
    min_score,
    nms_iou,
    *,
    canvas_hw: tuple[int, int],
    model_config: RetinaFaceConfig,
    pre_nms_topk: int = 512,
    max_faces: int = 64,
) -> FaceDetections:
    """The post-processing of :func:`detect_faces` (pure, jittable): raw heads loc (N, P, 4), conf (N, P, 2, after
    softmax) and landms (N, P, 10) of (H, W) = ``canvas_hw`` canvases -> prior decoding, the valid-prior rule, score
    filter, top-k, NMS and keep. The onnxruntime path (jaxface.ort_backend) feeds its heads here."""
    image_hw = jnp.asarray(image_hw, jnp.int32)
    h, w = (int(v) for v in canvas_hw)
    prior_ok = valid_prior_mask(model_config, (h, w), image_hw)
    priors = jnp.asarray(prior_boxes(model_config, h, w))
    canvas_wh = jnp.asarray([w, h], jnp.float32)
    post = partial(
        _postprocess_one,
        variances=model_config.variances,
        pre_nms_topk=min(pre_nms_topk, priors.shape[0]),
        max_faces=min(max_faces, pre_nms_topk, priors.shape[0]),
    )
    out = jax.vmap(post, in_axes=(0, 0, 0, None, None, 0, None, None))(
        loc,
        conf,
        landms,
        priors,
        canvas_wh,
        prior_ok,
        min_score,
        nms_iou,
    )
    boxes, scores, lmk, valid, ncand, nkept = out
    pad = max_faces - boxes.shape[1]
    if pad > 0:  # tiny canvases have fewer anchors than the requested capacity
        boxes = jnp.pad(boxes, ((0, 0), (0, pad), (0, 0)))
        scores = jnp.pad(scores, ((0, 0), (0, pad)))
        lmk = jnp.pad(lmk, ((0, 0), (0, pad), (0, 0), (0, 0)))
        valid = jnp.pad(valid, ((0, 0), (0, pad)))
    return FaceDetections(boxes, scores, lmk, valid, ncand, nkept)


def host_frame_sharding(batch: int):
    """A sharding that splits a batch of ``batch`` frames over this process's CPU devices, or None.

    XLA:CPU runs these small convnets on about one core (docs/speed.md); with the process started with several host
    devices (``JAX_NUM_CPU_DEVICES=2``, or ``jax.config.update("jax_num_cpu_devices", 2)`` before JAX is first used),
    each device runs its share of the frames on its own thread, with the same results. None when there is one
    device, the backend is not CPU, or no device count above 1 divides the batch.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.local_devices()
    if len(devices) < 2 or devices[0].platform != "cpu":
        return None
    n = max((k for k in range(1, len(devices) + 1) if batch % k == 0), default=1)
    if n < 2:
        return None
    return NamedSharding(Mesh(np.array(devices[:n]), ("frames",)), PartitionSpec("frames"))


@dataclass
class Detections:
    """Host-side detections of one image (numpy)."""

    boxes: np.ndarray  # (F, 4) x1 y1 x2 y2 pixels
    scores: np.ndarray  # (F,)
    landmarks: np.ndarray  # (F, 5, 2) pixels
    source: str = ""
    note: str | None = None
    truncated: bool = False

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def to_json(self) -> dict:
        faces = [
            {
                "box": [round(float(v), 2) for v in b],
                "score": round(float(s), 4),
                "landmarks": [[round(float(x), 2), round(float(y), 2)] for x, y in lm],
            }
            for b, s, lm in zip(self.boxes, self.scores, self.landmarks)
        ]
        out = {"source": self.source, "faces": faces}
        if self.note:
            out["note"] = self.note
        if self.truncated:
            out["truncated"] = True
        return out


def round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def letterbox(
    frames: list[np.ndarray], canvas_hw: tuple[int, int], mean_bgr
) -> tuple[np.ndarray, np.ndarray]:
    """Place frames top-left on mean-filled canvases: (N, H, W, 3) uint8 and their real sizes (N, 2)."""
    h, w = canvas_hw
    canvas = np.empty((len(frames), h, w, 3), np.uint8)
    mean = np.asarray(np.round(mean_bgr), np.uint8)
    sizes = np.zeros((len(frames), 2), np.int32)
    for i, f in enumerate(frames):
        fh, fw = f.shape[:2]
        canvas[i, :fh, :fw] = f
        # fill only what the frame does not cover (filling the whole canvas first cost ~20x the copy)
        canvas[i, :fh, fw:] = mean
        canvas[i, fh:] = mean
        sizes[i] = (fh, fw)
    return canvas, sizes


class FaceDetector:
    """Loads converted RetinaFace weights once; detects faces in lists of images, batched.

    >>> det = FaceDetector("~/.cache/jaxface/weights")          # doctest: +SKIP
    >>> faces = det.detect([cv2.imread("group.jpg")])[0]       # doctest: +SKIP
    """

    def __init__(
        self,
        weights_dir: str | Path | None = None,
        name: str = "retinaface",
        config: DetectorConfig = DetectorConfig(),
        batch_size: int = 4,
    ):

        weights_dir = (
            Path(weights_dir).expanduser() if weights_dir is not None else default_weights_dir()
        )
        params, meta = load_model(weights_dir, name, "retinaface")
        self.model_config = RetinaFaceConfig.from_dict(meta["config"])
        # one transfer for the whole tree (tree_map(jnp.asarray) compiled one program per shape)
        self.params = jax.device_put(params)
        self.config = config
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.meta = meta
        self._replicated: dict = {}  # mesh -> params replicated on it (host_frame_sharding)

    def canvas_for(self, shapes: list[tuple[int, int]]) -> tuple[int, int]:
        m = self.config.canvas_multiple
        return round_up(max(s[0] for s in shapes), m), round_up(max(s[1] for s in shapes), m)

    def detect_arrays(
        self, canvas: np.ndarray, sizes: np.ndarray, min_score: float | None = None
    ) -> FaceDetections:
        """Run the compiled detector on prepared canvases (N, H, W, 3) uint8 with real sizes (N, 2); the frames are
        split over the host CPU devices when the process has several (:func:`host_frame_sharding`)."""
        params = self.params
        sharding = host_frame_sharding(len(canvas))
        if sharding is None:
            canvas, sizes = jnp.asarray(canvas), jnp.asarray(sizes)
        else:
            if sharding.mesh not in self._replicated:
                whole = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
                self._replicated[sharding.mesh] = jax.device_put(self.params, whole)
            params = self._replicated[sharding.mesh]
            canvas = jax.device_put(np.asarray(canvas), sharding)
            sizes = jax.device_put(np.asarray(sizes, np.int32), sharding)
        return detect_faces(
            params,
            canvas,
            sizes,
            jnp.float32(self.config.min_score if min_score is None else min_score),
            jnp.float32(self.config.nms_iou),
            model_config=self.model_config,
            pre_nms_topk=self.config.pre_nms_topk,
            max_faces=self.config.max_faces,
        )

    def detect(
        self, images: list, sources: list[str] | None = None, min_score: float | None = None
    ) -> list[Detections]:
        """Detect faces in each image (BGR arrays of any sizes). Images are batched ``batch_size`` at a time on a
        shared canvas; a short last batch is padded so the compiled shape stays the same.

        Raises ImageError for an unusable array (use ``detect_files`` to keep going past bad files).
        """
        sources = sources or [f"image[{i}]" for i in range(len(images))]
        prepared = [as_bgr_frame(img, src) for img, src in zip(images, sources)]
        results: list[Detections] = []
        for start in range(0, len(prepared), self.batch_size):
            chunk = prepared[start : start + self.batch_size]
            frames = [f for f, _ in chunk]
            canvas_hw = self.canvas_for([f.shape[:2] for f in frames])
            padded = frames + [frames[-1]] * (self.batch_size - len(frames))
            canvas, sizes = letterbox(padded, canvas_hw, self.model_config.mean_bgr)
            out = jax.device_get(self.detect_arrays(canvas, sizes, min_score))
            for i, (_, note) in enumerate(chunk):
                v = out.valid[i]
                results.append(
                    Detections(
                        boxes=out.boxes[i][v],
                        scores=out.scores[i][v],
                        landmarks=out.landmarks[i][v],
                        source=sources[start + i],
                        note=note,
                        truncated=bool(
                            out.num_kept[i] > self.config.max_faces
                            or out.num_candidates[i] > self.config.pre_nms_topk
                        ),
                    )
                )
        return results

    def detect_files(
        self,
        paths: list[str | Path],
        min_score: float | None = None,
        *,
        max_pixels: int = PHOTO_MAX_PIXELS,
    ):
        """Detect faces in image files, reading ``batch_size`` files at a time (memory does not grow with the number
        of files). A photo of more than ``max_pixels`` pixels is detected downscaled (its note says so) and its boxes
        and landmarks are still given in the file's own pixels. Returns (detections per readable file, list of
        (path, error message)) for the files that could not be used."""
        results, errors, chunk = [], [], []

        def flush():
            found = self.detect([ph.image for _, ph in chunk], [s for s, _ in chunk], min_score)
            results.extend(in_original_pixels(d, ph) for d, (_, ph) in zip(found, chunk))
            chunk.clear()

        for p in paths:
            try:
                chunk.append((str(p), load_photo(p, max_pixels=max_pixels)))
            except ImageError as exc:
                errors.append((str(p), str(exc)))
                continue
            if len(chunk) == self.batch_size:
                flush()
        if chunk:
            flush()
        return results, errors


def in_original_pixels(det: Detections, photo: Photo) -> Detections:
    """``det`` found on ``photo.image``, with boxes and landmarks in the file's own pixels and the photo's note."""
    note = _join_notes(det.note, photo.note)
    if not photo.downscaled:
        return replace(det, note=note)
    sx, sy = photo.to_original
    return replace(
        det,
        boxes=(det.boxes * np.asarray([sx, sy, sx, sy], np.float32)).astype(np.float32),
        landmarks=(det.landmarks * np.asarray([sx, sy], np.float32)).astype(np.float32),
        note=_join_notes(note, "boxes and landmarks are in the original's pixels"),
    )
