"""RetinaFace: conversion, raw-head and post-processed parity with the upstream fixtures, batching, recompiles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import RETINAFACE_FIXTURES, require_shared, retinaface_fixture, retinaface_model_name

from jaxface.detector import DetectorConfig, FaceDetector, detect_faces, letterbox
from jaxface.models.retinaface import RetinaFace, RetinaFaceConfig, prior_boxes, upsample_nearest_to
from jaxface.ops.boxes import iou_matrix
from jaxface.ops.conv import depthwise_conv2d
from weights_convert.common import ConversionError
from weights_convert.retinaface import convert_state_dict
from weights_convert.torch_reader import extract_state_dict, load_checkpoint

FIXTURES = RETINAFACE_FIXTURES
# Raw-head tolerance. Each float32 run is only good to about 7e-5 on the landmark head, whose values reach 12:
# measured against our float64 forward of the same weights, hamilton landms: the upstream's float32 6.5e-5, ours
# 6.8e-5 (an AVX2 EPYC; on the AVX-512 Xeon of earlier rounds ours was closer to the upstream's). Two runs that are
# each that accurate can differ by the sum where their roundings point apart (1.19e-4 measured on the EPYC), so we
# allow 1.5e-4 absolute plus 1e-5 relative, and 2e-4 at most anywhere.
ATOL, RTOL = 1.5e-4, 1e-5


_fixture = retinaface_fixture
_model_name = retinaface_model_name


@pytest.mark.parametrize("name", FIXTURES)
def test_raw_heads_match_upstream(detectors, name):
    d = _fixture(name)
    det = detectors[_model_name(name)]
    assert str(d["checkpoint"]).endswith("mobilenet0.25_Final.pth")
    img = d["image_bgr"].astype(np.float32) - np.asarray(det.model_config.mean_bgr, np.float32)
    heads, _ = jax.jit(lambda p, x: RetinaFace(det.model_config).apply({"params": p}, x))(
        det.params, img[None]
    )
    np.testing.assert_array_equal(prior_boxes(det.model_config, *img.shape[:2]), d["priors"])
    for key in ("loc", "conf", "landms"):
        ours = np.asarray(heads[key][0])
        assert ours.shape == d[key].shape
        err = np.abs(ours - d[key])
        assert (err <= ATOL + RTOL * np.abs(d[key])).all(), f"{key}: max abs error {err.max():.3g}"
        assert err.max() < 2e-4


@pytest.mark.parametrize("name", FIXTURES)
def test_postprocessed_detections_match_upstream(detectors, name):
    d = _fixture(name)
    img = d["image_bgr"]
    out = jax.device_get(
        detectors[_model_name(name)].detect_arrays(img[None], np.array([img.shape[:2]], np.int32))
    )
    valid = out.valid[0]
    boxes, scores, lmk = out.boxes[0][valid], out.scores[0][valid], out.landmarks[0][valid]
    ref = d["dets"]
    assert len(boxes) == len(ref), "different number of detections"
    assert int(out.num_candidates[0]) <= 2048
    if len(ref) == 0:
        return
    iou = np.asarray(iou_matrix(jnp.asarray(ref[:, :4]), jnp.asarray(boxes)))
    match = iou.argmax(axis=1)
    assert len(set(match.tolist())) == len(ref)  # one-to-one, so none extra either
    assert iou.max(axis=1).min() >= 0.99
    np.testing.assert_allclose(scores[match], ref[:, 4], atol=1e-4)
    np.testing.assert_allclose(lmk[match].reshape(-1, 10), d["dets_landms"], atol=2e-3)
    assert (np.diff(scores) <= 0).all()


def test_conversion_lists_every_mismatch():
    state = dict(
        extract_state_dict(load_checkpoint(require_shared("weights", "retinaface_mnet025.pth")))
    )
    del state["fpn.merge1.0.weight"]
    del state["ssh2.conv3X3.1.running_var"]
    state["extra.layer.weight"] = np.zeros(3, np.float32)
    state["BboxHead.1.conv1x1.bias"] = np.zeros(7, np.float32)
    with pytest.raises(ConversionError) as info:
        convert_state_dict(state, "doctored.pth", RetinaFaceConfig())
    message = str(info.value)
    for needle in (
        "doctored.pth",
        "fpn.merge1.0.weight",
        "ssh2.conv3X3.1.running_var",
        "extra.layer.weight",
        "BboxHead.1.conv1x1.bias (shape (7,), expected (4,))".replace("(4,)", "(8,)"),
    ):
        assert needle in message, needle


def test_wrong_architecture_is_refused():
    state = extract_state_dict(
        load_checkpoint(require_shared("weights", "mobilefacenet_foamliu_112x112.pt"))
    )
    with pytest.raises(
        ConversionError, match="missing or wrong in checkpoint: body.stage1.0.0.weight"
    ):
        convert_state_dict(state, "mobilefacenet.pt", RetinaFaceConfig())


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("shape", [(2, 9, 12, 8), (1, 7, 5, 3)])
def test_shift_depthwise_matches_grouped_convolution(stride, shape):
    x = jax.random.normal(jax.random.PRNGKey(0), shape)
    k = jax.random.normal(jax.random.PRNGKey(1), (3, 3, 1, shape[-1]))
    a = depthwise_conv2d(x, k, stride=stride, impl="shift")
    b = depthwise_conv2d(x, k, stride=stride, impl="grouped")
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_nearest_upsampling_follows_torch_floor_rule():
    x = jnp.arange(12.0).reshape(1, 12, 1, 1)
    up = np.asarray(upsample_nearest_to(x, (23, 1)))[0, :, 0, 0]
    expected = np.floor(np.arange(23) * np.float32(12 / 23)).astype(int)
    np.testing.assert_array_equal(up, expected)


def _four_cameras():
    crowd = _fixture("crowd_1024x624")["image_bgr"]
    return [
        _fixture("noise_240x320")["image_bgr"],  # 0 faces
        _fixture("hamilton_f100_640x360")["image_bgr"],  # 1 face
        crowd,  # about 30 faces
        crowd[:360, :640],  # a crowd crop
    ]


def test_one_compile_for_0_1_and_30_faces(weights_dir):
    det = FaceDetector(
        weights_dir, config=DetectorConfig(min_score=0.2, max_faces=64), batch_size=4
    )
    frames = _four_cameras()
    canvas, sizes = letterbox(frames, (640, 1024), det.model_config.mean_bgr)
    before = detect_faces._cache_size()
    counts = []
    for order in ([0, 1, 2, 3], [1, 0, 3, 2], [2, 2, 0, 1]):
        out = jax.device_get(det.detect_arrays(canvas[order], sizes[order]))
        counts.append(out.valid.sum(axis=1).tolist())
    assert detect_faces._cache_size() - before <= 1
    flat = [c for row in counts for c in row]
    assert 0 in flat and 1 in flat and max(flat) >= 30, counts


def test_mixed_size_batch_equals_each_image_alone(weights_dir):
    det = FaceDetector(weights_dir, config=DetectorConfig(min_score=0.5), batch_size=4)
    alone = FaceDetector(weights_dir, config=DetectorConfig(min_score=0.5), batch_size=1)
    frames = [
        _fixture(n)["image_bgr"]
        for n in ("group_odd_357x533", "hamilton_f100_640x360", "noise_240x320")
    ]
    batched = det.detect(frames)
    for frame, b in zip(frames, batched):
        single = alone.detect([frame])[0]
        assert len(b) == len(single)
        if len(b):
            iou = np.asarray(iou_matrix(jnp.asarray(single.boxes), jnp.asarray(b.boxes)))
            # faces touching the right/bottom edge see the padding in deeper layers: measured IoU >= 0.93
            assert iou.max(axis=1).min() > 0.9
            np.testing.assert_allclose(b.scores[iou.argmax(axis=1)], single.scores, atol=5e-2)
