"""A job never writes over or deletes one of its own inputs, whatever --force, --resume and --video say
(the run-folder safety issue, item 1): the input may sit inside the output folder."""

import hashlib
import os
import shutil
from pathlib import Path

import pytest
from conftest import require_shared

from jaxface.cli import main
from jaxface.rundir import InputGuard
from jaxface.runner import DirectorySink, OutputError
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
    (d / ".jaxface_online" / "x.mp4").symlink_to(d / "cam.mp4")
    before = _tree(d)
    _prepare_folder(d, ["cam"], {}, resume=False, force=True, inputs=[str(d / "cam.mp4")])
    assert not (d / "cam.csv").exists()
    assert _tree(d)["cam.mp4"] == before["cam.mp4"]
    assert (d / ".jaxface_online").is_dir()  # it holds (a link to) an input: left alone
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
