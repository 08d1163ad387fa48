"""experiments/train_idnet.py: the readers of the shared MOT17-13 files it builds the training data from."""

import numpy as np
import pytest

from experiments import train_idnet
from jaxface._shared import shared_path


def test_mot17_data_reader():
    seq = shared_path("data", "mot17", "MOT17-13")
    if seq is None:
        pytest.skip("data/mot17/MOT17-13 not found in the shared data folder (set JAXFACE_SHARED)")
    gt = train_idnet.read_mot17_gt(seq / "gt.txt")
    assert len(gt["frame"]) == 11642 and len(np.unique(gt["identity"])) == 110
    assert gt["frame"].min() == 0 and gt["frame"].max() <= 749
    # boxes may reach past the frame (people entering or leaving), but each one overlaps the 960x540 video
    assert np.all(gt["box_xyxy"][:, 0] < 960) and np.all(gt["box_xyxy"][:, 1] < 540)
    assert np.all(gt["box_xyxy"][:, 2] > 0) and np.all(gt["box_xyxy"][:, 3] > 0)
    frames = train_idnet.read_mot17_video(seq / "video_960x540.h265", max_frames=3)
    assert frames.shape == (3, 540, 960, 3) and frames.dtype == np.uint8
    train_ids, test_ids = train_idnet.split_identities(gt["identity"])
    assert len(train_ids) + len(test_ids) == 110 and not set(train_ids) & set(test_ids)
