"""PFLD on detected face boxes: 98 landmarks in frame coordinates, the five alignment points, head pose and a
frontal-pose quality score, for all faces of all cameras in one jitted call.

Crop (as the PFLD-pytorch camera demo does it, in floating point): a square of side ``crop_scale * max(w, h)`` centred
on the box, resized to 112x112 with ``cv2.resize`` INTER_LINEAR conventions (half-pixel centres:
``src = x0 + (u + 0.5) * side / 112 - 0.5``), border 0. PFLD returns landmarks in [0, 1] of the crop; they map back as
``x0 + side * x``. The five points for alignment come from :func:`jaxface.ops.align.landmarks98_to_5`, or for the
trained 17-point model (``LandmarkDetector(weights, "pfld17")``, :data:`WFLW17`) from :func:`landmarks17_to_5`; that
model's AuxiliaryNet angles mean nothing (never trained): take its pose from the points, :mod:`jaxface.pose`
(docs/pose.md).

Pose: the AuxiliaryNet's (pitch, yaw, roll), degrees for the trained upstream model (its targets come from
``cv2.decomposeProjectionMatrix``). :func:`frontal_quality` turns them into a score in (0, 1]:
``exp(-((yaw / yaw_sigma)^2 + (pitch / pitch_sigma)^2) / 2)``; roll is ignored because alignment removes it.
"""

import functools
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxface.models.pfld import PFLD, PFLDConfig, preprocess
from jaxface.ops.align import landmarks98_to_5, warp_affine
from jaxface.weights import default_weights_dir, load_model

# The 17 points of abyssss52's PFLD (``PFLDConfig.abyssss52_17``), as WFLW indices, in the model's output order:
# brow ends (33, 37 | 42, 46), eye corners (60, 64 | 68, 72), nostril bottoms (55, 59), mouth corners (76, 82),
# lower lip middle (85), chin (16), nose tip (54), eye centres (96, 97). "Left" is the image's left.
WFLW17 = (33, 37, 42, 46, 60, 64, 68, 72, 55, 59, 76, 82, 85, 16, 54, 96, 97)
# RetinaFace's five points (left eye, right eye, nose tip, left and right mouth corner) as positions in WFLW17
FIVE_FROM_17 = (
    WFLW17.index(96),
    WFLW17.index(97),
    WFLW17.index(54),
    WFLW17.index(76),
    WFLW17.index(82),
)


def landmarks17_to_5(landmarks17):
    """(..., 17, 2) abyssss52 PFLD points -> (..., 5, 2) in RetinaFace's order: eye centres (WFLW 96, 97), nose tip
    (54), mouth corners (76, 82)."""
    return jnp.asarray(landmarks17)[..., jnp.array(FIVE_FROM_17), :]


def five_points(landmarks, num_landmarks: int):
    """(..., N, 2) PFLD landmarks (98 WFLW or the 17-point subset) -> (..., 5, 2) alignment points."""
    if num_landmarks == 98:
        return landmarks98_to_5(landmarks)
    if num_landmarks == len(WFLW17):
        return landmarks17_to_5(landmarks)
    raise ValueError(f"no five-point mapping for {num_landmarks} landmarks (expected 98 or 17)")


YAW_SIGMA_DEG = 25.0  # yaw at which the quality score is exp(-1/2) = 0.61
PITCH_SIGMA_DEG = (
    20.0  # pitch likewise (faces tolerate less pitch than yaw before recognition degrades)
)


class LandmarkResult(NamedTuple):
    """Per face slot: landmarks98 (..., N, 2) (N = config.num_landmarks: 98, or 17 for ``pfld17``) and landmarks5 (..., 5, 2) frame pixels, angles (..., 3) pitch, yaw,
    roll, quality (...) in (0, 1], valid (...) bool; ``...`` is (C, K) for :func:`detect_landmarks`."""

    landmarks98: jax.Array
    landmarks5: jax.Array
    angles: jax.Array
    quality: jax.Array
    valid: jax.Array


def crop_boxes(boxes_xyxy, crop_scale: float = 1.1):
    """(..., 4) x1 y1 x2 y2 boxes -> (..., 3) square crops (x0, y0, side) around the box centres."""
    boxes = jnp.asarray(boxes_xyxy, jnp.float32)
    w = boxes[..., 2] - boxes[..., 0]
    h = boxes[..., 3] - boxes[..., 1]
    side = crop_scale * jnp.maximum(w, h)
    cx = 0.5 * (boxes[..., 0] + boxes[..., 2])
    cy = 0.5 * (boxes[..., 1] + boxes[..., 3])
    return jnp.stack([cx - 0.5 * side, cy - 0.5 * side, side], axis=-1)


def crop_matrix(crop, size: int):
    """(3,) crop (x0, y0, side) -> (2, 3) forward matrix frame -> size x size crop, cv2.resize half-pixel convention."""
    x0, y0, side = crop[0], crop[1], jnp.maximum(crop[2], 1e-6)
    s = size / side
    return jnp.array([[s, 0.0, (0.5 - x0) * s - 0.5], [0.0, s, (0.5 - y0) * s - 0.5]])


def frontal_quality(angles, yaw_sigma: float = YAW_SIGMA_DEG, pitch_sigma: float = PITCH_SIGMA_DEG):
    """(..., 3) pitch, yaw, roll (degrees) -> (...) frontal-pose score in (0, 1], 1 for a frontal face."""
    pitch, yaw = angles[..., 0], angles[..., 1]
    return jnp.exp(-0.5 * ((yaw / yaw_sigma) ** 2 + (pitch / pitch_sigma) ** 2))


def detect_landmarks(
    params,
    frames_uint8,
    boxes_xyxy,
    valid,
    *,
    config: PFLDConfig,
    yaw_sigma: float = YAW_SIGMA_DEG,
    pitch_sigma: float = PITCH_SIGMA_DEG,
) -> LandmarkResult:
    """PFLD on every face box of every camera.

    Args:
        params: converted PFLD params.
        frames_uint8: (C, H, W, 3) uint8 BGR frames.
        boxes_xyxy: (C, K, 4) face boxes, x1 y1 x2 y2 frame pixels.
        valid: (C, K) bool mask of the slots holding a face.
        config: PFLD config (static).

    Returns:
        :class:`LandmarkResult` with (C, K, ...) arrays; invalid slots hold zeros and quality 0.
    """
    c, k = boxes_xyxy.shape[:2]
    size = config.input_size
    crops_xys = crop_boxes(boxes_xyxy, config.crop_scale)  # (C, K, 3)
    ok = valid & (crops_xys[..., 2] >= 1.0) & jnp.all(jnp.isfinite(crops_xys), axis=-1)
    safe = jnp.where(ok[..., None], crops_xys, jnp.array([0.0, 0.0, float(size)]))
    matrices = jax.vmap(jax.vmap(lambda cr: crop_matrix(cr, size)))(safe)

    def per_camera(frame, cam_matrices):
        return jax.vmap(lambda m: warp_affine(frame, m, (size, size)))(cam_matrices)

    crops = jax.vmap(per_camera)(frames_uint8, matrices).reshape(c * k, size, size, 3)
    out, _ = PFLD(config).apply({"params": params}, preprocess(crops, config))
    lm = out.landmarks.reshape(c, k, config.num_landmarks, 2)
    lm = safe[..., None, :2] + lm * safe[..., None, 2:3]
    angles = out.angles.reshape(c, k, 3)
    quality = frontal_quality(angles, yaw_sigma, pitch_sigma)
    mask = ok[..., None, None]
    lm = jnp.where(mask, lm, 0.0)
    lm5 = (
        five_points(lm, config.num_landmarks)
        if config.num_landmarks in (98, len(WFLW17))
        else jnp.zeros((c, k, 5, 2), lm.dtype)
    )
    return LandmarkResult(
        lm,
        jnp.where(mask, lm5, 0.0),
        jnp.where(ok[..., None], angles, 0.0),
        jnp.where(ok, quality, 0.0),
        ok,
    )


@functools.cache
def compiled_detect(config: PFLDConfig):
    """:func:`detect_landmarks` jitted for one config, shared by every LandmarkDetector of that config."""
    return jax.jit(functools.partial(detect_landmarks, config=config))


# the one trained PFLD among the converted weights (../shared/README.md): the 98-point "pfld" checkpoints hold random
# weights (kept for conversion parity), so they are used only when asked for by name
DEFAULT_LANDMARK_MODEL = "pfld17"


class LandmarkDetector:
    """Converted PFLD loaded from ``weights_dir/name``; compiled once per (C, H, W, K). The default model is the
    trained 17-point one (:data:`DEFAULT_LANDMARK_MODEL`; ``landmarks98`` then holds its 17 points); ``"pfld"`` is
    the 98-point layout, whose shared checkpoints are random weights.

    >>> lmk = LandmarkDetector("~/.cache/jaxface/weights")           # doctest: +SKIP
    >>> res = lmk.detect_image(image_bgr, detections.boxes)           # doctest: +SKIP
    >>> res.landmarks5.shape                                          # doctest: +SKIP
    (3, 5, 2)
    """

    def __init__(self, weights_dir: str | Path | None = None, name: str = DEFAULT_LANDMARK_MODEL):

        weights_dir = (
            Path(weights_dir).expanduser() if weights_dir is not None else default_weights_dir()
        )
        params, meta = load_model(weights_dir, name, "pfld")
        self.name = name
        self.meta = meta
        self.config = PFLDConfig.from_dict(meta["config"])
        # one transfer for the whole tree (tree_map(jnp.asarray) compiled one program per shape)
        self.params = jax.device_put(params)
        self._detect = compiled_detect(self.config)

    def detect(self, frames_bgr, boxes_xyxy, valid) -> LandmarkResult:
        """(C, H, W, 3) uint8, (C, K, 4), (C, K) -> LandmarkResult of numpy arrays."""
        frames = np.asarray(frames_bgr)
        boxes = np.asarray(boxes_xyxy, np.float32)
        valid = np.asarray(valid, bool)
        if frames.ndim != 4 or frames.dtype != np.uint8 or frames.shape[-1] != 3:
            raise ValueError(
                f"frames must be (C, H, W, 3) uint8 BGR, got {frames.shape} {frames.dtype}"
            )
        if (
            boxes.ndim != 3
            or boxes.shape[0] != frames.shape[0]
            or boxes.shape[2] != 4
            or valid.shape != boxes.shape[:2]
        ):
            raise ValueError(
                f"boxes must be (C={frames.shape[0]}, K, 4) with valid (C, K); got {boxes.shape}, "
                f"{valid.shape}"
            )
        out = self._detect(self.params, jnp.asarray(frames), jnp.asarray(boxes), jnp.asarray(valid))
        return LandmarkResult(*(np.asarray(v) for v in out))

    def detect_image(self, image_bgr, boxes_xyxy) -> LandmarkResult:
        """One image, F boxes (F, 4) -> LandmarkResult with (F, ...) arrays (F padded to a multiple of 8 inside)."""
        boxes = np.asarray(boxes_xyxy, np.float32).reshape(-1, 4)
        f = boxes.shape[0]
        k = max(8, -(-f // 8) * 8)
        padded = np.zeros((1, k, 4), np.float32)
        padded[0, :f] = boxes
        valid = np.zeros((1, k), bool)
        valid[0, :f] = True
        out = self.detect(np.asarray(image_bgr)[None], padded, valid)
        return LandmarkResult(*(v[0, :f] for v in out))
