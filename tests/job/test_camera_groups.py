"""Every camera at its own size: cameras grouped by canvas bucket (one compiled step per bucket, one time step for
all), a camera's rows, track ids and track-store entries equal to that camera alone, and checkpoints that do not
depend on the grouping (a grouped run interrupted and resumed gives the same CSVs)."""

import json
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import require_shared

import tracking
from jaxface.job import sinks
from jaxface.job.cameras import (
    camera_groups,
    canvas_bucket,
    merge_states,
    scatter_cameras,
    slice_state,
)
from jaxface.job.config import PipelineConfig
from jaxface.job.identities import TrackIdentities
from jaxface.job.loop import _GroupIdentities
from jaxface.pipeline import FacePipeline
from jaxface.video import open_source

FRAMES = 24


# ---------------------------------------------------------------------------------------------------- pure parts


def test_canvas_buckets_round_each_side_up_to_8():
    assert canvas_bucket((360, 640)) == (360, 640)
    assert canvas_bucket((80, 107)) == (80, 112)
    assert canvas_bucket((1, 1)) == (8, 8)
    assert canvas_bucket((1081, 1920)) == (1088, 1920)


def test_cameras_group_by_bucket_in_order_of_first_camera():
    hw = [(360, 640), (240, 320), (180, 320), (238, 317), (360, 640)]
    assert camera_groups(hw) == [((360, 640), [0, 4]), ((240, 320), [1, 3]), ((184, 320), [2])]


def test_group_states_merge_back_to_the_job_state():
    cfg = tracking.SortConfig(max_tracks=4, max_detections=3)
    state = tracking.init_state(cfg, 5)
    rng = np.random.default_rng(0)
    state = type(state)(
        *(np.asarray(rng.integers(0, 100, np.shape(x))).astype(np.asarray(x).dtype) for x in state)
    )
    groups = [((8, 8), [0, 4]), ((16, 8), [3, 1]), ((8, 16), [2])]
    parts = [slice_state(state, cams) for _, cams in groups]
    assert np.asarray(parts[1].ids).tolist() == np.asarray(state.ids)[[3, 1]].tolist()
    merged = merge_states(parts, groups, 5)
    for a, b in zip(merged, state):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_group_views_and_hooks_use_job_cameras():
    ids = TrackIdentities()
    view = _GroupIdentities(ids, [2, 0])
    view.add(0, 7, "alice", 0.8, True)  # group camera 0 is job camera 2
    view.add(1, 7, "bob", 0.6, True)
    assert ids.identity(2, 7) == ("alice", 0.8) and ids.identity(0, 7) == ("bob", 0.6)
    assert view.identity(0, 7)[0] == "alice" and view.has(1, 7) and not ids.has(1, 7)
    view.forget_dead(0, set())
    assert not ids.has(2, 7) and ids.has(0, 7)
    boxes = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    full = scatter_cameras(boxes, [2, 0], 3)
    np.testing.assert_array_equal(full[2], boxes[0])
    np.testing.assert_array_equal(full[0], boxes[1])
    assert not full[1].any()


# ---------------------------------------------------------------------------------------------------- real footage


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    """Three cameras of three sizes, as frame folders made here: the hamilton clip at 640x360, a YouTube Faces clip
    (320x240) and a 320x180 copy of the hamilton clip (INTER_AREA)."""
    root = tmp_path_factory.mktemp("footage")
    video = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    ytf = require_shared("data", "youtube_faces", "Aaron_Guiel")
    clip = next(p for p in sorted(ytf.iterdir()) if p.is_dir())
    folders = {n: root / n for n in ("ham", "ytf", "small")}
    for f in folders.values():
        f.mkdir()
    for index, frame, _ in open_source(str(video), "ham").frames(0, FRAMES):
        cv2.imwrite(str(folders["ham"] / f"{index:04d}.png"), frame)
        small = cv2.resize(frame, (320, 180), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folders["small"] / f"{index:04d}.png"), small)
    for index, frame, _ in open_source(str(clip), "ytf").frames(0, FRAMES):
        cv2.imwrite(str(folders["ytf"] / f"{index:04d}.png"), frame)
    return folders


@pytest.fixture(scope="module")
def pipe(weights_dir):
    return FacePipeline(None, weights_dir, config=PipelineConfig(min_hits=1))


def _run(pipe, folders: dict, names, out: Path, **kw) -> dict:
    """The job into ``out`` with the online names: the batch pass numbers the groups of unknown people over all
    cameras of a run (by design), so only the online CSVs can be compared byte for byte between runs."""
    kw.setdefault("online", True)
    report = pipe.run([str(folders[n]) for n in names], out, names=names, progress=False, **kw)
    assert report["status"] == "complete", report
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def mixed(pipe, footage, tmp_path_factory):
    """The three cameras of three sizes in one run (ham, ytf, small; checkpoints every 5 steps), read-only: the
    reference of the tests below (the rows do not depend on the checkpoint interval)."""
    out = tmp_path_factory.mktemp("mixed") / "run"
    return out, _run(pipe, footage, ["ham", "ytf", "small"], out, checkpoint_every=5)


def _recognitions(out: Path, camera: str) -> list:
    with sqlite3.connect(out / "tracks.db") as db:
        rows = db.execute(
            "SELECT track_id, frame, round(x1, 2), round(y1, 2), round(x2, 2), round(y2, 2), embedding "
            "FROM recognitions WHERE camera = ? ORDER BY frame, track_id",
            (camera,),
        ).fetchall()
    return rows


@pytest.mark.slow
def test_mixed_sizes_give_each_camera_its_own_rows(pipe, footage, mixed, tmp_path):
    """3 cameras of 3 sizes in one run: 3 groups (3 canvases, not one of the largest), and each camera's CSV and
    track-store recognitions byte-identical to that camera run alone (ids per camera from 1)."""
    names = ["ham", "ytf", "small"]
    mixed_out, summary = mixed
    processing = summary["run"]["processing"]
    assert processing["groups"] == [["ham"], ["ytf"], ["small"]]
    canvases = [processing["cameras"][n]["canvas"] for n in names]
    assert canvases[:2] == [[640, 360], [320, 240]] and len({tuple(c) for c in canvases}) == 3
    for n in names:  # [w, h]: each side of the processed size rounded up to a multiple of 8
        w, h = processing["cameras"][n]["processed_size"]
        assert processing["cameras"][n]["canvas"] == list(canvas_bucket((h, w)))[::-1]
    for n in names:
        alone_out = tmp_path / f"alone_{n}"
        alone = _run(pipe, footage, [n], alone_out)
        assert alone["run"]["processing"]["cameras"][n] == processing["cameras"][n]
        rows = (mixed_out / f"{n}.csv").read_bytes()
        assert rows, f"{n}: no rows, the comparison would prove nothing"
        assert rows == (alone_out / f"{n}.csv").read_bytes(), n
        rec = _recognitions(mixed_out, n)
        assert rec and rec == _recognitions(alone_out, n), n
    # boxes of the 320x180 copy are in its own pixels, whatever scale it was processed at
    small = [r for r in (mixed_out / "small.csv").read_text().splitlines()]
    assert all(float(r.split(",")[2]) < 320 and float(r.split(",")[3]) < 180 for r in small)


@pytest.mark.slow
def test_cameras_of_one_bucket_share_a_batch_and_keep_their_ids(pipe, footage, mixed, tmp_path):
    """Two cameras of one size run as one batch (one group) beside a third camera; every camera's CSV equals its
    CSV of a run with another companion (the mixed run: each camera alone in its group)."""
    first_out, first = mixed
    assert first["run"]["processing"]["groups"] == [["ham"], ["ytf"], ["small"]]
    folders = {**footage, "ham2": footage["ham"]}
    # the same frames under a second name would be refused as the same input: copy them
    copy = tmp_path / "ham2"
    copy.mkdir()
    for p in sorted(footage["ham"].iterdir()):
        (copy / p.name).write_bytes(p.read_bytes())
    folders["ham2"] = copy
    second = _run(pipe, folders, ["ham2", "ytf", "ham"], tmp_path / "b")
    assert second["run"]["processing"]["groups"] == [["ham2", "ham"], ["ytf"]]
    for n in ("ham", "ytf"):
        assert (first_out / f"{n}.csv").read_bytes() == (tmp_path / "b" / f"{n}.csv").read_bytes()
    assert (tmp_path / "b" / "ham2.csv").read_bytes() == (tmp_path / "b" / "ham.csv").read_bytes()


@pytest.mark.slow
def test_grouped_run_interrupted_resumes_identically(pipe, footage, mixed, tmp_path, monkeypatch):
    """A checkpoint of a grouped run holds the job-wide tracker state (cameras in job order) and resumes: a run
    interrupted mid-step (KeyboardInterrupt in a write of step 17) and resumed writes the uninterrupted CSVs."""
    names = ["ham", "ytf", "small"]
    full = mixed[0]  # the uninterrupted run, also checkpointed every 5 steps
    original = sinks.DirectorySink.write
    calls = {"n": 0}

    def interrupting_write(self, c, rows, frame=None, scale=1.0):
        calls["n"] += 1
        if calls["n"] == 3 * 17 + 2:
            raise KeyboardInterrupt
        return original(self, c, rows, frame, scale)

    monkeypatch.setattr(sinks.DirectorySink, "write", interrupting_write)
    report = pipe.run(
        [str(footage[n]) for n in names],
        tmp_path / "part",
        names=names,
        progress=False,
        checkpoint_every=5,
        online=True,
    )
    assert report["status"] == "interrupted"
    ck, arrays = sinks.DirectorySink(tmp_path / "part").load_checkpoint()
    assert ck["step"] == 15 and arrays["ids"].shape[0] == 3
    monkeypatch.setattr(sinks.DirectorySink, "write", original)
    _run(pipe, footage, names, tmp_path / "part", checkpoint_every=5, resume=True)
    for n in names:
        assert (full / f"{n}.csv").read_bytes() == (tmp_path / "part" / f"{n}.csv").read_bytes(), n
