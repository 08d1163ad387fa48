"""jaxface.scale.segments: planning, frame-exact ranges, and the job in time segments against one run of the whole
cameras on real footage (ids consistent per camera, rows differing only where explained, a corrupt frame inside a
segment, a segment that did not complete)."""

import json
import shutil
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import csv_track_rows

from jaxface.rundir import JobError, OutputError, ResumeError
from jaxface.scale.segments import (
    SEGMENTS_DIR,
    RangeSource,
    Segment,
    is_done,
    merge_segments,
    plan_segments,
    read_done,
    segment_dir,
)
from jaxface.video import open_source
from tracking.stitch import compare_tracks


def _folder(path: Path, n: int, size=(24, 32)) -> Path:
    path.mkdir(parents=True)
    for k in range(n):
        frame = np.full((*size, 3), k % 256, np.uint8)
        cv2.imwrite(str(path / f"{k:04d}.png"), frame)
    return path


# ---- planning ------------------------------------------------------------------------------------------------------
def test_plan_owns_every_frame_once_and_overlaps_the_segment_before(tmp_path):
    cam = _folder(tmp_path / "cam", 23)
    segs = plan_segments([str(cam)], None, 10, 3)
    assert [(s.start, s.stop, s.own_start, s.own_stop) for s in segs] == [
        (0, 10, 0, 10),
        # the 3-frame tail (not longer than the overlap) joins the segment before it
        (7, 23, 10, 23),
    ]
    assert {s.camera for s in segs} == {"cam"} and [s.index for s in segs] == [0, 1]
    # aligned starts: detector and periodic recognition on the frames of one whole run (lcm 5 here)
    segs = plan_segments([str(cam)], None, 8, 2, align=5)
    assert [s.start for s in segs] == [0, 5, 10]
    assert all(s.start % 5 == 0 for s in segs)
    owned = [f for s in segs for f in range(s.own_start, s.own_stop)]
    assert owned == list(range(23))
    # whole cameras
    assert plan_segments([str(cam)], ["x"], None, 0) == [Segment("x", 0, str(cam), 0, 0, 23, 0, 23)]


def test_bad_plans_are_clear_errors(tmp_path):
    cam = _folder(tmp_path / "cam", 12)
    with pytest.raises(JobError, match=r"overlap \(10 frames\) must be shorter than a segment"):
        plan_segments([str(cam)], None, 10, 10)
    with pytest.raises(JobError, match="overlap must be an integer >= 0, got -1"):
        plan_segments([str(cam)], None, 10, -1)
    with pytest.raises(JobError, match="segment_frames must be an integer >= 1, got 0"):
        plan_segments([str(cam)], None, 0, 0)
    with pytest.raises(JobError, match="segment_frames must be an integer >= 1, got True"):
        plan_segments([str(cam)], None, True, 0)
    with pytest.raises(JobError, match="aligned to a multiple of 7 frames"):
        plan_segments([str(cam)], None, 4, 3, align=7)
    with pytest.raises(JobError, match="given twice"):
        plan_segments([str(cam), str(cam)], None, 5, 1)
    missing = tmp_path / "missing.mp4"
    with pytest.raises(JobError, match="missing.mp4: no such file"):
        plan_segments([str(cam), str(missing)], None, 5, 1)
    errors = []
    segs = plan_segments([str(cam), str(missing)], None, 5, 1, errors=errors)
    assert {s.camera for s in segs} == {"cam"}  # the rest is planned
    assert errors == [("missing", f"{missing}: no such file or folder")]


def _video(path: Path, n: int) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25, (64, 48))
    for k in range(n):
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[:, : (k % 60) + 1] = 255  # a bar as long as the frame number: any shifted frame shows
        frame[: k % 48, :, 2] = 128
        writer.write(frame)
    writer.release()
    return path


def test_a_frame_range_of_a_video_is_frame_exact(tmp_path):
    path = _video(tmp_path / "clip.mp4", 40)
    whole = [f for _, f, _ in open_source(str(path), "clip").frames()]
    assert len(whole) == 40
    seg = Segment("clip", 0, str(path), 1, 17, 29, 20, 29)
    src = RangeSource(open_source(str(path), "clip"), 17, 29, seg)
    got = list(src.frames())
    # absolute indices: the rows carry camera frame numbers
    assert [i for i, _, _ in got] == list(range(17, 29))
    for i, frame, err in got:
        assert err is None and np.array_equal(frame, whole[i]), i
    # a resume of the job inside the range counts steps from the range's start
    assert [i for i, _, _ in src.frames(5)] == list(range(22, 29))
    assert [i for i, _, _ in src.frames(0, 3)] == [
        17,
        18,
        19,
    ]  # a probe of the range's first frames
    open_ended = RangeSource(open_source(str(path), "clip"), 30, None, seg)
    assert [i for i, _, _ in open_ended.frames(0, 4)] == [30, 31, 32, 33]
    assert [i for i, _, _ in open_ended.frames()] == list(range(30, 40))
    # the planned frame count of a video is its decoded one
    assert plan_segments([str(path)], None, 25, 5)[-1].stop == 40


def test_a_range_of_a_raw_h265_stream_is_frame_exact(shared):
    path = shared("data", "mot17", "MOT17-13", "video_960x540.h265")
    src = open_source(str(path), "m")
    # the stream states no usable count: it is counted by decoding
    assert src.info.num_frames is None
    whole = [f for _, f, _ in src.frames(0, 64)]
    seg = Segment("m", 0, str(path), 1, 50, 64, 55, 64)
    got = list(RangeSource(open_source(str(path), "m"), 50, 64, seg).frames())
    assert [i for i, _, _ in got] == list(range(50, 64))
    assert all(np.array_equal(f, whole[i]) for i, f, _ in got)


# ---- the job on real footage -------------------------------------------------------------------------------------
SEGMENT_FRAMES, OVERLAP = 60, 15


def _enrol(pipe, path, items):
    from jaxface.gallery import Gallery

    g = Gallery.create(path, pipe.recognizer.identity)
    for k, (name, image) in enumerate(items):
        det = pipe.detector.detect([image])[0]
        big = int(
            np.argmax((det.boxes[:, 2] - det.boxes[:, 0]) * (det.boxes[:, 3] - det.boxes[:, 1]))
        )
        g.add_photo(
            name, pipe.recognizer.embed_image(image, det.landmarks[big : big + 1])[0], f"{k}"
        )
    g.close()
    return path


_rows = csv_track_rows


@pytest.fixture(scope="module")
def runs(weights_dir, tmp_path_factory):
    """Two cameras: a video (the first 100 frames of the hamilton clip, written at run time: 2 segments) and the
    Aishwarya_Rai/0 frame folder (76 frames: 2 segments), once as one run of the whole cameras and once in segments
    of 60 frames with 15 frames of overlap; a gallery of Lin-Manuel Miranda (one frame of the clip) and Aishwarya
    Rai (three of her frames)."""
    from conftest import require_shared

    from jaxface.images import read_image
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_to_directory
    from jaxface.scale.local import run_segmented

    source = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    clip = require_shared("data", "youtube_faces", "Aishwarya_Rai", "0")
    root = tmp_path_factory.mktemp("segments")
    video = root / "hamilton100.mp4"
    cap = cv2.VideoCapture(str(source))
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 29.97, (640, 360))
    lin = None
    for k in range(131):
        frame = cap.read()[1]
        if k < 100:
            writer.write(frame)
        lin = frame
    writer.release()
    cap.release()
    pipe = FacePipeline(None, weights_dir)
    frames = sorted(clip.iterdir())
    gallery = _enrol(
        pipe,
        root / "g.db",
        [("lin_manuel_miranda", lin)]
        + [("aishwarya_rai", read_image(frames[k])[0]) for k in (0, 3, 6)],
    )
    pipe = FacePipeline(gallery, weights_dir)
    inputs = [str(video), str(clip)]
    whole = run_to_directory(pipe, inputs, root / "whole", progress=False)
    seg = run_segmented(
        pipe, inputs, root / "seg", segment_frames=SEGMENT_FRAMES, overlap=OVERLAP, progress=False
    )
    return {
        "pipe": pipe,
        "inputs": inputs,
        "root": root,
        "whole": (root / "whole", whole),
        "seg": (root / "seg", seg),
    }


@pytest.mark.slow
def test_segments_read_like_one_run(runs):
    out_w, rep_w = runs["whole"]
    out_s, rep_s = runs["seg"]
    assert rep_w["status"] == rep_s["status"] == "complete"
    assert rep_s["errors"] == 0
    summary_w = json.loads((out_w / "summary.json").read_text())
    summary_s = json.loads((out_s / "summary.json").read_text())
    assert summary_s["status"] == "complete"
    assert list(summary_s["cameras"]) == list(summary_w["cameras"])
    cams = list(summary_w["cameras"])
    segments = summary_s["run"]["segments"]
    assert [sum(1 for s in segments if s["camera"] == c) for c in cams] == [2, 2]
    for cam in cams:
        (a, names_a), (b, names_b) = _rows(out_w, cam), _rows(out_s, cam)
        cmp = compare_tracks(a, b, reference_labels=names_a, other_labels=names_b)
        boundaries = [s["own_start"] + 1 for s in segments if s["camera"] == cam and s["index"] > 0]
        # ids consistent per camera: one row per id and frame, ids from 1
        assert len(set(zip(b.frames.tolist(), b.ids.tolist()))) == len(b.frames)
        assert b.ids.min() >= 1
        # stitching adds fewer id switches than it has boundaries (measured: none here) and joins no two tracks
        assert cmp["added_id_switches"] < len(boundaries), cmp
        assert cmp["id_joins"] == {}, cmp
        # the rows differ only right after a boundary: a track reborn in the overlap has another Kalman history
        # (its boxes move by a few px: max_box_deviation) and can be confirmed a frame earlier or later
        for f in cmp["only_reference_frames"] + cmp["only_other_frames"]:
            assert any(0 <= f - s < OVERLAP for s in boundaries), (cam, f, cmp)
        assert cmp["matched"] >= 0.98 * len(a.frames), cmp
        # identity evidence merged before the batch pass: the same final names on the matched rows
        assert cmp["label_differences"] == 0, cmp
    assert summary_s["identities"].keys() == summary_w["identities"].keys()
    assert (out_s / "report.html").is_file()


@pytest.mark.slow
def test_merged_store_holds_each_segments_own_recognitions_under_the_merged_ids(runs):
    out_s, _ = runs["seg"]
    out_w, _ = runs["whole"]
    db = sqlite3.connect(out_s / "tracks.db")
    tracks = {
        (c, t): ident for c, t, ident in db.execute("SELECT camera, track_id, identity FROM tracks")
    }
    recs = list(db.execute("SELECT camera, track_id, step, frame FROM recognitions"))
    db.close()
    # frames and steps are the camera's, not the segment's
    assert all(f == s + 1 for _, _, s, f in recs)
    for cam in ("hamilton100", "Aishwarya_Rai_0"):
        b, names = _rows(out_s, cam)
        # every CSV track in the store
        assert {t for (c, t) in tracks if c == cam} == set(b.ids.tolist())
        # the final name of every row is its track's
        assert all(tracks[(cam, t)] == n for t, n in zip(b.ids.tolist(), names))
    # no recognition twice (the overlap's frames belong to one segment only)
    assert len(set(recs)) == len(recs)
    # aligned starts: the recognitions of reported tracks land on the frames of the whole run (a single run also
    # keeps those of tracks never reported; the merged store has the reported tracks' only)
    db = sqlite3.connect(out_w / "tracks.db")
    reported = {(c, t) for c, t in db.execute("SELECT camera, track_id FROM tracks")}
    whole_frames = {
        (c, f)
        for c, t, f in db.execute("SELECT camera, track_id, frame FROM recognitions")
        if (c, t) in reported
    }
    db.close()
    seg_frames = {(c, f) for c, _, _, f in recs}
    common = seg_frames & whole_frames
    assert len(common) >= 0.9 * len(whole_frames), (
        sorted(whole_frames - seg_frames),
        sorted(seg_frames - whole_frames),
    )


@pytest.mark.slow
def test_done_markers_are_verified_and_a_failed_segment_is_reported_with_the_rest_merged(
    runs, tmp_path
):
    from jaxface.job.checkpoint import pipeline_metadata
    from jaxface.scale.segments import DONE_FILE

    out_s, _ = runs["seg"]
    out = tmp_path / "copy"
    shutil.copytree(out_s, out)
    plan = [Segment(**{k: s[k] for k in Segment.__dataclass_fields__}) for s in _plan(out)]
    assert all(is_done(out, s) for s in plan)
    failed = next(s for s in plan if s.camera == "hamilton100" and s.index == 0)
    # a changed file in a segment folder: not done any more
    csv_path = segment_dir(out, failed) / f"{failed.camera}.csv"
    csv_path.write_text(csv_path.read_text() + "\n")
    assert not is_done(out, failed) and read_done(out, failed) is None
    # a fingerprint of another job: not done
    first = plan[-1]
    assert is_done(out, first)
    assert not is_done(out, first, {"job": {"other": 1}, "segment": {}})
    # the segment's marker gone (it failed): merged with the rest, the gap reported, exit non-zero
    (segment_dir(out, failed) / DONE_FILE).unlink()
    report = merge_segments(pipeline_metadata(runs["pipe"]), plan, out)
    assert report["errors"] >= 1
    summary = json.loads((out / "summary.json").read_text())
    messages = [e["error"] for e in summary["errors"]]
    assert any(
        f"segment 0 (frames 1-{failed.own_stop}) did not complete" in m
        and "missing from the outputs" in m
        for m in messages
    ), messages
    b, _ = _rows(out, failed.camera)
    frames = set(b.frames.tolist())
    # its frames are missing, the camera's next segment and the other camera are there
    assert not frames & set(range(1, failed.own_stop + 1))
    assert frames & set(range(failed.own_stop + 1, 101))
    other, _ = _rows(out, "Aishwarya_Rai_0")
    clean, _ = _rows(out_s, "Aishwarya_Rai_0")
    assert np.array_equal(other.frames, clean.frames) and np.array_equal(other.ids, clean.ids)
    assert b.ids.min() >= 1


def _plan(out: Path):
    return json.loads((out / "summary.json").read_text())["run"]["segments"]


@pytest.mark.slow
def test_a_corrupt_frame_inside_a_segment_is_reported_and_the_rest_processed(runs, tmp_path):
    from jaxface.scale.local import run_segmented

    clip = Path(runs["inputs"][1])
    bad = tmp_path / "Aishwarya_Rai" / "0"
    shutil.copytree(clip, bad)
    frames = sorted(bad.iterdir())
    victim = frames[66]  # inside the second segment's own frames (61-76)
    victim.write_bytes(b"\xff\xd8\xff\xe0 not a jpeg")
    out = tmp_path / "out"
    report = run_segmented(
        runs["pipe"],
        [str(bad)],
        out,
        segment_frames=SEGMENT_FRAMES,
        overlap=OVERLAP,
        progress=False,
    )
    assert report["status"] == "complete" and report["errors"] >= 1
    summary = json.loads((out / "summary.json").read_text())
    assert any(
        victim.name in e["error"] and "unreadable frame" in e["error"] for e in summary["errors"]
    )
    b, _ = _rows(out, "Aishwarya_Rai_0")
    assert 67 not in set(b.frames.tolist())  # the corrupt frame has no row
    assert {68, 76} <= set(b.frames.tolist())  # the frames after it are processed
    clean, _ = _rows(runs["seg"][0], "Aishwarya_Rai_0")
    keep = clean.frames < 61  # the first segment is untouched
    assert np.array_equal(b.frames[b.frames < 61], clean.frames[keep])
    assert np.array_equal(b.boxes[b.frames < 61], clean.boxes[keep])


def test_the_command_refuses_bad_segment_options_before_loading_models(tmp_path, capsys):
    from jaxface.cli import main

    cam = _folder(tmp_path / "cam", 5)
    weights = (
        tmp_path / "no_weights"
    )  # nothing to load: a refusal after loading would name the weights
    out = tmp_path / "o"
    base = ["track", str(cam), "--out", str(out), "--weights", str(weights)]
    assert main(base + ["--overlap", "3"]) == 2
    assert "--overlap needs --segment-frames" in capsys.readouterr().err
    assert main(base + ["--segment-frames", "10", "--overlap", "10"]) == 2
    assert (
        "--overlap (10 frames) must be less than --segment-frames (10)" in capsys.readouterr().err
    )
    assert main(base + ["--segment-frames", "20"]) == 2  # the default overlap, 25 frames
    assert "--overlap (25 frames)" in capsys.readouterr().err
    assert not out.exists()


def test_resume_refuses_another_jobs_folder(tmp_path):
    from jaxface.rundir import claim_outputs, record_outputs
    from jaxface.scale.local import _prepare_folder

    out = tmp_path / "o"
    (out / SEGMENTS_DIR).mkdir(parents=True)
    (out / SEGMENTS_DIR / "job.json").write_text(json.dumps({"overlap": 5}))
    with pytest.raises(ResumeError, match="overlap: checkpoint 5, now 6"):
        _prepare_folder(out, ["cam"], {"overlap": 6}, resume=True, force=False)
    with pytest.raises(OutputError, match="is not empty"):
        _prepare_folder(out, ["cam"], {"overlap": 6}, resume=False, force=False)
    (out / "cam.csv").write_text("")
    (out / "notes.txt").write_text("mine")
    # files no jaxface run of this folder is known to have written are never deleted
    with pytest.raises(OutputError, match="cam.csv"):
        _prepare_folder(out, ["cam"], {"overlap": 6}, resume=False, force=True)
    assert (out / "cam.csv").exists()
    claim_outputs(out, ["cam.csv", SEGMENTS_DIR])  # as a run writes them
    record_outputs(out)
    _prepare_folder(out, ["cam"], {"overlap": 6}, resume=False, force=True)
    # only jaxface outputs are removed
    assert sorted(p.name for p in out.iterdir()) == [".jaxface_manifest.json", "notes.txt"]
