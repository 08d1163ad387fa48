"""experiments/eval_grouping.py --multi: the choice rule, the thumbnail contrast x sharpness factor and the HDBSCAN
stand-in on hand cases (no weights, no shared data)."""

import cv2
import numpy as np
import pytest

from experiments import eval_grouping as eg


def _row(name, merges, face_f, track_f=0.9):
    part = {
        "merges_of_two_people": merges,
        "face_level": {"bcubed_f": face_f},
        "track_level": {"bcubed_f": track_f},
    }
    return {"variant": name, "half0": part}


def _today(merges, track_f, face_f):
    return {
        "merges_of_two_people": merges,
        "track_level": {"bcubed_f": track_f},
        "face_level": {"bcubed_f": face_f},
    }


def test_choose_prefers_fewest_merges_then_no_regression_on_todays_cases_then_face_f():
    rows = [
        _row("before", 1, 0.90),
        _row("merges less", 0, 0.80),
        _row("merges less, better F, regresses today", 0, 0.85),
        _row("failed", 0, 0.99) | {"error": "TypeError: x"},
    ]
    todays = {
        "before": _today(0, 0.966, 0.996),
        "merges less": _today(0, 0.966, 0.996),
        "merges less, better F, regresses today": _today(0, 0.9, 0.996),
    }
    assert eg.choose(rows, "half0", todays)["variant"] == "merges less"
    # without today's cases the better face F wins among the variants with fewest merges; a failed one never does
    assert eg.choose(rows, "half0")["variant"] == "merges less, better F, regresses today"
    # more merges on today's cases lose before anything else there
    todays["merges less"] = _today(1, 1.0, 1.0)
    assert eg.choose(rows, "half0", todays)["variant"] == "merges less, better F, regresses today"


def _jpeg(img):
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def test_thumbnail_contrast_and_sharpness_see_low_contrast_and_blur():
    rng = np.random.default_rng(0)
    sharp = np.clip(rng.normal(128, 50, (112, 112)), 0, 255).astype(np.uint8)
    flat = (sharp.astype(np.float32) * 0.2 + 100).astype(np.uint8)  # a fifth of the contrast
    blurred = cv2.GaussianBlur(sharp, (9, 9), 3.0)
    c_sharp, s_sharp = eg.thumbnail_contrast_sharpness(_jpeg(sharp))
    c_flat, s_flat = eg.thumbnail_contrast_sharpness(_jpeg(flat))
    c_blur, s_blur = eg.thumbnail_contrast_sharpness(_jpeg(blurred))
    assert c_flat < 0.3 * c_sharp
    assert s_flat == pytest.approx(s_sharp, rel=0.3)  # sharpness is relative to the contrast
    assert s_blur < 0.3 * s_sharp
    assert eg.thumbnail_contrast_sharpness(b"not a jpeg") is None
    # the factor: the best thumbnail's, 1 without thumbnails, contrast only with sharpness 0
    assert eg.image_quality_factor([], 40, 0.15) == 1.0
    assert eg.image_quality_factor([(20.0, 0.3), (40.0, 0.075)], 40, 0.15) == 0.5
    assert eg.image_quality_factor([(20.0, 0.01)], 40, 0) == 0.5
    assert eg.image_quality_factor([(80.0, 0.3)], 40, 0.15) == 1.0


def test_hdbscan_stand_in_groups_dense_tracks_and_leaves_noise_alone():
    pytest.importorskip("sklearn", reason="scikit-learn is an optional extra of this experiment")
    rng = np.random.default_rng(1)
    centres = np.eye(16)[:2]
    t = np.concatenate(
        [c + 0.05 * rng.standard_normal((6, 16)) for c in centres] + [np.eye(16)[5:6]]
    )
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    labels, how = eg.hdbscan_cluster({"min_cluster_size": 2, "min_samples": 1})(
        None, [], 0.44, similarity=t @ t.T
    )
    assert how == {} and sorted(set(labels.tolist())) == list(range(len(set(labels.tolist()))))
    assert len(set(labels[:6])) == 1 and len(set(labels[6:12])) == 1 and labels[0] != labels[6]
    assert labels[12] not in labels[:12]  # the noise track: a group of its own
    assert "scikit-learn" in eg._hdbscan_note()
