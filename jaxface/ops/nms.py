"""Fixed-size greedy NMS under jit."""

import jax
import jax.numpy as jnp
from jax import lax

from jaxface.ops.boxes import iou_matrix


def nms_fixed(boxes_xyxy, scores, valid, iou_threshold, *, pixel_offset: float = 1.0):
    """Exact greedy NMS over K candidates that are already sorted by descending score.

    Computes the fixed point ``keep = valid & ~any_j<i(keep_j & iou_ij > thr)``, which equals the greedy result and
    converges in a handful of iterations on real detections (at most K).

    Args:
        boxes_xyxy: (K, 4) pixels, sorted by descending score.
        scores: (K,) (unused for the order, kept for the signature's clarity).
        valid: (K,) bool candidates above the score threshold.
        iou_threshold: scalar; a box is suppressed by a kept, higher-scored box with IoU above it.
    Returns:
        keep: (K,) bool.
    """
    del scores
    k = boxes_xyxy.shape[0]
    iou = iou_matrix(boxes_xyxy, boxes_xyxy, pixel_offset)
    earlier = jnp.arange(k)[None, :] < jnp.arange(k)[:, None]  # [i, j]: j comes before i
    suppresses = (iou > iou_threshold) & earlier & valid[None, :]

    def body(state):
        keep, _ = state
        new = valid & ~jnp.any(suppresses & keep[None, :], axis=1)
        return new, jnp.any(new != keep)

    keep, _ = lax.while_loop(lambda s: s[1], body, (valid, jnp.array(True)))
    return keep


def select_top_k(scores, k: int):
    """Indices of the k highest scores, descending (k is static)."""
    _, idx = jax.lax.top_k(scores, k)
    return idx
