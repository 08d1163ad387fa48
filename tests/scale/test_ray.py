"""Ray as the engine of ``jaxface track`` (jaxface.scale.ray_engine): a real local Ray cluster (2 CPUs, small object
store), real weights, small cameras copied from ../shared YouTube Faces clips at run time.

The rule every cluster test checks: a run on Ray workers writes exactly what the in-process engine writes for the
same segments (CSVs byte for byte, summary identities/groups/errors, the track store's tracks), also when a worker
is SIGKILLed mid-segment, when a segment has corrupt frames, and when the driver is interrupted and resumed."""

import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="ray is an optional extra (pip install 'jaxface[ray]')")

from conftest import copy_frames as _copy_frames  # noqa: E402
from conftest import job_outputs  # noqa: E402
from conftest import youtube_clip as _clip  # noqa: E402

from jaxface.rundir import JobError  # noqa: E402
from jaxface.scale import ray_engine as distributed  # noqa: E402
from jaxface.scale.ray_engine import (  # noqa: E402
    RAY_STATE_DIR,
    RayEngineError,
    check_address,
    check_engine_arguments,
    run_with_ray,
    worker_environment,
)

# ------------------------------------------------------------------------------------------------- fast checks


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_unreachable_address_is_a_clear_error_in_seconds():
    port = _closed_port()
    t0 = time.perf_counter()
    with pytest.raises(RayEngineError, match=rf"127\.0\.0\.1:{port}: no Ray head node answers"):
        check_address(f"127.0.0.1:{port}", timeout=2.0)
    assert time.perf_counter() - t0 < 10  # ray.init alone retries for minutes
    with pytest.raises(RayEngineError, match="expected HOST:PORT"):
        check_address("cam1.mp4")  # an input taken as --ray's value


def test_more_workers_than_cores_and_bad_values_are_refused():
    with pytest.raises(
        RayEngineError, match=r"needs 3 CPU cores, this machine has 2.*at most --workers 2"
    ):
        check_engine_arguments(3, 1.0, 0.0, 2, cores=2)
    with pytest.raises(RayEngineError, match=r"needs 4 CPU cores.*at most --workers 1"):
        check_engine_arguments(2, 2.0, 0.0, 2, cores=2)
    check_engine_arguments(2, 1.0, 0.0, 2, cores=2)
    check_engine_arguments(64, 1.0, 0.0, 2, address="10.0.0.1:6379", cores=2)  # the cluster decides
    for bad in (
        dict(workers=0),
        dict(workers=True),
        dict(cpus_per_worker=0.0),
        dict(cpus_per_worker=float("nan")),
        dict(gpus_per_worker=-1.0),
        dict(retries=-1),
    ):
        kwargs = dict(workers=1, cpus_per_worker=1.0, gpus_per_worker=0.0, retries=2, cores=2)
        kwargs.update(bad)
        with pytest.raises(RayEngineError):
            check_engine_arguments(**kwargs)


def test_worker_environment_limits_xla_to_the_cpus_it_holds(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/x --xla_cpu_multi_thread_eigen=true")
    one = worker_environment(1.0, 0.0, "/cache")
    assert one["XLA_FLAGS"].split() == ["--xla_dump_to=/x", "--xla_cpu_multi_thread_eigen=false"]
    assert one["JAX_PLATFORMS"] == "cpu" and one["JAXFACE_CACHE"] == "/cache"
    assert one["OMP_NUM_THREADS"] == "1" and one["RAY_USAGE_STATS_ENABLED"] == "0"
    four = worker_environment(4.0, 0.5, None)
    assert "--xla_cpu_multi_thread_eigen=false" not in four["XLA_FLAGS"]
    assert "JAX_PLATFORMS" not in four and four["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    assert four["JAXFACE_CACHE"] == "off" and four["OMP_NUM_THREADS"] == "4"


def test_segments_shorter_than_the_overlap_are_refused_before_any_model_loads(tmp_path):
    cam = tmp_path / "cam"
    cam.mkdir()
    for i in range(30):
        (cam / f"{i:03d}.png").write_bytes(b"")  # never decoded: planning counts the files
    kwargs = {"weights": str(tmp_path / "no_weights"), "config": {}}
    with pytest.raises(JobError, match=r"overlap \(20 frames\) must be shorter than a segment"):
        run_with_ray(kwargs, [str(cam)], tmp_path / "out", segment_frames=10, overlap=20)
    assert not (tmp_path / "out").exists()


def _cli(*args, env=None, **kw):
    return subprocess.run(
        [sys.executable, "-m", "jaxface", "track", *args],
        capture_output=True,
        text=True,
        env=env or _env(),
        timeout=600,
        **kw,
    )


def _env():
    env = dict(os.environ)
    env["PYTHONWARNINGS"] = "ignore"
    return env


def test_cli_refuses_bad_engine_values_before_loading_models(tmp_path):
    cam = tmp_path / "cam"
    cam.mkdir()
    missing_weights = str(tmp_path / "no_weights")  # reaching the models would be another error
    port = _closed_port()
    r = _cli(
        str(cam),
        "--out",
        str(tmp_path / "o"),
        "--weights",
        missing_weights,
        f"--ray=127.0.0.1:{port}",
    )
    assert r.returncode == 2 and f"127.0.0.1:{port}: no Ray head node answers" in r.stderr, r.stderr
    r = _cli(
        str(cam), "--out", str(tmp_path / "o"), "--weights", missing_weights, "--workers", "64"
    )
    assert r.returncode == 2 and "needs 64 CPU cores" in r.stderr, r.stderr
    r = _cli(
        str(cam),
        "--out",
        str(tmp_path / "o"),
        "--weights",
        missing_weights,
        "--cpus-per-worker",
        "0",
    )
    assert r.returncode == 2 and "--cpus-per-worker" in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------- a real cluster


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """One local Ray instance for the module (2 CPUs, 96 MiB object store, loopback, no dashboard)."""
    if ray.is_initialized():
        ray.shutdown()
    rt, started = distributed.start_ray(None, 2, 0, 96)
    assert started
    yield rt
    rt.shutdown()


def test_local_instance_listens_on_loopback_only_and_has_no_dashboard(cluster):
    import psutil

    procs = psutil.Process().children(recursive=True)
    names = " ".join(p.name() for p in procs)
    assert "gcs_server" in names and "raylet" in names  # the instance is this process's
    listening = []
    for p in procs:
        try:
            listening += [c for c in p.net_connections("inet") if c.status == psutil.CONN_LISTEN]
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    assert listening, "no listening socket found: the check would pass vacuously"
    assert {c.laddr.ip for c in listening} <= {"127.0.0.1", "::1", "::ffff:127.0.0.1"}, listening
    assert "dashboard" not in names
    assert cluster.get_runtime_context().gcs_address.startswith("127.0.0.1:")


@pytest.fixture(scope="module")
def cams(tmp_path_factory):
    """camA: 40 frames, camB: 24 frames (320x240 real footage)."""
    root = tmp_path_factory.mktemp("raycams")
    return [
        _copy_frames(_clip("Aaron_Guiel"), root / "camA", 40),
        _copy_frames(_clip("Aishwarya_Rai"), root / "camB", 24),
    ]


@pytest.fixture(scope="module")
def pipe_kwargs(weights_dir):
    return {"gallery": None, "weights": str(weights_dir), "config": {}}


@pytest.fixture(scope="module")
def pipe(pipe_kwargs):
    return distributed.build_pipeline(pipe_kwargs)


def _sequential(pipe, inputs, out: Path, segment_frames, overlap):
    """The in-process engine on the same segments (jaxface.scale.segments), for comparison."""
    from jaxface.job.checkpoint import pipeline_metadata
    from jaxface.scale import segments as S

    segs = S.plan_segments(
        inputs, None, segment_frames, overlap, None, align=S.job_alignment(pipe.config)
    )
    out.mkdir(parents=True)
    for s in segs:
        S.run_segment(pipe, s, out)
    return S.merge_segments(pipeline_metadata(pipe), segs, out, gallery=pipe.gallery)


def _snapshot(out: Path) -> dict:
    db = sqlite3.connect(out / "tracks.db")
    try:
        tracks = db.execute("SELECT * FROM tracks ORDER BY camera, track_id").fetchall()
    finally:
        db.close()
    return {
        **job_outputs(out),
        "tracks": tracks,
    }


@pytest.fixture(scope="module")
def reference(pipe, cams, tmp_path_factory):
    """The in-process results: whole cameras, and 10-frame segments with a 5-frame overlap."""
    root = tmp_path_factory.mktemp("rayref")
    _sequential(pipe, cams, root / "whole", None, 0)
    _sequential(pipe, cams, root / "seg", 10, 5)
    return {"whole": _snapshot(root / "whole"), "seg": _snapshot(root / "seg")}


def _run(pipe_kwargs, pipe, cams, out, **kw):
    kw.setdefault("workers", 2)
    return run_with_ray(pipe_kwargs, cams, out, pipe=pipe, progress=False, keep_ray=True, **kw)


@pytest.mark.slow
def test_whole_cameras_on_two_workers_equal_the_in_process_run(
    cluster, pipe_kwargs, pipe, cams, reference, tmp_path, monkeypatch
):
    monkeypatch.setenv(
        "JAXFACE_CACHE", str(tmp_path / "cold_cache")
    )  # the workers' cache starts empty
    # and not the cache an earlier test of this session enabled in this process (the driver prefers the active one)
    monkeypatch.setattr("jaxface.compile_cache.active_cache_dir", lambda: None)
    report = _run(pipe_kwargs, pipe, cams, tmp_path / "out")
    assert report["status"] == "complete" and report["errors"] == 0
    assert _snapshot(tmp_path / "out") == reference["whole"]
    # the single-process job writes the same CSVs too
    from jaxface.run import run_to_directory

    run_to_directory(pipe, cams, tmp_path / "single", progress=False)
    single = _snapshot(tmp_path / "single")
    assert single["csv"] == reference["whole"]["csv"]
    engine = report["engine"]
    assert len(engine["per_worker"]) == 2  # both workers ran a camera
    first, second = engine["worker_start"]
    assert engine["staggered_start"]  # a cold cache: the first worker compiled alone
    assert first["cache"]["misses"] > 0 and first["cache"]["writes"] > 0
    assert (
        second["cache"]["misses"] == 0 and second["cache"]["hits"] > 0
    )  # the second did not recompile
    for w in engine["worker_start"]:
        assert "--xla_cpu_multi_thread_eigen=false" in w["env"]["XLA_FLAGS"]
        assert w["env"]["JAX_PLATFORMS"] == "cpu"
    # a local instance pins each one-CPU worker to its own core
    sets = distributed.worker_cpu_sets(2, 1)
    assert sets is not None and engine["cpu_sets"] == sets
    assert sorted(w["cpus"] for w in engine["worker_start"]) == sorted(sets)
    assert not (tmp_path / "out" / RAY_STATE_DIR).exists()


def test_worker_cpu_sets():
    import os

    mine = sorted(os.sched_getaffinity(0))
    n = len(mine)
    assert distributed.worker_cpu_sets(1, 1) == [mine[:1]]
    assert distributed.worker_cpu_sets(n, 1) == [[c] for c in mine]
    assert distributed.worker_cpu_sets(n + 1, 1) is None  # more than the process has: no pinning
    assert distributed.worker_cpu_sets(1, 0.5) is None  # fractions share cores: no pinning
    if n >= 2:
        assert distributed.worker_cpu_sets(1, 2) == [mine[:2]]


@pytest.mark.slow
def test_segments_on_two_workers_equal_the_in_process_segments_and_memory_stays_flat(
    cluster, pipe_kwargs, pipe, cams, reference, tmp_path
):
    report = _run(pipe_kwargs, pipe, cams, tmp_path / "out", segment_frames=10, overlap=5)
    assert report["status"] == "complete" and report["errors"] == 0
    assert _snapshot(tmp_path / "out") == reference["seg"]
    engine = report["engine"]
    assert engine["segments_total"] == len(engine["segments"]) == 6  # 4 + 2
    for w in engine["per_worker"].values():
        rss = w["rss_mb"]
        if (
            len(rss) >= 3
        ):  # after its first segment (compilations of new shapes) a worker stays flat
            assert max(rss[1:]) - rss[1] < 40, rss
    for s in engine["segments"]:
        assert s["worker"]["cores_used"] <= 1.5, s  # a one-CPU worker uses about one core
    assert engine["overhead_per_segment_s"]["median"] < 2.0


def _run_killing_a_worker(pipe_kwargs, pipe, cams, out: Path, camera: str):
    """The Ray run with the worker that runs ``camera`` SIGKILLed once it has begun the segment; (report, killed)."""
    killed: dict = {}
    stop = threading.Event()
    watcher = threading.Thread(target=_watch_and_kill, args=(out, camera, killed, stop))
    watcher.start()
    try:
        report = _run(pipe_kwargs, pipe, cams, out)
    finally:
        stop.set()
        watcher.join()
    return report, killed


def _watch_and_kill(out: Path, camera: str, killed: dict, stop: threading.Event):
    """SIGKILL the worker that runs ``camera``'s segment as soon as it has begun it (its CSV exists: the
    default mode writes rows in batches, so a short segment's rows may all come at its end)."""
    folder = out / RAY_STATE_DIR / "workers"
    while not stop.is_set():
        for f in folder.glob("*.json") if folder.is_dir() else []:
            try:
                st = json.loads(f.read_text())
            except (OSError, ValueError):
                continue
            seg = next(
                (x for x in st.get("segments", [st["segment"]]) if x["camera"] == camera), None
            )
            if st["state"] != "running" or seg is None:
                continue
            seg_dir = out / ".jaxface_segments" / camera / f"{seg['index']:05d}"
            csv = seg_dir / f"{camera}.csv"
            if csv.is_file() and not (seg_dir / "DONE.json").exists():
                killed.update(pid=st["pid"], rows=csv.read_text().count("\n"))
                os.kill(st["pid"], signal.SIGKILL)
                return
        time.sleep(0.05)


@pytest.mark.slow
def test_a_worker_killed_mid_segment_is_retried_and_the_outputs_are_the_same(
    cluster, pipe_kwargs, pipe, cams, reference, tmp_path
):
    out = tmp_path / "out"
    report, killed = _run_killing_a_worker(pipe_kwargs, pipe, cams, out, "camA")
    assert killed, "the worker was never caught mid-segment: the test proved nothing"
    assert report["status"] == "complete" and report["errors"] == 0, report
    assert _snapshot(out) == reference["whole"]
    engine = report["engine"]
    assert (
        str(killed["pid"]) not in engine["per_worker"]
    )  # its segment finished on a restarted worker
    assert any(w["restarted"] for w in engine["per_worker"].values())


@pytest.mark.slow
def test_a_bad_segment_is_reported_and_the_rest_processed(
    cluster, pipe_kwargs, pipe, cams, reference, tmp_path
):
    """camB's frames 13-15 are corrupt (its second segment): named in the errors, the rest is processed exactly
    as the in-process engine processes the same input."""
    bad = tmp_path / "camB"
    shutil.copytree(cams[1], bad)
    files = sorted(bad.iterdir())
    files[12].write_bytes(b"")
    files[13].write_bytes(np.random.default_rng(0).integers(0, 256, 4000, np.uint8).tobytes())
    files[14].write_bytes(files[14].read_bytes()[:500])
    inputs = [cams[0], str(bad)]
    report = _run(pipe_kwargs, pipe, inputs, tmp_path / "out", segment_frames=10, overlap=5)
    assert report["status"] == "complete" and report["errors"] >= 3
    _sequential(pipe, inputs, tmp_path / "seq", 10, 5)
    got, want = _snapshot(tmp_path / "out"), _snapshot(tmp_path / "seq")
    assert got == want
    messages = " ".join(e["error"] for e in got["errors"])
    for f in files[12:15]:
        assert f.name in messages
    assert got["csv"]["camA.csv"] == reference["seg"]["csv"]["camA.csv"]
    assert got["csv"]["camB.csv"]  # its good frames have rows


@pytest.mark.slow
def test_driver_interrupted_then_resumed_gives_the_same_outputs(
    cams, weights_dir, reference, tmp_path
):
    """SIGINT to the driver while its one task (both whole cameras, batched) runs: exit 130, nothing
    merged; --resume runs what is not done (the task in flight may still finish in its worker)."""
    out = tmp_path / "out"
    # one worker: both cameras are one task (jaxface.scale.tasks.plan_tasks)
    args = [*cams, "--out", str(out), "--weights", str(weights_dir), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxface", "track", *args],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 400
        while time.time() < deadline and proc.poll() is None:
            # the task's segment folders begun (their CSVs exist): it is mid-way (the default mode writes
            # rows in batches, so these short cameras' rows may all come at the end)
            if any((out / ".jaxface_segments").glob("*/*/*.csv")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "--resume" in err and not list(out.glob("*.csv"))  # nothing merged
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    r = _cli(*args, "--resume")
    assert r.returncode == 0, r.stderr
    # the task in flight at the SIGINT may still finish in its worker (a separate process) before Ray stops it
    done = re.search(r"(\d) of 2 segment\(s\) already done, (\d) to run", r.stderr)
    assert done and int(done[1]) + int(done[2]) == 2, r.stderr
    snap = _snapshot(out)
    assert snap["csv"] == reference["whole"]["csv"]
    assert snap["identities"] == reference["whole"]["identities"]
    assert snap["groups"] == reference["whole"]["groups"]


@pytest.fixture(scope="module")
def cams4(cams, tmp_path_factory):
    """Four whole cameras: camA (40 frames), camB (24) and two more real 320x240 clips of 24 frames."""
    root = tmp_path_factory.mktemp("raycams4")
    return [
        *cams,
        _copy_frames(_clip("Albert_Brooks"), root / "camC", 24),
        _copy_frames(_clip("Agbani_Darego"), root / "camD", 24),
    ]


@pytest.mark.slow
def test_four_cameras_on_two_workers_run_as_two_batched_tasks_and_survive_a_killed_worker(
    cluster, pipe_kwargs, pipe, cams4, tmp_path
):
    """4 whole cameras on 2 workers: 2 tasks of 2 cameras (one run_job each, batch 2); the worker running camA's
    task is SIGKILLed once it has written rows: Ray retries the task, its segment folders are replaced, and the
    outputs are those of one camera per segment in this process and (CSVs) of the plain single process."""
    from jaxface.run import run_to_directory

    _sequential(pipe, cams4, tmp_path / "ref", None, 0)
    reference = _snapshot(tmp_path / "ref")
    out = tmp_path / "out"
    report, killed = _run_killing_a_worker(pipe_kwargs, pipe, cams4, out, "camA")
    assert killed, "the worker was never caught mid-task: the test proved nothing"
    assert report["status"] == "complete" and report["errors"] == 0, report
    got = _snapshot(out)
    assert got == reference
    run_to_directory(pipe, cams4, tmp_path / "single", progress=False)
    assert got["csv"] == _snapshot(tmp_path / "single")["csv"]
    engine = report["engine"]
    assert engine["tasks_total"] == 2
    assert sorted(t["segments"] for t in engine["tasks"]) == [
        [["camA", 0], ["camB", 0]],
        [["camC", 0], ["camD", 0]],
    ]
    # progress and the summary stay per segment, each with its task
    assert sorted((s["camera"], s["task"]) for s in engine["segments"]) == [
        ("camA", 0),
        ("camB", 0),
        ("camC", 1),
        ("camD", 1),
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["run"]["engine"]["segments"]) == 4
    # Ray's own time for the task that was not killed (the killed one's includes the restart and the rerun)
    assert min(t["overhead_s"] for t in summary["run"]["engine"]["tasks"]) < 2.0
    # each worker compiled for its first task's cameras: a batch of two 320x240 cameras
    for w in engine["worker_start"]:
        assert w["warm_shapes"] == [[240, 320], [240, 320]]
    assert str(killed["pid"]) not in engine["per_worker"]
    assert any(w["restarted"] for w in engine["per_worker"].values())
