"""The batch pass: track store, final names on whole tracks, groups of unenrolled people, relabel, enrol from a run.

The first part builds small run folders by hand (a store, CSVs and a summary with 8-d embeddings) and needs no
weights; the second runs the job on the shared footage.
"""

import json
import os
import shutil
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxface import batch
from jaxface.batch import (
    BatchError,
    decide_name,
    enroll_from_run,
    final,
    finalize,
    group_tracks,
    relabel,
)
from jaxface.gallery import Gallery, GalleryError
from jaxface.quality import face_quality, frontalness
from jaxface.rundir import ONLINE_DIR, PENDING_DIR
from jaxface.trackstore import (
    SCHEMA_VERSION,
    STORE_FILE,
    StoreError,
    create_store,
)

IDENTITY = {
    "recognizer": "mobilefacenet",
    "variant": "foamliu-112x112-128d",
    "embedding_size": 8,
    "weights_sha256": "a" * 64,
}
FRONTAL = np.array(
    [[38.0, 50], [74, 50], [56, 70], [42, 90], [70, 90]]
)  # eyes, nose, mouth corners
PROFILE = np.array([[60.0, 50], [74, 50], [75, 70], [64, 90], [72, 90]])  # nose beyond the near eye


JPEG = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))[1].tobytes()


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


def _axis(k, noise=0.0, seed=0):
    v = np.zeros(8, np.float32)
    v[k] = 1.0
    return _unit(v + noise * np.random.default_rng(seed).standard_normal(8).astype(np.float32))


def _fake_run(out, cameras, identity=IDENTITY, status="complete"):
    """A finished run folder: cameras = {name: {track_id: [(frame, embedding, quality), ...]}}; every frame of a
    track is a CSV row, every listed face a stored recognition."""
    out.mkdir(parents=True, exist_ok=True)
    db = create_store(
        out / STORE_FILE,
        {
            "schema_version": SCHEMA_VERSION,
            "jaxface_version": "test",
            "recognizer": identity["recognizer"],
            "recognizer_identity": json.dumps(identity),
            "embedding_size": str(identity["embedding_size"]),
            "gallery": "",
            "threshold": "0.5",
            "group_threshold": "0.5",
        },
    )
    summary = {"status": status, "cameras": {}, "identities": {}, "errors": [], "run": {}}
    for cam, tracks in cameras.items():
        lines = []
        for tid, faces in tracks.items():
            for frame, emb, q in faces:
                lines.append(
                    (
                        frame,
                        f"{frame},{tid},1.00,2.00,30.00,30.00,0.9900,-1,-1,-1,unknown,-1.0000\n",
                    )
                )
                db.execute(
                    "INSERT INTO recognitions VALUES (?, ?, ?, ?, 0.99, 1, 2, 31, 32, 30, NULL, 1, ?, ?)",
                    (cam, tid, frame - 1, frame, q, np.asarray(emb, "<f4").tobytes()),
                )
                db.execute(
                    "INSERT INTO thumbnails VALUES (?, ?, -1, ?, ?, ?, ?)",
                    (cam, tid, frame, q, JPEG, frame - 1),
                )
        (out / f"{cam}.csv").write_text("".join(line for _, line in sorted(lines)))
        summary["cameras"][cam] = {"path": cam, "kind": "video", "fps": 10.0, "csv": f"{cam}.csv"}
    db.commit()
    db.close()
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def _gallery(path, people, identity=IDENTITY, threshold=0.5):
    g = Gallery.create(path, identity, threshold)
    for name, emb in people:
        g.add_photo(name, emb, f"{name}.jpg")
    return g


def _labels(out, cam):
    return {
        (int(r.split(",")[0]), int(r.split(",")[1])): r.split(",")[10]
        for r in (out / f"{cam}.csv").read_text().splitlines()
    }


def _tracks(out):
    db = sqlite3.connect(out / STORE_FILE)
    rows = {
        (c, t): (i, o, n)
        for c, t, i, o, n in db.execute(
            "SELECT camera, track_id, identity, online_identity, num_rows FROM tracks"
        )
    }
    db.close()
    return rows


def _consistent(out):
    """Every CSV row carries its track's label in the store, and the summary lists exactly those labels."""
    tracks = _tracks(out)
    summary = json.loads((out / "summary.json").read_text())
    seen = set()
    for cam, info in summary["cameras"].items():
        for line in (out / info["csv"]).read_text().splitlines():
            f = line.split(",")
            assert f[10] == tracks[(cam, int(f[1]))][0], (cam, line)
            seen.add(f[10])
    assert set(summary["identities"]) | set(summary.get("groups", {})) == seen
    return tracks


# ---- face quality ------------------------------------------------------------------------------------------
def test_frontalness_is_one_frontal_zero_in_profile_and_roll_invariant():
    assert frontalness(FRONTAL) == pytest.approx(1.0)
    assert frontalness(PROFILE) == 0.0
    half = FRONTAL.copy()
    half[2, 0] = 65.0  # nose halfway to the right eye
    assert frontalness(half) == pytest.approx(0.5)
    angle = np.deg2rad(35)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    assert frontalness(half @ rot.T) == pytest.approx(0.5)
    # the nose-offset measure (method="offset"); the default pose-based one is tests/components/test_face_quality.py's
    q = face_quality(
        [0.99, 0.99, 0.99], [80, 14, 80], np.stack([FRONTAL, FRONTAL, PROFILE]), method="offset"
    )
    assert q[0] == pytest.approx(0.99) and 0 < q[1] < 0.05 and q[2] == 0


# ---- names and groups ----------------------------------------------------------------------------------------
def test_final_name_weights_votes_by_quality():
    names = ["obama", "alice", "alice"]
    sims, known = [0.70, 0.50, 0.52], [True, True, True]
    # unweighted (the online rule), one strong profile vote loses to two frontal ones only by sum: 0.70 < 1.02
    assert decide_name(names, sims, known, [1, 1, 1], weighted=False)[0] == "alice"
    names = ["obama", "obama", "alice"]
    sims = [0.70, 0.65, 0.60]
    assert decide_name(names, sims, known, [1, 1, 1], weighted=False)[0] == "obama"
    # two profile faces (quality 0.05) against one frontal (0.9): the frontal one names the track
    name, sim = decide_name(names, sims, known, [0.05, 0.05, 0.9])
    assert name == "alice" and sim == pytest.approx(0.60)
    assert decide_name(["x"], [0.2], [False], [1.0]) == (None, -1.0)


def test_grouping_respects_cannot_link_and_threshold():
    a1, a2, b1 = _axis(0, 0.1, 1), _axis(0, 0.1, 2), _axis(1, 0.1, 3)
    labels = group_tracks(np.stack([a1, a2, b1]), [], 0.5)
    assert labels[0] == labels[1] != labels[2]
    # a1 and a2 were seen in the same frame: two people, whatever their faces look like
    labels = group_tracks(np.stack([a1, a2, b1]), [(0, 1)], 0.5)
    assert len(set(labels)) == 3
    # a third very similar track can join only one of them
    a3 = _axis(0, 0.05, 4)
    labels = group_tracks(np.stack([a1, a2, a3]), [(0, 1)], 0.5)
    assert labels[2] in (labels[0], labels[1]) and labels[0] != labels[1]
    assert len(set(group_tracks(np.stack([a1, b1]), [], 0.999))) == 2
    assert list(group_tracks(np.zeros((0, 8)), [], 0.5)) == []


def test_finalize_names_whole_tracks_and_groups_unenrolled_across_cameras(tmp_path):
    alice, p, q = _axis(0), _axis(1, 0.1, 5), _axis(2, 0.1, 6)
    run = _fake_run(
        tmp_path / "run",
        {
            "camA": {
                1: [(1, _axis(0, 0.05, 7), 0.9), (2, _axis(3), 0.9), (3, _axis(0, 0.05, 8), 0.9)],
                2: [(1, p, 0.8), (2, p, 0.8)],
                3: [(2, _axis(1, 0.1, 9), 0.8)],  # looks like track 2, but shares frame 2 with it
            },
            "camB": {4: [(5, p, 0.9)], 5: [(6, q, 0.7)], 6: [(7, q, 0.1), (8, q, 0.15)]},
        },
    )
    g = _gallery(tmp_path / "g.db", [("alice", alice)])
    info = finalize(run, g, 0.5)
    tracks = _consistent(run)
    assert tracks[("camA", 1)][0] == "alice"  # frame 2 (not alice) carries the track's name too
    assert _labels(run, "camA")[(2, 1)] == "alice"
    # track 2 (camA) and 4 (camB) are one person; 3 is another (same frame as 2); 5 a third
    assert tracks[("camA", 2)][0] == tracks[("camB", 4)][0] == "unknown-1"
    assert tracks[("camA", 3)][0] == "unknown-2" and tracks[("camB", 5)][0] == "unknown-3"
    assert tracks[("camB", 6)][0] == "unknown"  # no face of usable quality (all below 0.2)
    assert info["groups"] == 3 and info["named_tracks"] == 1
    summary = json.loads((run / "summary.json").read_text())
    assert set(summary["identities"]) == {"alice", "unknown"}
    assert list(summary["groups"]) == ["unknown-1", "unknown-2", "unknown-3"]
    assert set(summary["groups"]["unknown-1"]["cameras"]) == {"camA", "camB"}
    assert summary["run"]["batch"]["names"] == "final"
    db = sqlite3.connect(run / STORE_FILE)
    ranks = sorted(db.execute("SELECT rank FROM thumbnails WHERE camera='camA' AND track_id=1"))
    assert ranks == [(0,), (1,), (2,)]
    assert db.execute("SELECT value FROM meta WHERE key='batch_id'").fetchone()[0] == info["id"]
    # without a gallery every track with a face gets a group
    finalize(run, None)
    tracks = _consistent(run)
    assert {v[0] for v in tracks.values()} == {f"unknown-{k}" for k in range(1, 5)} | {"unknown"}
    assert (
        tracks[("camA", 1)][0] == "unknown-1"
    )  # alice's track, first seen at frame 1 with track 2's group


def test_relabel_and_enroll_from_run(tmp_path):
    p, q = _axis(1, 0.1, 5), _axis(2, 0.1, 6)
    run = _fake_run(
        tmp_path / "run",
        {"cam": {1: [(1, p, 0.9), (2, p, 0.9)], 2: [(1, q, 0.9)], 3: [(4, _axis(1, 0.1, 8), 0.9)]}},
    )
    g1 = tmp_path / "g1.db"
    _gallery(g1, [("alice", _axis(0))]).close()
    relabel(run, g1)
    assert {v[0] for v in _consistent(run).values()} == {"unknown-1", "unknown-2"}
    assert _tracks(run)[("cam", 3)][0] == "unknown-1"
    result = enroll_from_run(run, "unknown-1", "bob", g1)
    assert result["added"] == 3 and result["tracks"] == 2
    assert enroll_from_run(run, "unknown-1", "bob", g1)["added"] == 0  # the same faces again
    relabel(run, g1)
    tracks = _consistent(run)
    assert tracks[("cam", 1)][0] == tracks[("cam", 3)][0] == "bob"
    assert tracks[("cam", 2)][0] == "unknown-1"  # groups are renumbered among the unnamed
    with pytest.raises(BatchError, match=r"no track is labelled 'unknown-7'.*unknown-1"):
        enroll_from_run(run, "unknown-7", "carol", g1)
    # a new gallery file is created for the run's recogniser
    enroll_from_run(run, "unknown-1", "carol", tmp_path / "new.db")
    assert Gallery.open(tmp_path / "new.db", IDENTITY).people() == [("carol", 1)]


def test_bad_run_folders_and_galleries_give_clear_errors(tmp_path):
    run = _fake_run(tmp_path / "run", {"cam": {1: [(1, _axis(1), 0.9)]}})
    before = (run / "cam.csv").read_text()
    other = dict(IDENTITY, variant="xiaoccer-112x96-128d", recognizer="mobilefacenet_xiaoccer")
    _gallery(tmp_path / "other.db", [("alice", _axis(0))], identity=other).close()
    with pytest.raises(GalleryError, match="xiaoccer"):
        relabel(run, tmp_path / "other.db")
    with pytest.raises(GalleryError, match="does not exist"):
        relabel(run, tmp_path / "missing.db")
    with pytest.raises(GalleryError, match="xiaoccer"):
        enroll_from_run(run, "unknown-1", "x", tmp_path / "other.db")
    assert (run / "cam.csv").read_text() == before  # nothing touched
    with pytest.raises(BatchError, match="threshold"):
        relabel(run, None, threshold=3.0)
    with pytest.raises(BatchError, match="no such folder"):
        relabel(tmp_path / "nothing")
    old = _fake_run(tmp_path / "old", {"cam": {1: [(1, _axis(1), 0.9)]}})
    (old / STORE_FILE).unlink()
    with pytest.raises(StoreError, match="has no tracks.db.*older"):
        relabel(old)
    newer = _fake_run(tmp_path / "newer", {"cam": {1: [(1, _axis(1), 0.9)]}})
    db = sqlite3.connect(newer / STORE_FILE)
    db.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="schema version '99'"):
        relabel(newer)
    (newer / STORE_FILE).write_bytes(b"not a database at all" * 100)
    with pytest.raises(StoreError, match="not a jaxface track store"):
        relabel(newer)
    running = _fake_run(tmp_path / "running", {"cam": {1: [(1, _axis(1), 0.9)]}}, status="running")
    with pytest.raises(BatchError, match="'running'.*--resume"):
        relabel(running)
    broken = _fake_run(tmp_path / "broken", {"cam": {1: [(1, _axis(1), 0.9)]}})
    with open(broken / "cam.csv", "a") as f:
        f.write("2,1,oops\n")
    with pytest.raises(BatchError, match=r"cam.csv line 2: expected 12"):
        relabel(broken)
    assert not (broken / PENDING_DIR).exists()


@pytest.mark.parametrize("fail_at", ["before_commit", "after_commit"])
def test_interrupted_relabel_leaves_consistent_outputs(tmp_path, monkeypatch, fail_at):
    p = _axis(1, 0.1, 5)
    run = _fake_run(tmp_path / "run", {"a": {1: [(1, p, 0.9)]}, "b": {2: [(3, p, 0.9)]}})
    relabel(run, None)
    old = _consistent(run)
    g = tmp_path / "g.db"
    _gallery(g, [("bob", p)]).close()
    if fail_at == "before_commit":
        original = final.write_text_atomically

        def write(path, data):
            if path.name == "summary.json":
                raise KeyboardInterrupt
            return original(path, data)

        monkeypatch.setattr(final, "write_text_atomically", write)
    else:
        calls = []
        original = os.replace

        def replace(src, dst):  # the first CSV is moved into place, then the process dies
            if (
                Path(dst).parent == run
            ):  # a move of recover's (the pending files are written by rename too)
                calls.append(dst)
                if len(calls) == 2:
                    raise KeyboardInterrupt
            return original(src, dst)

        monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        relabel(run, g)
    monkeypatch.undo()
    assert (run / PENDING_DIR).exists()
    # the next reader finishes or undoes it: outputs agree with the store in both cases
    assert batch.recover(run) == ("rolled back" if fail_at == "before_commit" else "rolled forward")
    tracks = _consistent(run)
    if fail_at == "before_commit":
        assert tracks == old
    else:
        assert {v[0] for v in tracks.values()} == {"bob"}


# ---- the job on real footage ---------------------------------------------------------------------------------
def _video_frame(path, index):
    cap = cv2.VideoCapture(str(path))
    cap.set(cv2.CAP_PROP_POS_FRAMES, index)
    ok, frame = cap.read()
    cap.release()
    assert ok, (path, index)
    return frame


def _enrol_frames(pipe, path, items):
    """items: (name, BGR frame): the largest face of each frame is enrolled."""
    g = Gallery.create(path, pipe.recognizer.identity)
    for k, (name, image) in enumerate(items):
        det = pipe.detector.detect([image])[0]
        assert len(det) >= 1, name
        big = int(
            np.argmax((det.boxes[:, 2] - det.boxes[:, 0]) * (det.boxes[:, 3] - det.boxes[:, 1]))
        )
        g.add_photo(
            name, pipe.recognizer.embed_image(image, det.landmarks[big : big + 1])[0], f"{k}"
        )
    g.close()
    return path


@pytest.fixture(scope="module")
def footage(weights_dir, tmp_path_factory):
    """The hamilton clip and Aishwarya_Rai/0 as two cameras; gallery 1 holds Lin-Manuel Miranda (one frame of the
    clip), gallery 2 also Aishwarya Rai (three frames of hers)."""
    from conftest import require_shared

    from jaxface.images import read_image
    from jaxface.pipeline import FacePipeline

    video = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    clip = require_shared("data", "youtube_faces", "Aishwarya_Rai", "0")
    pipe = FacePipeline(None, weights_dir)
    root = tmp_path_factory.mktemp("galleries")
    lin = [("lin_manuel_miranda", _video_frame(video, 130))]
    frames = sorted(clip.iterdir())
    rai = [("aishwarya_rai", read_image(frames[k])[0]) for k in (0, 3, 6)]
    g1 = _enrol_frames(pipe, root / "g1.db", lin)
    g2 = _enrol_frames(pipe, root / "g2.db", lin + rai)
    return [str(video), str(clip)], g1, g2


def _job(weights_dir, inputs, out, gallery, **kwargs):
    import time

    from jaxface.job.sinks import DirectorySink
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_with_store

    pipe = FacePipeline(gallery, weights_dir)
    every = kwargs.pop("checkpoint_every", 100)
    online = kwargs.pop("online", False)
    sink = DirectorySink(out, checkpoint_every=every)
    t0 = time.perf_counter()
    report = run_with_store(pipe, inputs, sink, online=online, progress=False, **kwargs)
    report["wall_s"] = time.perf_counter() - t0
    return report


def _camera(out, path):
    cams = json.loads((out / "summary.json").read_text())["cameras"]
    return next(name for name, info in cams.items() if info["path"] == str(path))


def _store_rows(out, table, order):
    db = sqlite3.connect(out / STORE_FILE)
    rows = list(db.execute(f"SELECT * FROM {table} ORDER BY {order}"))
    db.close()
    return rows


@pytest.mark.slow
def test_relabel_gives_what_a_fresh_run_with_that_gallery_gives(weights_dir, footage, tmp_path):
    import time

    inputs, g1, g2 = footage
    run1, run2 = tmp_path / "run1", tmp_path / "run2"
    rep1 = _job(weights_dir, inputs, run1, g1, max_frames=160)
    assert rep1["status"] == "complete" and rep1["batch"]["names"] == "final"
    tracks = _consistent(run1)
    # Lin-Manuel Miranda sings alone from about frame 100: named on the whole of his tracks there
    lin = [r.split(",") for r in (run1 / "fr_short_hamilton_clip.csv").read_text().splitlines()]
    lin = [f[10] for f in lin if 110 <= int(f[0]) <= 160]
    assert lin and sum(n == "lin_manuel_miranda" for n in lin) >= 0.8 * len(lin)
    rai_cam = _camera(run1, inputs[1])
    rai = {v[0] for k, v in tracks.items() if k[0] == rai_cam}
    assert rai and all(
        n.startswith("unknown-") for n in rai
    )  # not enrolled: a group, not 'unknown'
    summary = json.loads((run1 / "summary.json").read_text())
    assert set(summary["groups"]) >= rai and "lin_manuel_miranda" in summary["identities"]
    db = sqlite3.connect(run1 / STORE_FILE)
    n_thumbs, bad = 0, 0
    for (jpeg,) in db.execute("SELECT jpeg FROM thumbnails"):
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        n_thumbs += 1
        bad += img is None or img.shape != (112, 112, 3)
    assert n_thumbs > 0 and bad == 0
    assert db.execute("SELECT MAX(rank) FROM thumbnails").fetchone()[0] <= 2
    db.close()

    t0 = time.perf_counter()
    info = relabel(run1, g2)
    relabel_s = time.perf_counter() - t0
    rep2 = _job(weights_dir, inputs, run2, g2, max_frames=160)
    print(
        f"relabel {relabel_s:.2f} s, run {rep2['wall_s']:.1f} s, {info['recognitions']} recognitions"
    )
    for cam in ("fr_short_hamilton_clip", rai_cam):
        assert (run1 / f"{cam}.csv").read_bytes() == (run2 / f"{cam}.csv").read_bytes(), cam
    assert _store_rows(run1, "tracks", "camera, track_id") == _store_rows(
        run2, "tracks", "camera, track_id"
    )
    s1, s2 = (json.loads((r / "summary.json").read_text()) for r in (run1, run2))
    assert s1["identities"] == s2["identities"] and s1["groups"] == s2["groups"]
    assert "aishwarya_rai" in s2["identities"]
    assert relabel_s < 0.2 * rep2["wall_s"]

    # enrol a group of run 1 under a name and relabel: that person is named everywhere
    fresh = tmp_path / "g_enrol.db"
    shutil.copy(g1, fresh)
    group = next(iter(rai))
    relabel(run1, g1)
    assert enroll_from_run(run1, group, "rai", fresh)["added"] >= 1
    relabel(run1, fresh)
    assert {v[0] for k, v in _tracks(run1).items() if k[0] == rai_cam} == {"rai"}


@pytest.mark.slow
def test_store_resumes_with_the_job_and_a_run_without_gallery_groups_everyone(
    weights_dir, footage, tmp_path, monkeypatch
):
    from jaxface.job import sinks

    inputs = footage[0][1:]  # Aishwarya_Rai/0
    kw = dict(max_frames=40, checkpoint_every=10)
    full = _job(weights_dir, inputs, tmp_path / "full", None, **kw)
    assert full["status"] == "complete"
    labels = {v[0] for v in _consistent(tmp_path / "full").values()}
    assert labels and all(n.startswith("unknown-") for n in labels)
    assert full["faces_embedded"] > 0  # faces are embedded without a gallery

    original = sinks.DirectorySink.write
    calls = {"n": 0}

    def interrupting_write(self, c, rows, frame=None, scale=1.0):
        calls["n"] += 1
        if calls["n"] == 25:
            raise KeyboardInterrupt
        return original(self, c, rows, frame, scale)

    monkeypatch.setattr(sinks.DirectorySink, "write", interrupting_write)
    part = _job(weights_dir, inputs, tmp_path / "part", None, **kw)
    assert part["status"] == "interrupted"
    assert len(_store_rows(tmp_path / "part", "recognitions", "step")) > 0
    monkeypatch.setattr(sinks.DirectorySink, "write", original)
    again = _job(weights_dir, inputs, tmp_path / "part", None, resume=True, **kw)
    assert again["status"] == "complete"
    for table, order in (
        ("recognitions", "camera, track_id, step"),
        ("tracks", "camera, track_id"),
        ("thumbnails", "camera, track_id, rank"),
    ):
        assert _store_rows(tmp_path / "full", table, order) == _store_rows(
            tmp_path / "part", table, order
        ), table
    cam = _camera(tmp_path / "full", inputs[0])
    full_csv = (tmp_path / "full" / f"{cam}.csv").read_bytes()
    assert full_csv and full_csv == (tmp_path / "part" / f"{cam}.csv").read_bytes()


def test_relabel_command(tmp_path, capsys):
    from jaxface.cli import main

    p = _axis(1, 0.1, 5)
    run = _fake_run(tmp_path / "run", {"cam": {1: [(1, p, 0.9)], 2: [(1, _axis(2), 0.9)]}})
    g = tmp_path / "g.db"
    _gallery(g, [("bob", p)]).close()
    assert main(["relabel", str(run), "--gallery", str(g)]) == 0
    assert json.loads(capsys.readouterr().out)["named_tracks"] == 1
    assert {v[0] for v in _consistent(run).values()} == {"bob", "unknown-1"}
    assert main(["relabel", str(run), "--no-gallery", "--quiet"]) == 0
    assert {v[0] for v in _consistent(run).values()} == {"unknown-1", "unknown-2"}
    assert main(["relabel", str(tmp_path / "nope")]) == 2
    assert "nope is not a run folder" in capsys.readouterr().err
    assert main(["relabel", str(run), "--gallery", str(g), "--no-gallery"]) == 2
    assert main(["relabel", str(run), "--gallery", str(tmp_path / "missing.db")]) == 2
    assert "missing.db does not exist" in capsys.readouterr().err


def test_the_jobs_own_csvs_are_kept_for_resume_and_put_back_only_when_it_goes_ahead(tmp_path):
    run = _fake_run(tmp_path / "run", {"cam": {1: [(1, _axis(1), 0.9), (2, _axis(1), 0.9)]}})
    online = (run / "cam.csv").read_bytes()
    finalize(run, None, keep_online=True)
    final = (run / "cam.csv").read_bytes()
    assert final != online and b"unknown-1" in final
    undo, done = batch.restore_online(run)
    assert (run / "cam.csv").read_bytes() == online  # what the job's checkpoint recorded
    undo()  # the resume was refused: the final names are back, the job's CSVs kept again
    assert (run / "cam.csv").read_bytes() == final
    assert (run / ONLINE_DIR / "cam.csv").read_bytes() == online
    _undo, done = batch.restore_online(run)
    done()
    assert (run / "cam.csv").read_bytes() == online and not (run / ONLINE_DIR).exists()
    assert batch.restore_online(run) is None
    # a final CSV edited after the pass is not swapped: the job's own check then refuses the resume
    finalize(run, None, keep_online=True)
    (run / "cam.csv").write_bytes(b"9" + (run / "cam.csv").read_bytes()[1:])
    assert batch.restore_online(run) is None
