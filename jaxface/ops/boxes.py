"""Box formats, prior-box decoding and IoU (pure jnp; single image unless stated)."""

import jax.numpy as jnp


def decode_boxes(loc, priors_cxcywh, variances=(0.1, 0.2)):
    """RetinaFace/SSD box decoding. loc (P, 4), priors (P, 4) normalised cx, cy, w, h -> (P, 4) normalised x1y1x2y2."""
    centre = priors_cxcywh[:, :2] + loc[:, :2] * variances[0] * priors_cxcywh[:, 2:]
    size = priors_cxcywh[:, 2:] * jnp.exp(loc[:, 2:] * variances[1])
    top_left = centre - size / 2
    return jnp.concatenate([top_left, top_left + size], axis=-1)


def decode_landmarks(landms, priors_cxcywh, variances=(0.1, 0.2)):
    """landms (P, 10) -> (P, 5, 2) normalised x, y."""
    offsets = landms.reshape(landms.shape[0], 5, 2)
    return priors_cxcywh[:, None, :2] + offsets * variances[0] * priors_cxcywh[:, None, 2:]


def iou_matrix(a_xyxy, b_xyxy, pixel_offset: float = 0.0):
    """IoU of every box in a (N, 4) with every box in b (M, 4) -> (N, M).

    ``pixel_offset=1`` is the inclusive-pixel convention of the reference ``py_cpu_nms`` (w = x2 - x1 + 1).
    """
    lt = jnp.maximum(a_xyxy[:, None, :2], b_xyxy[None, :, :2])
    rb = jnp.minimum(a_xyxy[:, None, 2:], b_xyxy[None, :, 2:])
    wh = jnp.maximum(rb - lt + pixel_offset, 0.0)
    inter = wh[..., 0] * wh[..., 1]
    area_a = (a_xyxy[:, 2] - a_xyxy[:, 0] + pixel_offset) * (
        a_xyxy[:, 3] - a_xyxy[:, 1] + pixel_offset
    )
    area_b = (b_xyxy[:, 2] - b_xyxy[:, 0] + pixel_offset) * (
        b_xyxy[:, 3] - b_xyxy[:, 1] + pixel_offset
    )
    union = area_a[:, None] + area_b[None, :] - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)
