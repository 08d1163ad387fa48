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

from jaxface.ops.partmaps import box_cell_masks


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
    grid = identity_map.shape[:2]
    row_in, col_in = box_cell_masks(boxes_xyxy, image_hw, grid)
    lowest = jnp.finfo(identity_map.dtype).min
    # Separable max: over each box's rows first, then over its columns; XLA fuses the masks into the reductions.
    by_col = jnp.max(jnp.where(row_in[:, :, None, None], identity_map[None], lowest), axis=1)  # (K, gw, D)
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
    return jax.vmap(parse_identities, in_axes=(0, 0, 0, None))(identity_maps, boxes_xyxy, valid, tuple(image_hw))
