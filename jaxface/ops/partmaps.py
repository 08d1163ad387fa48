"""Part maps for the identity network: OpenPose COCO layout rendered from faces or boxes, and the person mask.

The identity network's mixing stage (``jaxface.models.idnet``) takes body-part maps on its 1/8 feature grid, in the
layout of OpenPose's COCO body model: 18 part confidence channels, then 19 limbs x 2 part-affinity (PAF) channels, 56
channels in all. A real pose network can be plugged in through that layout; jaxface renders what it knows instead:

* :func:`render_face_part_maps` (source "faces"): from RetinaFace's five landmarks it renders the nose, both eyes and a
  neck estimate below the face as Gaussian confidence peaks, and the PAFs of the limbs neck-nose, nose-right-eye and
  nose-left-eye. Every other channel stays zero.
* :func:`box_mask` (source "boxes"): a 0/1 mask of the cells covered by the boxes. It gives the person mask only (where
  people are), no pose structure.

All functions are pure, single-frame and jittable; shapes are static. Pixel coordinates are continuous, with pixel
``(x, y)`` covering ``[x, x + 1) x [y, y + 1)``; grid cell ``(i, j)`` covers image pixels
``[i * H / gh, (i + 1) * H / gh)`` vertically, likewise horizontally.
"""

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

# OpenPose COCO body parts (18; OpenPose's 19th output channel, the background, is not used).
PART_NAMES: tuple[str, ...] = (
    "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist", "r_hip", "r_knee",
    "r_ankle", "l_hip", "l_knee", "l_ankle", "r_eye", "l_eye", "r_ear", "l_ear",
)  # fmt: skip
NUM_PARTS = len(PART_NAMES)

# The 19 limbs (part index pairs, 0-based) of the OpenPose COCO model, in its limb order. Limb ``l`` owns PAF channels
# ``NUM_PARTS + 2 l`` (x component) and ``NUM_PARTS + 2 l + 1`` (y component) of a part-map tensor here. OpenPose's own
# network emits the PAFs in a different channel order (its map-index table); permute them into this order.
LIMBS: tuple[tuple[int, int], ...] = (
    (1, 2), (1, 5), (2, 3), (3, 4), (5, 6), (6, 7), (1, 8), (8, 9), (9, 10), (1, 11),
    (11, 12), (12, 13), (1, 0), (0, 14), (14, 16), (0, 15), (15, 17), (2, 16), (5, 17),
)  # fmt: skip
NUM_LIMBS = len(LIMBS)
NUM_PART_MAP_CHANNELS = NUM_PARTS + 2 * NUM_LIMBS  # 56

NOSE, NECK, R_EYE, L_EYE = 0, 1, 14, 15
# The parts and limbs that the face source renders.
FACE_PARTS: tuple[int, ...] = (NOSE, NECK, R_EYE, L_EYE)
FACE_LIMBS: tuple[int, ...] = (
    LIMBS.index((NECK, NOSE)),
    LIMBS.index((NOSE, R_EYE)),
    LIMBS.index((NOSE, L_EYE)),
)


def grid_hw(image_hw: tuple[int, int]) -> tuple[int, int]:
    """The identity network's output grid for an input of ``image_hw`` pixels (static, Python ints).

    The low-level network max-pools 2x2 (floor) and then subsamples twice with stride-2 convolutions padded by one
    (ceil), so the grid is ``ceil(ceil(floor(n / 2) / 2) / 2)``: exactly ``n / 8`` when ``n`` is a multiple of 8.
    """

    def ceil_half(m: int) -> int:
        return -(-m // 2)

    def one(n: int) -> int:
        return ceil_half(ceil_half(n // 2))

    h, w = (int(v) for v in image_hw)
    if h < 2 or w < 2:
        raise ValueError(f"image_hw: expected at least 2x2 pixels, received {image_hw}")
    return one(h), one(w)


def _scales(image_hw: tuple[int, int], grid: tuple[int, int]) -> tuple[float, float]:
    """Grid cells per pixel along y and x."""
    return grid[0] / image_hw[0], grid[1] / image_hw[1]


def box_cells(
    boxes_xyxy: Float[Array, "k 4"], image_hw: tuple[int, int], grid: tuple[int, int]
) -> Int[Array, "k 4"]:
    """Boxes in pixels mapped to half-open cell ranges ``(y0, y1, x0, x1)`` of the grid, at least one cell each.

    Args:
        boxes_xyxy: (K, 4) boxes ``x1, y1, x2, y2`` in pixels of an ``image_hw`` frame.
        image_hw: (H, W) of the frame, static.
        grid: (gh, gw) of the feature grid, static (see :func:`grid_hw`).

    Returns:
        (K, 4) int32 ``y0, y1, x0, x1`` with ``0 <= y0 < y1 <= gh`` and ``0 <= x0 < x1 <= gw``: every cell that the box
        overlaps, clipped to the grid; a box smaller than a cell (or outside the frame) gets its nearest cell.
    """
    sy, sx = _scales(image_hw, grid)
    gh, gw = grid
    x0 = jnp.clip(jnp.floor(boxes_xyxy[:, 0] * sx), 0, gw - 1)
    y0 = jnp.clip(jnp.floor(boxes_xyxy[:, 1] * sy), 0, gh - 1)
    x1 = jnp.clip(jnp.ceil(boxes_xyxy[:, 2] * sx), x0 + 1, gw)
    y1 = jnp.clip(jnp.ceil(boxes_xyxy[:, 3] * sy), y0 + 1, gh)
    return jnp.stack([y0, y1, x0, x1], axis=-1).astype(jnp.int32)


def box_cell_masks(
    boxes_xyxy: Float[Array, "k 4"], image_hw: tuple[int, int], grid: tuple[int, int]
) -> tuple[Bool[Array, "k gh"], Bool[Array, "k gw"]]:
    """Per-box row and column membership of the grid cells (the separable form of each box's cell mask)."""
    cells = box_cells(boxes_xyxy, image_hw, grid)
    rows = jnp.arange(grid[0], dtype=jnp.int32)
    cols = jnp.arange(grid[1], dtype=jnp.int32)
    row_in = (rows[None, :] >= cells[:, 0:1]) & (rows[None, :] < cells[:, 1:2])
    col_in = (cols[None, :] >= cells[:, 2:3]) & (cols[None, :] < cells[:, 3:4])
    return row_in, col_in


def box_mask(
    boxes_xyxy: Float[Array, "k 4"],
    valid: Bool[Array, " k"],
    image_hw: tuple[int, int],
    grid: tuple[int, int],
) -> Float[Array, "gh gw"]:
    """The "boxes" part-map source: 1.0 on every grid cell covered by a valid box, else 0.0.

    Args:
        boxes_xyxy: (K, 4) person boxes ``x1, y1, x2, y2`` in pixels.
        valid: (K,) which slots hold a box.
        image_hw: (H, W) of the frame, static.
        grid: (gh, gw) feature grid, static.

    Returns:
        (gh, gw) float32 mask, cells chosen as in :func:`box_cells`.
    """
    row_in, col_in = box_cell_masks(boxes_xyxy, image_hw, grid)
    row_in = row_in & valid[:, None]
    inside = jnp.any(row_in[:, :, None] & col_in[:, None, :], axis=0)
    return inside.astype(jnp.float32)


def face_keypoints(landmarks5: Float[Array, "k 5 2"], neck_offset: float) -> Float[Array, "k 4 2"]:
    """Nose, neck, right eye and left eye (the order of :data:`FACE_PARTS`) from RetinaFace's five landmarks.

    RetinaFace's order is image-left eye, image-right eye, nose, image-left mouth corner, image-right mouth corner.
    For a frontal face the image-left eye is the subject's right eye, which is how OpenPose labels it (``r_eye``). The
    neck is an estimate: the mouth centre moved ``neck_offset`` eye-to-mouth distances further along the
    eyes-to-mouth direction (about where OpenPose puts the neck, between the shoulders, for an upright person).
    """
    eyes = 0.5 * (landmarks5[:, 0] + landmarks5[:, 1])
    mouth = 0.5 * (landmarks5[:, 3] + landmarks5[:, 4])
    neck = mouth + neck_offset * (mouth - eyes)
    return jnp.stack([landmarks5[:, 2], neck, landmarks5[:, 0], landmarks5[:, 1]], axis=1)


def _cell_centres(image_hw: tuple[int, int], grid: tuple[int, int]) -> Float[Array, "gh gw 2"]:
    """Cell centres in grid units ``(x, y)``: cell ``(i, j)`` is centred at ``(j + 0.5, i + 0.5)``."""
    ys = jnp.arange(grid[0], dtype=jnp.float32) + 0.5
    xs = jnp.arange(grid[1], dtype=jnp.float32) + 0.5
    gx, gy = jnp.meshgrid(xs, ys)
    return jnp.stack([gx, gy], axis=-1)


def render_part_maps(
    keypoints_xy: Float[Array, "k p 2"],
    keypoint_valid: Bool[Array, "k p"],
    parts: tuple[int, ...],
    limbs: tuple[int, ...],
    image_hw: tuple[int, int],
    grid: tuple[int, int],
    sigma_cells: float,
    paf_width_cells: float,
) -> Float[Array, "gh gw 56"]:
    """Render keypoints of K people into OpenPose-COCO-layout part maps on the feature grid.

    Confidence channel ``parts[p]`` is the maximum over people of ``exp(-d^2 / (2 sigma^2))``, ``d`` the distance in
    cells from the cell centre to keypoint ``p`` (OpenPose's ground-truth heat maps take the same maximum). The PAF of a
    limb ``a -> b`` is the unit vector from ``a`` to ``b`` on every cell whose centre lies within ``paf_width_cells`` of
    the segment (and between its ends), averaged over the people that cover the cell, as in OpenPose's ground truth.

    Args:
        keypoints_xy: (K, P, 2) keypoints ``x, y`` in pixels of an ``image_hw`` frame.
        keypoint_valid: (K, P) which keypoints exist (an invalid person has all False).
        parts: length-P static tuple, the COCO part index of each keypoint column.
        limbs: static tuple of limb indices into :data:`LIMBS` to render; both of a limb's parts must be in ``parts``.
        image_hw: (H, W) of the frame, static.
        grid: (gh, gw) feature grid, static.
        sigma_cells: Gaussian standard deviation in cells.
        paf_width_cells: half-width of a limb in cells.

    Returns:
        (gh, gw, 56) float32: 18 confidence channels then 19 x 2 PAF channels.
    """
    if keypoints_xy.shape[1] != len(parts):
        raise ValueError(
            f"keypoints_xy: expected {len(parts)} keypoints per person, received {keypoints_xy.shape}"
        )
    missing = [LIMBS[l] for l in limbs if LIMBS[l][0] not in parts or LIMBS[l][1] not in parts]
    if missing:
        raise ValueError(
            f"limbs: every limb's parts must be rendered; parts {parts} lack those of limbs {missing}"
        )
    sy, sx = _scales(image_hw, grid)
    kp = keypoints_xy * jnp.asarray([sx, sy], jnp.float32)  # (K, P, 2) in cells
    centres = _cell_centres(image_hw, grid)  # (gh, gw, 2)

    diff = centres[None, None] - kp[:, :, None, None, :]  # (K, P, gh, gw, 2)
    peaks = jnp.exp(-jnp.sum(diff * diff, axis=-1) / (2.0 * sigma_cells * sigma_cells))
    peaks = jnp.where(keypoint_valid[:, :, None, None], peaks, 0.0)
    peaks = (
        jnp.max(peaks, axis=0) if peaks.shape[0] else jnp.zeros(peaks.shape[1:], jnp.float32)
    )  # (P, gh, gw)
    conf = jnp.zeros((NUM_PARTS, *grid), jnp.float32)
    conf = conf.at[jnp.asarray(parts)].set(peaks)

    paf = jnp.zeros((NUM_LIMBS, 2, *grid), jnp.float32)
    for limb in limbs:
        a_col, b_col = parts.index(LIMBS[limb][0]), parts.index(LIMBS[limb][1])
        a, b = kp[:, a_col], kp[:, b_col]  # (K, 2)
        seg = b - a
        length = jnp.sqrt(jnp.sum(seg * seg, axis=-1))  # (K,)
        unit = seg / jnp.maximum(length, 1e-6)[:, None]
        rel = centres[None] - a[:, None, None, :]  # (K, gh, gw, 2)
        along = jnp.sum(rel * unit[:, None, None, :], axis=-1)
        across = jnp.abs(
            rel[..., 0] * unit[:, None, None, 1] - rel[..., 1] * unit[:, None, None, 0]
        )
        on = (along >= 0.0) & (along <= length[:, None, None]) & (across <= paf_width_cells)
        present = keypoint_valid[:, a_col] & keypoint_valid[:, b_col] & (length > 1e-6)
        on = on & present[:, None, None]
        count = jnp.sum(on, axis=0).astype(jnp.float32)  # (gh, gw)
        total = jnp.sum(
            jnp.where(on[..., None], unit[:, None, None, :], 0.0), axis=0
        )  # (gh, gw, 2)
        mean = total / jnp.maximum(count, 1.0)[..., None]
        paf = paf.at[limb].set(jnp.moveaxis(mean, -1, 0))
    paf = paf.reshape(2 * NUM_LIMBS, *grid)
    return jnp.moveaxis(jnp.concatenate([conf, paf], axis=0), 0, -1)


def render_face_part_maps(
    landmarks5: Float[Array, "k 5 2"],
    valid: Bool[Array, " k"],
    image_hw: tuple[int, int],
    grid: tuple[int, int],
    *,
    sigma_cells: float = 1.0,
    paf_width_cells: float = 1.0,
    neck_offset: float = 2.0,
) -> Float[Array, "gh gw 56"]:
    """The "faces" part-map source: nose, eyes and neck peaks and the neck-nose and nose-eye PAFs of K faces.

    Args:
        landmarks5: (K, 5, 2) RetinaFace landmarks ``x, y`` in pixels (image-left eye, image-right eye, nose, image-left
            mouth corner, image-right mouth corner).
        valid: (K,) which slots hold a face.
        image_hw: (H, W) of the frame, static.
        grid: (gh, gw) feature grid, static.
        sigma_cells, paf_width_cells: see :func:`render_part_maps`.
        neck_offset: see :func:`face_keypoints`.

    Returns:
        (gh, gw, 56) float32 part maps; channels other than nose, neck, eyes and the three face limbs are zero.
    """
    if landmarks5.ndim != 3 or landmarks5.shape[1:] != (5, 2):
        raise ValueError(f"landmarks5: expected shape (K, 5, 2), received {landmarks5.shape}")
    kp = face_keypoints(landmarks5, neck_offset)
    kp_valid = jnp.broadcast_to(valid[:, None], kp.shape[:2])
    return render_part_maps(
        kp, kp_valid, FACE_PARTS, FACE_LIMBS, image_hw, grid, sigma_cells, paf_width_cells
    )


def person_mask(
    part_maps: Float[Array, "... gh gw c"],
    *,
    num_parts: int = NUM_PARTS,
    part_threshold: float = 0.1,
    paf_threshold: float = 0.05,
) -> Float[Array, "... gh gw 1"]:
    """The thesis's person mask: any part confidence above its threshold, or any limb's PAF magnitude above its own.

    Args:
        part_maps: (..., gh, gw, num_parts + 2 L) part confidences then L limbs' (x, y) PAF pairs.
        num_parts: number of confidence channels in front.
        part_threshold: a cell is a person cell where ``max_p conf_p > part_threshold``.
        paf_threshold: ... or where ``max_l sqrt(paf_lx^2 + paf_ly^2) > paf_threshold``.

    Returns:
        (..., gh, gw, 1) float32 mask of 0.0 / 1.0.
    """
    channels = part_maps.shape[-1]
    if channels < num_parts or (channels - num_parts) % 2:
        raise ValueError(
            f"part_maps: expected {num_parts} confidence channels plus an even number of PAF channels, "
            f"received {channels} channels"
        )
    on = jnp.zeros(part_maps.shape[:-1] + (1,), bool)
    if num_parts:
        on = on | (jnp.max(part_maps[..., :num_parts], axis=-1, keepdims=True) > part_threshold)
    if channels > num_parts:
        paf = part_maps[..., num_parts:].reshape(
            *part_maps.shape[:-1], (channels - num_parts) // 2, 2
        )
        magnitude = jnp.sqrt(jnp.sum(paf * paf, axis=-1))
        on = on | (jnp.max(magnitude, axis=-1, keepdims=True) > paf_threshold)
    return on.astype(jnp.float32)


def face_to_body_boxes(
    face_boxes_xyxy: Float[Array, "... 4"], *, width_factor: float = 3.0, height_factor: float = 7.0
) -> Float[Array, "... 4"]:
    """Estimate body boxes from face boxes: centred horizontally on the face, ``width_factor`` face widths wide, from
    the face's top down ``height_factor`` face heights (a standing adult is about 7-8 head heights tall).

    Args:
        face_boxes_xyxy: (..., 4) face boxes ``x1, y1, x2, y2`` in pixels.

    Returns:
        (..., 4) body boxes in the same format; not clipped to the frame.
    """
    cx = 0.5 * (face_boxes_xyxy[..., 0] + face_boxes_xyxy[..., 2])
    w = face_boxes_xyxy[..., 2] - face_boxes_xyxy[..., 0]
    h = face_boxes_xyxy[..., 3] - face_boxes_xyxy[..., 1]
    top = face_boxes_xyxy[..., 1]
    half = 0.5 * width_factor * w
    return jnp.stack([cx - half, top, cx + half, top + height_factor * h], axis=-1)
