"""SORT's constant-velocity Kalman filter on boxes, as pure elementwise JAX functions.

Model (docs/SORT_BEHAVIOUR.md, "State and filter"; Bewley et al., ICIP 2016):

* state ``mean`` (..., 7) = ``[u, v, s, r, du, dv, ds]``: box centre, area ``s = w * h``, aspect ``r
  = w / h`` and the velocities of ``u, v, s`` (``r`` is constant); measurement ``z = [u, v, s, r]``;
* ``F`` = identity plus ones at (0, 4), (1, 5), (2, 6); ``H = [I4 | 0]``;
* ``R = diag(1, 1, 10, 10)``, ``Q = diag(1, 1, 1, 1, 0.01, 0.01, 1e-4)``,
  initial ``P = diag(10, 10, 10, 10, 1e4, 1e4, 1e4)``; update in Joseph form.

Because ``F``, ``H``, ``Q``, ``R`` and the initial ``P`` never couple different axes, the 7x7
covariance is block diagonal for ever: three 2x2 (position, velocity) blocks for ``u``, ``v``, ``s``
and a scalar for ``r``. The filter is therefore exactly four independent filters with a scalar
measurement each, and the covariance is stored compactly as ``cov`` (..., 4, 3): for axis ``a`` in
``(u, v, s, r)`` the entries ``(P_pos_pos, P_pos_vel, P_vel_vel)``. The ``r`` axis is the same
2-state filter with a velocity whose variance, process noise and coupling are zero, so its extra
entries stay exactly zero (adding zeros is exact in floating point). This is the same arithmetic as
the 7x7 matrix products minus the products with structural zeros; :func:`covariance_7x7` expands it
for inspection. Every function broadcasts over leading axes (tracks, streams) and is elementwise, so
XLA fuses it into a few loops.
"""

import jax.numpy as jnp

# Per-axis noise constants for axes (u, v, s, r) (docs/SORT_BEHAVIOUR.md).
MEASUREMENT_NOISE = (1.0, 1.0, 10.0, 10.0)  # diagonal of R
PROCESS_NOISE_POSITION = (1.0, 1.0, 1.0, 1.0)  # Q[0:4, 0:4] diagonal
PROCESS_NOISE_VELOCITY = (0.01, 0.01, 1e-4, 0.0)  # Q[4:7, 4:7] diagonal; r has no velocity
INITIAL_VARIANCE_POSITION = (10.0, 10.0, 10.0, 10.0)  # P0[0:4, 0:4] diagonal
INITIAL_VARIANCE_VELOCITY = (1e4, 1e4, 1e4, 0.0)  # P0[4:7, 4:7] diagonal; r has no velocity


def _velocity4(mean: jnp.ndarray) -> jnp.ndarray:
    """(..., 7) -> (..., 4) velocities of (u, v, s, r), the last one identically zero."""
    return jnp.concatenate([mean[..., 4:7], jnp.zeros_like(mean[..., :1])], axis=-1)


def _pack(position: jnp.ndarray, velocity4: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) positions and (..., 4) velocities -> (..., 7) state."""
    return jnp.concatenate([position, velocity4[..., :3]], axis=-1)


def xyxy_to_measurement(boxes_xyxy: jnp.ndarray) -> jnp.ndarray:
    """Boxes (..., 4) ``x1, y1, x2, y2`` -> measurements (..., 4) ``u, v, s, r``."""
    width = boxes_xyxy[..., 2] - boxes_xyxy[..., 0]
    height = boxes_xyxy[..., 3] - boxes_xyxy[..., 1]
    return jnp.stack(
        [
            boxes_xyxy[..., 0] + width / 2.0,
            boxes_xyxy[..., 1] + height / 2.0,
            width * height,
            width / height,
        ],
        axis=-1,
    )


def state_to_xyxy(mean: jnp.ndarray) -> jnp.ndarray:
    """States (..., 7) -> boxes (..., 4) ``x1, y1, x2, y2`` with ``w = sqrt(s * r)``, ``h = s / w``.

    A state with ``s * r < 0`` gives NaN corners, which the tracker uses to drop the track.
    """
    width = jnp.sqrt(mean[..., 2] * mean[..., 3])
    height = mean[..., 2] / width
    return jnp.stack(
        [
            mean[..., 0] - width / 2.0,
            mean[..., 1] - height / 2.0,
            mean[..., 0] + width / 2.0,
            mean[..., 1] + height / 2.0,
        ],
        axis=-1,
    )


def _constant(values: tuple[float, ...], like: jnp.ndarray) -> jnp.ndarray:
    return jnp.asarray(values, dtype=like.dtype)


def initiate(measurement: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """New tracks from measurements (..., 4) ``u, v, s, r``.

    Returns:
        ``mean`` (..., 7) with zero velocities and ``cov`` (..., 4, 3) = the initial ``P``.
    """
    zeros = jnp.zeros_like(measurement)
    mean = _pack(measurement, zeros)
    cov = jnp.stack(
        [
            zeros + _constant(INITIAL_VARIANCE_POSITION, measurement),
            zeros,
            zeros + _constant(INITIAL_VARIANCE_VELOCITY, measurement),
        ],
        axis=-1,
    )
    return mean, cov


def predict(mean: jnp.ndarray, cov: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """One constant-velocity step: ``x = F x``, ``P = F P F^T + Q``.

    If the predicted area would not be positive (``ds + s <= 0``) the area velocity is zeroed first,
    as the reference does.

    Args:
        mean: (..., 7) states.
        cov: (..., 4, 3) compact covariances.

    Returns:
        The predicted ``(mean, cov)``, same shapes.
    """
    area_velocity = jnp.where(mean[..., 6] + mean[..., 2] <= 0, 0.0, mean[..., 6])
    mean = mean.at[..., 6].set(area_velocity)
    position = mean[..., :4]
    velocity = _velocity4(mean)
    p_pp, p_pv, p_vv = cov[..., 0], cov[..., 1], cov[..., 2]
    # (F P F^T) for one axis with F = [[1, 1], [0, 1]]: the row sums of the 2x2 block, then Q.
    new_pp = (p_pp + p_pv) + (p_pv + p_vv) + _constant(PROCESS_NOISE_POSITION, mean)
    new_pv = p_pv + p_vv
    new_vv = p_vv + _constant(PROCESS_NOISE_VELOCITY, mean)
    return _pack(position + velocity, velocity), jnp.stack([new_pp, new_pv, new_vv], axis=-1)


def update(
    mean: jnp.ndarray, cov: jnp.ndarray, measurement: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Kalman update with measurements (..., 4) ``u, v, s, r``, covariance in Joseph form.

    Per axis, with the innovation variance ``S = P_pp + R`` and gain ``K = (P_pp, P_pv) / S``:
    ``x += K y`` and ``P = (I - K H) P (I - K H)^T + K R K^T``.

    Args:
        mean: (..., 7) states.
        cov: (..., 4, 3) compact covariances.
        measurement: (..., 4).

    Returns:
        The updated ``(mean, cov)``, same shapes.
    """
    noise = _constant(MEASUREMENT_NOISE, mean)
    p_pp, p_pv, p_vv = cov[..., 0], cov[..., 1], cov[..., 2]
    innovation = measurement - mean[..., :4]
    innovation_variance = p_pp + noise
    gain_position = p_pp / innovation_variance
    gain_velocity = p_pv / innovation_variance
    position = mean[..., :4] + gain_position * innovation
    velocity = _velocity4(mean) + gain_velocity * innovation
    # Joseph form with A = I - K H = [[1 - Kp, 0], [-Kv, 1]]: P' = A P A^T + R K K^T.
    keep = 1.0 - gain_position
    cross = p_pv - gain_velocity * p_pp  # row 1 of A P, column 0
    new_pp = keep * keep * p_pp + noise * gain_position * gain_position
    new_pv = keep * cross + noise * gain_position * gain_velocity
    new_vv = (gain_velocity * p_pp - p_pv) * gain_velocity + (p_vv - gain_velocity * p_pv)
    new_vv = new_vv + noise * gain_velocity * gain_velocity
    return _pack(position, velocity), jnp.stack([new_pp, new_pv, new_vv], axis=-1)


def covariance_7x7(cov: jnp.ndarray) -> jnp.ndarray:
    """Compact covariances (..., 4, 3) -> the full (..., 7, 7) matrices in the state order."""
    full = jnp.zeros(cov.shape[:-2] + (7, 7), dtype=cov.dtype)
    for axis in range(4):
        full = full.at[..., axis, axis].set(cov[..., axis, 0])
        if axis < 3:
            velocity_axis = axis + 4
            full = full.at[..., axis, velocity_axis].set(cov[..., axis, 1])
            full = full.at[..., velocity_axis, axis].set(cov[..., axis, 1])
            full = full.at[..., velocity_axis, velocity_axis].set(cov[..., axis, 2])
    return full
