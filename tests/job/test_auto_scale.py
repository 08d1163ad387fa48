"""The processing scale chosen per camera from the faces it shows (PipelineConfig.scale None, `--scale auto`, the
default): the documented rule, its record in summary.json, the override, and native footage left alone."""

import json
import sqlite3
from pathlib import Path

import cv2
import pytest
from conftest import require_shared

from jaxface.cli import main
from jaxface.job.cameras import AUTO_SCALE_FACE_PX, AUTO_SCALE_MAX_PIXELS, choose_scale
from jaxface.job.config import PipelineConfig
from jaxface.pipeline import FacePipeline
from jaxface.video import open_source

FRAMES = 20


@pytest.mark.parametrize(
    "heights, frame_hw, expected",
    [
        ([], (240, 320), 1.0),  # nothing seen: nothing to go on
        ([40, 45, 50], (240, 320), 1.0),  # large faces are never shrunk
        ([32], (240, 320), 1.0),
        ([25, 24, 26], (240, 320), 1.5),  # 25 x 1.5 = 37.5 >= 32
        ([20, 18, 90], (240, 320), 2.0),  # the median, not the mean (an outlier of 90 px)
        ([15, 11, 13], (80, 107), 3.0),  # 13 x 3 = 39
        ([7], (80, 107), 4.0),  # no step reaches 32 px: the largest
        ([20], (1080, 1920), 1.0),  # 1.5 x full HD is over the pixel cap
        ([10], (360, 640), 3.0),  # 4 x would be 2560x1440; 3 x is 1920x1080, the cap itself
        ([float("nan"), 0.0, 14.0], (80, 107), 3.0),  # unusable heights are left out
    ],
)
def test_the_rule(heights, frame_hw, expected):
    scale, why = choose_scale(heights, frame_hw)
    assert scale == expected, why
    h, w = frame_hw
    assert scale == 1.0 or h * w * scale * scale <= AUTO_SCALE_MAX_PIXELS
    assert f"scale {scale:g}" in why


def test_threshold_is_the_detectors_anchor_not_a_tuned_number():
    # the larger anchor of RetinaFace's finest level (min_sizes [[16, 32], ...], steps [8, ...])
    assert AUTO_SCALE_FACE_PX == 32.0


def test_config_and_cli_accept_auto_or_a_factor(tmp_path):
    assert PipelineConfig().scale is None
    assert PipelineConfig(scale=0.5).scale == 0.5
    for bad in ("auto", 5.0, 0.0, float("nan"), True):
        with pytest.raises(ValueError, match="scale"):
            PipelineConfig(scale=bad)
    for bad in ("5", "0", "nan", "big"):
        with pytest.raises(SystemExit) as exc:
            main(["track", str(tmp_path), "--out", str(tmp_path / "o"), "--scale", bad])
        assert exc.value.code == 2


def _frames(folder: Path, clip, scale: float | None) -> Path:
    folder.mkdir()
    for index, frame, _ in open_source(str(clip), "c").frames(0, FRAMES):
        if scale is not None:
            h, w = frame.shape[:2]
            size = (round(w * scale), round(h * scale))
            frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / f"{index:04d}.png"), frame)
    return folder


@pytest.fixture(scope="module")
def clip():
    root = require_shared("data", "youtube_faces", "Aaron_Guiel")
    return next(p for p in sorted(root.iterdir()) if p.is_dir())


@pytest.mark.slow
def test_small_faces_are_enlarged_and_native_ones_are_not(weights_dir, clip, tmp_path):
    """The YouTube Faces clip at 1/3 (107x80, faces ~11-22 px) gets scale 3 from its own faces, recorded in
    summary.json, with rows in its own pixels; the native clip (faces >= 32 px) keeps scale 1 and the very rows of
    a fixed `--scale 1` run."""
    small = _frames(tmp_path / "small", clip, 1 / 3)
    native = _frames(tmp_path / "native", clip, None)
    pipe = FacePipeline(None, weights_dir)
    report = pipe.run([str(small), str(native)], tmp_path / "auto", names=["small", "native"])
    assert report["status"] == "complete"
    run = json.loads((tmp_path / "auto" / "summary.json").read_text())["run"]
    cams = run["processing"]["cameras"]
    assert cams["small"]["scale"] == 3.0 and cams["small"]["processed_size"] == [321, 240], cams
    assert cams["small"]["median_face_px"] < AUTO_SCALE_FACE_PX <= cams["native"]["median_face_px"]
    assert cams["native"]["scale"] == 1.0 and cams["native"]["processed_size"] == [320, 240]
    assert run["fingerprint"]["scales"] == {"small": 3.0, "native": 1.0}
    rows = (tmp_path / "auto" / "small.csv").read_text().splitlines()
    assert len(rows) >= FRAMES // 2, "the enlarged camera should track its face"
    # the track store records each camera's own factor from processing to input pixels
    with sqlite3.connect(tmp_path / "auto" / "tracks.db") as db:
        factors = {r[0]: r[1:] for r in db.execute("SELECT camera, scale_x, scale_y FROM cameras")}
    assert factors == {"small": (107 / 321, 80 / 240), "native": (1.0, 1.0)}, factors
    for r in rows:
        left, top, w, h = (float(v) for v in r.split(",")[2:6])
        assert -5 < left and left + w < 112 and -5 < top and top + h < 85 and w < 40, r
    fixed = FacePipeline(None, weights_dir, config=PipelineConfig(scale=1.0))
    assert fixed.run([str(native)], tmp_path / "fixed", names=["native"])["status"] == "complete"
    fixed_run = json.loads((tmp_path / "fixed" / "summary.json").read_text())["run"]
    assert fixed_run["processing"]["cameras"]["native"]["rule"] == "fixed (--scale)"
    assert (tmp_path / "auto" / "native.csv").read_bytes() == (
        tmp_path / "fixed" / "native.csv"
    ).read_bytes()


@pytest.mark.slow
def test_a_fixed_scale_overrides_and_resume_checks_the_scales(weights_dir, clip, tmp_path, capsys):
    """`--scale 2` is used as given (no probe); resuming that run with the automatic scale is another job's
    folder (exit 2, nothing touched)."""
    small = _frames(tmp_path / "small", clip, 1 / 3)
    out = tmp_path / "out"
    base = ["track", str(small), "--weights", str(weights_dir), "--quiet", "--out", str(out)]
    assert main([*base, "--scale", "2", "--max-frames", "6"]) == 0
    run = json.loads((out / "summary.json").read_text())["run"]
    assert run["processing"]["cameras"]["small"] == {
        "scale": 2.0,
        "rule": "fixed (--scale)",
        "processed_size": [214, 160],
        "canvas": [216, 160],
    }
    before = (out / "small.csv").read_bytes()
    capsys.readouterr()
    assert main([*base, "--resume"]) == 2
    assert "scale" in capsys.readouterr().err
    assert (out / "small.csv").read_bytes() == before
