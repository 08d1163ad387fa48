"""PFLD: golden parity for the zip and legacy checkpoints, conversion errors, and the landmark pipeline."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import require_shared

from jaxface.landmarks import (
    LandmarkDetector,
    crop_boxes,
    crop_matrix,
    detect_landmarks,
    frontal_quality,
)
from jaxface.models.pfld import PFLD, PFLDConfig, preprocess
from jaxface.ops.align import warp_affine
from weights_convert import pfld as convert_pfld
from weights_convert.common import ConversionError
from weights_convert.torch_reader import load_checkpoint

CHECKPOINTS = ("pfld_random_init.pth.tar", "pfld_random_init_legacy.pth.tar")


@pytest.fixture(scope="module")
def fixture():
    return np.load(require_shared("fixtures", "pfld_random_init.npz"))


@pytest.fixture(scope="module")
def forward():
    model = PFLD(PFLDConfig())
    return jax.jit(lambda p, x: model.apply({"params": p}, x))


@pytest.fixture(scope="module")
def converted():
    out = {}

    def get(name):
        if name not in out:
            obj = load_checkpoint(require_shared("weights", name))
            params, config, meta = convert_pfld.convert(obj, name, verify_forward=False)
            out[name] = (
                obj,
                jax.tree_util.tree_map(jnp.asarray, params),
                PFLDConfig.from_dict(config),
                meta,
            )
        return out[name]

    return get


@pytest.mark.parametrize("name", CHECKPOINTS)
def test_golden_parity(converted, forward, fixture, name):
    """features (the AuxiliaryNet input), 196 landmark values and 3 angles within 1e-4 of the upstream model, from
    the fixture's model input and from the BGR crops through our preprocessing."""
    obj, params, cfg, meta = converted(name)
    assert convert_pfld.matches(obj) and convert_pfld.default_name(obj) == "pfld"
    assert meta["num_landmarks"] == 98 and cfg == PFLDConfig()
    x_fixture = jnp.asarray(fixture["input_nchw"].transpose(0, 2, 3, 1))
    x_ours = preprocess(jnp.asarray(fixture["crops_bgr"]), cfg)
    np.testing.assert_allclose(np.asarray(x_ours), np.asarray(x_fixture), atol=1e-6)
    out, inter = forward(params, jnp.concatenate([x_fixture, x_ours]))
    n = len(fixture["landmarks"])
    for part in (slice(0, n), slice(n, 2 * n)):
        np.testing.assert_allclose(
            np.asarray(inter["features"][part]).transpose(0, 3, 1, 2),
            fixture["features"],
            atol=1e-4,
            rtol=1e-4,
        )
        np.testing.assert_allclose(np.asarray(out.landmarks[part]), fixture["landmarks"], atol=1e-4)
        np.testing.assert_allclose(np.asarray(out.angles[part]), fixture["angles"], atol=1e-4)


def test_zip_and_legacy_checkpoints_convert_identically(converted):
    _, a, _, _ = converted(CHECKPOINTS[0])
    _, b, _, _ = converted(CHECKPOINTS[1])
    jax.tree_util.tree_map(
        lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b
    )


def test_doctored_checkpoint_lists_every_mismatch(converted):
    obj, _, _, _ = converted(CHECKPOINTS[0])
    doctored = {
        "epoch": 3,
        "pfld_backbone": dict(obj["pfld_backbone"]),
        "auxiliarynet": dict(obj["auxiliarynet"]),
    }
    del doctored["pfld_backbone"]["block5_3.conv.4.running_mean"]
    del doctored["auxiliarynet"]["fc2.bias"]
    doctored["auxiliarynet"]["fc3.weight"] = np.zeros((3, 3), np.float32)
    doctored["pfld_backbone"]["fc.weight"] = np.zeros((196, 170), np.float32)
    with pytest.raises(ConversionError) as info:
        convert_pfld.convert(doctored, "doctored.pth.tar", verify_forward=False)
    message = str(info.value)
    for expected in (
        "pfld_backbone.block5_3.conv.4.running_mean",
        "auxiliarynet.fc2.bias",
        "unused checkpoint key: auxiliarynet.fc3.weight",
        "pfld_backbone.fc.weight (shape (196, 170), expected (196, 176))",
        "4 problem(s)",
    ):
        assert expected in message, message


def test_wrong_architecture_is_refused():
    mfn = load_checkpoint(require_shared("weights", "mobilefacenet_foamliu_112x112.pt"))
    assert not convert_pfld.matches(mfn)
    with pytest.raises(ConversionError, match="not a PFLD-pytorch checkpoint"):
        convert_pfld.convert(mfn, "mfn.pt", verify_forward=False)


def test_crop_matrix_matches_cv2_resize():
    """The crop warp reproduces cv2.resize(INTER_LINEAR) of the square crop (half-pixel centres)."""
    rng = np.random.default_rng(0)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (300, 400, 3), dtype=np.uint8), (7, 7), 2)
    for x0, y0, side in ((40, 30, 224), (100, 50, 150), (10, 60, 90)):
        want = cv2.resize(
            frame[y0 : y0 + side, x0 : x0 + side], (112, 112), interpolation=cv2.INTER_LINEAR
        )
        m = crop_matrix(jnp.array([x0, y0, side], jnp.float32), 112)
        got = np.asarray(jax.jit(lambda f, m: warp_affine(f, m, (112, 112)))(jnp.asarray(frame), m))
        assert np.abs(got - want).mean() < 0.6, (x0, y0, side)


def test_crop_boxes_square_around_centre():
    crops = np.asarray(crop_boxes(jnp.array([[10.0, 20.0, 110.0, 70.0]]), 1.1))
    np.testing.assert_allclose(crops, [[5.0, -10.0, 110.0]], atol=1e-4)


def test_frontal_quality():
    q = np.asarray(
        frontal_quality(
            jnp.array([[0.0, 0.0, 30.0], [0.0, 25.0, 0.0], [20.0, 0.0, 0.0], [-40.0, 60.0, 0.0]])
        )
    )
    np.testing.assert_allclose(q[:3], [1.0, np.exp(-0.5), np.exp(-0.5)], rtol=1e-6)
    assert q[3] < 0.01


def test_landmarks_pipeline_maps_back_to_the_frame(converted, forward, fixture, tmp_path):
    """Paste the fixture's crops into a frame at known squares: the pipeline crops them back, so its frame
    landmarks equal the golden crop landmarks scaled and shifted, and the angles the golden angles."""
    from jaxface.weights import save_model

    obj, params, cfg, _ = converted(CHECKPOINTS[0])
    save_model(
        tmp_path, "pfld", "pfld", jax.tree_util.tree_map(np.asarray, params), cfg.to_dict(), {}
    )
    detector = LandmarkDetector(tmp_path, "pfld")
    crops = fixture["crops_bgr"][:3]
    frame = np.zeros((240, 400, 3), np.uint8)
    # a box whose 1.1x square is exactly a 112 px square at (x0, y0): side 112 / 1.1 centred there
    origins = [(10, 20), (140, 5), (270, 100)]
    boxes = []
    for (x0, y0), crop in zip(origins, crops):
        frame[y0 : y0 + 112, x0 : x0 + 112] = crop
        half = 0.5 * 112 / 1.1
        boxes.append([x0 + 56 - half, y0 + 56 - half, x0 + 56 + half, y0 + 56 + half])
    result = detector.detect_image(frame, np.array(boxes, np.float32))
    assert result.landmarks98.shape == (3, 98, 2) and result.landmarks5.shape == (3, 5, 2)
    assert bool(np.all(result.valid))
    golden = fixture["landmarks"][:3].reshape(3, 98, 2)
    expected = np.array(origins, np.float32)[:, None, :] + 112.0 * golden
    np.testing.assert_allclose(result.landmarks98, expected, atol=0.05)
    np.testing.assert_allclose(result.angles, fixture["angles"][:3], atol=1e-3)
    np.testing.assert_allclose(
        result.quality, np.asarray(frontal_quality(jnp.asarray(result.angles))), rtol=1e-5
    )
    # the five alignment points are the eye-contour centres, nose tip and mouth corners of the 98
    np.testing.assert_allclose(result.landmarks5[:, 2], result.landmarks98[:, 54], atol=1e-5)
    np.testing.assert_allclose(
        result.landmarks5[:, 0], result.landmarks98[:, 60:68].mean(axis=1), atol=1e-4
    )


def test_invalid_slots_are_zero(converted):
    _, params, cfg, _ = converted(CHECKPOINTS[0])
    frames = jnp.zeros((2, 64, 64, 3), jnp.uint8)
    boxes = jnp.asarray(np.tile(np.array([5.0, 5.0, 50.0, 50.0], np.float32), (2, 2, 1)))
    boxes = boxes.at[1, 1].set(jnp.nan)
    valid = jnp.array([[True, False], [True, True]])
    out = jax.jit(lambda p, f, b, v: detect_landmarks(p, f, b, v, config=cfg))(
        params, frames, boxes, valid
    )
    np.testing.assert_array_equal(np.asarray(out.valid), [[True, False], [True, False]])
    assert np.all(np.asarray(out.landmarks98)[~np.asarray(out.valid)] == 0)
    assert np.all(np.isfinite(np.asarray(out.landmarks98)))
