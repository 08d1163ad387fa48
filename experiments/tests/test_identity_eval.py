"""experiments/identity_eval: the scoring rules on a hand-built slice (values computed by hand), the data split, and a
small real-data run of the documented command (native, a few frames per clip, no distractors)."""

import io
import math

import numpy as np
import pytest

from experiments.identity_eval import data, protocol, scoring
from experiments.identity_eval.scoring import Prediction as P
from jaxface._shared import shared_path
from weights_convert.__main__ import convert_folder


def require_shared(*parts: str):
    """A path inside ../shared (or $JAXFACE_SHARED), skipping the test when it is absent."""
    path = shared_path(*parts)
    if path is None:
        pytest.skip(f"{'/'.join(parts)} not found in the shared data folder (set JAXFACE_SHARED)")
    return path


@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory):
    """The two networks the evaluation runs (RetinaFace, foamliu's MobileFaceNet), converted from ../shared."""
    source = tmp_path_factory.mktemp("checkpoints")
    for name in ("retinaface_mnet025.pth", "mobilefacenet_foamliu_112x112.pt"):
        (source / name).symlink_to(require_shared("weights", name))
    target = tmp_path_factory.mktemp("weights")
    log = io.StringIO()
    assert convert_folder(source, target, out=log) == 0, log.getvalue()
    return target


def _hand_slice():
    """Two clips. Clip A (alice), label box (0, 0, 10, 10) on 4 frames; clip B (carol), (10, 10, 30, 30) on 2."""
    a_box = np.array([[0, 0, 10, 10]] * 4, np.float32)
    b_box = np.array([[10, 10, 30, 30]] * 2, np.float32)
    a_preds = [
        [P((1, 1, 9, 9), "alice")],  # TP
        [P((2, 2, 8, 8), "bob")],  # wrong name -> FP
        [],  # missed -> FN
        [
            P((0, 0, 10, 10), "unknown"),  # left unknown -> FN
            P((20, 20, 30, 30), "bob"),  # named, on no labelled face -> extra FP
            P((40, 40, 50, 50), "unknown"),
        ],  # unknown and unmatched -> costs nothing
    ]
    b_preds = [
        [
            P(
                (12, 12, 32, 32), "dave"
            ),  # centre (22, 22): inside, but farther from the label centre (20, 20)
            P((11, 11, 29, 29), "carol"),
        ],  # centre (20, 20): the match -> TP; the dave box becomes an extra FP
        [
            P((25, 25, 45, 45), "carol")
        ],  # centre (35, 35) outside -> missed, and the named box is an extra FP
    ]
    return [(a_box, "alice"), (b_box, "carol")], [a_preds, b_preds]


def test_scoring_hand_slice():
    labels, preds = _hand_slice()
    res = scoring.score_all(labels, preds)
    a, b = res["clips"]
    assert a.outcomes == ["tp", "wrong", "missed", "unknown"]
    assert b.outcomes == ["tp", "missed"]
    assert b.matched == [1, None]
    assert (a.counts.extra, b.counts.extra) == (1, 2)
    t = res["total"].to_json()
    # faces 6 = TP 2 + wrong 1 + missed 2 + unknown 1; FP = wrong 1 + extra 3 = 4; FN = 2 + 1 = 3
    assert (t["faces"], t["tp"], t["fp"], t["fn"]) == (6, 2, 4, 3)
    assert (t["fp_wrong"], t["fp_extra"], t["fn_missed"], t["fn_unknown"]) == (1, 3, 2, 1)
    assert math.isclose(t["precision"], 2 / 6)
    assert math.isclose(t["recall"], 2 / 5)
    assert math.isclose(t["f"], 4 / 11)  # 2 * (1/3) * (2/5) / (1/3 + 2/5)
    assert math.isclose(t["recognition_rate"], 2 / 6)
    lo = t["labelled_only"]  # without the 3 extra boxes: P = 2 / 3, R = 2 / 5, F = 1 / 2
    assert (
        math.isclose(lo["precision"], 2 / 3)
        and math.isclose(lo["recall"], 0.4)
        and math.isclose(lo["f"], 0.5)
    )
    # clip A alone: P = 1 / 3 (TP 1, FP 1 + 1), R = 1 / 3 (FN 2), F = 1 / 3
    ca = a.counts.to_json()
    assert (
        math.isclose(ca["precision"], 1 / 3)
        and math.isclose(ca["recall"], 1 / 3)
        and math.isclose(ca["f"], 1 / 3)
    )


def test_scoring_edges():
    box = (0, 0, 10, 10)
    assert scoring.centre_inside((5, 5, 15, 15), box)  # centre (10, 10) on the corner: counts
    assert not scoring.centre_inside((5, 5, 15.2, 15), box)
    # nothing reported at all: precision undefined, recall 0
    t = scoring.score_all([(np.array([box], np.float32), "x")], [[[]]])["total"].to_json()
    assert (
        t["precision"] is None
        and t["recall"] == 0.0
        and t["f"] is None
        and t["recognition_rate"] == 0.0
    )
    # only a wrong name: P = 0 / 1, R = 0 / 0 (no FN) undefined, F undefined; the rate is still 0 / 1
    t = scoring.score_all([(np.array([box], np.float32), "x")], [[[P(box, "y")]]])[
        "total"
    ].to_json()
    assert (t["precision"], t["recall"], t["f"], t["recognition_rate"]) == (0.0, None, None, 0.0)
    # a wrong name plus a missed face: P = 0, R = 0 -> F = 0
    two = np.array([box, box], np.float32)
    t = scoring.score_all([(two, "x")], [[[P(box, "y")], []]])["total"].to_json()
    assert (t["precision"], t["recall"], t["f"]) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        scoring.score_clip(np.zeros((2, 4)), "x", [[]])


def test_per_frame_predictions_and_breakdown():
    people = ["alice", "bob"]
    label = np.array([[0, 0, 10, 10]] * 5, np.float32)
    box_in, box_out = [1, 1, 9, 9], [30, 30, 40, 40]

    def rec(boxes, scores, sims):
        return protocol.FrameRecords(
            np.array(boxes, np.float32).reshape(-1, 4),
            np.array(scores, np.float32),
            np.array(sims, np.float32).reshape(-1, 2),
        )

    records = [
        [
            rec([box_in], [0.9], [[0.6, 0.1]]),  # recognisable on its own
            rec([box_in], [0.9], [[0.2, 0.1]]),  # too weak
            rec([box_in], [0.3], [[0.8, 0.1]]),  # only below min_face_score 0.5
            rec([], [], []),  # not detected
            rec(
                [box_in, box_out], [0.9, 0.99], [[0.5, 0.6], [0.1, 0.7]]
            ),  # detected; bob is closer
        ]
    ]
    preds = protocol.per_frame_predictions(records, people, threshold=0.35, min_face_score=0.5)[0]
    assert [[p.identity for p in f] for f in preds] == [
        ["alice"],
        ["unknown"],
        [],
        [],
        ["bob", "bob"],
    ]
    lowered = protocol.per_frame_predictions(records, people, threshold=0.35, min_face_score=0.2)[0]
    assert [p.identity for p in lowered[2]] == ["alice"]
    # a tracking run's outcomes on the same frames: unknown, unknown, missed, missed, missed
    bd = protocol.breakdown(
        [["unknown", "unknown", "missed", "missed", "missed"]],
        records,
        [label],
        ["alice"],
        people,
        threshold=0.35,
        min_face_score=0.5,
    )
    assert bd["total"] == {
        "tp": 0,
        "wrong": 0,
        "not_detected": 1,
        "low_score": 1,
        "no_track": 1,
        "box_off": 0,
        "unknown_recognisable": 1,
        "unknown_weak": 1,
    }
    assert bd["true_person_similarity"] == pytest.approx([0.6, 0.2, 0.5])
    # the same, with a reported row on frame 4 whose landmarks sit on the face though its box centre does not
    centres = [[[], [], [], [], [(5.0, 5.0)]]]
    bd = protocol.breakdown(
        [["unknown", "unknown", "missed", "missed", "missed"]],
        records,
        [label],
        ["alice"],
        people,
        threshold=0.35,
        min_face_score=0.5,
        landmark_centres=centres,
    )
    assert (bd["total"]["no_track"], bd["total"]["box_off"]) == (0, 1)


def test_labels_and_split(tmp_path):
    (tmp_path / "Jo" / "3").mkdir(parents=True)
    rows = []
    for i in range(20):
        (tmp_path / "Jo" / "3" / f"3.{i + 7}.jpg").write_bytes(b"")
        rows.append(f"Jo\\3\\3.{i + 7}.jpg,0,100,50,40,40,0.0,1")
    (tmp_path / "Jo" / "Jo3.labeled_faces.txt").write_text("\n".join(rows) + "\n")
    clips = data.load_clips(tmp_path)
    assert len(clips) == 1 and clips[0].name == "Jo/3" and clips[0].person == "Jo"
    assert clips[0].frames[0] == tmp_path / "Jo" / "3" / "3.7.jpg"
    np.testing.assert_allclose(clips[0].boxes[0], [80, 30, 120, 70])
    assert (
        clips[0].enrol_indices == [0, 1, 2] and clips[0].eval_start == 3
    )  # a tenth of 20 is 2: at least 3
    c = data.Clip("p", "0", [tmp_path] * 132, np.zeros((132, 4), np.float32))
    assert c.enrol_indices == [0, 6, 12] and c.eval_start == 13 and len(c.eval_boxes()) == 119
    c = data.Clip("p", "0", [tmp_path] * 76, np.zeros((76, 4), np.float32))
    assert c.enrol_indices == [0, 3, 6] and c.eval_start == 7


@pytest.mark.slow
def test_real_slice_documented_command(weights_dir, tmp_path, monkeypatch):
    """The command's own code path on 8 evaluated frames per clip at native resolution (gallery: the clips'
    enrolment frames only). At native resolution these faces are easy: every labelled face must come out right."""
    require_shared("data", "youtube_faces")
    from experiments.identity_eval import __main__ as cli
    from experiments.identity_eval.report import write_report

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    args = cli.argparse.Namespace(
        weights=weights_dir,
        scales="1",
        max_frames=8,
        quick=True,
        no_distractors=True,
        fresh_gallery=False,
        threshold=0.35,
        idnet=None,
    )
    results = cli.run(args, log=lambda *_: None)
    (native,) = results["scales"]
    for mode in ("per_frame", "tracking"):
        t = native[mode]["total"]
        assert t["faces"] == 32 and t["tp"] + t["fp_wrong"] + t["fn"] == 32
        lo = t["labelled_only"]
        assert lo["precision"] == 1.0 and lo["recall"] == 1.0, (mode, t)
    assert (
        sum(native["breakdown"]["total"].values()) == 32
        and native["breakdown"]["total"]["tp"] == 32
    )
    paths = write_report(results, tmp_path / "out", plots=False)
    text = (tmp_path / "out" / "summary.md").read_text()
    assert "native: tracking (recognize_every=5)" in text and paths[0].name == "results.json"
