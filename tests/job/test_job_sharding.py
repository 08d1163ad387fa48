"""The job's camera axis sharded over several host devices (issue 12 item 3): the same rows as one device.

A process only gets several CPU devices if it asks before JAX starts (``JAX_NUM_CPU_DEVICES``), so the comparisons
run in subprocesses: the compiled step on one device against the same step split over two (with and without padded
cameras), and the whole command, whose CSVs must be byte-identical."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import pytest
from conftest import require_shared

from jaxface.camera_sharding import CameraSharding, camera_layout


def test_camera_layout():
    # (cameras, devices) -> (shards, padded cameras): each shard ceil(C / D) cameras, no shard only padding
    assert camera_layout(1, 2) == (1, 1)
    assert camera_layout(2, 2) == (2, 2)
    assert camera_layout(3, 2) == (2, 4)
    assert camera_layout(4, 2) == (2, 4)
    assert camera_layout(8, 2) == (2, 8)
    assert camera_layout(5, 4) == (3, 6)
    assert camera_layout(4, 8) == (4, 4)
    with pytest.raises(ValueError, match="at least one camera"):
        camera_layout(0, 2)


def test_one_device_means_the_job_runs_unsharded():
    if len(jax.local_devices()) != 1:
        pytest.skip("the test process has several devices")
    assert CameraSharding.for_cameras(4) is None


def _env(devices: int) -> dict:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_NUM_CPU_DEVICES": str(devices)}
    env.pop("XLA_FLAGS", None)
    return env


STEP_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import cv2, jax, numpy as np
    from jaxface.pipeline import FacePipeline

    weights, clip = sys.argv[1], sys.argv[2]
    cap = cv2.VideoCapture(clip)
    frames = []
    while len(frames) < 40:
        ok, f = cap.read()
        frames.append(f)
    pipe = FacePipeline(None, weights)
    out = {"devices": len(jax.local_devices())}
    for cams in (3, 4):
        sizes = np.tile(np.array([[360, 640]], np.int32), (cams, 1))
        runs = {}
        for sharded in (False, True):
            pipe.shard_cameras = sharded
            state = pipe.init_state(cams)
            steps = []
            for t in range(8):
                canvas = np.stack([frames[(5 * c + 3 * t) % 40] for c in range(cams)])
                valid = np.ones(cams, bool)
                valid[t % cams] = t != 5  # a camera without a frame now and then
                if t % 3 == 2:  # a Kalman-only step (--detect-every)
                    state, tracks = pipe._predict_track(state, valid)
                    res = (tracks,)
                else:
                    state, res = pipe._detect_track(canvas, sizes, valid, state)
                devices = {len(leaf.sharding.device_set) for leaf in jax.tree.leaves((state, res))}
                steps.append((jax.device_get((state, res)), devices))
            runs[sharded] = steps
        # bit-identical: equal arrays, NaN where NaN (the boxes of empty slots), same dtype
        same = all(
            x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
            for a, b in zip(runs[False], runs[True])
            for x, y in zip(jax.tree.leaves(a[0]), jax.tree.leaves(b[0]))
        )
        faces = int(sum(np.asarray(s[0][1].detections.valid).sum() for s in runs[False] if hasattr(s[0][1], "detections")))
        out[str(cams)] = {
            "identical": same,
            "faces": faces,
            "shapes_ok": all(np.asarray(s[0][0].ids).shape[0] == cams for s in runs[True]),
            "sharded_devices": sorted(set().union(*(s[1] for s in runs[True]))),
            "plain_devices": sorted(set().union(*(s[1] for s in runs[False]))),
        }
    print(json.dumps(out))
    """
)


@pytest.mark.slow
def test_sharded_step_gives_bit_identical_state_and_outputs(weights_dir, tmp_path):
    """3 cameras (padded to 4) and 4 cameras over 2 host devices, detection and Kalman-only steps, a camera
    without a frame: every leaf of the tracker state and of the outputs equals the one-device run exactly."""
    clip = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    script = tmp_path / "step.py"
    script.write_text(STEP_SCRIPT)
    out = subprocess.run(
        [sys.executable, str(script), str(weights_dir), str(clip)],
        env=_env(2),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["devices"] == 2, r
    for cams in ("3", "4"):
        assert r[cams]["sharded_devices"] == [2], r  # it really ran split over both devices
        assert r[cams]["plain_devices"] == [1], r
        assert r[cams]["shapes_ok"], r  # the padding never reaches the caller
        assert r[cams]["faces"] > 10, r  # faces were found, so identical outputs say something
        assert r[cams]["identical"], r


def _run_track(args, devices: int, cache: Path):
    env = {**_env(devices), "JAXFACE_CACHE": str(cache)}
    return subprocess.run(
        [sys.executable, "-m", "jaxface", "track", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.mark.slow
def test_cli_csvs_are_byte_identical_with_one_and_two_host_devices(weights_dir, tmp_path):
    """`jaxface track` on 3 copies of the hamilton clip and a YouTube Faces folder (other size), with the batch
    pass, once with one host device and once with two: every CSV byte-identical, the same people and groups in the
    summary."""
    clip = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    ytf = require_shared("data", "youtube_faces", "Aaron_Guiel")
    ytf = next(p for p in sorted(ytf.iterdir()) if p.is_dir())
    identities = require_shared("data", "identities")
    people = tmp_path / "people"
    for person in ("lin_manuel_miranda", "alex_lacamoire"):
        (people / person).mkdir(parents=True)
        for photo in sorted((identities / person).iterdir())[:2]:
            shutil.copyfile(photo, people / person / photo.name)
    cams = []
    for c in range(3):
        (tmp_path / f"cam{c}").mkdir()
        cams.append(str(shutil.copyfile(clip, tmp_path / f"cam{c}" / clip.name)))
    (tmp_path / "ytf").mkdir()
    for f in sorted(ytf.iterdir())[:24]:
        shutil.copyfile(f, tmp_path / "ytf" / f.name)
    cams.append(str(tmp_path / "ytf"))
    gallery = tmp_path / "g.db"
    # the gallery is only this test's input: enrolled in this process (one process start and compile less)
    from jaxface.cli import main

    assert (
        main(["enroll", str(people), "--gallery", str(gallery), "--weights", str(weights_dir)]) == 0
    )
    outs = {}
    for devices in (1, 2):
        out_dir = tmp_path / f"out{devices}"
        args = [*cams, "--gallery", str(gallery), "--out", str(out_dir), "--max-frames", "24"]
        args += ["--weights", str(weights_dir), "--quiet", "--detect-every", "2"]
        res = _run_track(args, devices, tmp_path / "c")
        assert res.returncode == 0, res.stderr[-3000:]
        outs[devices] = out_dir
    csvs = sorted(p.name for p in outs[1].glob("*.csv"))
    assert len(csvs) == 4, csvs
    rows = 0
    for name in csvs:
        one, two = (outs[1] / name).read_bytes(), (outs[2] / name).read_bytes()
        assert one == two, name
        rows += one.count(b"\n")
    assert rows > 40  # the cameras had faces
    s1, s2 = (json.loads((outs[d] / "summary.json").read_text()) for d in (1, 2))
    assert s1["identities"] == s2["identities"] and s1["groups"] == s2["groups"]
    # the batch pass grouped the unenrolled faces (the CSVs carry unknown-<k>), so names are compared too
    assert len(s1["groups"]) >= 1, s1["groups"]


def test_automatic_cpu_devices_rule():
    from jaxface.commands.track import MAX_CPU_DEVICES, choose_cpu_devices

    # auto: one device per camera up to the cores (and at most MAX_CPU_DEVICES); onnxruntime: one
    assert choose_cpu_devices(None, 4, "jax", cores=2) == 2
    assert choose_cpu_devices(None, 1, "jax", cores=16) == 1
    assert choose_cpu_devices(None, 3, "jax", cores=16) == 3
    assert choose_cpu_devices(None, 40, "jax", cores=64) == MAX_CPU_DEVICES
    assert choose_cpu_devices(None, 4, "onnxruntime", cores=2) == 1
    assert choose_cpu_devices(3, 1, "onnxruntime", cores=2) == 3  # asked for: given


def test_cli_cpu_devices_option_sets_the_devices_and_keeps_the_rows(weights_dir, tmp_path):
    """Without JAX_NUM_CPU_DEVICES, `--cpu-devices 2` runs the job on two host devices (summary.json says so) and
    gives the CSVs of `--cpu-devices 1`; a bad value is refused before anything runs."""
    clip = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    cams = []
    for c in range(2):
        (tmp_path / f"cam{c}").mkdir()
        cams.append(str(shutil.copyfile(clip, tmp_path / f"cam{c}" / clip.name)))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAXFACE_CACHE": str(tmp_path / "c")}
    env.pop("JAX_NUM_CPU_DEVICES", None)
    env.pop("XLA_FLAGS", None)
    outs = {}
    for devices in (1, 2):
        out_dir = tmp_path / f"out{devices}"
        res = subprocess.run(
            [sys.executable, "-m", "jaxface", "track", *cams, "--out", str(out_dir)]
            + ["--max-frames", "12", "--weights", str(weights_dir), "--quiet"]
            + ["--cpu-devices", str(devices), "--scale", "1"],
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert res.returncode == 0, res.stderr[-3000:]
        summary = json.loads((out_dir / "summary.json").read_text())
        assert summary["run"]["devices"] == devices
        outs[devices] = out_dir
    csvs = sorted(p.name for p in outs[1].glob("*.csv"))
    assert len(csvs) == 2, csvs
    for name in csvs:
        one, two = (outs[1] / name).read_bytes(), (outs[2] / name).read_bytes()
        assert one == two and one.count(b"\n") > 12, name
    bad = subprocess.run(
        [sys.executable, "-m", "jaxface", "track", *cams, "--out", str(tmp_path / "bad")]
        + ["--cpu-devices", "0"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "--cpu-devices" in bad.stderr
    assert not (tmp_path / "bad").exists()
