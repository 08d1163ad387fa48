"""The compact Kalman filter against hand-computed values and the full 7x7 matrix formulas."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tracking import kalman

# The model of docs/SORT_BEHAVIOUR.md written out as full matrices (float64).
F = np.eye(7)
F[0, 4] = F[1, 5] = F[2, 6] = 1.0
H = np.eye(4, 7)
R = np.diag([1.0, 1.0, 10.0, 10.0])
Q = np.diag([1.0, 1.0, 1.0, 1.0, 0.01, 0.01, 1e-4])
P0 = np.diag([10.0, 10.0, 10.0, 10.0, 1e4, 1e4, 1e4])


# Jitted once per dtype and shape (eager dispatch compiles every primitive separately).
predict, update, initiate = (
    jax.jit(kalman.predict),
    jax.jit(kalman.update),
    jax.jit(kalman.initiate),
)
expand, to_xyxy = jax.jit(kalman.covariance_7x7), jax.jit(kalman.state_to_xyxy)


def full_predict(x, P):
    x = x.copy()
    if x[6] + x[2] <= 0:
        x[6] = 0.0
    return F @ x, F @ P @ F.T + Q


def full_update(x, P, z):
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (z - H @ x)
    A = np.eye(7) - K @ H
    return x, A @ P @ A.T + K @ R @ K.T


def test_measurement_round_trip_and_box_from_state():
    boxes = jnp.asarray([[10.0, 20.0, 50.0, 100.0], [0.0, 0.0, 3.0, 1.0]])
    z = kalman.xyxy_to_measurement(boxes)
    np.testing.assert_allclose(z[0], [30.0, 60.0, 3200.0, 0.5], rtol=1e-6)
    mean, _ = initiate(z)
    np.testing.assert_allclose(to_xyxy(mean), boxes, atol=1e-5)


def test_negative_area_times_aspect_gives_nan_box():
    mean = jnp.asarray([[5.0, 5.0, -4.0, 1.0, 0.0, 0.0, 0.0]])
    assert bool(jnp.all(jnp.isnan(to_xyxy(mean))))


def test_hand_computed_first_predict_and_update():
    # One track born from z = (100, 50, 400, 1): the first prediction adds the velocity variance to
    # the position variance, P_pp = 10 + 1e4 + 1, P_pv = 1e4, P_vv = 1e4 + q_v.
    mean, cov = initiate(jnp.asarray([100.0, 50.0, 400.0, 1.0]))
    mean, cov = predict(mean, cov)
    np.testing.assert_allclose(mean, [100.0, 50.0, 400.0, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(cov[0], [10011.0, 1e4, 1e4 + 0.01], rtol=1e-7)
    np.testing.assert_allclose(cov[2], [10011.0, 1e4, 1e4 + 1e-4], rtol=1e-7)
    np.testing.assert_allclose(cov[3], [11.0, 0.0, 0.0], rtol=1e-7)
    # Update with u measured 2 px right: gain (10011, 1e4) / (10011 + 1).
    mean, cov = update(mean, cov, jnp.asarray([102.0, 50.0, 400.0, 1.0]))
    innovation_variance = 10012.0
    np.testing.assert_allclose(mean[0], 100.0 + 2.0 * 10011.0 / innovation_variance, rtol=1e-7)
    np.testing.assert_allclose(mean[4], 2.0 * 1e4 / innovation_variance, rtol=1e-6)
    # Joseph form for a scalar measurement reduces to P_pp' = R P_pp / S.
    np.testing.assert_allclose(cov[0, 0], 10011.0 / innovation_variance, rtol=1e-5)


def test_area_velocity_guard():
    mean = jnp.asarray([10.0, 10.0, 5.0, 1.0, 1.0, 1.0, -6.0])
    cov = jnp.zeros((4, 3))
    predicted, _ = predict(mean, cov)
    assert float(predicted[2]) == 5.0 and float(predicted[6]) == 0.0


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_random_sequences_match_full_matrix_filter(dtype):
    rng = np.random.default_rng(0)
    # float32: area values reach 5e4 (spacing 4e-3), which bounds the absolute error of s and ds.
    rtol, atol = {"float32": (2e-5, 5e-3), "float64": (1e-10, 1e-9)}[dtype]
    with jax.enable_x64(dtype == "float64"):
        for _ in range(5):
            z0 = np.array(
                [
                    rng.uniform(0, 1000),
                    rng.uniform(0, 500),
                    rng.uniform(500, 5e4),
                    rng.uniform(0.3, 0.8),
                ]
            )
            x, P = np.concatenate([z0, np.zeros(3)]), P0.copy()
            mean, cov = initiate(jnp.asarray(z0, dtype))
            for _ in range(20):
                x, P = full_predict(x, P)
                mean, cov = predict(mean, cov)
                if rng.uniform() < 0.7:
                    z = x[:4] + rng.normal(0, [3, 3, 300, 0.02])
                    x, P = full_update(x, P, z)
                    mean, cov = update(mean, cov, jnp.asarray(z, dtype))
                np.testing.assert_allclose(np.asarray(mean, np.float64), x, rtol=rtol, atol=atol)
                full = np.asarray(expand(cov), np.float64)
                np.testing.assert_allclose(full, P, rtol=rtol * 10, atol=atol)
            assert mean.dtype == jnp.dtype(dtype)


def test_broadcasts_over_leading_axes():
    z = jnp.tile(jnp.asarray([10.0, 10.0, 100.0, 1.0]), (3, 5, 1))
    mean, cov = initiate(z)
    mean, cov = predict(mean, cov)
    mean, cov = update(mean, cov, z)
    assert mean.shape == (3, 5, 7) and cov.shape == (3, 5, 4, 3)
    assert expand(cov).shape == (3, 5, 7, 7)
