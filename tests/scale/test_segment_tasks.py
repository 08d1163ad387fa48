"""jaxface.scale.tasks: several cameras' segments of one frame range run in one run_job (cameras batched), their
outputs routed to each camera's own segment folder. The rule these tests hold it to: a run in multi-camera tasks
writes exactly what the one-camera-per-segment run writes (CSVs byte for byte, summary identities/groups/errors/
cameras, every table of the merged track store), and whole cameras in tasks write the plain process's CSVs; resume
stays per segment; a bad camera of a task is reported in its own segment and the others complete."""

import json
import shutil
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import copy_frames as _copy_frames
from conftest import job_outputs
from conftest import youtube_clip as _clip

from jaxface.scale.segments import (
    DONE_FILE,
    Segment,
    is_done,
    plan_segments,
    segment_dir,
    segment_fingerprint,
)
from jaxface.scale.tasks import WHOLE, plan_tasks, run_task


def _seg(cam: str, c: int, k: int, start: int, stop: int, own_start=None, own_stop=None):
    return Segment(
        cam,
        c,
        f"/x/{cam}",
        k,
        start,
        stop,
        start if own_start is None else own_start,
        stop if own_stop is None else own_stop,
    )


def _keys(tasks):
    return [[(s.camera, s.index) for s in t.segments] for t in tasks]


# ---- planning --------------------------------------------------------------------------------------------------
def test_whole_cameras_are_split_over_the_workers_in_input_order():
    segs = [
        _seg(f"c{k}", k, 0, 0, 100 + 10 * k) for k in range(5)
    ]  # different lengths: still whole cameras
    assert _keys(plan_tasks(segs, 2)) == [
        [("c0", 0), ("c1", 0), ("c2", 0)],
        [("c3", 0), ("c4", 0)],
    ]
    assert _keys(plan_tasks(segs[:4], 2)) == [[("c0", 0), ("c1", 0)], [("c2", 0), ("c3", 0)]]
    # one process (the sequential driver): one task, the plain run's batch
    assert _keys(plan_tasks(segs[:4], 1)) == [[(f"c{k}", 0) for k in range(4)]]
    assert all(t.key == WHOLE for t in plan_tasks(segs, 3))
    # more workers than cameras: one camera per task
    assert _keys(plan_tasks(segs[:2], 4)) == [[("c0", 0)], [("c1", 0)]]
    # the cap: one camera per task is the engines' behaviour before tasks
    assert _keys(plan_tasks(segs[:3], 1, cameras_per_task=1)) == [
        [("c0", 0)],
        [("c1", 0)],
        [("c2", 0)],
    ]
    assert _keys(plan_tasks(segs[:3], 1, cameras_per_task=2)) == [
        [("c0", 0), ("c1", 0)],
        [("c2", 0)],
    ]


def _time_plan(cams: int, segments: int, n=100, overlap=10):
    out = []
    for c in range(cams):
        for k in range(segments):
            own = (k * n, (k + 1) * n)
            out.append(_seg(f"c{c}", c, k, max(0, own[0] - overlap), own[1], *own))
    return out


def test_time_segments_of_one_range_form_a_task():
    plan = _time_plan(4, 8)
    tasks = plan_tasks(plan, 2)
    assert len(tasks) == 8 and all(len(t.segments) == 4 for t in tasks)
    for k, t in enumerate(tasks):  # by start, cameras in input order
        assert [(s.camera, s.index) for s in t.segments] == [(f"c{c}", k) for c in range(4)]
        assert t.key == (t.segments[0].start, t.segments[0].stop)
    # every segment exactly once, never two segments of one camera in a task
    flat = [s for t in tasks for s in t.segments]
    assert sorted(flat, key=lambda s: (s.camera, s.index)) == sorted(
        plan, key=lambda s: (s.camera, s.index)
    )
    assert all(len({s.camera for s in t.segments}) == len(t.segments) for t in tasks)
    # one camera: one segment per task (today's behaviour)
    one = _time_plan(1, 6)
    assert _keys(plan_tasks(one, 2)) == [[("c0", k)] for k in range(6)]
    # fewer ranges than workers: a range is split so that every worker has a task
    assert _keys(plan_tasks(_time_plan(4, 1, overlap=0), 2)) == [
        [("c0", 0), ("c1", 0)],
        [("c2", 0), ("c3", 0)],
    ]


def test_ranges_that_differ_are_separate_tasks_and_resume_keeps_segment_kinds():
    # c1 is longer: its last segment has another stop than c0's
    plan = [
        _seg("c0", 0, 0, 0, 100),
        _seg("c0", 0, 1, 90, 200, 100, 200),
        _seg("c1", 1, 0, 0, 100),
        _seg("c1", 1, 1, 90, 230, 100, 230),
    ]
    assert _keys(plan_tasks(plan, 1)) == [[("c0", 0), ("c1", 0)], [("c0", 1)], [("c1", 1)]]
    # a resume with only c0's first segment left: still a time segment (not grouped with whole cameras)
    short = _seg("c2", 2, 0, 0, 80)
    tasks = plan_tasks([plan[0], short], 1, plan=plan + [short])
    assert _keys(tasks) == [[("c2", 0)], [("c0", 0)]]
    assert tasks[0].key == WHOLE and tasks[1].key == (0, 100)


@pytest.mark.parametrize("bad", [0, -1, True, 1.5, "2"])
def test_a_bad_cap_is_refused(bad):
    with pytest.raises(ValueError, match="cameras_per_task must be an integer >= 1"):
        plan_tasks([], 1, bad)


# ---- the engines on real footage ----------------------------------------------------------------------------
SEGMENT_FRAMES, OVERLAP = 10, 5


def _snapshot(out: Path) -> dict:
    db = sqlite3.connect(out / "tracks.db")
    try:
        tables = {
            t: db.execute(f"SELECT * FROM {t} ORDER BY 1, 2, 3").fetchall()
            for t in ("tracks", "recognitions", "tentative", "thumbnails", "cameras")
        }
    finally:
        db.close()
    # embeddings apart: the recogniser runs the faces of all the task's cameras in one bucket, which moves an
    # embedding by float rounding (up to 3e-5 measured; a plain multi-camera run does the same)
    recs = tables.pop("recognitions")
    return {
        **job_outputs(out),
        **tables,
        "recognitions": [r[:-1] for r in recs],
        "embeddings": _Close(
            np.stack([np.frombuffer(r[-1], "<f4") for r in recs]) if recs else None
        ),
    }


class _Close:
    """Equal when the arrays agree to 1e-4 (cosine-scale embeddings of unit norm)."""

    def __init__(self, value):
        self.value = value

    def __eq__(self, other):
        a, b = self.value, other.value
        if a is None or b is None:
            return a is b
        return a.shape == b.shape and bool(np.allclose(a, b, rtol=0, atol=1e-4))

    def __repr__(self):
        return f"_Close({None if self.value is None else self.value.shape})"


@pytest.fixture(scope="module")
def footage(weights_dir, tmp_path_factory):
    """camA, camB: 40 frames each (4 segments of 10 with 5 of overlap, the same ranges), camC: 24 frames (its
    ranges differ after the first); real 320x240 footage; a gallery of one person."""
    from jaxface.pipeline import FacePipeline

    root = tmp_path_factory.mktemp("tasks")
    cams = [
        _copy_frames(_clip("Aaron_Guiel"), root / "camA", 40),
        _copy_frames(_clip("Aishwarya_Rai"), root / "camB", 40),
        _copy_frames(_clip("Albert_Brooks"), root / "camC", 24),
    ]
    pipe = FacePipeline(None, weights_dir)
    return {"pipe": pipe, "cams": cams, "root": root}


@pytest.fixture(scope="module")
def one_per_segment(footage):
    """The reference: one camera per run_job (cameras_per_task=1), in segments and whole."""
    from jaxface.scale.local import run_segmented

    root, pipe, cams = footage["root"], footage["pipe"], footage["cams"]
    seg = run_segmented(
        pipe, cams, root / "ref_seg", segment_frames=SEGMENT_FRAMES, overlap=OVERLAP,
        progress=False, cameras_per_task=1,
    )  # fmt: skip
    whole = run_segmented(pipe, cams, root / "ref_whole", progress=False, cameras_per_task=1)
    assert seg["status"] == whole["status"] == "complete"
    return {"seg": _snapshot(root / "ref_seg"), "whole": _snapshot(root / "ref_whole")}


@pytest.fixture(scope="module")
def in_tasks(footage):
    from jaxface.scale.local import run_segmented

    root, pipe, cams = footage["root"], footage["pipe"], footage["cams"]
    seg = run_segmented(
        pipe, cams, root / "seg", segment_frames=SEGMENT_FRAMES, overlap=OVERLAP, progress=False
    )
    whole = run_segmented(pipe, cams, root / "whole", progress=False)
    return {"seg": (root / "seg", seg), "whole": (root / "whole", whole)}


@pytest.mark.slow
def test_segments_in_tasks_write_what_one_camera_per_segment_writes(one_per_segment, in_tasks):
    out, report = in_tasks["seg"]
    assert report["status"] == "complete" and report["errors"] == 0
    # camA and camB share every range: 4 tasks of 2 cameras; camC's first range is theirs, its second its own
    tasks = report["tasks"]
    assert [["camA", 0], ["camB", 0], ["camC", 0]] in tasks
    assert sum(len(t) > 1 for t in tasks) == 4 and len(tasks) == 5
    got = _snapshot(out)
    assert got["csv"] and got["recognitions"] and got["tracks"]  # not vacuous
    assert got == one_per_segment["seg"]


@pytest.mark.slow
def test_whole_cameras_in_one_task_write_the_plain_process_outputs(
    footage, one_per_segment, in_tasks, tmp_path
):
    from jaxface.run import run_to_directory

    out, report = in_tasks["whole"]
    assert report["status"] == "complete" and report["tasks"] == [
        [["camA", 0], ["camB", 0], ["camC", 0]]
    ]
    got = _snapshot(out)
    assert got == one_per_segment["whole"]
    run_to_directory(footage["pipe"], footage["cams"], tmp_path / "plain", progress=False)
    plain = _snapshot(tmp_path / "plain")
    assert got["csv"] == plain["csv"]
    assert got["identities"] == plain["identities"] and got["groups"] == plain["groups"]
    assert [r[:2] + r[3:] for r in got["tracks"]] == [r[:2] + r[3:] for r in plain["tracks"]]


@pytest.mark.slow
def test_each_camera_of_a_task_has_its_own_verified_segment(footage, in_tasks):
    out, _ = in_tasks["seg"]
    pipe = footage["pipe"]
    plan = plan_segments(footage["cams"], None, SEGMENT_FRAMES, OVERLAP, align=5)
    for seg in plan:
        folder = segment_dir(out, seg)
        assert is_done(out, seg, segment_fingerprint(pipe, seg)), seg
        summary = json.loads((folder / "summary.json").read_text())
        # a one-camera run's summary: only this camera, its own frames
        assert list(summary["cameras"]) == [seg.camera]
        done = json.loads((folder / DONE_FILE).read_text())
        assert done["report"]["camera_frames"] == seg.stop - seg.start
        db = sqlite3.connect(folder / "tracks.db")
        cams = {r[0] for r in db.execute("SELECT camera FROM recognitions")}
        db.close()
        assert cams <= {seg.camera}


@pytest.mark.slow
def test_resume_after_a_partial_run_of_a_task_runs_only_its_unfinished_segments(
    footage, one_per_segment, in_tasks, tmp_path
):
    from jaxface.scale.local import run_segmented

    out = tmp_path / "out"
    shutil.copytree(in_tasks["seg"][0], out)
    plan = {(s.camera, s.index): s for s in plan_segments(footage["cams"], None, 10, 5, align=5)}
    # a task killed mid-way: camA 1 has part of its rows and no marker, camB 1 of the same task no marker
    a1, b1, c1 = plan[("camA", 1)], plan[("camB", 1)], plan[("camC", 1)]
    csv_a = segment_dir(out, a1) / "camA.csv"
    csv_a.write_text("".join(csv_a.read_text().splitlines(True)[:3]))
    (segment_dir(out, a1) / DONE_FILE).unlink()
    (segment_dir(out, b1) / DONE_FILE).unlink()
    shutil.rmtree(segment_dir(out, c1))  # a task that never started
    for f in ("camA.csv", "camB.csv", "camC.csv", "summary.json", "tracks.db"):
        (out / f).unlink()
    report = run_segmented(
        footage["pipe"], footage["cams"], out, segment_frames=10, overlap=5, resume=True,
        progress=False,
    )  # fmt: skip
    assert report["status"] == "complete"
    assert report["segments_run"] == 3 and report["segments_kept"] == len(plan) - 3
    # the two unfinished segments of one range run together again
    assert report["tasks"] == [[["camA", 1], ["camB", 1]], [["camC", 1]]]
    assert _snapshot(out) == one_per_segment["seg"]


def _corrupt_copy(src: str, dst: Path, victims) -> list[Path]:
    shutil.copytree(src, dst)
    files = sorted(dst.iterdir())
    for k in victims:
        files[k].write_bytes(b"\xff\xd8\xff\xe0 not a jpeg")
    return [files[k] for k in victims]


@pytest.mark.slow
def test_a_corrupt_frame_in_one_camera_of_a_task_is_reported_with_the_rest_merged(
    footage, one_per_segment, tmp_path
):
    from jaxface.scale.local import run_segmented

    cams = footage["cams"]
    bad = tmp_path / "camB"
    victims = _corrupt_copy(
        cams[1], bad, [12]
    )  # frame 13: inside camB's second segment's own frames
    inputs = [cams[0], str(bad), cams[2]]
    kw = dict(segment_frames=10, overlap=5, progress=False)
    report = run_segmented(footage["pipe"], inputs, tmp_path / "tasks", **kw)
    ref = run_segmented(footage["pipe"], inputs, tmp_path / "ref", cameras_per_task=1, **kw)
    assert report["status"] == ref["status"] == "complete" and report["errors"] >= 1
    assert [["camA", 1], ["camB", 1]] in report["tasks"]  # the bad frame's segment ran in a task
    got, want = _snapshot(tmp_path / "tasks"), _snapshot(tmp_path / "ref")
    assert got["errors"] == want["errors"]
    assert any(
        victims[0].name in e["error"] and "unreadable frame" in e["error"] for e in got["errors"]
    ), got["errors"]
    # the other cameras of the task are untouched
    for cam in ("camA.csv", "camC.csv"):
        assert got["csv"][cam] == want["csv"][cam] == one_per_segment["seg"]["csv"][cam]
    # camB: the rows it gets in a segment of its own, byte for byte, none on the bad frame, rows after it (its
    # tracker waits for its next frame while the task's other cameras are stepped: tracking.hold_streams)
    assert got["csv"]["camB.csv"] == want["csv"]["camB.csv"]
    frames = [int(line.split(",")[0]) for line in got["csv"]["camB.csv"].decode().splitlines()]
    assert 13 not in frames and max(frames) == 40
    # whole cameras in one task are the plain job, bad frame included: byte-identical CSVs
    from jaxface.run import run_to_directory

    run_segmented(footage["pipe"], inputs, tmp_path / "whole", progress=False)
    run_to_directory(footage["pipe"], inputs, tmp_path / "plain", progress=False)
    whole, plain = _snapshot(tmp_path / "whole"), _snapshot(tmp_path / "plain")
    assert whole["csv"] == plain["csv"] and whole["errors"] == plain["errors"]


@pytest.mark.slow
def test_a_camera_that_cannot_be_opened_fails_its_own_segment_only(footage, tmp_path):
    cams = [str(tmp_path / c) for c in ("camA", "camB")]
    for src, dst in zip(footage["cams"], cams):
        _copy_frames(Path(src), Path(dst), 12)
    plan = plan_segments(cams, None, None, 0)
    shutil.rmtree(cams[1])  # gone between planning and running
    out = tmp_path / "out"
    report = run_task(footage["pipe"], plan, out)
    a, b = plan
    assert [r["status"] for r in report["segments"]] == ["complete", "failed"]
    assert is_done(out, a) and not is_done(out, b)
    assert not (segment_dir(out, b) / DONE_FILE).exists()
    summary = json.loads((segment_dir(out, b) / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert any("camB" in e["error"] and "no such file" in e["error"] for e in summary["errors"])
    rows = (segment_dir(out, a) / "camA.csv").read_text()
    assert rows.count("\n") > 0
    # the camera that ran: what it writes alone
    from jaxface.scale.segments import run_segment

    run_segment(footage["pipe"], a, tmp_path / "alone")
    assert rows == (segment_dir(tmp_path / "alone", a) / "camA.csv").read_text()


def test_a_task_refuses_two_segments_of_one_camera(tmp_path):
    segs = [_seg("c0", 0, 0, 0, 10), _seg("c0", 0, 1, 5, 20, 10, 20)]
    with pytest.raises(ValueError, match="at most one segment of each camera"):
        run_task(None, segs, tmp_path)


@pytest.mark.slow
def test_cameras_of_one_task_keep_their_own_automatic_scale(footage, tmp_path):
    """camA (320x240, faces ~42 px: scale 1) and camB shrunk to 128x96 at run time (faces ~25 px: scale 1.5) in one
    task: each camera runs at the scale it gets alone, and writes what it writes alone (rows, store, scale)."""
    from jaxface.scale.segments import run_segment

    small = tmp_path / "camB"
    small.mkdir()
    for f in sorted(Path(footage["cams"][1]).iterdir())[:16]:
        image = cv2.imread(str(f))
        cv2.imwrite(str(small / f.name), cv2.resize(image, (128, 96), interpolation=cv2.INTER_AREA))
    cam_a = tmp_path / "camA"
    _copy_frames(Path(footage["cams"][0]), cam_a, 16)
    plan = plan_segments([str(cam_a), str(small)], None, None, 0)
    pipe = footage["pipe"]
    assert pipe.config.scale is None  # the automatic scale
    report = run_task(pipe, plan, tmp_path / "task")
    assert [r["status"] for r in report["segments"]] == ["complete", "complete"]
    scales = [r["camera_scale"]["scale"] for r in report["segments"]]
    assert scales == [1.0, 1.5]  # two scales in one task: not vacuous
    for seg in plan:
        run_segment(pipe, seg, tmp_path / "alone")
        a, b = segment_dir(tmp_path / "task", seg), segment_dir(tmp_path / "alone", seg)
        assert (a / f"{seg.camera}.csv").read_bytes() == (b / f"{seg.camera}.csv").read_bytes()
        assert (a / f"{seg.camera}.csv").stat().st_size > 0
        done_a = json.loads((a / DONE_FILE).read_text())["report"]
        done_b = json.loads((b / DONE_FILE).read_text())["report"]
        assert done_a["camera_scale"] == done_b["camera_scale"]
        assert done_a["camera_frames"] == done_b["camera_frames"] == 16
        for table in ("cameras", "recognitions", "tentative"):
            rows = []
            for folder in (a, b):
                db = sqlite3.connect(folder / "tracks.db")
                rows.append(db.execute(f"SELECT * FROM {table} ORDER BY 1, 2, 3").fetchall())
                db.close()
            assert rows[0] == rows[1], (seg.camera, table)


def test_the_command_refuses_cameras_per_task_without_segments_or_ray(tmp_path, capsys):
    from jaxface.cli import main

    out = tmp_path / "o"
    base = ["track", str(tmp_path), "--out", str(out), "--weights", str(tmp_path / "no_weights")]
    assert main([*base, "--cameras-per-task", "2"]) == 2
    assert "--cameras-per-task needs --segment-frames or --ray/--workers" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # argparse: not an integer >= 1
        main([*base, "--segment-frames", "30", "--cameras-per-task", "0"])
    assert exit_info.value.code == 2
    assert not out.exists()


@pytest.mark.slow
def test_the_command_passes_cameras_per_task_to_the_plan(footage, weights_dir, tmp_path):
    """`jaxface track --segment-frames N --cameras-per-task 1`: every task holds one camera's segment; without the
    option the segments of one frame range share a task; the rows are the same."""
    import subprocess
    import sys

    weights, cams = weights_dir, footage["cams"][:2]

    def track(out, *extra):
        cmd = [sys.executable, "-m", "jaxface", "track", *cams, "--weights", str(weights)]
        cmd += ["--out", str(tmp_path / out), "--segment-frames", "20", "--overlap", "5", "--quiet"]
        done = subprocess.run([*cmd, *extra], capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        summary = json.loads((tmp_path / out / "summary.json").read_text())
        return summary["run"]["tasks"]

    assert all(len(t) == 1 for t in track("one", "--cameras-per-task", "1"))
    assert max(len(t) for t in track("all")) == 2
    assert job_outputs(tmp_path / "one")["csv"] == job_outputs(tmp_path / "all")["csv"]
