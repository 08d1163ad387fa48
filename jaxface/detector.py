"""Batched RetinaFace detection: a pure jitted ``detect_faces`` and the thin ``FaceDetector`` shell around it.

Everything from the uint8 frames to the final boxes (normalisation, network, prior decoding, score filter, top-k,
NMS, keep) runs inside one compiled function over a batch of frames. Shapes are static: the batch size, the canvas
size, ``pre_nms_topk`` candidates and ``max_faces`` outputs per frame. The number of faces is carried by a validity
mask, so it never causes a recompile.
"""

from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxface.models.retinaface import RetinaFace, RetinaFaceConfig, prior_boxes
from jaxface.ops.boxes import decode_boxes, decode_landmarks
from jaxface.ops.nms import nms_fixed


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
    image_hw,
    min_score,
    nms_iou,
    *,
    variances,
    pre_nms_topk,
    max_faces,
):
    scores = conf[:, 1]
    candidate = scores > min_score
    masked = jnp.where(candidate, scores, -1.0)
    top_scores, top_idx = jax.lax.top_k(masked, pre_nms_topk)
    top_valid = top_scores > min_score
    scale = jnp.concatenate([canvas_wh, canvas_wh])
    boxes = decode_boxes(loc[top_idx], priors[top_idx], variances) * scale
    lmk = decode_landmarks(landms[top_idx], priors[top_idx], variances) * canvas_wh
    # a box whose centre lies in the padding of a letterboxed frame does not belong to the frame
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    inside = (centre[:, 0] < image_hw[1]) & (centre[:, 1] < image_hw[0])
    top_valid = top_valid & inside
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


@partial(jax.jit, static_argnames=("model_config", "pre_nms_topk", "max_faces"))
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
) -> FaceDetections:
    """Detect faces in a batch of BGR frames.

    Args:
        params: converted RetinaFace params (the ``params`` collection).
        frames_uint8: (N, H, W, 3) uint8 BGR canvases; frames smaller than the canvas sit in the top-left corner,
            padded with the model mean.
        image_hw: (N, 2) int32 real height and width of each frame inside its canvas.
        min_score, nms_iou: scalars.
    """
    n, h, w, _ = frames_uint8.shape
    x = frames_uint8.astype(jnp.float32) - jnp.asarray(model_config.mean_bgr, jnp.float32)
    heads, _ = RetinaFace(model_config).apply({"params": params}, x)
    priors = jnp.asarray(prior_boxes(model_config, h, w))
    canvas_wh = jnp.asarray([w, h], jnp.float32)
    post = partial(
        _postprocess_one,
        variances=model_config.variances,
        pre_nms_topk=min(pre_nms_topk, priors.shape[0]),
        max_faces=min(max_faces, pre_nms_topk, priors.shape[0]),
    )
    out = jax.vmap(post, in_axes=(0, 0, 0, None, None, 0, None, None))(
        heads["loc"],
        heads["conf"],
        heads["landms"],
        priors,
        canvas_wh,
        image_hw,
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


class ImageError(ValueError):
    """An input image is missing, unreadable or unusable."""


def as_bgr_frame(image, source: str = "image") -> tuple[np.ndarray, str | None]:
    """Validate one image array: (H, W, 3) uint8 BGR. Grayscale is replicated to 3 channels and BGRA drops alpha
    (the returned note says so); anything else raises ImageError naming the source."""
    if image is None:
        raise ImageError(f"{source}: could not be read as an image")
    image = np.asarray(image)
    note = None
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        image = np.repeat(image.reshape(image.shape[0], image.shape[1], 1), 3, axis=2)
        note = "grayscale image: replicated to 3 channels"
    elif image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
        note = "4-channel image: alpha channel dropped"
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"{source}: expected an (H, W, 3) BGR image, got shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ImageError(f"{source}: image has zero size {image.shape[:2]}")
    if image.dtype != np.uint8:
        if (
            np.issubdtype(image.dtype, np.floating)
            and image.size
            and float(np.nanmax(image)) <= 1.0
        ):
            raise ImageError(
                f"{source}: expected uint8 0-255 pixel values, got {image.dtype} in [0, 1]"
            )
        image = np.clip(image, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image), note


def read_image(path: str | Path) -> tuple[np.ndarray, str | None]:
    """Read an image file as BGR uint8; raises ImageError naming the file when it is missing or unreadable."""
    import cv2

    path = Path(path)
    if not path.exists():
        raise ImageError(f"{path}: no such file")
    if path.is_dir():
        raise ImageError(f"{path}: is a directory, expected an image file")
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        raise ImageError(f"{path}: file is empty")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{path}: not a readable image (unknown format or corrupt data)")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    return as_bgr_frame(image, str(path))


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
    canvas[:] = np.asarray(np.round(mean_bgr), np.uint8)
    sizes = np.zeros((len(frames), 2), np.int32)
    for i, f in enumerate(frames):
        canvas[i, : f.shape[0], : f.shape[1]] = f
        sizes[i] = f.shape[:2]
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
        from jaxface.weights import default_weights_dir, load_model

        weights_dir = (
            Path(weights_dir).expanduser() if weights_dir is not None else default_weights_dir()
        )
        params, meta = load_model(weights_dir, name, "retinaface")
        self.model_config = RetinaFaceConfig.from_dict(meta["config"])
        self.params = jax.tree_util.tree_map(jnp.asarray, params)
        self.config = config
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.meta = meta

    def canvas_for(self, shapes: list[tuple[int, int]]) -> tuple[int, int]:
        m = self.config.canvas_multiple
        return round_up(max(s[0] for s in shapes), m), round_up(max(s[1] for s in shapes), m)

    def detect_arrays(
        self, canvas: np.ndarray, sizes: np.ndarray, min_score: float | None = None
    ) -> FaceDetections:
        """Run the compiled detector on prepared canvases (N, H, W, 3) uint8 with real sizes (N, 2)."""
        return detect_faces(
            self.params,
            jnp.asarray(canvas),
            jnp.asarray(sizes),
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

    def detect_files(self, paths: list[str | Path], min_score: float | None = None):
        """Detect faces in image files. Returns (detections per readable file, list of (path, error message))."""
        images, sources, notes, errors = [], [], [], []
        for p in paths:
            try:
                img, note = read_image(p)
            except ImageError as exc:
                errors.append((str(p), str(exc)))
                continue
            images.append(img)
            sources.append(str(p))
            notes.append(note)
        results = self.detect(images, sources, min_score)
        for r, note in zip(results, notes):
            r.note = note
        return results, errors
