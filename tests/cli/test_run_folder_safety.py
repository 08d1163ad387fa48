"""A job never writes over or deletes one of its own inputs, whatever --force, --resume and --video say
(the run-folder safety issue, item 1): the input may sit inside the output folder."""

import hashlib
import os
import shutil
from pathlib import Path

import pytest
from conftest import require_shared

from jaxface.cli import main
from jaxface.job.sinks import DirectorySink
from jaxface.rundir import InputGuard, OutputError, claim_outputs, record_outputs
from jaxface.scale.local import _prepare_folder
from jaxface.video import SourceInfo


def _tree(root: Path) -> dict:
    """Every file under ``root`` with its sha256 (what a test checks is unchanged)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def clip_in_folder(tmp_path):
    """``tmp/d/cam.mp4``: a real video inside what will be the output folder, and a file beside ``d``."""
    d = tmp_path / "d"
    d.mkdir()
    shutil.copyfile(require_shared("data", "videos", "fr_short_hamilton_clip.mp4"), d / "cam.mp4")
    (tmp_path / "beside.txt").write_text("not the job's")
    return d


def test_guard_knows_files_links_and_folders(tmp_path):
    video = tmp_path / "v.mp4"
    video.write_bytes(b"x")
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "0001.jpg").write_bytes(b"y")
    os.link(video, tmp_path / "hard.mp4")
    os.symlink(video, tmp_path / "soft.mp4")
    other = tmp_path / "other.csv"
    other.write_text("z")
    guard = InputGuard([str(video), frames, object()])  # an in-memory camera is nobody's file
    assert guard.protects(video) and guard.protects(tmp_path / "hard.mp4")
    assert guard.protects(tmp_path / "soft.mp4")
    assert guard.protects(frames) and guard.protects(frames / "0001.jpg")
    assert guard.protects(frames / "not_yet.csv")  # inside an input folder, existing or not
    assert not guard.protects(other) and not guard.protects(tmp_path / "frames2")
    assert guard.holds_input(tmp_path) and not guard.holds_input(tmp_path / "nothing")
    message = guard.problem([other, tmp_path / "hard.mp4"])
    assert "hard.mp4" in message and "would overwrite an input" in message
    assert guard.problem([other]) is None


def _info(path: Path) -> SourceInfo:
    return SourceInfo("cam", str(path), "video", 25.0, 10, 4, 4)


def test_force_never_deletes_an_input_named_like_an_earlier_output(clip_in_folder):
    d = clip_in_folder
    (d / "summary.json").write_text('{"cameras": {"cam": {}}}')  # an earlier run had a camera "cam"
    (d / "cam.csv").write_text("1,1\n")
    # its manifest even lists the video (as if an earlier --video run had written d/cam.mp4): still an input now
    claim_outputs(d, ["summary.json", "cam.csv", "cam.mp4"])
    before = _tree(d)
    sink = DirectorySink(d, force=True)
    sink.begin([_info(d / "cam.mp4")], {}, resume=False)
    sink.finish("complete", {})
    assert (d / "cam.mp4").is_file()
    assert _tree(d)["cam.mp4"] == before["cam.mp4"]  # the input is untouched
    assert (d / "cam.csv").read_text() == ""  # the earlier run's CSV was replaced


@pytest.mark.parametrize("resume", [False, True])
def test_annotated_video_over_its_own_input_is_refused(clip_in_folder, resume):
    d = clip_in_folder
    before = _tree(d.parent)
    with pytest.raises(OutputError, match="would overwrite an input"):
        DirectorySink(d, video=True, force=not resume).begin(
            [_info(d / "cam.mp4")], {}, resume=resume
        )
    assert _tree(d.parent) == before


def test_segmented_force_keeps_inputs(clip_in_folder):
    d = clip_in_folder
    (d / "cam.csv").write_text("old\n")
    (d / ".jaxface_online").mkdir()
    (d / ".jaxface_online" / "cam.csv").write_text("old\n")
    claim_outputs(d, ["cam.csv", "cam.mp4", ".jaxface_online"])  # the input listed too: still kept
    record_outputs(d)
    before = _tree(d)
    _prepare_folder(d, ["cam"], {}, resume=False, force=True, inputs=[str(d / "cam.mp4")])
    assert not (d / "cam.csv").exists() and not (d / ".jaxface_online").exists()
    assert _tree(d)["cam.mp4"] == before["cam.mp4"]
    frames = d / "frames"
    frames.mkdir()
    with pytest.raises(OutputError, match="would overwrite an input"):
        _prepare_folder(d, ["frames"], {}, resume=False, force=True, inputs=[str(d)])


def test_the_issue_repro_loses_nothing(clip_in_folder, weights_dir, capsys):
    """``jaxface track d/cam.mp4 --out d --force`` and ``--resume --video`` on the same folder."""
    d = clip_in_folder
    before = _tree(d.parent)
    common = ["track", str(d / "cam.mp4"), "--out", str(d), "--weights", str(weights_dir)]
    common += ["--max-frames", "3", "--quiet"]
    assert main([*common, "--force", "--video"]) == 2
    assert "would overwrite an input" in capsys.readouterr().err
    assert _tree(d.parent) == before
    assert main([*common, "--resume", "--video"]) == 2
    assert "would overwrite an input" in capsys.readouterr().err
    assert _tree(d.parent) == before
    # without --video the job runs next to its input and leaves it as it was
    assert main([*common, "--force"]) == 0
    after = _tree(d.parent)
    assert after["d/cam.mp4"] == before["d/cam.mp4"]
    assert after["beside.txt"] == before["beside.txt"]
    assert "d/cam.csv" in after


# ---- a run folder is untrusted input: paths, links, sizes and types (items 2, 3, 6, 7) ----------------------------
@pytest.fixture(scope="module")
def finished_run(weights_dir, tmp_path_factory):
    """One small finished run (12 real frames, no gallery: everyone grouped), copied by each test."""
    from conftest import copy_frames, youtube_clip

    from jaxface.pipeline import FacePipeline

    root = tmp_path_factory.mktemp("finished")
    cam = copy_frames(youtube_clip("Aaron_Guiel"), root / "camA", 12)
    out = root / "run"
    report = FacePipeline(None, weights_dir).run([cam], out, progress=False)
    assert report["status"] == "complete"
    return out, cam


def _copy_run(finished_run, tmp_path) -> Path:
    """``tmp/box/run``: a copy of the finished run, with a sibling ``tmp/box/other`` a test may point at."""
    box = tmp_path / "box"
    shutil.copytree(finished_run[0], box / "run", symlinks=True)
    (box / "other").mkdir()
    (box / "other" / "camA.csv").write_text("1,1,0,0,1,1,1,-1,-1,-1,someone,1\n")
    (box / "evil").write_text("outside")
    return box / "run"


def _relabel_refused(run: Path, capsys, *expected) -> None:
    box = run.parent
    before = _tree(box)
    assert main(["relabel", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for text in expected:
        assert text in err, (text, err)
    assert _tree(box) == before  # nothing inside or beside the run changed


def test_a_batch_plan_naming_a_path_outside_moves_nothing(finished_run, tmp_path, capsys):
    import json

    from jaxface.batch import recover
    from jaxface.rundir import RunFolderError

    run = _copy_run(finished_run, tmp_path)
    pending = run / ".jaxface_batch"
    pending.mkdir()
    (pending / "x").write_text("pending")
    db = __import__("sqlite3").connect(run / "tracks.db")
    batch_id = dict(db.execute("SELECT key, value FROM meta"))["batch_id"]
    db.close()
    for name in ("../evil", "/etc/passwd", "a/../../evil", 7):
        (pending / "batch.json").write_text(json.dumps({"id": batch_id, "files": ["x", name]}))
        before = _tree(run.parent)
        with pytest.raises(RunFolderError):
            recover(run)
        assert _tree(run.parent) == before


def test_summary_csv_names_and_links_are_refused(finished_run, tmp_path, capsys):
    import json

    run = _copy_run(finished_run, tmp_path)
    summary = json.loads((run / "summary.json").read_text())
    for csv in ("../other/camA.csv", str(run.parent / "other" / "camA.csv"), 3, "camB.csv"):
        bad = json.loads(json.dumps(summary))
        bad["cameras"]["camA"]["csv"] = csv
        (run / "summary.json").write_text(json.dumps(bad))
        _relabel_refused(run, capsys, "cameras['camA'].csv")
    (run / "summary.json").write_text(json.dumps(summary))
    # the right name, but a link to another run's CSV: never rewritten through
    (run / "camA.csv").unlink()
    (run / "camA.csv").symlink_to(run.parent / "other" / "camA.csv")
    _relabel_refused(run, capsys, "symbolic link")


def test_a_store_or_summary_that_is_a_link_or_not_a_file_is_refused(finished_run, tmp_path, capsys):
    run = _copy_run(finished_run, tmp_path)
    shutil.copyfile(run / "tracks.db", run.parent / "other" / "tracks.db")
    (run / "tracks.db").unlink()
    (run / "tracks.db").symlink_to(run.parent / "other" / "tracks.db")
    _relabel_refused(run, capsys, "symbolic link")
    run = _copy_run(finished_run, tmp_path / "2")
    (run / "summary.json").unlink()
    (run / "summary.json").symlink_to("/dev/zero")  # would grow to all memory if read
    _relabel_refused(run, capsys, "symbolic link")
    (run / "summary.json").unlink()
    os.mkfifo(run / "summary.json")  # would block forever if opened for reading
    _relabel_refused(run, capsys, "not a regular file")


def test_an_oversized_or_deeply_nested_summary_is_refused(finished_run, tmp_path, capsys):
    from jaxface.rundir import MAX_SUMMARY_BYTES

    run = _copy_run(finished_run, tmp_path)
    with open(run / "summary.json", "r+b") as f:
        f.truncate(MAX_SUMMARY_BYTES + 1)  # sparse: refused by its size, before a byte is read
    _relabel_refused(run, capsys, "more than a jaxface run writes")
    (run / "summary.json").write_text("[" * 100_000 + "]" * 100_000)
    _relabel_refused(run, capsys, "nested too deeply")
    (run / "summary.json").write_text('{"cameras": [1, 2]}')
    _relabel_refused(run, capsys, "cameras")


@pytest.mark.parametrize(
    "column, value",
    [("embedding", "'text'"), ("embedding", "x'00'"), ("step", "'five'"), ("quality", "'good'")],
)
def test_tampered_store_values_are_a_clear_error(finished_run, tmp_path, capsys, column, value):
    import sqlite3

    run = _copy_run(finished_run, tmp_path)
    db = sqlite3.connect(run / "tracks.db")
    with db:
        db.execute(f"UPDATE recognitions SET {column} = {value} WHERE rowid = 1")
    db.close()
    _relabel_refused(run, capsys, "recognition")


def test_resume_never_writes_through_a_linked_csv_or_checkpoint(finished_run, tmp_path, capsys):
    from jaxface.rundir import ResumeError

    run = _copy_run(finished_run, tmp_path)
    # this job's own fingerprint: only the link differs from a resumable folder
    meta = {"fingerprint": DirectorySink(run).load_checkpoint()[0]["fingerprint"]}
    outside = run.parent / "other" / "camA.csv"
    (run / "camA.csv").unlink()
    (run / "camA.csv").symlink_to(outside)
    before = _tree(run.parent)
    info = SourceInfo("camA", finished_run[1], "frames", 25.0, 12, 240, 320)
    with pytest.raises(ResumeError, match="symbolic link"):
        DirectorySink(run).begin([info], meta, resume=True)
    assert _tree(run.parent) == before
    run = _copy_run(finished_run, tmp_path / "2")
    ck = run / ".jaxface_checkpoint"
    shutil.move(ck, run.parent / "other" / "ck")
    ck.symlink_to(run.parent / "other" / "ck")
    before = _tree(run.parent)
    with pytest.raises(ResumeError, match="symbolic link"):
        DirectorySink(run).begin([info], meta, resume=True)
    # --force removes the link itself, never the linked folder's files
    sink = DirectorySink(run, force=True)
    sink.begin([info], {}, resume=False)
    sink.finish("complete", {})
    assert not ck.is_symlink() or not ck.exists()
    assert _tree(run.parent / "other") == {
        k.removeprefix("other/"): v for k, v in before.items() if k.startswith("other/")
    }


def test_a_linked_segment_folder_is_never_emptied(tmp_path):
    from jaxface.scale.segments import Segment, segment_dir

    out = tmp_path / "out"
    (out / ".jaxface_segments").mkdir(parents=True)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep")
    (out / ".jaxface_segments" / "cam").symlink_to(victim)
    seg = Segment("cam", 0, "cam.mp4", 0, 0, 10, 0, 10)
    with pytest.raises(OutputError, match="symbolic link"):
        segment_dir(out, seg)
    assert (victim / "precious.txt").read_text() == "keep"


# ---- --force deletes only what a run of this folder provably wrote (item 9) ---------------------------------------
def test_force_refuses_files_no_jaxface_run_wrote(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"mine": true}')
    (out / "tracks.db").write_bytes(b"my own database")
    (out / "notes.txt").write_text("mine")
    before = _tree(tmp_path)
    info = SourceInfo("cam", "cam.mp4", "video", 25.0, 10, 4, 4)
    with pytest.raises(OutputError, match="summary.json, tracks.db"):
        DirectorySink(out, force=True).begin([info], {}, resume=False)
    assert _tree(tmp_path) == before  # nothing was deleted


def test_force_refuses_a_user_file_inside_a_jaxface_folder(tmp_path):
    out = tmp_path / "out"
    (out / ".jaxface_online").mkdir(parents=True)
    claim_outputs(out, [".jaxface_online"])  # a run wrote the folder and recorded what was in it
    record_outputs(out)
    (out / ".jaxface_online" / "mine.txt").write_text("the batch pass would delete this folder")
    before = _tree(tmp_path)
    info = SourceInfo("cam", "cam.mp4", "video", 25.0, 10, 4, 4)
    with pytest.raises(OutputError, match="mine.txt"):
        DirectorySink(out, force=True).begin([info], {}, resume=False)
    assert _tree(tmp_path) == before


def test_force_keeps_a_file_changed_since_the_run_wrote_it(
    finished_run, tmp_path, weights_dir, capsys
):
    run = _copy_run(finished_run, tmp_path)
    args = ["track", finished_run[1], "--out", str(run), "--weights", str(weights_dir)]
    args += ["--max-frames", "4", "--quiet", "--force"]
    (run / "camA.csv").write_text((run / "camA.csv").read_text() + "my edit\n")
    before = _tree(run.parent)
    assert main(args) == 2
    assert "camA.csv (changed since jaxface wrote it)" in capsys.readouterr().err
    assert _tree(run.parent) == before
    # as the run left it, every file is provably the run's: --force starts again
    shutil.rmtree(run.parent)
    run = _copy_run(finished_run, tmp_path)
    (run / "notes.txt").write_text("mine")
    assert main(args) == 0
    assert (run / "notes.txt").read_text() == "mine"
    assert sum(1 for _ in open(run / "camA.csv")) > 0


# ---- inputs that are not files, and more cameras than memory (item 12) ---------------------------------------------
def test_a_fifo_or_device_input_is_named_as_such(tmp_path):
    from jaxface.video import SourceError, open_source

    os.mkfifo(tmp_path / "cam.mp4")  # opening it for reading would block forever
    for path in (tmp_path / "cam.mp4", Path("/dev/zero")):
        with pytest.raises(SourceError, match="not a regular file"):
            open_source(str(path), "cam")
    with pytest.raises(SourceError, match="no such file"):
        open_source(str(tmp_path / "missing.mp4"), "cam")


def test_more_cameras_than_memory_is_said_before_the_first_step(capsys):
    from jaxface.job.cameras import warn_memory

    warn_memory([SourceInfo(f"c{k}", f"c{k}", "video", 25.0, 10, 240, 320) for k in range(4)])
    assert capsys.readouterr().err == ""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    side = int((total / 200 / 10 / 3) ** 0.5) + 8  # 200 cameras whose frames take all of memory
    warn_memory([SourceInfo(f"c{k}", f"c{k}", "video", 25.0, 10, side, side) for k in range(200)])
    err = capsys.readouterr().err
    assert "200 cameras" in err and "--cameras-per-task" in err
