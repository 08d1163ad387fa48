"""Exact assignment against scipy, SORT's association rule, padding and masking."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from tracking import assignment

# Few distinct shapes: every shape costs a compilation of the solver's loops (seconds on 2 cores),
# so the small hand-made cases below are padded into the shapes of the random ones.
solve_batch = jax.jit(jax.vmap(assignment.solve_assignment))
associate_batch = jax.jit(jax.vmap(assignment.associate, in_axes=(0, 0, None)), static_argnums=2)
associate_streams = jax.jit(assignment.associate_streams, static_argnums=(2, 3))
NUM_DETS, NUM_TRACKS = 6, 10


def _total(cost, col_for_row, row_for_col):
    n, m = cost.shape
    if n <= m:
        assert np.all(col_for_row >= 0), "every row must be assigned"
        assert len(set(col_for_row.tolist())) == n, "a column is used twice"
        assert np.all(row_for_col[col_for_row] == np.arange(n)), "the two index maps disagree"
        return cost[np.arange(n), col_for_row].sum()
    assert np.all(row_for_col >= 0), "every column must be assigned"
    assert len(set(row_for_col.tolist())) == m, "a row is used twice"
    return cost[row_for_col, np.arange(m)].sum()


def _sort_like(rng, batch, n, m):
    """Negative IoU-like costs: mostly zero, a few overlaps, many zero (padding) rows."""
    cost = -rng.uniform(0.0, 1.0, (batch, n, m)) * (rng.uniform(size=(batch, n, m)) < 0.15)
    cost[:, n // 2 :, :] *= rng.uniform(size=(batch, 1, 1)) < 0.5  # padding rows in half the batch
    return cost


@pytest.mark.parametrize("shape", [(5, 7), (7, 5), (6, 6)])  # rows <, > and = columns
def test_total_cost_equals_scipy(shape):
    rng = np.random.default_rng(shape[0] * 10 + shape[1])
    batch = 30
    random = rng.uniform(0.0, 1.0, (batch,) + shape)
    tied = rng.integers(0, 3, (batch,) + shape).astype(np.float64)  # many equal-cost optima
    sort_like = _sort_like(rng, batch, *shape)
    cost = np.concatenate([random, tied, sort_like]).astype(np.float32)
    kinds = ["random"] * batch + ["tied"] * batch + ["sort_like"] * batch
    active = jnp.ones((len(cost),), bool)
    col_for_row, row_for_col = jax.device_get(solve_batch(jnp.asarray(cost), active))
    for k in range(len(cost)):
        rows, cols = linear_sum_assignment(cost[k])
        expected = cost[k][rows, cols].sum()
        got = _total(cost[k], col_for_row[k], row_for_col[k])
        assert got == pytest.approx(expected, abs=1e-5), f"{kinds[k]} {shape} matrix {k}"


def test_empty_matrices():
    for shape in ((0, 3), (3, 0), (0, 0)):
        col_for_row, row_for_col = assignment.solve_assignment(jnp.zeros(shape))
        assert col_for_row.shape == (shape[0],) and row_for_col.shape == (shape[1],)
    track_for_det, det_for_track, used = assignment.associate(
        jnp.zeros((0, 4)), jnp.zeros((0, 4), bool), 0.3
    )
    assert track_for_det.shape == (0,) and det_for_track.shape == (4,) and not bool(used)


def test_inactive_solver_runs_no_search():
    cost = np.zeros((2, 6, 6), np.float32)  # padded with zero rows and columns
    cost[:, :2, :2] = [[-0.9, -0.8], [-0.85, -0.1]]  # both rows want column 0
    col_for_row, _ = jax.device_get(solve_batch(jnp.asarray(cost), jnp.asarray([False, True])))
    assert col_for_row[0, :2].tolist() == [0, -1]  # the greedy start only
    assert col_for_row[1, :2].tolist() == [1, 0]  # -0.8 - 0.85 beats -0.9 - 0.1


def test_iou_matrix_hand_values():
    a = jnp.asarray([[0.0, 0.0, 10.0, 10.0]])
    b = jnp.asarray([[5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0], [0.0, 0.0, 10.0, 10.0]])
    np.testing.assert_allclose(assignment.iou_matrix(a, b), [[50.0 / 150.0, 0.0, 1.0]], rtol=1e-6)


def reference_associate(iou, pair_valid, threshold):
    """The association rule of docs/SORT_BEHAVIOUR.md on the valid sub-matrix, with scipy."""
    det_rows = np.flatnonzero(pair_valid.any(axis=1))
    track_cols = np.flatnonzero(pair_valid.any(axis=0))
    sub = iou[np.ix_(det_rows, track_cols)]
    matches = set()
    if sub.size:
        above = sub > threshold
        if above.any() and above.sum(axis=1).max() <= 1 and above.sum(axis=0).max() <= 1:
            pairs = np.argwhere(above)
        else:
            pairs = np.stack(linear_sum_assignment(-sub), axis=1)
        for r, c in pairs:
            if sub[r, c] >= threshold:
                matches.add((int(det_rows[r]), int(track_cols[c])))
    return matches


def _random_association_batch(rng, batch, num_dets, num_tracks):
    iou = rng.uniform(0.0, 1.0, (batch, num_dets, num_tracks)) * (
        rng.uniform(size=(batch, num_dets, num_tracks)) < 0.25
    )
    det_valid = rng.uniform(size=(batch, num_dets)) < 0.7
    track_valid = rng.uniform(size=(batch, num_tracks)) < 0.7
    pair_valid = det_valid[:, :, None] & track_valid[:, None, :]
    # Invalid slots carry large IoU values: they must still never match.
    iou = np.where(pair_valid, iou, 0.95).astype(np.float32)
    return iou, pair_valid


@pytest.mark.parametrize("num_dets, num_tracks", [(NUM_DETS, NUM_TRACKS), (NUM_TRACKS, NUM_DETS)])
def test_associate_matches_reference_rule_and_masks_invalid_slots(num_dets, num_tracks):
    rng = np.random.default_rng(num_dets)
    iou, pair_valid = _random_association_batch(rng, 64, num_dets, num_tracks)
    track_for_det, det_for_track, used_optimal = jax.device_get(
        associate_batch(jnp.asarray(iou), jnp.asarray(pair_valid), 0.3)
    )
    assert used_optimal.any() and not used_optimal.all()  # both paths are exercised
    for k in range(len(iou)):
        got = {(d, int(t)) for d, t in enumerate(track_for_det[k]) if t >= 0}
        assert got == reference_associate(iou[k], pair_valid[k], 0.3), f"matrix {k}"
        assert all(pair_valid[k][d, t] for d, t in got), "an invalid slot was matched"
        for d, t in got:
            assert det_for_track[k][t] == d
        assert (det_for_track[k] >= 0).sum() == len(got)


def test_associate_streams_equals_per_stream_associate():
    rng = np.random.default_rng(7)
    iou, pair_valid = _random_association_batch(rng, 64, NUM_DETS, NUM_TRACKS)
    expected = jax.device_get(associate_batch(jnp.asarray(iou), jnp.asarray(pair_valid), 0.3))
    # A search batch smaller than the number of conflicting streams exercises the chunk loop.
    got = jax.device_get(associate_streams(jnp.asarray(iou), jnp.asarray(pair_valid), 0.3, 3))
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(e, g)


def _associate_small(iou_2x2):
    """Associate a 2x2 IoU matrix padded into the compiled (NUM_DETS, NUM_TRACKS) shape."""
    iou = np.zeros((1, NUM_DETS, NUM_TRACKS), np.float32)
    valid = np.zeros((1, NUM_DETS, NUM_TRACKS), bool)
    iou[0, :2, :2] = iou_2x2
    valid[0, :2, :2] = True
    iou[0, 2:, :] = iou[0, :, 2:] = 0.9  # padding slots look attractive but are invalid
    track_for_det, det_for_track, used_optimal = jax.device_get(
        associate_batch(jnp.asarray(iou), jnp.asarray(valid), 0.3)
    )
    assert np.all(track_for_det[0, 2:] == -1) and np.all(det_for_track[0, 2:] == -1)
    return track_for_det[0, :2].tolist(), det_for_track[0, :2].tolist(), bool(used_optimal[0])


def test_shortcut_is_kept_even_where_the_optimum_differs():
    # Rows are detections d1, d2; columns are tracks A, B. Only A-d1 exceeds 0.3, so the shortcut
    # applies and matches A-d1, although d2-A + d1-B would have a larger total IoU (0.53 > 0.5).
    track_for_det, _, used_optimal = _associate_small([[0.5, 0.28], [0.25, 0.0]])
    assert track_for_det == [0, -1] and not used_optimal


def test_optimal_matches_below_threshold_are_rejected():
    # Row d1 has two entries above 0.3, so the optimum is used: d1-B (0.45) + d2-A (0.25) = 0.7
    # beats d1-A (0.5); then d2-A is rejected for being below 0.3, leaving d2 and A unmatched.
    track_for_det, det_for_track, used_optimal = _associate_small([[0.5, 0.45], [0.25, 0.0]])
    assert used_optimal
    assert track_for_det == [1, -1] and det_for_track == [-1, 0]


def test_zero_overlap_means_no_match():
    track_for_det, det_for_track, _ = _associate_small([[0.0, 0.0], [0.0, 0.0]])
    assert track_for_det == [-1, -1] and det_for_track == [-1, -1]


def test_rank_of_true():
    mask = jnp.asarray([False, True, True, False, True])
    assert assignment.rank_of_true(mask).tolist() == [0, 0, 1, 2, 2]
