"""IoU cost, exact linear assignment and SORT's association rule for one stream, in JAX.

Everything here works on one stream (one cost matrix); the tracker batches it over streams with
``vmap``. Under ``vmap`` a ``lax.while_loop`` runs until its slowest member finishes, so the solver
is built to need few iterations on tracking costs (see :func:`solve_assignment`), and streams that
do not need it run none.

Association (docs/SORT_BEHAVIOUR.md, step 3):

1. IoU between detections and predicted track boxes; invalid detection slots and dead track slots
   get IoU 0 (cost 0 under the ``-IoU`` cost), so they can only ever be paired with IoU 0 and are
   then rejected.
2. If the matrix thresholded at ``> iou_threshold`` has at most one entry per row and per column and
   at least one entry, those entries are the matches (the reference's shortcut, which can differ
   from the optimum, so it is reproduced rather than skipped).
3. Otherwise the matches are an optimal assignment maximising the total IoU.
4. Matches with IoU below ``iou_threshold`` are rejected.
"""

import jax
import jax.numpy as jnp
from jax import lax


def iou_matrix(boxes_a_xyxy: jnp.ndarray, boxes_b_xyxy: jnp.ndarray) -> jnp.ndarray:
    """Intersection over union of every pair of boxes.

    Args:
        boxes_a_xyxy: (N, 4) ``x1, y1, x2, y2``.
        boxes_b_xyxy: (M, 4) ``x1, y1, x2, y2``.

    Returns:
        (N, M) IoU; intersection widths and heights are clamped at 0. Two empty boxes give NaN
        (0 / 0); callers mask invalid slots.
    """
    a = boxes_a_xyxy[:, None, :]
    b = boxes_b_xyxy[None, :, :]
    inter_w = jnp.maximum(
        0.0, jnp.minimum(a[..., 2], b[..., 2]) - jnp.maximum(a[..., 0], b[..., 0])
    )
    inter_h = jnp.maximum(
        0.0, jnp.minimum(a[..., 3], b[..., 3]) - jnp.maximum(a[..., 1], b[..., 1])
    )
    intersection = inter_w * inter_h
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return intersection / (area_a + area_b - intersection)


def threshold_shortcut(
    iou: jnp.ndarray, pair_valid: jnp.ndarray, iou_threshold: float
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The reference's shortcut: are the ``IoU > threshold`` entries already a one-to-one matching?

    Args:
        iou: (N, M).
        pair_valid: (N, M) bool, False for pairs involving an invalid slot.
        iou_threshold: scalar.

    Returns:
        ``applies`` () bool: at least one entry and at most one per row and per column;
        ``above`` (N, M) bool: the thresholded entries (the matches when ``applies``).
    """
    above = pair_valid & (iou > iou_threshold)
    row_counts = _reduce(above.astype(jnp.int32), 1, "sum")
    col_counts = _reduce(above.astype(jnp.int32), 0, "sum")
    applies = jnp.any(row_counts > 0) & jnp.all(row_counts <= 1) & jnp.all(col_counts <= 1)
    return applies, above


# XLA:CPU rewrites every reduction over an axis longer than 32 into a reduce-window plus a reduce
# (its TreeReductionRewriter), and reduce-window is slow there (about 25 us per call at (88, 16,
# 64)). Long axes are therefore first folded in halves with elementwise ops.
_FOLD_WIDTH = 32


def _reduce(x: jnp.ndarray, axis: int, kind: str) -> jnp.ndarray:
    """min / max / any / sum of ``x`` along one axis; axes longer than 32 are folded first."""
    pairwise = {"min": jnp.minimum, "max": jnp.maximum, "any": jnp.logical_or, "sum": jnp.add}[kind]
    final = {"min": jnp.min, "max": jnp.max, "any": jnp.any, "sum": jnp.sum}[kind]
    axis = axis % x.ndim
    while x.shape[axis] > _FOLD_WIDTH:
        size = x.shape[axis]
        half = size // 2
        folded = pairwise(
            lax.slice_in_dim(x, 0, half, axis=axis), lax.slice_in_dim(x, half, 2 * half, axis=axis)
        )
        if size % 2:
            folded = jnp.concatenate(
                [folded, lax.slice_in_dim(x, 2 * half, size, axis=axis)], axis=axis
            )
        x = folded
    return final(x, axis=axis)


# Index searches are written as a min over ``where(mask, iota, size)``: XLA:CPU runs argmin/argmax
# along the minor axis as a slow variadic reduction (about 10x slower than two plain reductions).


def _first_true(mask: jnp.ndarray, axis: int = -1, missing: int = 0) -> jnp.ndarray:
    """Index of the first True entry along ``axis`` (``missing`` where there is none), int32."""
    size = mask.shape[axis]
    iota = lax.broadcasted_iota(jnp.int32, mask.shape, axis % mask.ndim)
    first = _reduce(jnp.where(mask, iota, size), axis, "min")
    return jnp.where(first < size, first, missing)


def rank_of_true(mask: jnp.ndarray) -> jnp.ndarray:
    """For a 1-D bool mask (n,), the number of True entries before each position (int32).

    ``rank_of_true(mask)[i]`` is the rank of entry ``i`` among the True entries when ``mask[i]``.
    Written as a product with a triangular matrix: XLA:CPU lowers ``cumsum`` to a quadratic
    reduce-window, which costs about 100 us per call at (88, 32); the small float32 matmul is exact
    for any n < 2^24.
    """
    n = mask.shape[-1]
    strictly_before = jnp.triu(jnp.ones((n, n), jnp.float32), k=1)  # [j, i] = 1 where j < i
    return jnp.dot(mask.astype(jnp.float32), strictly_before).astype(jnp.int32)


def _initial_assignment(cost: jnp.ndarray):
    """Exact start for an (n, m) problem, n <= m: potentials, partial assignment on tight pairs.

    * Row reduction ``u_i = min_j c_ij`` with ``v = 0`` is dual feasible; a pair with ``c_ij = u_i``
      is tight.
    * Rows whose entries are all equal (padding, or a detection overlapping no track) are tight with
      every column: they take the columns left free, in order, at the end.
    * Every other row asks for its cheapest column; each column goes to the lowest-index row asking.

    Returns ``(u, v, col_for_row, row_for_col)``; rows that lost their column have ``col_for_row =
    -1``.
    """
    n, m = cost.shape
    row_ids = jnp.arange(n, dtype=jnp.int32)
    col_ids = jnp.arange(m, dtype=jnp.int32)
    u = _reduce(cost, 1, "min")
    v = jnp.zeros((m,), dtype=cost.dtype)
    # (an or-reduction: a float max here would be sent to a slow library reduction by XLA:CPU)
    flexible = ~_reduce(cost != u[:, None], 1, "any")
    wanted = _first_true(cost == u[:, None], axis=1)
    # The lowest-index asking row wins each column (scatter-min; flexible rows ask for nothing).
    winner = (
        jnp.full((m,), n, jnp.int32).at[jnp.where(flexible, m, wanted)].min(row_ids, mode="drop")
    )
    row_for_col = jnp.where(winner < n, winner, -1)
    wins = (~flexible) & (row_for_col[wanted] == row_ids)
    col_for_row = jnp.where(wins, wanted, -1)
    # The k-th flexible row gets the k-th free column (enough exist: winners + flexible rows <= n <=
    # m).
    col_free = row_for_col < 0
    free_rank = rank_of_true(col_free)
    free_cols = (
        jnp.full((m,), m, jnp.int32).at[jnp.where(col_free, free_rank, m)].set(col_ids, mode="drop")
    )
    flexible_rank = rank_of_true(flexible)
    target = free_cols[jnp.clip(flexible_rank, 0, m - 1)]
    col_for_row = jnp.where(flexible, target, col_for_row)
    row_for_col = row_for_col.at[jnp.where(flexible, target, m)].set(row_ids, mode="drop")
    return u, v, col_for_row, row_for_col


def _augment(cost, u, v, col_for_row, row_for_col, active):
    """Complete a partial assignment of an (n, m) problem, n <= m, by shortest augmenting paths.

    One Dijkstra search on the reduced costs ``c_ij - u_i - v_j`` per unassigned row (the
    Jonker-Volgenant / Crouse scheme), preferring free columns on ties, then the potential update
    and the flip of the path. Potentials keep ``v <= 0`` and ``v = 0`` on free columns, so the
    result is optimal for the rectangular problem. Returns ``(col_for_row, row_for_col)``.
    """
    n, m = cost.shape
    row_ids = jnp.arange(n, dtype=jnp.int32)
    col_ids = jnp.arange(m, dtype=jnp.int32)
    inf = jnp.asarray(jnp.inf, dtype=cost.dtype)

    def pending(carry):
        return active & _reduce(carry[2] < 0, 0, "any")

    def augment_one(carry):
        u, v, col_for_row, row_for_col = carry
        # Under vmap this body also runs for members that are already done; they must not search
        # (a square problem has no free column left to find).
        running = pending(carry)
        start = _first_true(col_for_row < 0)

        def search_cond(search):
            return running & (search[-1] < 0)

        def search_body(search):
            row, min_value, distance, path, scanned_cols, scanned_rows, _ = search
            scanned_rows = scanned_rows | (row_ids == row)
            reduced = min_value + cost[row] - u[row] - v
            better = (~scanned_cols) & (reduced < distance)
            path = jnp.where(better, row, path)
            distance = jnp.where(better, reduced, distance)
            open_distance = jnp.where(scanned_cols, inf, distance)
            lowest = _reduce(open_distance, 0, "min")
            candidates = open_distance == lowest
            free_candidates = candidates & (row_for_col < 0)
            col = jnp.where(
                _reduce(free_candidates, 0, "any"),
                _first_true(free_candidates),
                _first_true(candidates),
            )
            scanned_cols = scanned_cols | (col_ids == col)
            sink = jnp.where(row_for_col[col] < 0, col, -1)
            return row_for_col[col], lowest, distance, path, scanned_cols, scanned_rows, sink

        search = (
            start,
            jnp.zeros((), cost.dtype),
            jnp.full((m,), inf),
            jnp.full((m,), -1, jnp.int32),
            jnp.zeros((m,), bool),
            jnp.zeros((n,), bool),
            jnp.asarray(-1, jnp.int32),
        )
        _, min_value, distance, path, scanned_cols, scanned_rows, sink = lax.while_loop(
            search_cond, search_body, search
        )
        # Potentials: the start row gains min_value; the other scanned rows and the scanned columns
        # shift by (min_value - distance of their column).
        matched_col = jnp.clip(col_for_row, 0, m - 1)
        row_shift = jnp.where(row_ids == start, min_value, min_value - distance[matched_col])
        u = u + jnp.where(scanned_rows, row_shift, 0.0)
        v = v - jnp.where(scanned_cols, min_value - distance, 0.0)

        def flip_cond(flip):
            return flip[0] >= 0

        def flip_body(flip):
            col, col_for_row, row_for_col = flip
            row = path[col]
            previous_col = col_for_row[row]
            row_for_col = jnp.where(col_ids == col, row, row_for_col)
            col_for_row = jnp.where(row_ids == row, col, col_for_row)
            next_col = jnp.where(row == start, -1, previous_col)
            return next_col, col_for_row, row_for_col

        _, col_for_row, row_for_col = lax.while_loop(
            flip_cond, flip_body, (sink, col_for_row, row_for_col)
        )
        return u, v, col_for_row, row_for_col

    _, _, col_for_row, row_for_col = lax.while_loop(
        pending, augment_one, (u, v, col_for_row, row_for_col)
    )
    return col_for_row, row_for_col


def _solve_rows_le_cols(cost: jnp.ndarray, active: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Exact min-cost assignment of every row of an (n, m) matrix, n <= m."""
    u, v, col_for_row, row_for_col = _initial_assignment(cost)
    return _augment(cost, u, v, col_for_row, row_for_col, active)


def solve_assignment(
    cost: jnp.ndarray, active: jnp.ndarray | bool = True
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Exact minimum-cost linear assignment of an (N, M) matrix (jittable, vmappable).

    Every row is assigned when N <= M, every column when N > M (the total cost is that of
    ``scipy.optimize.linear_sum_assignment``; among equal-cost optima the choice may differ).

    Args: cost: (N, M) finite costs. active: () bool; when False no path search runs (under ``vmap``
        this lets members that do not need the assignment cost nothing) and the result is only the
        greedy initialisation.

    Returns: ``col_for_row`` (N,) int32 (-1 where unassigned) and ``row_for_col`` (M,) int32 (-1
        likewise).
    """
    n, m = cost.shape
    if n == 0 or m == 0:
        return jnp.full((n,), -1, jnp.int32), jnp.full((m,), -1, jnp.int32)
    active = jnp.asarray(active, bool)
    if n <= m:
        return _solve_rows_le_cols(cost, active)
    row_for_col, col_for_row = _solve_rows_le_cols(cost.T, active)
    return col_for_row, row_for_col


def _prepare(iou: jnp.ndarray, pair_valid: jnp.ndarray, iou_threshold: float):
    """Masking, the shortcut and the solver's start for one stream (all but the path search)."""
    num_dets, num_tracks = iou.shape
    iou = jnp.where(pair_valid, iou, 0.0)
    shortcut_applies, above = threshold_shortcut(iou, pair_valid, iou_threshold)
    needs_optimal = (~shortcut_applies) & jnp.any(_reduce(pair_valid, 1, "any"))
    # The solver assigns every row, so rows are the shorter side (static choice).
    cost = -iou if num_dets <= num_tracks else -iou.T
    u, v, col_for_row, row_for_col = _initial_assignment(cost)
    return iou, shortcut_applies, above, needs_optimal, (cost, u, v, col_for_row, row_for_col)


def _finish(iou, pair_valid, iou_threshold, shortcut_applies, above, needs_optimal, solution):
    """Pick the shortcut or the optimal matches, reject those below the threshold (one stream)."""
    num_dets, num_tracks = iou.shape
    col_for_row, row_for_col = solution
    optimal_track_for_det = col_for_row if num_dets <= num_tracks else row_for_col
    shortcut_track_for_det = _first_true(above, axis=1, missing=-1)
    track_for_det = jnp.where(shortcut_applies, shortcut_track_for_det, optimal_track_for_det)
    track_for_det = jnp.where(needs_optimal | shortcut_applies, track_for_det, -1)
    # Rejection below the threshold, written as masks over (D, T) rather than gathers (XLA:CPU's
    # generic gather costs about 100 us here).
    chosen = (
        track_for_det[:, None] == jnp.arange(num_tracks, dtype=jnp.int32)[None, :]
    ) & pair_valid
    chosen = chosen & (iou >= iou_threshold)
    pair_ok = _reduce(chosen, 1, "any")
    track_for_det = jnp.where(pair_ok, track_for_det, -1)
    det_for_track = _first_true(chosen, axis=0, missing=-1)
    return track_for_det, det_for_track


def _empty_association(num_dets: int, num_tracks: int, batch: tuple[int, ...] = ()):
    return (
        jnp.full(batch + (num_dets,), -1, jnp.int32),
        jnp.full(batch + (num_tracks,), -1, jnp.int32),
        jnp.zeros(batch, bool),
    )


def associate(
    iou: jnp.ndarray, pair_valid: jnp.ndarray, iou_threshold: float
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """SORT's association of detections (rows) to tracks (columns) for one stream.

    Vmappable; for many streams :func:`associate_streams` gives the same result faster.

    Args:
        iou: (D, T) IoU of every detection with every predicted track box.
        pair_valid: (D, T) bool: valid detection and live track.
        iou_threshold: scalar (reference 0.3).

    Returns:
        ``track_for_det`` (D,) int32 (-1: unmatched), ``det_for_track`` (T,) int32 (-1: unmatched),
        ``used_optimal`` () bool: the shortcut did not apply and the optimal assignment was used.
    """
    num_dets, num_tracks = iou.shape
    if num_dets == 0 or num_tracks == 0:
        return _empty_association(num_dets, num_tracks)
    iou, shortcut_applies, above, needs_optimal, start = _prepare(iou, pair_valid, iou_threshold)
    solution = _augment(*start, active=needs_optimal)
    track_for_det, det_for_track = _finish(
        iou, pair_valid, iou_threshold, shortcut_applies, above, needs_optimal, solution
    )
    return track_for_det, det_for_track, needs_optimal


def associate_streams(
    iou: jnp.ndarray, pair_valid: jnp.ndarray, iou_threshold: float, search_batch: int = 16
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """:func:`associate` for S streams at once (call it outside ``vmap``).

    The cheap parts (masking, shortcut, the solver's exact start) run vectorised over all streams.
    Only the streams left with a conflicting row need the sequential path search; they are gathered
    ``search_batch`` at a time into a small batch, so the search loops run on short vectors and the
    streams that need none cost nothing.

    Args:
        iou: (S, D, T).
        pair_valid: (S, D, T) bool.
        iou_threshold: scalar.
        search_batch: streams per path-search batch (static).

    Returns:
        ``track_for_det`` (S, D), ``det_for_track`` (S, T), ``used_optimal`` (S,).
    """
    num_streams, num_dets, num_tracks = iou.shape
    if num_dets == 0 or num_tracks == 0:
        return _empty_association(num_dets, num_tracks, (num_streams,))
    iou, shortcut_applies, above, needs_optimal, start = jax.vmap(_prepare, in_axes=(0, 0, None))(
        iou, pair_valid, iou_threshold
    )
    cost, u, v, col_for_row, row_for_col = start
    batch = min(search_batch, num_streams)

    def search_chunk(carry):
        col_for_row, row_for_col, pending = carry
        # The first `batch` pending streams, in stream order (jnp.nonzero would lower to a cumsum).
        rank = rank_of_true(pending)
        picked = (
            jnp.full((batch,), num_streams, jnp.int32)
            .at[jnp.where(pending & (rank < batch), rank, batch)]
            .set(jnp.arange(num_streams, dtype=jnp.int32), mode="drop")
        )
        real = picked < num_streams
        take = jnp.clip(picked, 0, num_streams - 1)
        sub_col_for_row, sub_row_for_col = jax.vmap(_augment)(
            cost[take], u[take], v[take], col_for_row[take], row_for_col[take], real
        )
        col_for_row = col_for_row.at[picked].set(sub_col_for_row, mode="drop")
        row_for_col = row_for_col.at[picked].set(sub_row_for_col, mode="drop")
        pending = pending.at[picked].set(False, mode="drop")
        return col_for_row, row_for_col, pending

    pending = needs_optimal & _reduce(col_for_row < 0, 1, "any")
    col_for_row, row_for_col, _ = lax.while_loop(
        lambda carry: jnp.any(carry[2]), search_chunk, (col_for_row, row_for_col, pending)
    )
    track_for_det, det_for_track = jax.vmap(_finish, in_axes=(0, 0, None, 0, 0, 0, 0))(
        iou,
        pair_valid,
        iou_threshold,
        shortcut_applies,
        above,
        needs_optimal,
        (col_for_row, row_for_col),
    )
    return track_for_det, det_for_track, needs_optimal
