"""Identity parsing: one identity vector per box, read out of the spatial identity map.

The identity of a person is the per-channel maximum of the 1/8-resolution identity map over the grid cells that the
person's box covers (at least one cell), as in the thesis. The number of boxes per frame is fixed (``K`` slots with a
validity mask), so one compiled function serves every frame whatever the number of people; the whole-frame network pass
costs the same for 1 or 30 people and parsing is a cheap masked reduction.
"""

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxface.ops.partmaps import box_cells


def parse_identities(
    identity_map: Float[Array, "gh gw d"],
    boxes_xyxy: Float[Array, "k 4"],
    valid: Bool[Array, " k"],
    image_hw: tuple[int, int],
) -> Float[Array, "k d"]:
    """Per-channel maximum of one frame's identity map inside each box.

    Args:
        identity_map: (gh, gw, D) identity map of one frame.
        boxes_xyxy: (K, 4) boxes ``x1, y1, x2, y2`` in pixels of the ``image_hw`` input frame; mapped to the grid with
            :func:`jaxface.ops.partmaps.box_cells` (every overlapped cell, at least one).
        valid: (K,) which slots hold a box.
        image_hw: (H, W) of the input frame in pixels, static.

    Returns:
        (K, D) raw identity vectors (not normalised); rows of invalid slots are 0.
    """
    if identity_map.ndim != 3:
        raise ValueError(f"identity_map: expected shape (gh, gw, D), received {identity_map.shape}")
    if boxes_xyxy.ndim != 2 or boxes_xyxy.shape[-1] != 4 or valid.shape != boxes_xyxy.shape[:1]:
        raise ValueError(
            f"boxes_xyxy, valid: expected shapes (K, 4) and (K,), received {boxes_xyxy.shape} and {valid.shape}"
        )
    gh, gw, d = identity_map.shape
    cells = box_cells(boxes_xyxy, image_hw, (gh, gw))
    y0, y1, x0, x1 = cells[:, 0], cells[:, 1], cells[:, 2], cells[:, 3]
    lowest = jnp.finfo(identity_map.dtype).min
    # Row ranges through a sparse table: level l holds the max over 2**l consecutive rows, and any range of n rows is
    # the max of two (overlapping) level-floor(log2 n) entries. A masked max over (K, gh, gw, D) instead costs 5-10x
    # more on XLA:CPU (a reduction over a non-minor axis of a large broadcast).
    levels = [identity_map]
    while 2 ** len(levels) <= gh:
        prev, span = levels[-1], 2 ** (len(levels) - 1)
        levels.append(jnp.maximum(prev[:-span], prev[span:]))  # (gh - 2**l + 1, gw, D)
    n = y1 - y0  # >= 1
    powers = 2 ** jnp.arange(len(levels), dtype=jnp.int32)
    level = jnp.sum(powers[None, :] <= n[:, None], axis=1) - 1  # floor(log2 n)
    by_col = jnp.full((boxes_xyxy.shape[0], gw, d), lowest, identity_map.dtype)
    for l, table in enumerate(levels):
        last = table.shape[0] - 1
        top = table[jnp.clip(y0, 0, last)]
        bottom = table[jnp.clip(y1 - 2**l, 0, last)]
        by_col = jnp.where(
            (level == l)[:, None, None], jnp.maximum(top, bottom), by_col
        )  # (K, gw, D)
    cols = jnp.arange(gw, dtype=jnp.int32)
    col_in = (cols[None, :] >= x0[:, None]) & (cols[None, :] < x1[:, None])
    pooled = jnp.max(jnp.where(col_in[:, :, None], by_col, lowest), axis=1)  # (K, D)
    return jnp.where(valid[:, None], pooled, 0.0)


@functools.partial(jax.jit, static_argnames=("image_hw",))
def parse_identities_cameras(
    identity_maps: Float[Array, "c gh gw d"],
    boxes_xyxy: Float[Array, "c k 4"],
    valid: Bool[Array, "c k"],
    image_hw: tuple[int, int],
) -> Float[Array, "c k d"]:
    """:func:`parse_identities` for C cameras at once (jit + vmap over the camera axis).

    Args:
        identity_maps: (C, gh, gw, D).
        boxes_xyxy: (C, K, 4) boxes in pixels of the ``image_hw`` frames.
        valid: (C, K).
        image_hw: (H, W) of the frames, static.

    Returns:
        (C, K, D) raw identity vectors, 0 for invalid slots.
    """
    return jax.vmap(parse_identities, in_axes=(0, 0, 0, None))(
        identity_maps, boxes_xyxy, valid, tuple(image_hw)
    )
