"""Five-point face alignment: least-squares similarity transform and an OpenCV-compatible bilinear warp, batched.

Pure, jittable functions. The per-face maths is written for one face and batched with ``vmap`` in one place
(:func:`align_faces`), so all faces of all cameras of a batch are aligned in one call, with validity masks.

Conventions (those of ``cv2.warpAffine``, ``../shared/docs/ENGINEERING.md`` section 3):

* a matrix ``M`` (2, 3) maps source-frame pixel coordinates to crop coordinates (the *forward* matrix that
  ``cv2.warpAffine`` takes); sampling uses its inverse, ``src = M^-1 [u, v, 1]`` for each crop pixel (u, v);
* pixel centres sit at integer coordinates; points outside the frame read as 0 (``BORDER_CONSTANT``, value 0);
* the source coordinate is used exactly (OpenCV 5.x computes it in floating point; OpenCV 4.x rounded it to 1/32 px,
  ``INTER_BITS = 5``, which ``subpixel_bits=5`` reproduces). On the ``align.npz`` fixture (OpenCV 5.1 crops) the exact
  form gives a mean absolute difference of about 0.001 grey levels, at most 1 (rounding ties).

Templates: the ArcFace 112x112 five points (insightface ``arcface_dst``: left eye, right eye, nose tip, left and right
mouth corner, image-left first) and the 112x96 variant, the same points shifted left by 8 px (the crop used by
SphereFace/CosFace and Xiaoccer's MobileFaceNet).
"""

import jax
import jax.numpy as jnp
import numpy as np

# insightface ``arcface_dst`` (recognition/common/face_align.py), the reference five points for a 112x112 crop.
ARCFACE_TEMPLATE_112x112 = np.array(
    [
        [38.2946, 51.6963],
        [73.5318, 51.5014],
        [56.0252, 71.7366],
        [41.5493, 92.3655],
        [70.7299, 92.2041],
    ],
    dtype=np.float32,
)
# 112 high x 96 wide: the same template with 8 px cut from each side.
ARCFACE_TEMPLATE_112x96 = ARCFACE_TEMPLATE_112x112 - np.array([8.0, 0.0], np.float32)


def template_for(crop_hw: tuple[int, int]) -> np.ndarray:
    """The five-point template (5, 2) for a (112, 112) or (112, 96) crop."""
    crop_hw = tuple(int(v) for v in crop_hw)
    if crop_hw == (112, 112):
        return ARCFACE_TEMPLATE_112x112
    if crop_hw == (112, 96):
        return ARCFACE_TEMPLATE_112x96
    raise ValueError(
        f"no alignment template for crop size {crop_hw}; expected (112, 112) or (112, 96)"
    )


def similarity_transform(src, dst, weights=None):
    """Least-squares similarity (rotation, uniform scale, translation; no reflection) mapping ``src`` onto ``dst``.

    Closed-form 2-D Umeyama (1991): with centred points a = src - mean, b = dst - mean,
    ``[p, q] = [sum a.b, sum a x b] / sum |a|^2`` gives ``R s = [[p, -q], [q, p]]`` and ``t = mean_dst - R s mean_src``.
    This is the same minimiser as the SVD form (which forces det R = +1), without the SVD.

    Args:
        src: (P, 2) source points (frame pixels).
        dst: (P, 2) target points (crop pixels).
        weights: optional (P,) non-negative point weights (e.g. 0 for missing points).

    Returns:
        (M (2, 3) float32 forward matrix src -> dst, ok) where ok is False for degenerate input (all points equal,
        or non-finite).
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    w = (
        jnp.ones(src.shape[:1], jnp.float32)
        if weights is None
        else jnp.asarray(weights, jnp.float32)
    )
    wsum = jnp.maximum(jnp.sum(w), 1e-12)
    mu_s = jnp.sum(src * w[:, None], axis=0) / wsum
    mu_d = jnp.sum(dst * w[:, None], axis=0) / wsum
    a = src - mu_s
    b = dst - mu_d
    var = jnp.sum(w * jnp.sum(a * a, axis=1))
    dot = jnp.sum(w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    cross = jnp.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    ok = (var > 1e-6) & jnp.all(jnp.isfinite(src)) & jnp.isfinite(var)
    safe_var = jnp.where(ok, var, 1.0)
    p = jnp.where(ok, dot / safe_var, 1.0)
    q = jnp.where(ok, cross / safe_var, 0.0)
    rs = jnp.array([[p, -q], [q, p]])
    t = jnp.where(ok, mu_d - rs @ jnp.where(ok, mu_s, 0.0), 0.0)
    return jnp.concatenate([rs, t[:, None]], axis=1), ok


def invert_affine(matrix):
    """Inverse of a (..., 2, 3) affine matrix (as ``cv2.invertAffineTransform``); singular matrices give zeros."""
    a, b, c = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 0, 2]
    d, e, f = matrix[..., 1, 0], matrix[..., 1, 1], matrix[..., 1, 2]
    det = a * e - b * d
    inv_det = jnp.where(jnp.abs(det) > 1e-12, 1.0 / jnp.where(det == 0, 1.0, det), 0.0)
    ia, ib, id_, ie = e * inv_det, -b * inv_det, -d * inv_det, a * inv_det
    ic = -(ia * c + ib * f)
    if_ = -(id_ * c + ie * f)
    return jnp.stack([jnp.stack([ia, ib, ic], -1), jnp.stack([id_, ie, if_], -1)], -2)


def transform_points(matrix, points):
    """Apply a (2, 3) affine matrix to (..., 2) points."""
    return points @ matrix[:, :2].T + matrix[:, 2]


def warp_affine(
    image,
    matrix,
    out_hw: tuple[int, int],
    *,
    subpixel_bits: int | None = None,
    round_output: bool = True,
):
    """Bilinear warp of one image to a crop, with ``cv2.warpAffine(img, M, (w, h), INTER_LINEAR, borderValue=0)``
    conventions.

    Args:
        image: (H, W, C) uint8 or float image.
        matrix: (2, 3) forward matrix (image coordinates -> crop coordinates).
        out_hw: static (h, w) of the crop.
        subpixel_bits: round source coordinates to 1/2^bits pixel like OpenCV 4.x (5); None (default) keeps them
            exact, as OpenCV 5.x does.
        round_output: round to the nearest integer and clip to 0-255, as OpenCV's uint8 output does.

    Returns:
        (h, w, C) float32 crop.
    """
    h, w = int(out_hw[0]), int(out_hw[1])
    height, width, channels = image.shape
    inv = invert_affine(jnp.asarray(matrix, jnp.float32))
    u = jnp.arange(w, dtype=jnp.float32)
    v = jnp.arange(h, dtype=jnp.float32)
    sx = inv[0, 0] * u[None, :] + inv[0, 1] * v[:, None] + inv[0, 2]
    sy = inv[1, 0] * u[None, :] + inv[1, 1] * v[:, None] + inv[1, 2]
    if subpixel_bits is not None:
        scale = float(1 << subpixel_bits)
        sx = jnp.round(sx * scale) / scale
        sy = jnp.round(sy * scale) / scale
    x0 = jnp.floor(sx)
    y0 = jnp.floor(sy)
    fx = (sx - x0)[..., None]
    fy = (sy - y0)[..., None]
    x0 = x0.astype(jnp.int32)
    y0 = y0.astype(jnp.int32)
    flat = jnp.asarray(image).reshape(height * width, channels).astype(jnp.float32)

    def tap(yy, xx):
        inside = (xx >= 0) & (xx < width) & (yy >= 0) & (yy < height)
        index = jnp.clip(yy, 0, height - 1) * width + jnp.clip(xx, 0, width - 1)
        return jnp.where(inside[..., None], jnp.take(flat, index, axis=0), 0.0)

    top = tap(y0, x0) * (1.0 - fx) + tap(y0, x0 + 1) * fx
    bottom = tap(y0 + 1, x0) * (1.0 - fx) + tap(y0 + 1, x0 + 1) * fx
    crop = top * (1.0 - fy) + bottom * fy
    if round_output:
        crop = jnp.clip(jnp.round(crop), 0.0, 255.0)
    return crop


def estimate_alignment(landmarks5, template):
    """(..., 5, 2) landmarks -> ((..., 2, 3) forward matrices onto ``template`` (5, 2), (...) ok mask)."""
    template = jnp.asarray(template, jnp.float32)
    flat = jnp.asarray(landmarks5, jnp.float32).reshape(-1, 5, 2)
    matrices, ok = jax.vmap(lambda lm: similarity_transform(lm, template))(flat)
    batch = landmarks5.shape[:-2]
    return matrices.reshape(*batch, 2, 3), ok.reshape(batch)


def align_faces(
    frames,
    landmarks5,
    valid,
    *,
    crop_hw: tuple[int, int] = (112, 112),
    template=None,
    subpixel_bits: int | None = None,
    round_output: bool = True,
):
    """Align every face of every camera at once.

    Args:
        frames: (C, H, W, 3) uint8 frames (any channel order; it is kept).
        landmarks5: (C, K, 5, 2) five points per face slot in frame pixels (left eye, right eye, nose, left mouth,
            right mouth; image-left first), e.g. RetinaFace's or :func:`landmarks98_to_5` of PFLD's.
        valid: (C, K) bool, which face slots hold a face.
        crop_hw: static crop size, (112, 112) or (112, 96).
        template: (5, 2) target points; defaults to the ArcFace template for ``crop_hw``.

    Returns:
        crops (C, K, h, w, 3) float32 with 0-255 values (zeros in invalid slots), matrices (C, K, 2, 3) forward
        frame -> crop, and valid (C, K): the input mask and-ed with a non-degenerate transform.
    """
    template = template_for(crop_hw) if template is None else template
    c, k = landmarks5.shape[:2]
    if frames.shape[0] != c or valid.shape != (c, k):
        raise ValueError(
            f"frames (C={frames.shape[0]}, ...), landmarks5 (C, K, 5, 2) = {landmarks5.shape} and valid (C, K) = "
            f"{valid.shape} disagree"
        )
    # Invalid slots may hold garbage (NaN): align them with the template itself and mask the result.
    safe = jnp.where(valid[..., None, None], landmarks5, jnp.asarray(template, jnp.float32))
    matrices, ok = estimate_alignment(safe, template)
    valid = valid & ok

    def per_camera(frame, cam_matrices):
        return jax.vmap(
            lambda m: warp_affine(
                frame, m, crop_hw, subpixel_bits=subpixel_bits, round_output=round_output
            )
        )(cam_matrices)

    crops = jax.vmap(per_camera)(frames, matrices)
    crops = jnp.where(valid[..., None, None, None], crops, 0.0)
    return crops, matrices, valid


# WFLW 98-point layout (Wu et al. 2018, "Look at Boundary"): 60-67 the image-left eye contour, 68-75 the image-right
# eye contour, 54 the nose tip, 76 and 82 the outer mouth corners, 96 and 97 the pupils.
WFLW_LEFT_EYE = tuple(range(60, 68))
WFLW_RIGHT_EYE = tuple(range(68, 76))
WFLW_NOSE_TIP = 54
WFLW_MOUTH_LEFT = 76
WFLW_MOUTH_RIGHT = 82


def landmarks98_to_5(landmarks98):
    """(..., 98, 2) WFLW landmarks -> (..., 5, 2) alignment points in RetinaFace/ArcFace order: eye centres (mean of
    each eye contour), nose tip, left and right mouth corners (image-left first)."""
    lm = jnp.asarray(landmarks98)
    if lm.shape[-2:] != (98, 2):
        raise ValueError(f"expected (..., 98, 2) WFLW landmarks, got {lm.shape}")
    left_eye = jnp.mean(lm[..., WFLW_LEFT_EYE, :], axis=-2)
    right_eye = jnp.mean(lm[..., WFLW_RIGHT_EYE, :], axis=-2)
    return jnp.stack(
        [
            left_eye,
            right_eye,
            lm[..., WFLW_NOSE_TIP, :],
            lm[..., WFLW_MOUTH_LEFT, :],
            lm[..., WFLW_MOUTH_RIGHT, :],
        ],
        axis=-2,
    )
