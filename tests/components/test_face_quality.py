"""Face quality from head pose: the frontalness curve, the NumPy pose solver, the batch pass's yaw gate on name
votes and the quality recomputed from an older store's points (docs/batch.md, "Face quality from head pose")."""

import json
import math

import numpy as np
import pytest

from jaxface import batch
from jaxface.batch import decide_name, finalize, load_evidence
from jaxface.gallery import Gallery
from jaxface.pose import (
    FRONTAL_UP_TO_DEG,
    MODEL5_MM,
    PROFILE_FROM_DEG,
    VOTE_MAX_YAW_DEG,
    angle_weight,
    pose_from_5,
    pose_from_5_batch,
    pose_frontalness,
    project,
)
from jaxface.quality import face_quality, frontalness, pose_frontalness5
from jaxface.trackstore import (
    SCHEMA_VERSION,
    STORE_FILE,
    create_store,
    open_store,
)

IDENTITY = {
    "recognizer": "mobilefacenet",
    "variant": "foamliu-112x112-128d",
    "embedding_size": 8,
    "weights_sha256": "b" * 64,
}


def _face(pitch=0.0, yaw=0.0, roll=0.0, centre=(320.0, 240.0), focal=3000.0):
    """RetinaFace-order five points of the generic face at this pose, about 10 face heights away."""
    return project(MODEL5_MM, (pitch, yaw, roll), distance_mm=1200.0, focal_px=focal, centre=centre)


def _unit(k):
    v = np.zeros(8, np.float32)
    v[k] = 1.0
    return v


# ---- the curve ---------------------------------------------------------------------------------------------------
def test_angle_weight_is_one_when_near_frontal_zero_from_profile_and_smooth_between():
    assert angle_weight([0, 10, -FRONTAL_UP_TO_DEG]).tolist() == [1.0, 1.0, 1.0]
    assert angle_weight([PROFILE_FROM_DEG, -80, 90]).tolist() == [0.0, 0.0, 0.0]
    mid = (FRONTAL_UP_TO_DEG + PROFILE_FROM_DEG) / 2
    assert angle_weight(mid) == pytest.approx(0.5)
    assert angle_weight(-mid) == pytest.approx(0.5)
    grid = np.linspace(0, 90, 181)
    assert np.all(np.diff(angle_weight(grid)) <= 1e-12)  # never rises as the face turns away
    assert angle_weight(np.nan) == 0.0
    # yaw and pitch both count, roll does not (the alignment undoes it)
    angles = np.array([[0, 60, 0], [60, 0, 0], [0, 0, 80], [np.nan, 0, 0]], float)
    w60 = float(angle_weight(60))
    assert pose_frontalness(angles) == pytest.approx([w60, w60, 1.0, 0.0])


def test_pose_frontalness_keeps_three_quarter_faces_the_offset_measure_calls_profiles():
    three_quarter = _face(yaw=45)
    assert pose_frontalness5(three_quarter) > 0.7
    assert frontalness(three_quarter) < 0.5  # the nose-offset measure (the one before)
    assert pose_frontalness5(_face()) == pytest.approx(1.0)
    assert pose_frontalness5(_face(yaw=-85)) < 0.1
    q = face_quality([0.99, 0.99], [80, 80], np.stack([_face(), _face(yaw=45)]))
    assert q[0] == pytest.approx(0.99) and q[1] > 0.7 * 0.99
    q_off = face_quality([0.99], [80], _face(yaw=45)[None], method="offset")
    assert q_off[0] == pytest.approx(0.99 * float(frontalness(_face(yaw=45))))
    with pytest.raises(ValueError, match="frontalness method must be one of"):
        face_quality([0.9], [80], _face()[None], method="gaussian")


# ---- the NumPy solver --------------------------------------------------------------------------------------------
def test_numpy_pose_agrees_with_solvepnp_and_recovers_synthetic_angles():
    rng = np.random.default_rng(3)
    angles = np.column_stack(
        [rng.uniform(-30, 30, 60), rng.uniform(-70, 70, 60), rng.uniform(-60, 60, 60)]
    )
    pts = np.stack(
        [
            _face(*a, centre=rng.uniform(50, 600, 2), focal=float(rng.uniform(500, 5000)))
            for a in angles
        ]
    )
    pts += rng.normal(0, 0.3, pts.shape) * (pts.std() / 30)  # a little landmark noise
    ours, cv = pose_from_5_batch(pts), pose_from_5(pts)
    assert np.abs(ours - cv).max() < 0.1  # degrees: the same minimum of the same reprojection error
    clean = np.stack([_face(*a) for a in angles])
    assert np.abs(pose_from_5_batch(clean)[:, 1] - angles[:, 1]).max() < 3.0
    # shapes: one face, a (2, 3) grid of faces, none
    assert pose_from_5_batch(clean[0]).shape == (3,)
    assert pose_from_5_batch(clean[:6].reshape(2, 3, 5, 2)).shape == (2, 3, 3)
    assert pose_from_5_batch(np.zeros((0, 5, 2))).shape == (0, 3)


def test_numpy_pose_is_nan_for_unusable_points_and_refuses_bad_shapes():
    good = _face(yaw=20)
    bad = np.stack([good, np.full((5, 2), np.nan), np.full((5, 2), 7.0)])
    bad[0, 0, 0] = good[0, 0]
    out = pose_from_5_batch(bad)
    assert np.all(np.isfinite(out[0])) and np.isnan(out[1:]).all()
    assert pose_frontalness5(bad).tolist()[1:] == [0.0, 0.0]
    with pytest.raises(ValueError, match=r"points must be \(\.\.\., 5, 2\), got \(4, 2\)"):
        pose_from_5_batch(np.zeros((4, 2)))


# ---- the vote gate -----------------------------------------------------------------------------------------------
def test_yaw_gate_drops_profile_votes_and_a_track_of_profiles_gets_no_name():
    names, sims, known = ["obama", "obama", "alice"], [0.70, 0.65, 0.50], [True, True, True]
    yaw = [70.0, -65.0, 10.0]
    q = [1.0, 1.0, 1.0]
    assert decide_name(names, sims, known, q, weighted=False)[0] == "obama"
    name, sim = decide_name(names, sims, known, q, False, yaw=yaw, max_yaw=VOTE_MAX_YAW_DEG)
    assert (name, sim) == ("alice", pytest.approx(0.50))
    # only profile votes: no name; an unknown yaw (NaN) still votes; the gate at the boundary itself keeps it
    assert decide_name(names[:2], sims[:2], known[:2], q[:2], False, 0.0, yaw[:2], 45.0) == (
        None,
        -1.0,
    )
    assert decide_name(["obama"], [0.7], [True], [1.0], False, 0.0, [np.nan], 45.0)[0] == "obama"
    assert decide_name(["obama"], [0.7], [True], [1.0], False, 0.0, [-45.0], 45.0)[0] == "obama"
    assert decide_name(names, sims, known, q, False, yaw=yaw, max_yaw=None)[0] == "obama"
    with pytest.raises(ValueError, match="yaw has"):
        decide_name(names, sims, known, q, False, yaw=[1.0], max_yaw=45.0)


def _run_with_points(out, tracks, quality_stored=0.01):
    """A finished run folder whose recognitions carry five points: tracks = {track_id: [(frame, emb, yaw), ...]}
    (yaw None: no points stored, as an older store without landmarks)."""
    out.mkdir(parents=True)
    db = create_store(
        out / STORE_FILE,
        {
            "schema_version": SCHEMA_VERSION,
            "jaxface_version": "test",
            "recognizer": IDENTITY["recognizer"],
            "recognizer_identity": json.dumps(IDENTITY),
            "embedding_size": "8",
            "gallery": "",
            "threshold": "0.5",
            "group_threshold": "0.5",
        },
    )
    lines = []
    for tid, faces in tracks.items():
        for frame, emb, yaw in faces:
            lines.append(
                (frame, f"{frame},{tid},1.00,2.00,80.00,80.00,0.9900,-1,-1,-1,unknown,-1\n")
            )
            lmk = None if yaw is None else _face(yaw=yaw).astype("<f4").tobytes()
            db.execute(
                "INSERT INTO recognitions VALUES (?, ?, ?, ?, 0.99, 1, 2, 81, 82, 80, ?, 0, ?, ?)",
                (
                    "cam",
                    tid,
                    frame - 1,
                    frame,
                    lmk,
                    quality_stored,
                    np.asarray(emb, "<f4").tobytes(),
                ),
            )
    (out / "cam.csv").write_text("".join(line for _, line in sorted(lines)))
    summary = {"status": "complete", "cameras": {}, "identities": {}, "errors": [], "run": {}}
    summary["cameras"]["cam"] = {"path": "cam", "kind": "video", "fps": 10.0, "csv": "cam.csv"}
    (out / "summary.json").write_text(json.dumps(summary))
    db.commit()
    db.close()
    return out


def test_older_store_quality_is_recomputed_from_its_points_and_kept_without_them(tmp_path):
    run = _run_with_points(
        tmp_path / "run",
        {1: [(1, _unit(0), 45.0), (2, _unit(0), 0.0)], 2: [(1, _unit(1), None)]},
        quality_stored=0.01,  # what the nose-offset frontalness stored for a three-quarter face, say
    )
    db = open_store(run)
    ev = load_evidence(db)
    ev_offset = load_evidence(db, frontalness="offset")
    db.close()
    size = (80 - 12) / (64 - 12)
    assert ev[("cam", 1)].quality[1] == pytest.approx(0.99 * min(size, 1.0))
    assert ev[("cam", 1)].quality[0] > 0.7 * 0.99
    assert ev[("cam", 1)].yaw == pytest.approx([45.0, 0.0], abs=1.0)
    assert ev_offset[("cam", 1)].quality[0] == pytest.approx(
        0.99 * float(frontalness(_face(yaw=45))), rel=1e-5
    )
    # no points stored: the stored quality, an unknown yaw
    assert ev[("cam", 2)].quality == [0.01] and math.isnan(ev[("cam", 2)].yaw[0])


def test_a_track_seen_only_in_profile_is_grouped_not_named_and_the_gate_is_recorded(tmp_path):
    run = _run_with_points(
        tmp_path / "run",
        {
            1: [(1, _unit(0), 70.0), (2, _unit(0), -65.0), (3, _unit(0), 68.0)],  # profile "obama"
            2: [(1, _unit(1), 5.0), (2, _unit(1), 40.0)],  # alice, frontal and three-quarter
        },
    )
    g = Gallery.create(tmp_path / "g.db", IDENTITY, 0.5)
    g.add_photo("obama", _unit(0), "obama.jpg")
    g.add_photo("alice", _unit(1), "alice.jpg")
    info = finalize(run, g, 0.5, min_group_quality=0.0)
    db = open_store(run)
    names = dict(db.execute("SELECT track_id, identity FROM tracks"))
    db.close()
    assert names == {1: "unknown-1", 2: "alice"}
    assert info["vote_max_yaw_deg"] == VOTE_MAX_YAW_DEG
    summary = json.loads((run / "summary.json").read_text())
    assert summary["run"]["batch"]["frontalness"] == "pose"
    # without the gate the profile track is named as its votes say
    finalize(run, g, 0.5, min_group_quality=0.0, max_yaw=None)
    db = open_store(run)
    assert dict(db.execute("SELECT track_id, identity FROM tracks"))[1] == "obama"
    db.close()
    # a profile track whose faces are too poor for a group stays plain unknown
    finalize(run, g, 0.5, min_group_quality=0.5)
    db = open_store(run)
    assert dict(db.execute("SELECT track_id, identity FROM tracks"))[1] == batch.UNKNOWN
    db.close()


def test_numpy_pose_in_chunks_equals_one_solve(monkeypatch):
    import jaxface.pose as pose

    rng = np.random.default_rng(5)
    pts = np.stack([_face(*rng.uniform(-40, 40, 3)) for _ in range(7)])
    whole = pose_from_5_batch(pts)
    monkeypatch.setattr(pose, "_CHUNK", 3)
    np.testing.assert_array_equal(pose_from_5_batch(pts), whole)
