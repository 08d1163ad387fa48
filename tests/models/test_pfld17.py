"""The trained 17-point PFLD (abyssss52/PFLD_pytorch, width 0.5, ``plfd_backbone`` key): conversion and landmarks.

There is no golden fixture for this checkpoint (no torch here), so the conversion is proved by what can be checked
without one: every key consumed with the right shape; bn8 folded by hand; and on real faces its eye centres, nose
tip and mouth corners land near RetinaFace's five points, inside the face crop, in left/right order, where the same
weights with the architecture details changed (ReLU instead of ReLU6, bn8 left out) do not.
"""

import dataclasses
import io
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import require_shared

from jaxface.landmarks import FIVE_FROM_17, WFLW17, five_points
from jaxface.models.pfld import PFLDConfig
from jaxface.pose import pose_from_17
from jaxface.weights import expected_param_shapes
from weights_convert import pfld as convert_pfld
from weights_convert.common import ConversionError, StateDictReader, flatten_params
from weights_convert.torch_reader import load_checkpoint

CHECKPOINT = "pfld17_w050_trained_abyssss52.pth.tar"


@pytest.fixture(scope="module")
def checkpoint():
    return load_checkpoint(require_shared("weights", CHECKPOINT))


@pytest.fixture(scope="module")
def converted(checkpoint):
    params, config, meta = convert_pfld.convert(checkpoint, CHECKPOINT)
    return params, PFLDConfig.from_dict(config), meta


@pytest.fixture(scope="module")
def real_faces(weights_dir):
    """The frontal faces (score > 0.9) of one photo: (image, box, RetinaFace five points)."""
    from jaxface.detector import FaceDetector
    from jaxface.images import read_image

    image, _ = read_image(require_shared("data", "photos", "fr_obama_and_biden.jpg"))
    d = FaceDetector(weights_dir).detect([image])[0]
    out = [(image, d.boxes[k], d.landmarks[k]) for k in np.flatnonzero(d.scores > 0.9)]
    assert len(out) >= 3
    return out


def crops_of(faces, cfg):
    """(N, 112, 112, 3) uint8 crops as the landmark path cuts them (crop_matrix + bilinear warp, border 0)."""
    import cv2

    from jaxface.landmarks import crop_boxes, crop_matrix

    out = []
    for image, box, _ in faces:
        m = np.asarray(crop_matrix(crop_boxes(box, cfg.crop_scale), 112), np.float64)
        out.append(cv2.warpAffine(image, m, (112, 112), flags=cv2.INTER_LINEAR, borderValue=0))
    return np.stack(out)


def test_every_key_is_consumed_with_the_right_shape(checkpoint, converted):
    params, cfg, meta = converted
    assert (
        convert_pfld.matches(checkpoint)
        and convert_pfld.backbone_key(checkpoint) == "plfd_backbone"
    )
    assert convert_pfld.default_name(checkpoint) == "pfld17"
    assert cfg == PFLDConfig.abyssss52_17() and meta == {"num_landmarks": 17, "epoch": 89}
    assert (cfg.channels(64), cfg.channels(128)) == (32, 64)
    flat = flatten_params(params)
    want = expected_param_shapes("pfld", cfg)  # jax.eval_shape of the Flax model
    assert {k: v.shape for k, v in flat.items()} == want
    assert flat["conv2/kernel"].shape == (3, 3, 1, 32)  # depthwise
    assert flat["fc/kernel"].shape == (176, 34)
    assert flat["auxiliarynet/conv1/kernel"].shape == (3, 3, 32, 128)
    # every tensor of the file is used (BN statistics folded); only num_batches_tracked is left
    state = convert_pfld.flat_state(checkpoint)
    reader = StateDictReader(state, CHECKPOINT)
    convert_pfld.apply_table(convert_pfld.build_table(cfg, "plfd_backbone"), reader)
    assert reader.leftovers() == [] and reader.missing == []
    assert all(k in reader.used or k.endswith("num_batches_tracked") for k in state)


def test_bn8_is_folded_into_conv8(checkpoint, converted):
    params, _, _ = converted
    b = checkpoint["plfd_backbone"]
    w, bias = (np.asarray(b[f"conv8.{k}"], np.float64) for k in ("weight", "bias"))
    g, beta, mean, var = (
        np.asarray(b[f"bn8.{k}"], np.float64)
        for k in ("weight", "bias", "running_mean", "running_var")
    )
    scale = g / np.sqrt(var + 1e-5)
    np.testing.assert_allclose(params["conv8"]["bias"], (bias - mean) * scale + beta, rtol=1e-6)
    np.testing.assert_allclose(
        params["conv8"]["kernel"],
        (w * scale[:, None, None, None]).transpose(2, 3, 1, 0),
        rtol=1e-6,
        atol=1e-9,
    )


def test_doctored_17_point_checkpoints_name_every_problem(checkpoint):
    doctored = {
        "epoch": 1,
        "plfd_backbone": dict(checkpoint["plfd_backbone"]),
        "auxiliarynet": dict(checkpoint["auxiliarynet"]),
    }
    del doctored["plfd_backbone"]["bn8.running_var"]
    doctored["plfd_backbone"]["fc.weight"] = np.zeros((34, 170), np.float32)
    with pytest.raises(ConversionError) as info:
        convert_pfld.convert(doctored, "doctored17.pth.tar", verify_forward=False)
    message = str(info.value)
    for expected in (
        "plfd_backbone.bn8.running_var",
        "plfd_backbone.fc.weight (shape (34, 170), expected (34, 176))",
    ):
        assert expected in message, message
    both = {**doctored, "pfld_backbone": checkpoint["plfd_backbone"]}
    assert not convert_pfld.matches(both)
    with pytest.raises(ConversionError, match="not both"):
        convert_pfld.convert(both, "both.pth.tar", verify_forward=False)


def test_config_accepts_half_width_and_old_records():
    cfg = PFLDConfig(width_factor=0.5)
    assert (cfg.channels(64), cfg.channels(128), cfg.channels(16)) == (32, 64, 8)
    old = {"num_landmarks": 98, "input_size": 112, "crop_scale": 1.1, "pixel_divisor": 255.0}
    assert PFLDConfig.from_dict({**old, "width_factor": 1}) == PFLDConfig()
    assert PFLDConfig.from_dict(PFLDConfig.abyssss52_17().to_dict()) == PFLDConfig.abyssss52_17()
    with pytest.raises(ValueError, match="activation must be one of"):
        PFLDConfig(activation="gelu")
    with pytest.raises(ValueError, match="positive"):
        PFLDConfig(width_factor=0.0)


def test_all_command_converts_it_instead_of_skipping(tmp_path):
    from weights_convert.__main__ import convert_folder

    folder = tmp_path / "ckpts"
    folder.mkdir()
    (folder / CHECKPOINT).symlink_to(require_shared("weights", CHECKPOINT))
    log = io.StringIO()
    assert convert_folder(folder, tmp_path / "w", out=log) == 0, log.getvalue()
    assert f"converted {CHECKPOINT}" in log.getvalue() and "skipped" not in log.getvalue()
    assert (tmp_path / "w" / "pfld17" / "params.npz").is_file()


def _five_point_nme(params, cfg, faces) -> np.ndarray:
    """Per face: mean distance of the five mapped points to RetinaFace's, in inter-ocular distances (one batched
    call on the crops: one compile per config)."""
    from jaxface.landmarks import crop_boxes
    from jaxface.models.pfld import PFLD, preprocess

    out, _ = jax.jit(lambda p, x: PFLD(cfg).apply({"params": p}, preprocess(x, cfg)))(
        jax.device_put(params), jnp.asarray(crops_of(faces, cfg))
    )
    lm = np.asarray(out.landmarks, np.float64).reshape(len(faces), 17, 2)
    errors = []
    for (_, box, lm5), pts in zip(faces, lm):
        x0, y0, side = np.asarray(crop_boxes(box, cfg.crop_scale), np.float64)
        ours = np.array([x0, y0]) + side * pts[list(FIVE_FROM_17)]
        errors.append(np.linalg.norm(ours - lm5, axis=1).mean() / np.linalg.norm(lm5[1] - lm5[0]))
    return np.array(errors)


@pytest.mark.slow
def test_real_faces_land_on_retinaface_points(checkpoint, converted, real_faces):
    """Mean distance of the five mapped points to RetinaFace's below 0.15 inter-ocular distances on every frontal
    face; the same weights read as ReLU (polarisZhao) or without bn8 are far off: the converter's reading of the
    architecture is what makes them land."""
    params, cfg, _ = converted
    nme = _five_point_nme(params, cfg, real_faces)
    assert nme.max() < 0.15, nme
    relu = _five_point_nme(params, dataclasses.replace(cfg, activation="relu"), real_faces)
    assert relu.mean() > 2 * nme.mean() + 0.1, (relu, nme)
    conv8 = {k: np.asarray(checkpoint["plfd_backbone"][f"conv8.{k}"]) for k in ("weight", "bias")}
    no_bn8 = {
        **params,
        "conv8": {
            "kernel": conv8["weight"].transpose(2, 3, 1, 0).astype(np.float32),
            "bias": conv8["bias"].astype(np.float32),
        },
    }
    assert _five_point_nme(no_bn8, cfg, real_faces).mean() > 2 * nme.mean() + 0.1


@pytest.mark.slow
def test_landmark_detector_pfld17_in_frame_pixels(weights_dir, real_faces):
    """LandmarkDetector(name='pfld17'): 17 points per face inside its 1.1 x crop, left/right in order, the five
    alignment points the WFLW 96/97/54/76/82 ones, pose of these frontal faces within 25 degrees of yaw."""
    from jaxface.landmarks import LandmarkDetector, crop_boxes

    lmk = LandmarkDetector(
        weights_dir
    )  # the default: the trained model, not the random-weight 98-point one
    assert lmk.name == "pfld17" and lmk.meta["source_checkpoint"].startswith("pfld17_")
    assert lmk.config.num_landmarks == 17 and len(WFLW17) == 17
    for image, box, _ in real_faces:
        r = lmk.detect_image(image, box[None])
        pts = r.landmarks98[0]
        assert pts.shape == (17, 2) and r.valid[0]
        np.testing.assert_allclose(r.landmarks5[0], pts[list(FIVE_FROM_17)])
        np.testing.assert_allclose(np.asarray(five_points(pts, 17)), r.landmarks5[0])
        x0, y0, side = np.asarray(crop_boxes(box[None]))[0]
        assert np.all((pts >= [x0, y0]) & (pts <= [x0 + side, y0 + side]))
        eyes, mouth = r.landmarks5[0][[0, 1]], r.landmarks5[0][[3, 4]]
        assert eyes[0, 0] < eyes[1, 0] and mouth[0, 0] < mouth[1, 0]
        yaw = pose_from_17(pts)[1]
        assert math.isfinite(yaw) and abs(yaw) < 25, yaw
    with pytest.raises(ValueError, match="expected 98 or 17"):
        five_points(np.zeros((3, 2)), 3)
