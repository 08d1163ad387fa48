"""The persistent compilation cache (jaxface.compile_cache) as the commands use it.

Every run here is a fresh process with its own cache folder under tmp_path. Whether a run was
served from the cache is read from JAX's own monitoring events (cache hits / cache writes), never
from timings.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from jaxface import compile_cache

ROOT = Path(__file__).resolve().parents[2]

# A process that runs one command's main() and reports JAX's cache events and ours as JSON.
_RUNNER = textwrap.dedent(
    """
    import json, sys
    import jax.monitoring

    events = {}

    def listen(event, **kwargs):
        events[event] = events.get(event, 0) + 1

    jax.monitoring.register_event_listener(listen)
    if sys.argv[1] == "tracking":
        from tracking.__main__ import main
    else:
        from jaxface.cli import main
    status = main(sys.argv[2:])
    from jaxface.compile_cache import cache_stats
    from jaxface.exported import stats
    report = {
        "status": status,
        "hits": events.get("/jax/compilation_cache/cache_hits", 0),
        "writes": events.get("/jax/compilation_cache/cache_misses", 0),
        "ours": cache_stats(),
        "exported": stats(),
    }
    print("@@REPORT" + json.dumps(report))
    """
)


def _run(tmp_path, command, args, cache, *, extra_env=None, background=False):
    runner = tmp_path / "runner.py"
    if not runner.exists():
        runner.write_text(_RUNNER)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")  # never the user's real cache
    if cache is None:
        env.pop("JAXFACE_CACHE", None)
    else:
        env["JAXFACE_CACHE"] = str(cache)
    env.update(extra_env or {})
    argv = [sys.executable, str(runner), command, *map(str, args)]
    if background:
        return subprocess.Popen(
            argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    done = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    return _report(done.returncode, done.stdout, done.stderr)


def _report(returncode, stdout, stderr):
    assert returncode == 0, f"runner failed ({returncode}):\n{stderr[-3000:]}"
    line = [x for x in stdout.splitlines() if x.startswith("@@REPORT")][-1]
    report = json.loads(line[len("@@REPORT") :])
    report["stderr"] = stderr
    return report


def _det_file(path: Path, num_frames: int, seed: int) -> Path:
    """A small MOTChallenge detection file: a few boxes drifting over the frames."""
    rng = np.random.default_rng(seed)
    starts = rng.uniform(20, 400, size=(4, 2))
    rows = []
    for frame in range(1, num_frames + 1):
        for k, (x, y) in enumerate(starts):
            if (frame + k) % 7 == 0:
                continue  # a missed detection now and then
            rows.append(f"{frame},-1,{x + 2 * frame:.2f},{y + frame:.2f},40.00,80.00,0.9,-1,-1,-1")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture
def det_files(tmp_path):
    return [_det_file(tmp_path / "det" / f"cam{i}.txt", 30 + 7 * i, seed=i) for i in range(4)]


def _entries(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.xla"))


def _outputs(folder: Path) -> dict:
    return {p.name: p.read_text() for p in sorted(folder.glob("*.txt"))}


# ---------------------------------------------------------------------------------------------
# where the cache lives


def test_folder_default_env_override_and_off(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXFACE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.configured_cache_dir() == tmp_path / "xdg" / "jaxface" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compile_cache.configured_cache_dir() == tmp_path / "home" / ".cache" / "jaxface" / "jax"
    monkeypatch.setenv("JAXFACE_CACHE", str(tmp_path / "moved"))
    assert compile_cache.configured_cache_dir() == tmp_path / "moved"
    for off in ("off", "OFF", "0", "false", "none", " no "):
        monkeypatch.setenv("JAXFACE_CACHE", off)
        assert compile_cache.configured_cache_dir() is None, off
    monkeypatch.setenv("JAXFACE_CACHE", "")
    assert compile_cache.configured_cache_dir() == tmp_path / "home" / ".cache" / "jaxface" / "jax"


def test_no_cache_flag_is_accepted_before_and_after_the_command():
    from jaxface.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["--no-cache", "detect", "x.jpg"]).no_cache is True
    assert parser.parse_args(["detect", "x.jpg", "--no-cache"]).no_cache is True
    assert parser.parse_args(["detect", "x.jpg"]).no_cache is False


def test_stream_and_frame_buckets():
    from tracking.__main__ import chunk_frames, stream_bucket

    assert [stream_bucket(n) for n in (1, 2, 3, 4, 5, 8, 9, 11, 16, 17, 88)] == [
        1,
        2,
        4,
        4,
        8,
        8,
        16,
        16,
        16,
        24,
        88,
    ]
    assert [chunk_frames(n) for n in (1, 64, 65, 128, 129, 300, 512, 513, 5000)] == [
        64,
        64,
        128,
        128,
        256,
        512,
        512,
        512,
        512,
    ]


# ---------------------------------------------------------------------------------------------
# hits across runs


def test_tracker_second_run_is_served_from_the_cache(tmp_path, det_files):
    cache = tmp_path / "cache"
    first = _run(tmp_path, "tracking", [*det_files[:3], "--out", tmp_path / "out1"], cache)
    entries = _entries(cache)
    assert first["status"] == 0
    assert first["hits"] == 0 and first["writes"] > 0
    assert len(entries) == first["writes"] == first["ours"]["writes"]
    # the chunk's traced program is saved too (jaxface.exported), as the job's are
    assert first["exported"]["exported"] == first["exported"]["written"] == 1
    saved = sorted((cache / "exported").glob("*.jaxexp"))
    assert [p.name.split("-")[0] for p in saved] == ["_run_chunk"]
    # 4 streams instead of 3 fall in the same bucket (4): the same programs, all from the cache
    second = _run(tmp_path, "tracking", [*det_files, "--out", tmp_path / "out2"], cache)
    assert second["status"] == 0
    assert second["writes"] == 0 and second["hits"] == first["writes"]
    assert second["exported"]["loaded"] == 1 and second["exported"]["exported"] == 0
    assert _entries(cache) == entries and sorted((cache / "exported").glob("*.jaxexp")) == saved
    out1, out2 = _outputs(tmp_path / "out1"), _outputs(tmp_path / "out2")
    assert set(out2) == {f"cam{i}.txt" for i in range(4)}
    assert all(out2[name] == text for name, text in out1.items())
    # the saved program gives the rows of the tracker's own jit (cache off)
    plain = _run(tmp_path, "tracking", [*det_files, "--out", tmp_path / "out3", "--no-cache"], None)
    assert plain["exported"]["loaded"] == plain["exported"]["exported"] == 0
    assert _outputs(tmp_path / "out3") == out2


def test_no_cache_flag_and_env_off_write_nothing(tmp_path, det_files):
    args = [det_files[0], "--out", tmp_path / "out"]
    flagged = _run(tmp_path, "tracking", [*args, "--no-cache"], None)
    off = _run(tmp_path, "tracking", args, "off")
    for report in (flagged, off):
        assert report["status"] == 0
        assert report["hits"] == 0 and report["writes"] == 0
    assert not (tmp_path / "xdg").exists()  # the default folder was not even created


def test_default_folder_is_used_when_nothing_is_set(tmp_path, det_files):
    report = _run(tmp_path, "tracking", [det_files[0], "--out", tmp_path / "out"], None)
    assert report["status"] == 0 and report["writes"] > 0
    assert len(_entries(tmp_path / "xdg" / "jaxface" / "jax")) == report["writes"]


# ---------------------------------------------------------------------------------------------
# unusable and damaged caches only warn


@pytest.mark.parametrize("case", ["file_in_the_way", "below_a_file", "read_only"])
def test_unusable_cache_folder_warns_and_the_command_succeeds(tmp_path, det_files, case):
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    cache = {"file_in_the_way": blocker, "below_a_file": blocker / "jax"}.get(case)
    if case == "read_only":
        if os.geteuid() == 0:
            pytest.skip("root can write into a read-only folder")
        cache = tmp_path / "ro"
        cache.mkdir()
        cache.chmod(0o500)
    report = _run(tmp_path, "tracking", [det_files[0], "--out", tmp_path / "out"], cache)
    assert report["status"] == 0
    assert (tmp_path / "out" / "cam0.txt").read_text()
    assert f"warning: jaxface: compilation cache {cache} is not usable" in report["stderr"]
    assert "running without it" in report["stderr"]
    assert report["writes"] == 0 and report["hits"] == 0
    assert blocker.read_text() == "not a folder"


def test_damaged_entries_warn_are_recompiled_and_replaced(tmp_path, det_files):
    cache = tmp_path / "cache"
    args = [*det_files[:2], "--out"]
    first = _run(tmp_path, "tracking", [*args, tmp_path / "out1"], cache)
    entries = _entries(cache)
    assert len(entries) == first["writes"] >= 1
    rng = np.random.default_rng(0)
    payload = rng.bytes(300)
    damages = [
        lambda data: rng.bytes(500),  # garbage
        lambda data: data[:100],  # truncated
        lambda data: b"",  # emptied
        # a valid frame around a payload that is not an executable: JAX itself must reject it
        lambda data: compile_cache._MAGIC + compile_cache._digest(payload) + payload,
    ]
    for round_ in range(len(damages)):  # every kind of damage met by some entry
        kinds = set()
        for index, entry in enumerate(entries):
            kinds.add((round_ + index) % len(damages))
            entry.write_bytes(damages[(round_ + index) % len(damages)](entry.read_bytes()))
        report = _run(tmp_path, "tracking", [*args, tmp_path / f"out{round_ + 2}"], cache)
        assert report["status"] == 0
        if kinds - {len(damages) - 1}:  # damage our checksum sees
            assert "warning: jaxface: compilation cache entry" in report["stderr"]
            assert "is damaged" in report["stderr"]
            assert report["ours"]["damaged"] >= 1
        if len(damages) - 1 in kinds:  # an intact entry of ours that JAX refuses
            assert "Error reading persistent compilation cache entry" in report["stderr"]
        assert report["writes"] == len(entries)  # every damaged entry compiled again, replaced
        assert _outputs(tmp_path / f"out{round_ + 2}") == _outputs(tmp_path / "out1")
    healed = _run(tmp_path, "tracking", [*args, tmp_path / "out9"], cache)
    assert healed["writes"] == 0 and healed["hits"] == first["writes"]
    assert "damaged" not in healed["stderr"] and "Error reading" not in healed["stderr"]


def test_two_processes_at_once_share_one_cache(tmp_path, det_files):
    cache = tmp_path / "cache"
    procs = [
        _run(
            tmp_path,
            "tracking",
            [*det_files[:2], "--out", tmp_path / f"out{i}"],
            cache,
            background=True,
        )
        for i in range(2)
    ]
    reports = [_report(p.wait(timeout=600), *p.communicate()) for p in procs]
    for report in reports:
        assert report["status"] == 0
        assert "warning" not in report["stderr"].lower(), report["stderr"]
    assert _outputs(tmp_path / "out0") == _outputs(tmp_path / "out1")
    leftovers = [p.name for p in cache.iterdir() if p.name.endswith(".partial")]
    assert not leftovers  # no temporary file left behind
    after = _run(tmp_path, "tracking", [*det_files[:2], "--out", tmp_path / "out2"], cache)
    assert after["writes"] == 0 and after["hits"] == len(_entries(cache))


# ---------------------------------------------------------------------------------------------
# the jaxface command line


@pytest.fixture(scope="module")
def detector_weights(tmp_path_factory):
    from conftest import require_shared

    from weights_convert.__main__ import convert_file

    checkpoint = require_shared("weights", "retinaface_mnet025.pth")
    target = tmp_path_factory.mktemp("weights")
    convert_file("retinaface", Path(checkpoint), target, name="retinaface")
    return target


def test_jaxface_detect_second_run_is_served_from_the_cache(tmp_path, detector_weights):
    import cv2

    image = tmp_path / "noise.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 255, (96, 120, 3), np.uint8))
    cache = tmp_path / "cache"
    args = ["detect", image, "--weights", detector_weights, "--json"]
    first = _run(tmp_path, "jaxface", [*args, tmp_path / "a.json"], cache)
    assert first["status"] == 0 and first["hits"] == 0 and first["writes"] > 0
    assert len(_entries(cache)) == first["writes"]
    second = _run(tmp_path, "jaxface", [*args, tmp_path / "b.json"], cache)
    assert second["status"] == 0 and second["writes"] == 0
    # everything the second run runs comes from the cache; it runs less: the expected parameter shapes are read
    # from the cache folder too (jaxface.weights), so the PRNG key of the first run's shape trace is not compiled
    assert 0 < second["hits"] <= first["writes"]
    assert list((cache / "param_shapes").glob("retinaface-*.json"))
    # the detector's traced program is saved by the first run and read back by the second (jaxface.exported)
    assert first["exported"]["written"] >= 1 and first["exported"]["loaded"] == 0
    assert second["exported"]["loaded"] >= 1 and second["exported"]["exported"] == 0
    assert list((cache / "exported").glob("detect_faces-*.jaxexp"))
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()
    off = _run(tmp_path, "jaxface", ["--no-cache", *args, tmp_path / "c.json"], cache)
    assert off["status"] == 0 and off["hits"] == 0 and off["writes"] == 0
    assert off["exported"]["loaded"] == 0 and off["exported"]["exported"] == 0
    # the plain jit (cache off) and the saved program give the same detections
    assert (tmp_path / "c.json").read_text() == (tmp_path / "b.json").read_text()


@pytest.mark.slow
def test_track_second_run_reads_the_saved_programs_and_writes_the_same_rows(tmp_path, weights_dir):
    """The job's step and embedding programs, on two host devices (the camera axis sharded), are saved by the
    first run and read back by the second; the rows equal those of the plain jit (cache off)."""
    import shutil

    from conftest import job_outputs, require_shared

    clip = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    cams = [tmp_path / "camA.mp4", tmp_path / "camB.mp4"]
    for cam in cams:
        shutil.copyfile(clip, cam)
    cache = tmp_path / "cache"

    def track(out, *extra):
        args = ["track", *cams, "--weights", weights_dir, "--out", tmp_path / out]
        return _run(tmp_path, "jaxface", [*extra, *args, "--max-frames", "12", "--quiet"], cache)

    first = track("a")
    assert first["status"] == 0 and first["exported"]["written"] >= 2
    names = {p.name.split("-")[0] for p in (cache / "exported").glob("*.jaxexp")}
    # the default mode aligns at each step and embeds in batches (jaxface.job.embedding_queue)
    assert {"detect_track_step", "align_for_network", "embed_network_inputs"} <= names
    second = track("b")
    assert second["status"] == 0 and second["exported"]["exported"] == 0
    assert second["exported"]["loaded"] >= 2 and second["writes"] == 0
    off = track("c", "--no-cache")
    assert off["status"] == 0 and off["exported"]["loaded"] == off["exported"]["exported"] == 0
    reference = job_outputs(tmp_path / "c")
    assert reference["csv"] and job_outputs(tmp_path / "a") == reference
    assert job_outputs(tmp_path / "b") == reference


# ---------------------------------------------------------------------------------------------
# the Python API: opt-in, never implicit


_API_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, jax.monitoring
    import jaxface
    from jaxface import detector, pipeline  # noqa: F401  (importing the library enables nothing)

    events = {}
    jax.monitoring.register_event_listener(
        lambda event, **kw: events.__setitem__(event, events.get(event, 0) + 1)
    )
    implicit = jax.config.jax_compilation_cache_dir
    folder = jaxface.enable_compilation_cache(sys.argv[1])
    jax.jit(lambda x: (x * 2.0).sum())(jax.numpy.ones((3, 5))).block_until_ready()
    print("@@" + json.dumps({
        "implicit": implicit,
        "folder": str(folder),
        "hits": events.get("/jax/compilation_cache/cache_hits", 0),
        "writes": events.get("/jax/compilation_cache/cache_misses", 0),
    }))
    """
)


def test_python_api_opts_in_explicitly(tmp_path):
    script = tmp_path / "api.py"
    script.write_text(_API_SCRIPT)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env.pop("JAXFACE_CACHE", None)
    reports = []
    for _ in range(2):
        done = subprocess.run(
            [sys.executable, str(script), str(tmp_path / "c")],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0, done.stderr[-3000:]
        line = [x for x in done.stdout.splitlines() if x.startswith("@@")][-1]
        reports.append(json.loads(line[2:]))
    first, second = reports
    assert first["implicit"] is None  # importing FacePipeline / FaceDetector set no cache folder
    assert first["folder"] == str(tmp_path / "c")
    assert first["writes"] > 0 and first["hits"] == 0
    assert second["writes"] == 0 and second["hits"] == first["writes"]
