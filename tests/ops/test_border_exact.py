"""Border-exact detection: a frame on a larger canvas gives the raw heads (in its valid region) and the detections of
the frame alone, whatever fills the rest of the canvas, and the upstream detections of the golden fixtures."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import RETINAFACE_FIXTURES, retinaface_fixture, retinaface_model_name

from jaxface.detector import DetectorConfig, FaceDetector, detect_faces, letterbox
from jaxface.models.retinaface import (
    RetinaFace,
    level_sizes,
    prior_boxes,
    valid_prior_mask,
)
from jaxface.ops.boxes import iou_matrix
from jaxface.ops.conv import ConvImpl, zero_outside

FIXTURES = RETINAFACE_FIXTURES
# a canvas larger than each fixture by odd margins (rows, cols); detections are also checked on the canvas that
# FaceDetector.detect picks (the next multiple of 128)
MARGIN = (37, 5)


_fixture = retinaface_fixture
_model_name = retinaface_model_name


@jax.jit
def _zero_outside(x, hw):
    return zero_outside(x, hw)


@partial(jax.jit, static_argnames=("config", "masked"))
def _network(params, x, valid_hw, *, config, masked=True):
    return RetinaFace(config).apply({"params": params}, x, valid_hw=valid_hw if masked else None)[0]


def _heads(det, x, valid_hw, masked=True):
    return jax.device_get(_network(det.params, x, valid_hw, config=det.model_config, masked=masked))


def _valid_region(heads, config, canvas_hw, image_hw, k):
    """The rows of a canvas head (P, k) that belong to the image's own feature maps, in the image's prior order."""
    out, start = [], 0
    for (fh, fw), (vh, vw) in zip(level_sizes(config, *canvas_hw), level_sizes(config, *image_hw)):
        n = fh * fw * config.num_anchors
        level = heads[start : start + n].reshape(fh, fw, config.num_anchors, k)
        out.append(level[:vh, :vw].reshape(-1, k))
        start += n
    return np.concatenate(out)


def _canvas(img, canvas_hw, fill, mean_bgr):
    if fill == "mean":
        canvas, _ = letterbox([img], canvas_hw, mean_bgr)
        return canvas
    rng = np.random.default_rng(7)
    canvas = rng.integers(0, 256, (1, *canvas_hw, 3), dtype=np.uint8)
    canvas[0, : img.shape[0], : img.shape[1]] = img
    return canvas


@pytest.mark.parametrize("name", FIXTURES)
def test_raw_heads_on_canvas_equal_the_frame_alone(detectors, name):
    d = _fixture(name)
    det = detectors[_model_name(name)]
    img = d["image_bgr"]
    h, w = img.shape[:2]
    canvas_hw = (h + MARGIN[0], w + MARGIN[1])
    mean = np.asarray(det.model_config.mean_bgr, np.float32)
    hw = np.array([[h, w]], np.int32)
    alone = _heads(det, img[None].astype(np.float32) - mean, hw)
    for fill in ("mean", "noise"):  # what letterbox pads with, and garbage
        canvas = _canvas(img, canvas_hw, fill, det.model_config.mean_bgr).astype(np.float32) - mean
        placed = _heads(det, canvas, hw)
        for key, k in (("loc", 4), ("conf", 2), ("landms", 10)):
            region = _valid_region(placed[key][0], det.model_config, canvas_hw, (h, w), k)
            assert region.shape == alone[key][0].shape == d[key].shape
            err = np.abs(region - alone[key][0]).max()
            scale = max(1.0, float(np.abs(d[key]).max()))
            assert err <= 1e-5 * scale, f"{fill} {key}: canvas vs alone {err:.3g}"
            # and the frame alone is the upstream network (raw-head parity, test_retinaface's tolerance)
            assert np.abs(alone[key][0] - d[key]).max() < 2e-4


def test_without_masking_the_canvas_changes_border_heads(detectors):
    """The check above can fail: unmasked, the padding reaches the border cells (so the masking is what helps)."""
    d = _fixture("group_odd_357x533")
    det = detectors["retinaface"]
    img = d["image_bgr"]
    h, w = img.shape[:2]
    canvas_hw = (h + 27, w + 107)  # 384 x 640, the canvas FaceDetector picks
    mean = np.asarray(det.model_config.mean_bgr, np.float32)
    canvas = letterbox([img], canvas_hw, det.model_config.mean_bgr)[0].astype(np.float32) - mean
    unmasked = _heads(det, canvas, np.array([[h, w]], np.int32), masked=False)
    region = _valid_region(unmasked["conf"][0], det.model_config, canvas_hw, (h, w), 2)
    assert np.abs(region - d["conf"]).max() > 1e-3


def _match(ref_boxes, ref_scores, ref_lmk, boxes, scores, lmk, score_tol, lmk_tol):
    assert len(boxes) == len(ref_boxes), f"{len(boxes)} detections, expected {len(ref_boxes)}"
    if len(ref_boxes) == 0:
        return
    iou = np.asarray(iou_matrix(jnp.asarray(ref_boxes), jnp.asarray(boxes)))
    match = iou.argmax(axis=1)
    assert len(set(match.tolist())) == len(ref_boxes)
    assert iou.max(axis=1).min() >= 0.9999
    np.testing.assert_allclose(scores[match], ref_scores, atol=score_tol)
    np.testing.assert_allclose(lmk[match].reshape(len(match), -1), ref_lmk, atol=lmk_tol)


# the raw-head test covers every fixture; detections on four of them keep the file's run time down
@pytest.mark.parametrize(
    "name",
    ["crowd_1024x624", "group_odd_357x533", "noise_240x320", "zipckpt_hamilton_f100_640x360"],
)
def test_detections_on_canvas_equal_alone_and_upstream(detectors, name):
    d = _fixture(name)
    det = detectors[_model_name(name)]
    img = d["image_bgr"]
    h, w = img.shape[:2]
    alone = jax.device_get(det.detect_arrays(img[None], np.array([[h, w]], np.int32)))
    canvas_hw = (-(-h // 128) * 128, -(-w // 128) * 128)  # the canvas FaceDetector.detect uses
    if canvas_hw == (h, w):
        canvas_hw = (h + MARGIN[0], w + MARGIN[1])
    for fill in ("mean", "noise"):
        canvas = _canvas(img, canvas_hw, fill, det.model_config.mean_bgr)
        out = jax.device_get(det.detect_arrays(canvas, np.array([[h, w]], np.int32)))
        v, va = out.valid[0], alone.valid[0]
        _match(
            alone.boxes[0][va],
            alone.scores[0][va],
            alone.landmarks[0][va].reshape(-1, 10),
            out.boxes[0][v],
            out.scores[0][v],
            out.landmarks[0][v],
            score_tol=1e-6,
            lmk_tol=1e-3,
        )
        ref = d["dets"]
        _match(
            ref[:, :4],
            ref[:, 4],
            d["dets_landms"],
            out.boxes[0][v],
            out.scores[0][v],
            out.landmarks[0][v],
            score_tol=1e-4,
            lmk_tol=2e-3,
        )


def test_face_detector_pads_photos_without_changing_border_faces(detectors):
    """``FaceDetector.detect`` pads a photo to a multiple of 128; the odd-sized group photo's faces touch its right
    and bottom edges, and still score what upstream scores on the photo alone."""
    d = _fixture("group_odd_357x533")
    det = detectors["retinaface"]
    assert det.canvas_for([d["image_bgr"].shape[:2]]) == (384, 640)
    got = det.detect([d["image_bgr"]])[0]
    ref = d["dets"]
    _match(
        ref[:, :4], ref[:, 4], d["dets_landms"], got.boxes, got.scores, got.landmarks, 1e-4, 2e-3
    )


def test_mixed_sizes_in_one_batch_equal_each_alone(weights_dir):
    det = FaceDetector(weights_dir, config=DetectorConfig(min_score=0.3), batch_size=4)
    names = ("group_odd_357x533", "hamilton_f100_640x360", "noise_240x320", "obama_biden_1000x714")
    frames = [_fixture(n)["image_bgr"] for n in names]
    batched = det.detect(frames)
    for frame, b in zip(frames, batched):
        h, w = frame.shape[:2]
        alone = jax.device_get(det.detect_arrays(frame[None], np.array([[h, w]], np.int32)))
        va = alone.valid[0]
        _match(
            alone.boxes[0][va],
            alone.scores[0][va],
            alone.landmarks[0][va].reshape(-1, 10),
            b.boxes,
            b.scores,
            b.landmarks,
            1e-6,
            1e-3,
        )


@pytest.mark.parametrize("hw", [(1, 1), (7, 9), (33, 64), (357, 533), (360, 640)])
def test_valid_priors_are_the_priors_of_the_frame_alone(hw):
    from jaxface.models.retinaface import RetinaFaceConfig

    config = RetinaFaceConfig()
    canvas_hw = (384, 640)
    mask = np.asarray(valid_prior_mask(config, canvas_hw, jnp.asarray([hw], jnp.int32)))[0]
    canvas_priors = prior_boxes(config, *canvas_hw)
    alone = prior_boxes(config, *hw)
    assert mask.sum() == len(alone)
    # the same anchors in pixels: centres and sizes scaled by each one's own canvas
    scale_c = np.array([canvas_hw[1], canvas_hw[0]] * 2, np.float64)
    scale_a = np.array([hw[1], hw[0]] * 2, np.float64)
    np.testing.assert_allclose(canvas_priors[mask] * scale_c, alone * scale_a, atol=1e-3)


def test_zero_outside_keeps_exactly_the_valid_region():
    x = jnp.ones((2, 5, 6, 3))
    y = np.asarray(_zero_outside(x, jnp.asarray([[5, 6], [2, 4]], jnp.int32)))
    assert y[0].all()
    assert y[1, :2, :4].all() and not y[1, 2:].any() and not y[1, :, 4:].any()


def test_legacy_convolutions_give_the_same_detections(detectors):
    """The pre-speed-work formulation (kept for the benchmark) computes the same network."""
    d = _fixture("hamilton_f100_640x360")
    det = detectors["retinaface"]
    img = d["image_bgr"][None]
    hw = np.array([img.shape[1:3]], np.int32)
    args = (det.params, jnp.asarray(img), jnp.asarray(hw), jnp.float32(0.02), jnp.float32(0.4))
    kw = dict(model_config=det.model_config, pre_nms_topk=2048, max_faces=750)
    new = jax.device_get(detect_faces(*args, **kw))
    old = jax.device_get(detect_faces(*args, **kw, impl=ConvImpl.legacy()))
    assert new.valid.sum() == old.valid.sum() == len(d["dets"])
    np.testing.assert_allclose(new.boxes[new.valid], old.boxes[old.valid], atol=1e-3)
    np.testing.assert_allclose(new.scores[new.valid], old.scores[old.valid], atol=1e-5)


def test_letterbox_places_each_frame_top_left_and_fills_only_the_rest_with_the_mean():
    rng = np.random.default_rng(0)
    frames = [
        rng.integers(0, 256, (36, 64, 3), dtype=np.uint8),
        rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
        np.zeros((1, 1, 3), np.uint8),
        rng.integers(0, 256, (40, 72, 3), dtype=np.uint8),  # the canvas's own size
    ]
    mean = (104.2, 116.7, 123.4)
    canvas, sizes = letterbox(frames, (40, 72), mean)
    expected = np.empty((4, 40, 72, 3), np.uint8)
    expected[:] = np.array([104, 117, 123], np.uint8)
    for i, f in enumerate(frames):
        expected[i, : f.shape[0], : f.shape[1]] = f
    np.testing.assert_array_equal(canvas, expected)
    assert sizes.tolist() == [[36, 64], [24, 32], [1, 1], [40, 72]]
