"""Ray as the engine of ``jaxface track --ray [ADDRESS] --workers N``: the job's time segments (``jaxface.scale.segments``)
run as Ray actor tasks, the driver merges them into the outputs a single-process run writes (docs/scale.md, "Ray").

* The driver (this process) validates everything, builds the pipeline once for its metadata and the segments'
  fingerprints (no compilation), plans the segments (:func:`jaxface.scale.segments.plan_segments`), skips the verified
  ones with ``resume`` (:func:`jaxface.scale.segments.is_done`), groups the rest into tasks
  (:func:`jaxface.scale.tasks.plan_tasks`: the cameras' segments of one frame range together, whole cameras split
  over the workers) and hands the tasks to a :class:`ray.util.ActorPool`.
* Each worker is a Ray actor holding ``cpus_per_worker`` CPUs (and ``gpus_per_worker`` GPUs): it builds the
  :class:`~jaxface.job.engine.Engine` once, compiles its step for the cameras of its first task (their batch and
  canvas) through the shared persistent compilation cache (the first worker compiles, the others start once its
  programs are in the cache), and then runs task after task: one run_job of the task's cameras, batched
  (:func:`jaxface.scale.tasks.run_task`; a task of one segment: :func:`jaxface.scale.segments.run_segment`), each
  camera's outputs in its own segment folder under ``OUTDIR/.jaxface_segments/``.
  XLA's threads follow the CPUs it holds (environment in the actor's ``runtime_env``: one CPU turns XLA:CPU's Eigen
  thread pool off, so the worker uses one core).
* Faults: a worker that dies (killed, out of memory) is restarted by Ray and its task retried
  (``max_task_retries``; the task's segment folders are replaced); a task that still fails, or a bad segment
  (corrupt frames: reported by run_job in that camera's segment, the rest processed), is reported and the others go
  on; the run then exits 1. Progress and ``summary.json``'s ``run.engine.segments[]`` stay per segment (each with
  its ``task``); ``run.engine.tasks[]`` has each task's times and Ray's overhead. Ctrl-C stops the driver and the
  workers; ``--resume`` runs only the segments without a verified ``DONE.json``.
* The driver merges (:func:`jaxface.scale.segments.merge_segments`: stitching, CSVs, summary.json, tracks.db, the batch
  pass, the report page). Merging and the batch pass are the serial part of the job.

A local Ray instance (the default, no ADDRESS) listens on 127.0.0.1 only, starts no dashboard and sends no usage
statistics. ``ADDRESS`` connects to a running cluster (``ray start --head``) whose nodes have jaxface, its weights and
the inputs at the same paths.
"""

import json
import os
import shutil
import socket
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

from jaxface import compile_cache
from jaxface._fs import write_text_atomically
from jaxface.compile_cache import cache_stats, enable_compilation_cache
from jaxface.job.checkpoint import pipeline_metadata
from jaxface.job.config import PipelineConfig
from jaxface.job.engine import Engine
from jaxface.job.options import RunOptions, no_other_keywords, options_from
from jaxface.job.progress import Progress
from jaxface.rundir import (
    RAY_STATE_DIR,
    SEGMENTS_DIR,
    JobError,
)
from jaxface.scale.local import NOT_SEGMENTED, prepare_segmented_folder, split_done
from jaxface.scale.segments import (
    SegmentOptions,
    interrupted_report,
    job_alignment,
    merge_segments,
    plan_segments,
    run_segment,
    segment_fingerprints,
    write_interrupted_summary,
)
from jaxface.scale.tasks import plan_tasks, run_task
from jaxface.video import camera_names, open_source

DEFAULT_RETRIES = 2
DEFAULT_OBJECT_STORE_MB = (
    128  # segments exchange small reports only; the frames never travel through Ray
)
CONNECT_TIMEOUT_S = 5.0
MAX_WORKERS = 1024


class RayEngineError(JobError):
    """Unusable engine arguments or an unreachable cluster (the command exits 2 before any work)."""


# ---- arguments --------------------------------------------------------------------------------------------------
def available_cpus() -> int:
    """The cores this process may run on (its CPU affinity), which a local Ray instance is given."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def check_engine_arguments(
    workers, cpus_per_worker, gpus_per_worker, retries, address=None, cores=None
) -> None:
    """Raise RayEngineError naming the value and what was expected. ``cores``: the local machine's (None: this
    process's CPU affinity); checked only when no ``address`` is given (a cluster's size is checked on connecting)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= MAX_WORKERS:
        raise RayEngineError(f"--workers must be an integer in [1, {MAX_WORKERS}], got {workers!r}")
    for name, value, low in (
        ("--cpus-per-worker", cpus_per_worker, 0.0),
        ("--gpus-per-worker", gpus_per_worker, 0.0),
    ):
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or value != value
            or value < low
            or value > 1024
        ):
            raise RayEngineError(f"{name} must be a number in [0, 1024], got {value!r}")
    if cpus_per_worker <= 0:
        raise RayEngineError(
            f"--cpus-per-worker must be > 0 (each worker runs the pipeline on CPU cores), got {cpus_per_worker!r}"
        )
    if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= 100:
        raise RayEngineError(f"retries must be an integer in [0, 100], got {retries!r}")
    if address is None:
        cores = available_cpus() if cores is None else cores
        need = workers * cpus_per_worker
        if need > cores:
            raise RayEngineError(
                f"--workers {workers} x --cpus-per-worker {cpus_per_worker:g} needs {need:g} CPU cores, this machine "
                f"has {cores}: use at most --workers {max(1, int(cores // cpus_per_worker))} (more workers than "
                "cores only queue behind each other and each still compiles and holds a pipeline)"
            )


@dataclass(frozen=True)
class RayOptions:
    """The Ray engine's settings (``jaxface track --workers/--cpus-per-worker/--gpus-per-worker/--ray``;
    docs/scale.md). ``address`` None: a local Ray started (and stopped) by this run. ``keep_ray``: leave the Ray
    instance running (tests, benchmarks)."""

    workers: int = 1
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0
    address: str | None = None
    retries: int = DEFAULT_RETRIES
    object_store_mb: int = DEFAULT_OBJECT_STORE_MB
    ray_temp_dir: str | Path | None = None
    keep_ray: bool = False

    def check(self) -> None:
        """RayEngineError naming a value out of range (:func:`check_engine_arguments`)."""
        check_engine_arguments(
            self.workers, self.cpus_per_worker, self.gpus_per_worker, self.retries, self.address
        )


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Fail fast, naming the address, when nothing answers there (``ray.init`` itself retries for minutes).
    ``auto`` and ``ray://`` client addresses are checked the same way (host:port); ``auto`` is left to Ray."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayEngineError(
            f"--ray {address!r}: expected HOST:PORT of a Ray head node (for instance 127.0.0.1:6379, as "
            "`ray start --head` prints), ray://HOST:PORT, auto, or no value to start a local instance"
        )
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise RayEngineError(
            f"--ray {address}: no Ray head node answers there ({exc.strerror or exc}); start one with "
            f"`ray start --head --port {port}` or leave ADDRESS out to start a local instance"
        ) from None


# ---- the worker --------------------------------------------------------------------------------------------------
def worker_environment(cpus_per_worker: float, gpus_per_worker: float, cache_dir) -> dict:
    """Environment of a worker process: XLA's and OpenCV's threads limited to the CPUs it holds, the shared
    compilation cache, CPU-only JAX for CPU workers (GPU workers: no preallocation when they share a GPU)."""
    env = {"RAY_USAGE_STATS_ENABLED": "0", "JAXFACE_CACHE": str(cache_dir) if cache_dir else "off"}
    threads = max(1, int(cpus_per_worker))
    flags = os.environ.get("XLA_FLAGS", "").split()
    flags = [f for f in flags if not f.startswith("--xla_cpu_multi_thread_eigen")]
    if threads == 1:
        flags.append("--xla_cpu_multi_thread_eigen=false")
    env["XLA_FLAGS"] = " ".join(flags)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(threads)
    env["JAXFACE_WORKER_THREADS"] = str(threads)
    if gpus_per_worker <= 0:
        env["JAX_PLATFORMS"] = "cpu"
    elif gpus_per_worker < 1:
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


def worker_cpu_sets(workers: int, cpus_per_worker: float) -> list[list[int]] | None:
    """The CPUs each worker of a local instance is pinned to: worker i gets the i-th run of ``cpus_per_worker`` of
    this process's CPUs, so "one CPU each" is one core each (unpinned, a one-CPU worker used 1.3-1.5 cores: its
    decoding thread and XLA's threads outside the limited pool). None (no pinning) for fractional CPUs or when the
    workers need more CPUs than this process has."""
    if cpus_per_worker < 1 or float(cpus_per_worker) != int(cpus_per_worker):
        return None
    try:
        mine = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    per = int(cpus_per_worker)
    if workers * per > len(mine):
        return None
    return [mine[i * per : (i + 1) * per] for i in range(workers)]


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as f:
            return round(int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)
    except (OSError, ValueError, IndexError):
        return None


class SegmentWorker:
    """One Ray worker: a pipeline built and compiled once, then segments one after another (made a Ray actor by
    :func:`_actor_class`; usable in-process for tests)."""

    def __init__(self, pipeline_kwargs: dict, out_dir: str, fps=None, warm_hw=None, cpus=None):
        import ray

        t0 = time.perf_counter()
        self.cpus = None
        if (
            cpus
        ):  # before JAX starts its threads, which inherit it (a restarted actor is pinned again)
            try:
                os.sched_setaffinity(0, set(cpus))
                self.cpus = sorted(os.sched_getaffinity(0))
            except (AttributeError, OSError, ValueError):
                self.cpus = None
        threads = int(os.environ.get("JAXFACE_WORKER_THREADS", "0") or 0)
        if threads:
            import cv2

            cv2.setNumThreads(threads)

        enable_compilation_cache()  # JAXFACE_CACHE from the runtime_env: the driver's folder, or off
        self.pipe = build_pipeline(pipeline_kwargs)
        self.out_dir, self.fps = out_dir, fps
        self.pid = os.getpid()
        try:
            with (
                warnings.catch_warnings()
            ):  # the property reads a deprecated attribute inside Ray itself
                warnings.simplefilter("ignore")
                self.restarted = bool(ray.get_runtime_context().was_current_actor_reconstructed)
        except Exception:  # outside an actor (tests) or an older Ray
            self.restarted = False
        self.warm_s = 0.0
        self.warm_shapes = _warm_shapes(warm_hw)
        if self.warm_shapes:
            # compile the step for the cameras of its first task now (batch and canvas; the shared cache)
            import numpy as np

            t1 = time.perf_counter()
            self.pipe.process([np.zeros((2, *hw, 3), np.uint8) for hw in self.warm_shapes])
            self.warm_s = time.perf_counter() - t1
        self.start_s = time.perf_counter() - t0
        self.cache_at_start = cache_stats()
        self.segments = 0

    def ready(self) -> dict:

        return {
            "pid": self.pid,
            "start_s": round(self.start_s, 3),
            "warm_s": round(self.warm_s, 3),
            "warm_shapes": [list(hw) for hw in self.warm_shapes],
            "cpus": self.cpus,
            "restarted": self.restarted,
            "cache": cache_stats(),
            "rss_mb": _rss_mb(),
            "env": {k: os.environ.get(k) for k in ("XLA_FLAGS", "JAX_PLATFORMS", "JAXFACE_CACHE")},
        }

    def _status(self, seg, state: str, segments=None) -> None:
        folder = Path(self.out_dir) / RAY_STATE_DIR / "workers"
        segments = [seg] if segments is None else list(segments)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            write_text_atomically(  # a status file for people and tests: not worth a sync
                folder / f"{self.pid}.json",
                json.dumps(
                    {
                        "pid": self.pid,
                        "state": state,
                        "segment": asdict(seg),
                        "segments": [asdict(s) for s in segments],
                        "time": time.time(),
                    }
                ),
                durable=False,
            )
        except OSError:
            pass  # a status file is for people and tests; the segment's own outputs decide

    def run(self, seg, fingerprint: dict | None = None) -> dict:
        """Run one segment; returns what the driver reports (the segment, run_job's report, times, memory)."""

        self._status(seg, "running")
        wall0, cpu0 = time.perf_counter(), time.process_time()
        started = time.time()
        try:
            report = run_segment(
                self.pipe, seg, self.out_dir, fps=self.fps, fingerprint=fingerprint
            )
        except Exception as exc:
            raise SegmentFailed(
                f"{seg.camera} segment {seg.index} (frames {seg.own_start + 1}-{seg.own_stop}): "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        finally:
            self._status(seg, "idle")
        self.segments += 1
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        return {
            "segment": asdict(seg),
            "report": {
                k: report.get(k)
                for k in ("status", "steps", "camera_frames", "errors", "failed_cameras")
            },
            "worker": self._record(started, wall, cpu),
        }

    def _record(self, started: float, wall: float, cpu: float) -> dict:
        """This worker after a segment or task: its process, what it ran, the task's wall / CPU time, memory, cache."""

        return {
            "pid": self.pid,
            "restarted": self.restarted,
            "segments_run": self.segments,
            "started": started,
            "wall_s": round(wall, 3),
            "cpu_s": round(cpu, 3),
            "cores_used": round(cpu / wall, 3) if wall > 0 else None,
            "rss_mb": _rss_mb(),
            "cache": cache_stats(),
        }

    def run_task(self, index: int, segments, fingerprints) -> dict:
        """Run one task (:mod:`jaxface.scale.tasks`: several cameras' segments of one frame range in one run_job;
        a task of one segment is :meth:`run`'s). Returns the task's times and a report per segment."""

        segments = list(segments)
        self._status(segments[0], "running", segments)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        started = time.time()
        try:
            if len(segments) == 1:
                reports = [
                    run_segment(
                        self.pipe,
                        segments[0],
                        self.out_dir,
                        fps=self.fps,
                        fingerprint=fingerprints[0],
                    )
                ]
            else:
                reports = run_task(self.pipe, segments, self.out_dir, self.fps, fingerprints)[
                    "segments"
                ]
        except Exception as exc:
            names = ", ".join(
                f"{s.camera} segment {s.index} (frames {s.own_start + 1}-{s.own_stop})"
                for s in segments
            )
            raise SegmentFailed(f"task {index}: {names}: {type(exc).__name__}: {exc}") from exc
        finally:
            self._status(segments[0], "idle", segments)
        self.segments += len(segments)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        keys = ("status", "steps", "camera_frames", "errors", "failed_cameras")
        return {
            "task": index,
            "segments": [asdict(s) for s in segments],
            "reports": [{k: r.get(k) for k in keys} for r in reports],
            "worker": self._record(started, wall, cpu),
        }


def _warm_shapes(warm_hw) -> list:
    """``warm_hw``: None, one (height, width), or a list of them (the cameras of a task) -> a list of (h, w)."""
    if warm_hw is None:
        return []
    if len(warm_hw) == 2 and all(isinstance(v, int) for v in warm_hw):
        return [tuple(warm_hw)]
    return [tuple(int(v) for v in hw) for hw in warm_hw]


class SegmentFailed(RuntimeError):
    """A segment raised in its worker (the message names the camera, segment and frames)."""


def pipeline_config(kwargs: dict):
    """The PipelineConfig of ``pipeline_kwargs['config']`` (a dict of its fields, or one), validated."""

    config = kwargs.get("config") or {}
    return config if isinstance(config, PipelineConfig) else PipelineConfig(**config)


def build_pipeline(kwargs: dict):
    """The Engine of ``pipeline_kwargs``: gallery, weights, recognizer, detector, config (a dict of
    PipelineConfig fields)."""

    rest = {k: v for k, v in kwargs.items() if k != "config"}
    return Engine(config=pipeline_config(kwargs), **rest)


def _cache_has_programs(cache_dir) -> bool:
    """Does the compilation cache folder hold any compiled program yet (None: no cache)?"""
    if not cache_dir:
        return False
    try:
        with os.scandir(cache_dir) as entries:
            return any(e.name.endswith(".xla") for e in entries)
    except OSError:
        return False


def _actor_class(ray):
    return ray.remote(SegmentWorker)


# ---- Ray -----------------------------------------------------------------------------------------------------------
def _import_ray(local: bool):
    """Import Ray configured for this job. A local instance binds to loopback only: Ray takes its node address from
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` (off: 127.0.0.1, as it does on laptops), read when it is imported."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    if local:
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    try:
        import ray
    except ImportError:
        raise RayEngineError(
            "--ray needs Ray, an optional extra: pip install 'jaxface[ray]'"
        ) from None
    if local:
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False  # when Ray was imported before this call
    return ray


def start_ray(address, num_cpus: int, num_gpus: float | None, object_store_mb: int, temp_dir=None):
    """Connect to ``address`` or start a local instance (loopback, no dashboard, no usage statistics).
    Returns (ray, started_here)."""
    local = address is None
    if not local:
        check_address(address)
    ray = _import_ray(local)
    if ray.is_initialized():
        return ray, False
    kwargs = dict(configure_logging=False, log_to_driver=True, include_dashboard=False)
    if local:
        kwargs.update(
            address="local",
            num_cpus=num_cpus,
            num_gpus=num_gpus,
            object_store_memory=int(object_store_mb) * 2**20,
            _node_ip_address="127.0.0.1",
        )
        if temp_dir is not None:
            kwargs["_temp_dir"] = str(temp_dir)
    else:
        kwargs = dict(configure_logging=False, log_to_driver=True, address=address)
    try:
        with warnings.catch_warnings():
            # Ray starts its processes with fork + exec, which JAX's fork warning does not tell apart from a fork
            warnings.filterwarnings(
                "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
            )
            ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise RayEngineError(
            f"--ray {address or '(local)'}: Ray could not start or connect: {exc}"
        ) from exc
    return ray, True


def _check_cluster(ray, workers, cpus_per_worker, gpus_per_worker, address) -> dict:
    resources = ray.cluster_resources()
    cpus, gpus = float(resources.get("CPU", 0)), float(resources.get("GPU", 0))
    where = f"the Ray cluster at {address}" if address else "the local Ray instance"
    if workers * cpus_per_worker > cpus:
        raise RayEngineError(
            f"--workers {workers} x --cpus-per-worker {cpus_per_worker:g} needs {workers * cpus_per_worker:g} "
            f"CPUs, {where} has {cpus:g}"
        )
    if workers * gpus_per_worker > gpus:
        raise RayEngineError(
            f"--workers {workers} x --gpus-per-worker {gpus_per_worker:g} needs {workers * gpus_per_worker:g} "
            f"GPUs, {where} has {gpus:g}"
        )
    return {"cpus": cpus, "gpus": gpus}


# ---- the driver ----------------------------------------------------------------------------------------------------
def run_with_ray(
    pipeline_kwargs: dict,
    inputs: list,
    out_dir,
    *,
    options: RunOptions | None = None,
    segmenting: SegmentOptions | None = None,
    engine_options: RayOptions | None = None,
    pipe=None,
    **kwargs,
) -> dict:
    """Run the job's segments on Ray workers and merge them into ``out_dir`` (see the module docstring).

    ``pipeline_kwargs``: what each worker builds its Engine from (``gallery``, ``weights``, ``recognizer``,
    ``detector`` and ``config``, a dict of PipelineConfig fields); ``pipe``: the driver's own pipeline of the same
    arguments when it already has one (metadata and fingerprints; else it is built here, without compiling).
    ``options`` (:class:`~jaxface.job.options.RunOptions`: ``names``, ``fps``, ``resume``, ``force``, ``online``,
    ``progress``), ``segmenting`` (:class:`~jaxface.scale.segments.SegmentOptions`; ``segment_frames`` None: whole
    cameras) and ``engine_options`` (:class:`RayOptions`: ``workers``, ``cpus_per_worker``, ``gpus_per_worker``,
    ``address``, ``retries``, ``object_store_mb``, ``ray_temp_dir``, ``keep_ray``), or their fields as keywords.
    The segments to run are grouped into tasks (:func:`jaxface.scale.tasks.plan_tasks`: the cameras' segments of
    one frame range together, whole cameras split into ``workers`` tasks; ``cameras_per_task`` caps a task, 1 runs
    one camera per task); each task is one run_job on one worker, its cameras batched.

    Returns the merge report with ``engine`` (workers, cluster, per-segment times, retries, Ray's overhead). Raises
    RayEngineError / JobError / OutputError (the CLI's exit 2) before any segment runs.
    """
    t_start = time.perf_counter()
    options = options_from(RunOptions, options, kwargs, "run_with_ray")
    segmenting = options_from(SegmentOptions, segmenting, kwargs, "run_with_ray")
    engine_options = options_from(RayOptions, engine_options, kwargs, "run_with_ray")
    no_other_keywords(kwargs, "run_with_ray")
    options.refuse("Ray workers", *NOT_SEGMENTED)
    engine_options.check()
    try:
        plan_tasks([], engine_options.workers, segmenting.cameras_per_task)
    except ValueError as exc:
        raise RayEngineError(str(exc)) from None
    config = pipe.config if pipe is not None else pipeline_config(pipeline_kwargs)
    open_errors: list = []
    segments = plan_segments(  # bad segment lengths are refused before any model loads
        inputs,
        options.names,
        segmenting.segment_frames,
        segmenting.frames_of_overlap,
        options.fps,
        align=job_alignment(config),
        errors=open_errors,
    )
    if pipe is None:
        pipe = build_pipeline(pipeline_kwargs)
    for _name, message in open_errors:
        print(f"error: {message}", file=sys.stderr)
    out = Path(out_dir)
    done, tasks, fingerprints = _prepare_run(
        pipe, inputs, out, segments, options, segmenting, engine_options
    )
    bar = Progress(
        sum(s.stop - s.start for s in segments),
        sys.stderr.isatty() if options.progress is None else bool(options.progress),
        unit="camera-frame",
    )
    bar.skip(sum(s.stop - s.start for s in done))
    engine = _engine_record(engine_options, segmenting, segments, done, tasks)
    status = "complete"
    try:
        if tasks:
            status = _run_tasks_on_ray(
                pipeline_kwargs, out, tasks, fingerprints, options.fps, engine, bar, engine_options
            )
    finally:
        bar.close()
    if status == "interrupted":
        return _interrupted(out, segments, done, engine)
    return _merge(pipe, segments, out, options.online, open_errors, engine, t_start, segmenting)


def _prepare_run(pipe, inputs, out: Path, segments, options, segmenting, engine_options):
    """The folder rules and the job record of the in-process segmented driver (a run on Ray and one in this
    process are the same job, and either can --resume the other's segments); returns the segments already done,
    the tasks to run and every segment's fingerprint."""
    names = (
        [str(n) for n in options.names]
        if options.names is not None
        else camera_names([str(i) for i in inputs])
    )
    prepare_segmented_folder(pipe, inputs, names, out, options, segmenting)
    if not options.resume:
        shutil.rmtree(out / RAY_STATE_DIR, ignore_errors=True)  # status files of an interrupted run
    fingerprints = segment_fingerprints(pipe, segments, options.fps)
    done, todo = split_done(out, segments, fingerprints, options.resume)
    tasks = plan_tasks(todo, engine_options.workers, segmenting.cameras_per_task, plan=segments)
    if options.resume:
        print(
            f"note: --resume: {len(done)} of {len(segments)} segment(s) already done, {len(todo)} to run",
            file=sys.stderr,
        )
    return done, tasks, fingerprints


def _engine_record(engine_options: RayOptions, segmenting, segments, done, tasks) -> dict:
    """``summary.json``'s ``run.engine`` as it starts; the run fills in times, tasks and failures."""
    return {
        "engine": "ray",
        "address": engine_options.address,
        "workers": engine_options.workers,
        "cpus_per_worker": engine_options.cpus_per_worker,
        "gpus_per_worker": engine_options.gpus_per_worker,
        "retries": engine_options.retries,
        "segments_total": len(segments),
        "segments_skipped": len(done),
        "tasks_total": len(tasks),
        "cameras_per_task": segmenting.cameras_per_task,
        "segments": [],
        "tasks": [],
        "failed": [],
    }


def _interrupted(out: Path, segments, done, engine: dict) -> dict:
    """Stopped before the merge: the summary and report of an interrupted run (finished segments are kept)."""
    finished = len(engine["segments"]) + len(done)
    run = {
        "segments_planned": len(segments),
        "segments_done": finished,
        "engine": _summarise(engine),
    }
    write_interrupted_summary(out, run)
    print(
        f"interrupted: {finished} of {len(segments)} segment(s) are done in {out / SEGMENTS_DIR}; "
        "nothing was merged yet",
        file=sys.stderr,
    )
    return interrupted_report(engine=_summarise(engine))


def _merge(
    pipe, segments, out: Path, online: bool, open_errors, engine: dict, t_start: float, segmenting
) -> dict:
    """Merge the segments into OUTDIR (as the in-process driver does) and report the engine's numbers."""
    t0 = time.perf_counter()
    report = merge_segments(
        pipeline_metadata(pipe),
        segments,
        out,
        final_names=not online,
        errors=open_errors,
        gallery=pipe.gallery,
        iou_threshold=segmenting.iou_threshold,
        min_frames=segmenting.min_frames,
        extra={"engine": _summarise(engine)},
    )
    engine["merge_s"] = round(time.perf_counter() - t0, 3)
    elapsed = time.perf_counter() - t_start
    report["engine"] = _summarise(engine)
    report["elapsed_s"] = round(elapsed, 3)
    report.setdefault("steps", report.get("camera_frames", 0))
    report["camera_frames_per_s"] = (
        round(report.get("camera_frames", 0) / elapsed, 2) if elapsed > 0 else None
    )
    if engine["failed"]:
        report["errors"] = report.get("errors", 0) + len(engine["failed"])
    shutil.rmtree(out / RAY_STATE_DIR, ignore_errors=True)
    return report


def _run_tasks_on_ray(
    pipeline_kwargs, out, tasks, fingerprints, fps, engine: dict, bar, engine_options: RayOptions
) -> str:
    """Start (or join) Ray, check the cluster and run ``tasks`` on actors; returns complete / interrupted. A Ray
    this call started is shut down again unless ``engine_options.keep_ray``."""
    o = engine_options
    cache_dir = compile_cache.active_cache_dir() or compile_cache.configured_cache_dir()
    gpus = None if o.gpus_per_worker > 0 else 0
    ray, started_here = None, False
    try:
        t0 = time.perf_counter()
        ray, started_here = start_ray(
            o.address, available_cpus(), gpus, o.object_store_mb, o.ray_temp_dir
        )
        engine["ray_start_s"] = round(time.perf_counter() - t0, 3)
        engine["cluster"] = _check_cluster(
            ray, o.workers, o.cpus_per_worker, o.gpus_per_worker, o.address
        )
        workers = min(o.workers, len(tasks))
        pin = worker_cpu_sets(workers, o.cpus_per_worker) if o.address is None else None
        actors = _start_actors(
            ray, pipeline_kwargs, out, tasks, fps, workers, o, cache_dir, engine, pin
        )
        try:
            return _run_on_actors(ray, actors, tasks, fingerprints, o.retries, engine, bar)
        finally:
            for a in actors:
                ray.kill(a)
    finally:
        if ray is not None and started_here and not o.keep_ray:
            ray.shutdown()


def _summarise(engine: dict) -> dict:
    """The engine's record with per-worker totals and Ray's overhead per segment (median driver-seen time minus
    the worker's own time)."""
    import statistics

    out = dict(engine)
    tasks = engine.get("tasks", [])
    # Ray's own time per task (the driver's wait minus the worker's run), and spread over the task's segments
    per_task = [t["driver_s"] - t["worker"]["wall_s"] for t in tasks if "driver_s" in t]
    per_segment = [
        (t["driver_s"] - t["worker"]["wall_s"]) / max(1, len(t["segments"]))
        for t in tasks
        if "driver_s" in t
        for _ in t["segments"]
    ]
    for key, values in (("overhead_per_task_s", per_task), ("overhead_per_segment_s", per_segment)):
        if values:
            out[key] = {
                "median": round(statistics.median(values), 4),
                "max": round(max(values), 4),
            }
    per_worker: dict = {}
    for t in tasks:
        w = t["worker"]
        d = per_worker.setdefault(
            w["pid"],
            {
                "tasks": 0,
                "segments": 0,
                "wall_s": 0.0,
                "cpu_s": 0.0,
                "rss_mb": [],
                "restarted": False,
            },
        )
        d["tasks"] += 1
        d["segments"] += len(t["segments"])
        d["wall_s"] = round(d["wall_s"] + w["wall_s"], 3)
        d["cpu_s"] = round(d["cpu_s"] + w["cpu_s"], 3)
        d["rss_mb"].append(w["rss_mb"])
        d["restarted"] = d["restarted"] or w["restarted"]
        d["cache"] = w["cache"]
    out["per_worker"] = {str(k): v for k, v in per_worker.items()}
    return out


def _task_shapes(task, fps, config) -> list | None:
    """The processed sizes of a task's cameras (what its run_job compiles for), None when a camera cannot be
    opened (it reports its own problem). The automatic scale is taken as 1 (the probe decides in the worker)."""

    scale = (dict(config).get("scale", 1.0) if config else 1.0) or 1.0
    shapes = []
    for seg in task.segments:
        try:
            src = open_source(seg.source, seg.camera, fps)
        except Exception:  # the segment reports its own camera problems
            return None
        try:
            hw = (src.info.height, src.info.width)
        finally:
            src.close()
        shapes.append((max(1, round(hw[0] * scale)), max(1, round(hw[1] * scale))))
    return shapes


def _start_actors(
    ray, pipeline_kwargs, out: Path, tasks, fps, workers, o: RayOptions, cache_dir, engine, pin
):
    """Start ``workers`` actors, each warmed up for the cameras of task ``i`` (the pool hands the first tasks out
    in order, so a worker's first task does not compile). With a cold cache the first worker compiles alone and
    the others load its programs; with a cache that already holds programs all start at once (waiting would cost
    the first worker's start time on every run). Returns the ready actors."""
    actor = _actor_class(ray).options(
        num_cpus=o.cpus_per_worker,
        num_gpus=o.gpus_per_worker,
        max_restarts=-1,
        max_task_retries=o.retries,
        runtime_env={
            "env_vars": worker_environment(o.cpus_per_worker, o.gpus_per_worker, cache_dir)
        },
    )
    config = pipeline_kwargs.get("config")
    warm = [_task_shapes(tasks[i % len(tasks)], fps, config) for i in range(workers)]
    engine["cpu_sets"] = pin

    def start(i):
        return actor.remote(
            pipeline_kwargs, str(out.absolute()), fps, warm[i], None if pin is None else pin[i]
        )

    t0 = time.perf_counter()
    stagger = workers > 1 and not _cache_has_programs(cache_dir)
    engine["staggered_start"] = stagger
    actors = [start(i) for i in range(1 if stagger else workers)]
    ready = []
    try:
        if stagger:
            ready.append(ray.get(actors[0].ready.remote()))
            actors += [start(i) for i in range(1, workers)]
        ready += ray.get([a.ready.remote() for a in actors[len(ready) :]])
    except ray.exceptions.RayActorError as exc:
        for a in actors:
            ray.kill(a)
        raise RayEngineError(f"a Ray worker could not build the pipeline: {exc}") from exc
    engine["workers_ready_s"] = round(time.perf_counter() - t0, 3)
    engine["worker_start"] = ready
    return actors


def _run_on_actors(ray, actors, tasks, fingerprints, retries: int, engine: dict, bar) -> str:
    """Run every task of ``tasks`` (:class:`jaxface.scale.tasks.Task`) through an ActorPool of ``actors``,
    recording results and failures in ``engine``. Returns complete / interrupted (Ctrl-C)."""
    from ray.util import ActorPool

    t0 = time.perf_counter()
    pool = ActorPool(actors)
    submitted: dict = {}

    def call(a, task):
        submitted[task.index] = time.perf_counter()
        return a.run_task.remote(
            task.index,
            list(task.segments),
            [fingerprints[(s.camera, s.index)] for s in task.segments],
        )

    for task in tasks:
        pool.submit(call, task)
    finished = set()
    try:
        while pool.has_next():
            try:
                result = pool.get_next_unordered()
            except ray.exceptions.RayTaskError as exc:  # raised in the worker, after Ray's retries
                cause = getattr(exc, "cause", None)
                message = str(cause) if cause is not None else str(exc).splitlines()[0]
                print(f"error: {message}", file=sys.stderr)
                engine["failed"].append({"error": message})
                continue
            except ray.exceptions.RayActorError as exc:  # the worker died more often than retried
                message = f"a worker died {retries + 1} time(s) running a task: {exc}"
                print(f"error: {message.splitlines()[0]}", file=sys.stderr)
                engine["failed"].append({"error": message.splitlines()[0]})
                continue
            finished.add(result["task"])
            _record_task(
                engine, result, round(time.perf_counter() - submitted[result["task"]], 4), bar
            )
    except KeyboardInterrupt:
        return "interrupted"
    missing = [
        f"{s.camera} segment {s.index}"
        for t in tasks
        if t.index in submitted and t.index not in finished
        for s in t.segments
    ]
    for entry in engine["failed"]:
        if "camera" not in entry and missing:
            entry["segments_not_done"] = missing
    engine["elapsed_segments_s"] = round(time.perf_counter() - t0, 3)
    return "complete"


def _record_task(engine: dict, result: dict, driver_s: float, bar) -> None:
    """One finished task in ``engine``: its times, its segments' statuses, a failure per incomplete segment."""
    index, w = result["task"], result["worker"]
    engine["tasks"].append(
        {
            "task": index,
            "segments": [[seg["camera"], seg["index"]] for seg in result["segments"]],
            "frames": sum(seg["stop"] - seg["start"] for seg in result["segments"]),
            "driver_s": driver_s,
            "overhead_s": round(driver_s - w["wall_s"], 4),
            "worker": w,
        }
    )
    for seg, rep in zip(result["segments"], result["reports"]):
        engine["segments"].append(
            {
                "camera": seg["camera"],
                "index": seg["index"],
                "task": index,
                "frames": seg["stop"] - seg["start"],
                "status": rep.get("status"),
                "errors": rep.get("errors"),
                "driver_s": driver_s,
                "worker": w,
            }
        )
        done = len(engine["segments"]) + engine["segments_skipped"]
        bar.advance(seg["stop"] - seg["start"], f"{done}/{engine['segments_total']} segments")
        if rep.get("status") != "complete":  # merge_segments names it too
            engine["failed"].append(
                {
                    "camera": seg["camera"],
                    "index": seg["index"],
                    "task": index,
                    "error": f"{seg['camera']} segment {seg['index']}: status {rep.get('status')}",
                }
            )
