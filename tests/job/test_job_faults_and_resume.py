"""The multi-camera job under hostile conditions (issue 10): colliding camera names, odd frames, kills and
interrupts at every checkpoint step, resume mismatches, a full disk, bad options, CSV injection.

Inputs are crafted at run time in tmp_path (small frame folders copied from ../shared YouTube Faces clips, damaged
files, galleries with hostile names); the models are the real converted weights."""

import csv
import errno
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import require_shared
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxface.cli import main
from jaxface.gallery import Gallery
from jaxface.images import read_image
from jaxface.job import checkpoint as job_checkpoint
from jaxface.job import sinks
from jaxface.job.config import PipelineConfig
from jaxface.job.sinks import DirectorySink
from jaxface.pipeline import FacePipeline
from jaxface.rundir import (
    CHECKPOINT_DIR,
    CHECKPOINT_FILE,
    RESERVE_FILE,
    JobError,
    OutputError,
    ResumeError,
    claim_outputs,
    csv_text,
    format_row,
    strict_json,
)
from jaxface.video import (
    ArraySource,
    CameraReader,
    FrameFolderSource,
    camera_names,
    check_camera_names,
    safe_name,
)

pytestmark = pytest.mark.slow

FRAMES = 16  # per crafted camera
HOSTILE = ('=HYPERLINK("http://x")+1', 'Rai, "the" actress')  # names enrolled for camA and camB


# ---------------------------------------------------------------------------------------------------- fixtures


def _copy_frames(src: Path, dst: Path, n: int = FRAMES) -> Path:
    dst.mkdir(parents=True)
    for f in sorted(src.iterdir())[:n]:
        shutil.copyfile(f, dst / f.name)
    return dst


def _ytf_clip(person: str) -> Path:
    root = require_shared("data", "youtube_faces", person)
    return next(p for p in sorted(root.iterdir()) if p.is_dir())


@pytest.fixture(scope="module")
def cams(tmp_path_factory):
    """Two small cameras (frame folders of 16 real 320x240 frames each) that the tests may not modify."""
    root = tmp_path_factory.mktemp("cams")
    return [
        str(_copy_frames(_ytf_clip("Aaron_Guiel"), root / "camA")),
        str(_copy_frames(_ytf_clip("Aishwarya_Rai"), root / "camB")),
    ]


@pytest.fixture(scope="module")
def gallery_path(weights_dir, cams, tmp_path_factory):
    """camA's and camB's people enrolled (from their first frames) under names a spreadsheet would execute."""
    pipe = FacePipeline(None, weights_dir)
    path = tmp_path_factory.mktemp("gallery") / "hostile.db"
    gallery = Gallery.create(path, pipe.recognizer.identity)
    for cam, name in zip(cams, HOSTILE):
        for f in sorted(Path(cam).iterdir())[:3]:
            image = read_image(f)[0]
            det = pipe.detector.detect([image])[0]
            big = int(
                np.argmax((det.boxes[:, 2] - det.boxes[:, 0]) * (det.boxes[:, 3] - det.boxes[:, 1]))
            )
            emb = pipe.recognizer.embed_image(image, det.landmarks[big : big + 1])
            gallery.add_photo(name, emb[0], f"{name}-{f.name}")
    gallery.close()
    return path


@pytest.fixture(scope="module")
def pipe(weights_dir, gallery_path):
    return FacePipeline(gallery_path, weights_dir)


@pytest.fixture(scope="module")
def full(pipe, cams, tmp_path_factory):
    """The uninterrupted run: CSV bytes per camera, and the folder."""
    out = tmp_path_factory.mktemp("full") / "out"
    report = pipe.run(cams, out, progress=False, checkpoint_every=4)
    assert report["status"] == "complete" and report["errors"] == 0
    csvs = {p.name: p.read_bytes() for p in out.glob("*.csv")}
    assert set(csvs) == {"camA.csv", "camB.csv"} and all(csvs.values())
    return csvs, out


def _csvs(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in Path(out).glob("*.csv")}


def _assert_rows_complete(out: Path) -> None:
    for p in Path(out).glob("*.csv"):
        text = p.read_text()
        assert not text or text.endswith("\n"), f"{p.name} ends inside a row"
        assert all(len(r) == 12 for r in csv.reader(io.StringIO(text))), p.name


def _snapshot(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in Path(out).rglob("*") if p.is_file()}


def _cli(cams, gallery_path, weights_dir, out, *extra):
    return [
        "track",
        *cams,
        "--gallery",
        str(gallery_path),
        "--weights",
        str(weights_dir),
        "--out",
        str(out),
        "--quiet",
        "--checkpoint-every",
        "4",
        *extra,
    ]


def _summary(out: Path) -> dict:
    def refuse(constant):
        raise AssertionError(f"summary.json holds {constant}: not strict JSON")

    return json.loads((Path(out) / "summary.json").read_text(), parse_constant=refuse)


# ---------------------------------------------------------------------------------------------- 5: camera names


def test_colliding_stems_get_distinct_meaningful_names():
    assert camera_names(["a/cam.mp4", "b/cam.mp4", "cam_2.mp4"]) == ["a_cam", "b_cam", "cam_2"]
    # a YouTube Faces clip folder '5' and a MOTChallenge 'img1' say nothing: their parents are kept
    assert camera_names(["/d/Aaron_Guiel/5", "/d/MOT17-02-FRCNN/img1"]) == [
        "Aaron_Guiel_5",
        "MOT17-02-FRCNN_img1",
    ]
    assert camera_names(["/x/fr_short_hamilton_clip.mp4"]) == ["fr_short_hamilton_clip"]
    # names that differ only by case would share a file on macOS/Windows; a counter never makes another's name
    names = camera_names(["/d/Cam.mp4", "/d/cam.mp4", "/e/cam_2.mp4"])
    assert len({n.casefold() for n in names}) == 3 and "cam_2" in names
    assert safe_name("../we;ird n\u00e4me$") == "we_ird_n\u00e4me" and safe_name("CON") == "cam_CON"
    assert safe_name("") == "camera" and len(safe_name("x" * 500)) == 80


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.lists(
            st.sampled_from(
                ["a", "A", "cam", "Cam", "5", "img1", "x y", "=", ".", "b\u00e4", "CON"]
            ),
            min_size=1,
            max_size=3,
        ),
        min_size=1,
        max_size=6,
    ),
    st.sampled_from(["", ".mp4", ".MP4", ".avi"]),
)
def test_names_are_unique_and_safe_for_any_paths(parts, suffix):
    paths = ["/" + "/".join(p) + suffix for p in parts]
    names = camera_names(paths)
    assert len(names) == len(paths)
    assert len({n.casefold() for n in names}) == len(names), (paths, names)
    for n in names:
        assert n == safe_name(n) and n and len(n) <= 80


def test_user_names_that_collide_are_refused(pipe, cams, tmp_path):
    for names, expected in (
        (["cam", "CAM"], "same output files"),
        (["cam", "a/b"], "not a usable camera name"),
        (["only_one"], "2 inputs"),
        (["ok", "=x"], "not a usable camera name"),
    ):
        with pytest.raises(JobError, match=expected):
            pipe.run(cams, tmp_path / "o", names=names, progress=False)
        with pytest.raises(ValueError, match=expected):
            check_camera_names(names, 2)
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_same_input_twice_is_refused(cams, gallery_path, weights_dir, tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(_cli([cams[0], cams[0] + "/"], gallery_path, weights_dir, out))
    assert rc == 2
    assert "given twice (inputs 1 and 2)" in capsys.readouterr().err
    assert not out.exists()


def test_issue_example_writes_three_cameras(gallery_path, weights_dir, cams, tmp_path):
    """`jaxface track a/cam b/cam cam_2` wrote two cameras into cam_2.csv; now three CSVs with their own rows."""
    paths = [tmp_path / "a" / "cam", tmp_path / "b" / "cam", tmp_path / "cam_2"]
    for p, src in zip(paths, (cams[0], cams[1], cams[0])):
        _copy_frames(Path(src), p, 4)
    out = tmp_path / "out"
    rc = main(_cli([str(p) for p in paths], gallery_path, weights_dir, out))
    assert rc == 0
    summary = _summary(out)
    assert sorted(summary["cameras"]) == ["a_cam", "b_cam", "cam_2"]
    for name, info in summary["cameras"].items():
        rows = list(csv.reader(open(out / info["csv"])))
        assert rows and all(len(r) == 12 for r in rows), name
        assert [int(r[0]) for r in rows] == sorted(
            int(r[0]) for r in rows
        )  # one camera per file, in order
    assert (out / "a_cam.csv").read_text() != (out / "b_cam.csv").read_text()


# --------------------------------------------------------------------------------------- 6: one camera's bad frames


def _odd_camera(src: Path, dst: Path) -> dict:
    """A copy of a camera with hostile frames; returns {frame number: what was done to it}."""
    _copy_frames(src, dst)
    files = sorted(dst.iterdir())
    image = cv2.imread(str(files[3]))
    cv2.imwrite(
        str(files[3]), cv2.resize(image, (480, 360))
    )  # larger than the camera's first frame
    cv2.imwrite(
        str(files[5].with_suffix(".png")),
        cv2.cvtColor(cv2.imread(str(files[5])), cv2.COLOR_BGR2GRAY),
    )
    files[5].unlink()
    cv2.imwrite(
        str(files[6].with_suffix(".png")),
        cv2.cvtColor(cv2.imread(str(files[6])), cv2.COLOR_BGR2BGRA),
    )
    files[6].unlink()
    files[7].write_bytes(b"")  # 0-byte frame
    files[8].write_bytes(
        np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    )  # not a JPEG
    data = files[9].read_bytes()
    files[9].write_bytes(data[: len(data) // 2])  # truncated JPEG: OpenCV refuses it
    return {4: "larger", 6: "gray", 7: "bgra", 8: "empty", 9: "corrupt", 10: "truncated"}


def test_one_cameras_bad_frames_do_not_stop_the_others(
    gallery_path, weights_dir, cams, tmp_path, full
):
    odd = tmp_path / "odd"
    kinds = _odd_camera(Path(cams[0]), odd)
    out = tmp_path / "out"
    rc = main(_cli([str(odd), cams[1]], gallery_path, weights_dir, out))
    assert rc == 1  # bad frames are failures worth an exit code, and the rest was processed
    summary = _summary(out)
    assert summary["status"] == "complete"
    errors = {e["error"] for e in summary["errors"]}
    files = sorted(odd.iterdir(), key=lambda p: p.name)
    assert any(
        str(files[3]) in e and "480x360" in e and "320x240" in e and "skipped" in e for e in errors
    )
    assert any(str(files[7]) in e and "empty" in e for e in errors)
    assert any(str(files[8]) in e and "skipped" in e for e in errors)
    assert all(e["camera"] == "odd" and not e["fatal"] for e in summary["errors"])
    assert any(str(files[9]) in e and "skipped" in e for e in errors)
    frames = {int(r[0]) for r in csv.reader(open(out / "odd.csv"))}
    assert not frames & {4, 8, 9, 10}  # skipped frames have no rows
    # grayscale and BGRA frames were converted and processed (frame 7: the track born on 5 is confirmed)
    assert 7 in frames and not any(".png" in e for e in errors)
    # the other camera ran every frame, exactly as in a run without the odd camera's problems
    assert (out / "camB.csv").read_bytes() == full[0]["camB.csv"]
    assert summary["run"]["camera_frames"] == 2 * FRAMES - 4
    assert kinds


@pytest.mark.parametrize("detect_every", [1, 2])
def test_a_camera_with_missing_frames_gets_the_rows_it_gets_alone(
    gallery_path, weights_dir, cams, tmp_path, detect_every
):
    """A camera whose frames go missing now and then (unreadable, another size: skipped) is tracked as when it runs
    alone, where such a step does not exist for it: its tracker waits for its next frame while the companion in
    its batch is stepped (tracking.hold_streams). So its CSV is byte-identical with and without the companion, on
    detection steps and on Kalman-only ones (--detect-every 2)."""
    odd = tmp_path / "odd"
    _odd_camera(Path(cams[0]), odd)
    csvs = {}
    for label, inputs in (("alone", [str(odd)]), ("pair", [str(odd), cams[1]])):
        out = tmp_path / label
        extra = ("--detect-every", str(detect_every), "--scale", "1")
        assert (
            main(_cli(inputs, gallery_path, weights_dir, out, *extra)) == 1
        )  # bad frames reported
        csvs[label] = (out / "odd.csv").read_bytes()
    frames = {int(r[0]) for r in csv.reader(io.StringIO(csvs["alone"].decode()))}
    assert len(frames) > 5 and not frames & {4, 8, 9, 10}
    assert csvs["pair"] == csvs["alone"]


@pytest.mark.parametrize("scale", [None, 0.5])
def test_reader_skips_a_frame_of_another_size_even_when_resizing(cams, tmp_path, scale):
    odd = tmp_path / "odd"
    _odd_camera(Path(cams[0]), odd)
    source = FrameFolderSource(odd, "odd")
    resize = None if scale is None else (lambda f: cv2.resize(f, (160, 120)))
    reader = CameraReader(source, transform=resize)
    items = []
    while (item := reader.next()) is not None:
        items.append(item)
    reader.close()
    assert [i for i, _, _ in items] == list(range(FRAMES))
    bad = {i + 1 for i, frame, err in items if frame is None}
    assert bad == {4, 8, 9, 10}
    assert all(
        f.shape == ((240, 320, 3) if scale is None else (120, 160, 3))
        for _, f, _ in items
        if f is not None
    )


def test_array_frames_gray_and_bgra_are_converted():
    gray = np.full((8, 10), 7, np.uint8)
    bgra = np.zeros((8, 10, 4), np.uint8)
    wrong = np.zeros((8, 10, 2), np.uint8)
    got = list(ArraySource([np.zeros((8, 10, 3), np.uint8), gray, bgra, wrong], "arr").frames())
    assert [f is None for _, f, _ in got] == [False, False, False, True]
    assert got[1][1].shape == (8, 10, 3) and int(got[1][1][0, 0, 2]) == 7
    assert "frame 4" in got[3][2] and "(8, 10, 2)" in got[3][2]


# ------------------------------------------------------------------------ 7: checkpoint, resume, output folder


class _Killed(BaseException):
    """Stands for the process being killed: nothing in the job catches it."""


def test_kill_at_every_rename_then_resume_is_identical(pipe, cams, full, tmp_path, monkeypatch):
    original = os.replace
    k = 0
    while True:
        k += 1
        calls = {"n": 0}

        def replace(src, dst, k=k, calls=calls):
            calls["n"] += 1
            if calls["n"] == k:
                raise _Killed(f"killed at rename {k}: {src} -> {dst}")
            return original(src, dst)

        out = tmp_path / f"kill{k}"
        monkeypatch.setattr(os, "replace", replace)
        try:
            pipe.run(cams, out, progress=False, checkpoint_every=4)
            killed = False
        except _Killed:
            killed = True
        finally:
            monkeypatch.setattr(os, "replace", original)
        if not killed:
            break
        _assert_rows_complete(out)
        ckpt = out / CHECKPOINT_DIR
        assert not ckpt.exists() or {p.name for p in ckpt.iterdir()} <= {
            CHECKPOINT_FILE,
            f".{CHECKPOINT_FILE}.tmp",
        }
        report = pipe.run(cams, out, progress=False, checkpoint_every=4, resume=True)
        assert report["status"] == "complete", k
        assert _csvs(out) == full[0], f"resume after a kill at rename {k} differs"
        assert _summary(out)["status"] == "complete"
    assert (
        k > 10
    )  # begin, step 0, 4 periodic checkpoints, the last one and the summaries: all were hit


def _wait_for(predicate, proc, timeout=240.0):
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(
                f"process ended early: {proc.returncode}\n{proc.stderr.read().decode()}"
            )
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out")
        time.sleep(0.02)


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except OSError:
        return 0


def _env():
    env = dict(os.environ)
    env["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"  # as conftest sets it for this process
    env["JAXFACE_SHARED"] = str(require_shared())
    return env


def test_sigkilled_job_resumes_identically(cams, gallery_path, weights_dir, full, tmp_path):
    out = tmp_path / "out"
    args = _cli(cams, gallery_path, weights_dir, out)
    args[args.index("--checkpoint-every") + 1] = (
        "1"  # a checkpoint on every step: the kill lands among them
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxface", *args], env=_env(), stderr=subprocess.PIPE
    )
    _wait_for(lambda: _lines(out / "camA.csv") >= 3, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert _summary(out)["status"] == "running"  # what a kill leaves: --resume knows better
    assert main([*args, "--resume"]) == 0
    assert _csvs(out) == full[0]
    assert _summary(out)["status"] == "complete"


def test_damaged_checkpoint_is_refused_and_nothing_is_lost(
    cams, gallery_path, weights_dir, tmp_path, capsys
):
    out = tmp_path / "out"
    args = _cli(cams, gallery_path, weights_dir, out, "--max-frames", "6")
    assert main(args) == 0
    path = out / CHECKPOINT_DIR / CHECKPOINT_FILE
    assert sorted(p.name for p in path.parent.iterdir()) == [CHECKPOINT_FILE]  # one file
    good = path.read_bytes()
    for damage in (
        good[:-1] + bytes([good[-1] ^ 1]),  # one bit
        good[: len(good) // 2],  # truncated
        b"",  # emptied
        good.replace(b"JAXFACE-CHECKPOINT 2", b"JAXFACE-CHECKPOINT 9"),
    ):
        path.write_bytes(damage)
        before = _snapshot(out)
        assert main([*args, "--resume"]) == 2
        err = capsys.readouterr().err
        assert "damaged checkpoint" in err and str(path) in err and "nothing" in err
        assert _snapshot(out) == before
    # a checkpoint of the older two-file format is recognised, not resumed
    path.unlink()
    (out / CHECKPOINT_DIR / "checkpoint.json").write_text("{}")
    assert main([*args, "--resume"]) == 2
    assert "older jaxface" in capsys.readouterr().err


def test_resume_refuses_another_jobs_folder(
    cams, gallery_path, weights_dir, tmp_path, capsys, monkeypatch
):
    camA = _copy_frames(Path(cams[0]), tmp_path / "camA")
    inputs = [str(camA), cams[1]]
    out = tmp_path / "out"
    args = _cli(inputs, gallery_path, weights_dir, out, "--max-frames", "6")
    assert main(args) == 0
    capsys.readouterr()
    before = _snapshot(out)

    def refused(extra_args, *expected):
        assert main(extra_args) == 2
        err = capsys.readouterr().err
        for text in expected:
            assert text in err, (text, err)
        assert _snapshot(out) == before  # nothing changed, nothing lost

    refused([*args, "--resume", "--threshold", "0.3"], "config.threshold", "another job")
    refused([*args, "--resume", "--recognize-every", "2"], "config.recognize_every")
    refused([*args, "--resume", "--fps", "30"], "fps: checkpoint null, now 30.0")
    other = tmp_path / "other.db"
    shutil.copyfile(gallery_path, other)
    with Gallery.open(other) as g:
        g.add_photo("someone", np.ones(g.embedding_size, np.float32), "x")
    refused(
        [*_cli(inputs, other, weights_dir, out, "--max-frames", "6"), "--resume"], "gallery_sha256"
    )
    frame = sorted(camA.iterdir())[2]
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns + 10**9))
    refused([*args, "--resume"], "inputs[0].sha256")
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns - 10**9))
    monkeypatch.setattr("jaxface.__version__", "0.0.0-other")
    refused([*args, "--resume"], "jaxface: checkpoint")
    monkeypatch.undo()
    real = job_checkpoint.pipeline_metadata

    def other_weights(pipe):
        md = real(pipe)
        md["detector"] = {**md["detector"], "sha256": "0" * 64}
        return md

    monkeypatch.setattr(job_checkpoint, "pipeline_metadata", other_weights)
    refused([*args, "--resume"], "detector_sha256")
    monkeypatch.undo()
    csv_path = out / "camA.csv"
    csv_path.write_bytes(b"9" + csv_path.read_bytes()[1:])  # edited inside the checkpointed part
    before = _snapshot(out)
    refused([*args, "--resume"], "camA.csv", "changed since")
    # with everything as it was, resume works (the run was complete: nothing left to do)
    csv_path.write_bytes(b"1" + csv_path.read_bytes()[1:])
    assert main([*args, "--resume"]) == 0


def test_non_empty_output_folder_needs_resume_or_force(
    cams, gallery_path, weights_dir, tmp_path, capsys
):
    camC = _copy_frames(Path(cams[1]), tmp_path / "camC", 4)
    out = tmp_path / "out"
    args = _cli([cams[0], str(camC)], gallery_path, weights_dir, out, "--max-frames", "4")
    assert main(args) == 0
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    before = _snapshot(out)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "is not empty" in err and "--force" in err and "--resume" in err
    assert _snapshot(out) == before
    assert main([*args, "--resume", "--force"]) == 2
    # --force with other cameras: the earlier run's camC.csv goes too, the user's notes stay
    args_ab = _cli(cams, gallery_path, weights_dir, out, "--max-frames", "4", "--force")
    assert main(args_ab) == 0
    names = {p.name for p in out.iterdir()}
    assert {CHECKPOINT_DIR, "camA.csv", "camB.csv", "notes.txt", "summary.json"} <= names
    assert "camC.csv" not in names
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(_summary(out)["cameras"]) == ["camA", "camB"]


def test_fresh_run_discards_an_earlier_runs_checkpoint_only_with_force(tmp_path):
    from jaxface.video import SourceInfo

    stale = tmp_path / CHECKPOINT_DIR
    stale.mkdir()
    (stale / CHECKPOINT_FILE).write_text("{}")
    info = SourceInfo("cam", "cam.mp4", "video", 25.0, 10, 4, 4)
    with pytest.raises(OutputError, match="not empty"):
        DirectorySink(tmp_path).begin([info], {}, resume=False)
    assert (stale / CHECKPOINT_FILE).exists()
    with pytest.raises(ResumeError, match="damaged checkpoint"):
        DirectorySink(tmp_path).begin([info], {}, resume=True)
    # a checkpoint that no run of this folder is known to have written is never deleted, even by --force
    with pytest.raises(OutputError, match="checkpoint.jxc"):
        DirectorySink(tmp_path, force=True).begin([info], {}, resume=False)
    assert (stale / CHECKPOINT_FILE).exists()
    claim_outputs(tmp_path, [CHECKPOINT_DIR])  # as the earlier run listed it
    sink = DirectorySink(tmp_path, force=True)
    assert sink.begin([info], {}, resume=False) is None
    assert (
        not stale.exists()
    )  # an interrupted fresh run can never be resumed from the older checkpoint
    sink.finish("complete", {})
    assert not (tmp_path / RESERVE_FILE).exists()


# ------------------------------------------------------------------------------ 8: failures that say so


class _Disk:
    """A disk of ``limit`` bytes under the output folder: writes fill it (partially, like a real one), deleting
    files frees it."""

    def __init__(self, folder: Path, limit: int):
        self.folder, self.limit = folder, limit

    def used(self) -> int:
        return sum(p.stat().st_size for p in self.folder.rglob("*") if p.is_file())

    def open(self, path, mode):
        disk = self

        class Limited(io.FileIO):
            def write(self, data):
                room = disk.limit - disk.used()
                if room <= 0:
                    raise OSError(errno.ENOSPC, "No space left on device")
                return super().write(memoryview(data)[:room])

        return Limited(path, mode)


def test_full_disk_fails_cleanly_and_resumes(pipe, cams, full, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    out.mkdir()
    written = sum(len(v) for v in full[0].values())
    disk = _Disk(out, 10**12)
    monkeypatch.setattr(sinks, "_open_for_write", disk.open)
    original = DirectorySink.write
    calls = {"n": 0}

    def write(self, c, rows, frame=None, scale=1.0):
        calls["n"] += 1
        if calls["n"] == 9:  # step 5: the disk is full but for half a row
            disk.limit = disk.used() + 30
        return original(self, c, rows, frame, scale)

    monkeypatch.setattr(DirectorySink, "write", write)
    report = pipe.run(cams, out, progress=False, checkpoint_every=4)
    assert report["status"] == "failed"
    err = capsys.readouterr().err
    assert "No space left on device" in err
    summary = _summary(out)
    assert summary["status"] == "failed"
    message = " ".join(e["error"] for e in summary["errors"] if e["fatal"])
    assert "No space left on device" in message and str(out) in message
    left = {p.name for p in out.rglob("*")}
    assert not {n for n in left if n.endswith((".tmp", ".partial")) or n == RESERVE_FILE}, left
    _assert_rows_complete(out)
    assert sum(map(len, _csvs(out).values())) < written
    monkeypatch.undo()
    # what was written is the start of the real online output (the track store's final names come at the end)
    online = pipe.run(cams, tmp_path / "online", progress=False, store=False)
    assert online["status"] == "complete"
    for name, data in _csvs(out).items():
        assert _csvs(tmp_path / "online")[name].startswith(data) and data.count(b"\n") >= 4, name
    # space again: --resume finishes the job exactly
    assert (
        pipe.run(cams, out, progress=False, checkpoint_every=4, resume=True)["status"] == "complete"
    )
    assert _csvs(out) == full[0]


def test_no_room_for_the_reserve_is_a_clear_error(
    cams, gallery_path, weights_dir, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.setattr(sinks, "_open_for_write", _Disk(out, 1000).open)
    assert main(_cli(cams, gallery_path, weights_dir, out)) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and "reserving" in err
    assert list(out.iterdir()) == []


def test_progress_bar_of_a_real_run_goes_to_stderr_and_changes_no_output(
    pipe, cams, tmp_path, capsys
):
    quiet = pipe.run(cams, tmp_path / "quiet", progress=False, max_frames=6, store=False)
    capsys.readouterr()
    shown = pipe.run(cams, tmp_path / "shown", progress=True, max_frames=6, store=False)
    captured = capsys.readouterr()
    assert quiet["status"] == shown["status"] == "complete"
    assert "6/16" in captured.err and "camera-frames/s" in captured.err and "step" in captured.err
    assert captured.out == ""
    assert _csvs(tmp_path / "shown") == _csvs(tmp_path / "quiet")


def test_rows_are_on_disk_after_every_step(pipe, cams, tmp_path, monkeypatch):
    original = DirectorySink.write
    seen = []

    def write(self, c, rows, frame=None, scale=1.0):
        original(self, c, rows, frame, scale)
        seen.append(
            os.path.getsize(self._paths[c]) == self._complete[c]
        )  # visible to any reader now

    monkeypatch.setattr(DirectorySink, "write", write)
    pipe.run(cams, tmp_path / "o", progress=False, checkpoint_every=1000, max_frames=6)
    assert len(seen) == 12 and all(seen)


def _raise_sigint():
    signal.raise_signal(signal.SIGINT)


@pytest.mark.parametrize("point", ["write", "checkpoint_rename", "reader", "compiled_step"])
def test_sigint_stops_between_steps_and_resumes_identically(
    pipe, cams, full, tmp_path, monkeypatch, point
):
    state = {"n": 0}
    handler_before = signal.getsignal(signal.SIGINT)

    def once(k):
        state["n"] += 1
        if state["n"] == k:
            _raise_sigint()

    if point == "write":
        original = DirectorySink.write

        def hook(self, c, rows, frame=None, scale=1.0):
            once(9)  # half-way through step 5: camA written, camB not yet
            return original(self, c, rows, frame, scale)

        monkeypatch.setattr(DirectorySink, "write", hook)
    elif point == "checkpoint_rename":
        original = os.replace

        def hook(src, dst):
            if Path(dst).name == CHECKPOINT_FILE:
                once(2)  # between writing the step-4 checkpoint and renaming it into place
            return original(src, dst)

        monkeypatch.setattr(os, "replace", hook)
    elif point == "reader":
        original = CameraReader.next

        def hook(self):
            once(13)
            return original(self)

        monkeypatch.setattr(CameraReader, "next", hook)
    else:
        original = FacePipeline._detect_track
        original_begin = DirectorySink.begin
        begun = []

        def begin(self, *args, **kwargs):
            begun.append(True)
            return original_begin(self, *args, **kwargs)

        def hook(self, *args):
            if begun:  # not the automatic scale's probe, which runs before the outputs are opened
                once(1)  # in the job's first (compiling) call
            return original(self, *args)

        monkeypatch.setattr(DirectorySink, "begin", begin)
        monkeypatch.setattr(FacePipeline, "_detect_track", hook)
    out = tmp_path / "out"
    report = pipe.run(cams, out, progress=False, checkpoint_every=4)
    monkeypatch.undo()
    assert state["n"] >= 1
    assert report["status"] == "interrupted" and _summary(out)["status"] == "interrupted"
    assert 0 < report["steps"] < FRAMES
    assert signal.getsignal(signal.SIGINT) is handler_before  # handler given back
    _assert_rows_complete(out)
    assert (
        pipe.run(cams, out, progress=False, checkpoint_every=4, resume=True)["status"] == "complete"
    )
    assert _csvs(out) == full[0]


def test_sigint_during_the_scale_probe_writes_nothing(pipe, cams, tmp_path, monkeypatch):
    """Ctrl-C before the outputs are opened (the automatic scale's probe) stops at once and leaves no file (the
    command line turns the KeyboardInterrupt into exit 130)."""
    original = FacePipeline._detect_track

    def hook(self, *args):
        _raise_sigint()
        return original(self, *args)

    monkeypatch.setattr(FacePipeline, "_detect_track", hook)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        pipe.run(cams, out, progress=False)
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize(
    "when, every",
    [("started", "4"), ("rows", "4"), ("checkpointing", "1")],
)
def test_ctrl_c_on_the_command_line_exits_130_and_resumes(
    cams, gallery_path, weights_dir, full, tmp_path, when, every
):
    out = tmp_path / "out"
    args = _cli(cams, gallery_path, weights_dir, out)
    args[args.index("--checkpoint-every") + 1] = every
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxface", *args], env=_env(), stderr=subprocess.PIPE
    )
    ready = {
        "started": lambda: (
            out / CHECKPOINT_DIR / CHECKPOINT_FILE
        ).exists(),  # step 0, first compile ahead
        "rows": lambda: _lines(out / "camA.csv") >= 3,
        "checkpointing": lambda: _lines(out / "camA.csv") >= 8,  # a checkpoint on every step
    }[when]
    _wait_for(ready, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    err = err.decode()
    assert proc.returncode == 130, err  # never -11, never 0
    assert "Traceback" not in err and "--resume" in err
    assert _summary(out)["status"] == "interrupted"
    _assert_rows_complete(out)
    assert main([*args, "--resume"]) == 0
    assert _csvs(out) == full[0]


_STUCK_JOB = """
import sys, time
from pathlib import Path
from jaxface.job import sinks as runner_sinks
from jaxface.cli import main

marker, *args = sys.argv[1:]
original = runner_sinks.DirectorySink.write
calls = {"n": 0}

def write(self, c, rows, frame=None, scale=1.0):
    calls["n"] += 1
    if calls["n"] == 7:  # step 4 hangs, as if stuck in a decoder or a compiled call
        Path(marker).write_text("stuck")
        time.sleep(300)
    return original(self, c, rows, frame, scale)

runner_sinks.DirectorySink.write = write
rc = main(args)
print("finished", rc)
sys.exit(rc)
"""


def test_second_ctrl_c_aborts_at_once(cams, gallery_path, weights_dir, full, tmp_path):
    out, marker = tmp_path / "out", tmp_path / "stuck"
    args = _cli(cams, gallery_path, weights_dir, out)
    args[args.index("--checkpoint-every") + 1] = "2"
    proc = subprocess.Popen(
        [sys.executable, "-c", _STUCK_JOB, str(marker), *args],
        env=_env(),
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    _wait_for(marker.exists, proc)
    proc.send_signal(signal.SIGINT)  # noted: the job would stop after this step, but the step hangs
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out_text, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err.decode()
    assert b"aborted by a second interrupt" in err and b"finished" not in out_text
    assert main([*args, "--resume"]) == 0  # from the step-2 checkpoint
    assert _csvs(out) == full[0]


# ------------------------------------------------------------------------------------- 10: options and CSVs


@pytest.mark.parametrize(
    "option",
    [
        ["--fps", "-1"],
        ["--fps", "nan"],
        ["--fps", "inf"],
        ["--checkpoint-every", "0"],
        ["--max-frames", "0"],
        ["--threshold", "nan"],
        ["--scale", "nan"],
        ["--min-score", "nan"],
        ["--max-faces", "0"],
    ],
)
def test_bad_options_are_refused(option, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["track", "x.mp4", "--out", str(tmp_path / "o"), *option])
    assert exc.value.code == 2
    assert option[0] in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_capacities_beyond_the_compiled_bound_are_refused(cams, weights_dir, tmp_path, capsys):
    rc = main(
        [
            "track",
            cams[0],
            "--weights",
            str(weights_dir),
            "--out",
            str(tmp_path / "o"),
            "--max-faces",
            "65536",
        ]
    )
    assert rc == 2 and "max_faces must be at most 1024" in capsys.readouterr().err
    for kwargs in (
        dict(max_faces=65536),
        dict(max_tracks=4096),
        dict(recognize_every=True),
        dict(scale=float("inf")),
    ):
        with pytest.raises(ValueError):
            PipelineConfig(**kwargs)
    PipelineConfig(max_faces=1024, max_tracks=1024)  # the bound itself is fine


def test_api_arguments_are_checked(pipe, cams, tmp_path):
    for kwargs, expected in (
        (dict(fps=float("nan")), "fps"),
        (dict(fps=-1.0), "fps"),
        (dict(max_frames=0), "max_frames"),
        (dict(checkpoint_every=0), "checkpoint_every"),
        (dict(resume=True, force=True), "exclude"),
    ):
        with pytest.raises(JobError, match=expected):
            pipe.run(cams, tmp_path / "o", progress=False, **kwargs)


def test_summary_is_strict_json_even_with_nan(tmp_path):
    from jaxface.video import SourceInfo

    sink = DirectorySink(tmp_path)
    sink.begin(
        [SourceInfo("cam", "cam.mp4", "video", 25.0, None, 4, 4)], {"x": float("nan")}, False
    )
    sink.finish("complete", {"camera_frames_per_s": float("inf"), "nested": [float("-inf"), 1.5]})
    summary = _summary(tmp_path)
    assert summary["run"]["x"] is None and summary["run"]["nested"] == [None, 1.5]
    assert strict_json({"a": (float("nan"), np.float32(2.0))}) == {"a": [None, 2.0]}


def test_csv_identity_cannot_inject_formulas():
    from jaxface.rundir import TrackRow

    cases = {
        "=1+1": "'=1+1",
        "+cmd": "'+cmd",
        "-2": "'-2",
        "@SUM(A1)": "'@SUM(A1)",
        "\t=x": "' =x",
        "a,b": "a,b",
        'say "hi"': 'say "hi"',
        "two\nlines\r": "two lines ",
        "unknown": "unknown",
        "Zoë": "Zoë",
    }
    for name, shown in cases.items():
        line = format_row(TrackRow(3, 1, (1.0, 2.0, 11.0, 22.0), 0.9, name, 0.5))
        assert line.count("\n") == 1 and line.endswith("\n")
        fields = next(csv.reader(io.StringIO(line)))
        assert len(fields) == 12 and fields[10] == shown, (name, fields)
        assert fields[:10] == [
            "3",
            "1",
            "1.00",
            "2.00",
            "10.00",
            "20.00",
            "0.9000",
            "-1",
            "-1",
            "-1",
        ]
        assert csv_text(name) in line


def test_hostile_gallery_names_reach_the_csv_escaped(full):
    _, out = full
    names = set()
    for p in out.glob("*.csv"):
        rows = list(csv.reader(open(p)))
        assert all(len(r) == 12 for r in rows)
        names |= {r[10] for r in rows}
    assert "'" + HOSTILE[0] in names and HOSTILE[1] in names  # both recognised, the formula defused
    assert not any(n.startswith(("=", "+", "-", "@")) for n in names)
    assert set(_summary(out)["identities"]) <= {*HOSTILE, "unknown"}  # JSON keeps the real names
