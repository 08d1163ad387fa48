"""Head pose from landmarks (jaxface.pose): synthetic projections of the 3-D model at known angles, mirror symmetry,
roll invariance, bad input. Needs no shared files."""

import math

import numpy as np
import pytest

from jaxface import pose as P

# the camera the solver assumes (principal point at the points' centroid, focal FOCAL_FACTOR x their RMS spread)
# is exactly a pinhole camera at FOCAL_FACTOR x the model's RMS spread, when the model is centred on its x-y centroid
POSES = [
    (0, 0, 0),
    (10, 30, 5),
    (-15, -45, -20),
    (20, 60, 0),
    (-20, 10, 40),
    (5, -20, -60),
    (25, 0, 0),
    (0, 0, 170),
]


def centred(model):
    return model - np.array([*model[:, :2].mean(axis=0), 0.0])


def matched_projection(model, angles, focal=500.0, centre=(320.0, 240.0)):
    m = centred(model)
    spread = float(np.sqrt(np.mean(np.sum(m[:, :2] ** 2, axis=1))))
    return P.project(m, angles, P.FOCAL_FACTOR * spread, focal, centre)


def angle_error(got, want):
    d = (np.asarray(got) - np.asarray(want) + 180.0) % 360.0 - 180.0
    return np.abs(d)


@pytest.mark.parametrize("angles", POSES)
def test_synthetic_projections_recover_their_angles(angles):
    """17 points within 0.5 degrees; the five points (10 equations for 6 unknowns) within 3 degrees."""
    pts17 = matched_projection(P.MODEL17_MM, angles)
    assert angle_error(P.pose_from_17(pts17), angles).max() < 0.5
    pts5 = matched_projection(P.MODEL5_MM, angles)
    assert angle_error(P.pose_from_5(pts5), angles).max() < 3.0


def test_far_camera_still_reads_yaw():
    """A nearly orthographic camera (1000 x farther than the solver assumes): yaw within 3 degrees up to 45."""
    for angles in [(0, 0, 0), (10, 30, 5), (-15, -45, -20), (0, 20, 30)]:
        pts = P.project(P.MODEL17_MM, angles, 1e6, 1e6, (0, 0))
        got = P.pose_from_17(pts)
        assert abs(got[1] - angles[1]) < 3.0, (angles, got)


def test_sign_conventions():
    """Yaw > 0: the nose tip moves to the image's left of the eyes' midpoint; pitch > 0: down; roll > 0 clockwise
    (y down), i.e. the right eye lower than the left."""
    nose, left_eye, right_eye = 14, 15, 16
    pts = matched_projection(P.MODEL17_MM, (0, 30, 0))
    assert pts[nose, 0] < (pts[left_eye, 0] + pts[right_eye, 0]) / 2
    assert P.pose_from_17(pts)[1] > 25
    pts = matched_projection(P.MODEL17_MM, (0, 0, 20))
    assert pts[right_eye, 1] > pts[left_eye, 1]
    assert P.pose_from_17(pts)[2] > 15


@pytest.mark.parametrize("angles", POSES[:6])
def test_mirror_symmetry(angles):
    """Mirroring the image (x -> -x) and exchanging the left/right labels negates yaw and roll, keeps pitch."""
    for model, perm, solve in (
        (P.MODEL17_MM, P.MIRROR17, P.pose_from_17),
        (P.MODEL5_MM, P.MIRROR5, P.pose_from_5),
    ):
        pts = matched_projection(model, angles) + np.random.default_rng(1).normal(
            0, 0.5, (len(model), 2)
        )
        mirrored = pts[list(perm)] * np.array([-1.0, 1.0])
        a, b = solve(pts), solve(mirrored)
        np.testing.assert_allclose(b, a * np.array([1.0, -1.0, -1.0]), atol=0.05)


def test_model_is_mirror_symmetric():
    for model, perm in ((P.MODEL17_MM, P.MIRROR17), (P.MODEL5_MM, P.MIRROR5)):
        np.testing.assert_array_equal(model[list(perm)] * np.array([-1, 1, 1]), model)


@pytest.mark.parametrize("theta", [-70.0, -15.0, 10.0, 45.0, 120.0])
def test_roll_invariance(theta):
    """An in-plane rotation of the points about their centroid changes roll by that angle and nothing else."""
    rng = np.random.default_rng(2)
    for model, solve in ((P.MODEL17_MM, P.pose_from_17), (P.MODEL5_MM, P.pose_from_5)):
        pts = matched_projection(model, (8, 25, -5)) + rng.normal(0, 0.5, (len(model), 2))
        c = pts.mean(axis=0)
        t = math.radians(theta)
        rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        turned = (
            (pts - c) @ rot.T + c + np.array([13.0, -7.0])
        )  # and moved: the position does not matter
        a, b = solve(pts), solve(turned)
        assert angle_error(b[:2], a[:2]).max() < 0.05
        assert angle_error(b[2], a[2] + theta) < 0.05


def test_scale_and_position_invariance():
    pts = matched_projection(P.MODEL17_MM, (5, -30, 10))
    a = P.pose_from_17(pts)
    b = P.pose_from_17(pts * 3.7 + np.array([1000.0, -50.0]))
    np.testing.assert_allclose(a, b, atol=0.05)


def test_euler_round_trip():
    for angles in POSES[:7]:
        np.testing.assert_allclose(
            P.euler_from_rotation(P.rotation_from_euler(*angles)), angles, atol=1e-9
        )


def test_batches_and_bad_input():
    good = matched_projection(P.MODEL17_MM, (0, 20, 0))
    batch = np.stack([good, np.full((17, 2), np.nan), np.zeros((17, 2)), good])
    out = P.pose_from_17(batch.reshape(2, 2, 17, 2))
    assert out.shape == (2, 2, 3)
    flat = out.reshape(4, 3)
    assert np.isnan(flat[1]).all() and np.isnan(flat[2]).all()  # non-finite, coincident
    np.testing.assert_allclose(flat[0], flat[3])
    q = P.pose_quality(flat)
    assert q[1] == 0 and q[2] == 0 and 0 < q[0] <= 1
    assert P.pose_from_17(np.zeros((0, 17, 2))).shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 17, 2\), got \(5, 2\)"):
        P.pose_from_17(np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 5, 2\)"):
        P.pose_from_5(good)


def test_pose_quality():
    q = P.pose_quality(np.array([[0, 0, 0], [0, 25, 0], [20, 0, 90], [0, 90, 0], [0, -25, 0]]))
    np.testing.assert_allclose(q[:3], [1.0, math.exp(-0.5), math.exp(-0.5)])
    assert q[3] < 0.01 and q[4] == q[1]
