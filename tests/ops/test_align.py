"""Five-point similarity transform and OpenCV-compatible warp: analytic cases, parity with align.npz and cv2."""

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import require_shared

from jaxface.ops.align import (
    ARCFACE_TEMPLATE_112x96,
    ARCFACE_TEMPLATE_112x112,
    align_faces,
    estimate_alignment,
    invert_affine,
    landmarks98_to_5,
    similarity_transform,
    template_for,
    transform_points,
    warp_affine,
)


def _similarity(scale, angle, tx, ty):
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    return np.array([[c, -s, tx], [s, c, ty]], np.float32)


@pytest.fixture(scope="module")
def align_fixture():
    return np.load(require_shared("fixtures", "align.npz"))


@pytest.fixture(scope="module")
def crowd_frame(align_fixture):
    names = set(align_fixture["source_image"].tolist())
    assert names == {"crowd_1024x624"}, names
    return np.load(require_shared("fixtures", "retinaface_crowd_1024x624.npz"))["image_bgr"]


_similarity_transform = jax.jit(similarity_transform)
_estimate_alignment = jax.jit(estimate_alignment)
_warp_112x112 = jax.jit(lambda img, m: warp_affine(img, m, (112, 112)))
_warp_112x96 = jax.jit(lambda img, m: warp_affine(img, m, (112, 96)))


def test_recovers_an_exact_similarity():
    rng = np.random.default_rng(0)
    for _ in range(10):
        m = _similarity(
            rng.uniform(0.2, 3.0), rng.uniform(-np.pi, np.pi), *rng.uniform(-200, 200, 2)
        )
        src = rng.uniform(0, 500, (5, 2)).astype(np.float32)
        dst = src @ m[:, :2].T + m[:, 2]
        est, ok = _similarity_transform(src, dst)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(est)[:, :2], m[:, :2], atol=1e-4)
        np.testing.assert_allclose(np.asarray(est)[:, 2], m[:, 2], atol=5e-2)


def test_weights_ignore_a_point():
    src = np.array([[10, 10], [50, 12], [30, 30], [15, 50], [45, 52]], np.float32)
    m = _similarity(1.5, 0.3, 5, -7)
    dst = src @ m[:, :2].T + m[:, 2]
    dst[2] += 40.0  # a wild nose point, weighted out
    est, _ = _similarity_transform(src, dst, weights=np.array([1, 1, 0, 1, 1], np.float32))
    np.testing.assert_allclose(np.asarray(est), m, atol=1e-3)


def test_degenerate_points_are_flagged():
    _, ok = _similarity_transform(np.full((5, 2), 7.0, np.float32), ARCFACE_TEMPLATE_112x112)
    assert not bool(ok)
    _, ok = _similarity_transform(np.full((5, 2), np.nan, np.float32), ARCFACE_TEMPLATE_112x112)
    assert not bool(ok)


def test_invert_affine_matches_opencv():
    m = _similarity(1.7, 0.4, 300.0, -20.0)
    np.testing.assert_allclose(
        np.asarray(jax.jit(invert_affine)(jnp.asarray(m))),
        cv2.invertAffineTransform(m),
        rtol=1e-5,
        atol=1e-4,
    )


def test_templates(align_fixture):
    np.testing.assert_allclose(
        ARCFACE_TEMPLATE_112x112, align_fixture["template_112x112"], atol=1e-5
    )
    np.testing.assert_allclose(ARCFACE_TEMPLATE_112x96, align_fixture["template_112x96"], atol=1e-5)
    assert template_for((112, 96)) is ARCFACE_TEMPLATE_112x96
    with pytest.raises(ValueError, match=r"\(112, 112\) or \(112, 96\)"):
        template_for((128, 128))


@pytest.mark.parametrize("size", ["112x112", "112x96"])
def test_matrices_match_the_fixture(align_fixture, size):
    template = align_fixture[f"template_{size}"]
    est, ok = _estimate_alignment(jnp.asarray(align_fixture["landmarks5"]), template)
    want = align_fixture[f"matrix_{size}"]
    assert bool(np.all(ok))
    np.testing.assert_allclose(np.asarray(est)[..., :2], want[..., :2], atol=2e-5)
    # translations are up to ~1250 px: float32 resolution there is ~1e-4
    np.testing.assert_allclose(np.asarray(est)[..., 2], want[..., 2], atol=1e-3)


@pytest.mark.parametrize("size", ["112x112", "112x96"])
def test_crops_match_opencv(align_fixture, crowd_frame, size):
    """Our batched alignment, from the landmarks, vs the fixture's cv2.warpAffine crops: mean |diff| < 1 grey level
    per crop (it is ~0.001 in practice: OpenCV 5 computes the coordinates in floating point too)."""
    hw = (112, 112) if size == "112x112" else (112, 96)
    lm = align_fixture["landmarks5"][None]  # (1, 12, 5, 2)
    crops, matrices, valid = jax.jit(lambda f, l, v: align_faces(f, l, v, crop_hw=hw))(
        jnp.asarray(crowd_frame[None]), jnp.asarray(lm), jnp.ones(lm.shape[:2], bool)
    )
    assert bool(np.all(valid))
    want = align_fixture[f"crops_{size}_bgr"].astype(np.float32)
    diff = np.abs(np.asarray(crops[0]) - want)
    per_crop = diff.reshape(len(want), -1).mean(axis=1)
    assert per_crop.max() < 1.0, per_crop
    assert per_crop.mean() < 0.05, per_crop
    # and against OpenCV run here, on the fixture's own matrices
    for i in range(0, len(want), 5):
        cv = cv2.warpAffine(
            crowd_frame,
            align_fixture[f"matrix_{size}"][i],
            (hw[1], hw[0]),
            flags=cv2.INTER_LINEAR,
            borderValue=0,
        )
        warp = _warp_112x112 if size == "112x112" else _warp_112x96
        ours = np.asarray(
            warp(
                jnp.asarray(crowd_frame),
                jnp.asarray(align_fixture[f"matrix_{size}"][i], jnp.float32),
            )
        )
        assert np.abs(ours - cv).mean() < 0.05


def test_warp_matches_opencv_across_the_border():
    """Random similarities that put much of the crop outside the frame: border value 0 as in OpenCV."""
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (90, 130, 3), dtype=np.uint8)
    warp = _warp_112x112
    for _ in range(6):
        m = _similarity(rng.uniform(0.5, 2.0), rng.uniform(-1, 1), *rng.uniform(-80, 60, 2))
        ours = np.asarray(warp(jnp.asarray(image), jnp.asarray(m)))
        cv = cv2.warpAffine(image, m, (112, 112), flags=cv2.INTER_LINEAR, borderValue=0)
        assert np.abs(ours - cv).mean() < 0.1
        assert np.abs(ours - cv).max() <= 1.0


def test_batched_alignment_masks_and_does_not_retrace(align_fixture, crowd_frame):
    """Two cameras x 8 slots, garbage (NaN) in the invalid slots, different valid counts, one compile."""
    lm = align_fixture["landmarks5"]

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(frames, landmarks, valid):
        return align_faces(frames, landmarks, valid)

    frames = jnp.asarray(np.stack([crowd_frame, crowd_frame[:, ::-1]]))
    for count in (3, 8, 0):
        landmarks = np.full((2, 8, 5, 2), np.nan, np.float32)
        valid = np.zeros((2, 8), bool)
        landmarks[0, :count] = lm[:count]
        valid[0, :count] = True
        landmarks[1, :2] = lm[:2] * np.array([-1, 1]) + np.array(
            [1023, 0]
        )  # mirrored frame, mirrored points
        valid[1, :2] = True
        crops, matrices, ok = step(frames, jnp.asarray(landmarks), jnp.asarray(valid))
        crops = np.asarray(crops)
        assert crops.shape == (2, 8, 112, 112, 3)
        np.testing.assert_array_equal(np.asarray(ok), valid)
        assert np.all(np.isfinite(crops))
        assert np.all(crops[~valid] == 0)
        if count:
            np.testing.assert_allclose(
                crops[0, :count], align_fixture["crops_112x112_bgr"][:count], atol=1.0
            )


def test_transform_points_puts_landmarks_on_the_template(align_fixture):
    m, _ = _estimate_alignment(jnp.asarray(align_fixture["landmarks5"]), ARCFACE_TEMPLATE_112x112)
    mapped = jax.jit(jax.vmap(transform_points))(m, jnp.asarray(align_fixture["landmarks5"]))
    # a least-squares fit: points land near (not on) the template
    assert float(jnp.abs(mapped - ARCFACE_TEMPLATE_112x112).max()) < 8.0


def test_landmarks98_to_5():
    lm = np.zeros((2, 98, 2), np.float32)
    lm[:, 60:68] = [10.0, 20.0]
    lm[:, 60] = [6.0, 20.0]
    lm[:, 61] = [14.0, 20.0]
    lm[:, 68:76] = [50.0, 21.0]
    lm[:, 54] = [30.0, 40.0]
    lm[:, 76] = [15.0, 60.0]
    lm[:, 82] = [45.0, 61.0]
    five = np.asarray(jax.jit(landmarks98_to_5)(jnp.asarray(lm)))
    np.testing.assert_allclose(
        five[0], [[10, 20], [50, 21], [30, 40], [15, 60], [45, 61]], atol=1e-6
    )
    with pytest.raises(ValueError, match="98, 2"):
        landmarks98_to_5(jnp.zeros((68, 2)))
