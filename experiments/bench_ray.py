"""Scaling of ``jaxface track`` on Ray workers, side by side in one run: the plain single process, 1 Ray worker and 2
Ray workers of one CPU each, on 4 cameras (4 copies of the hamilton clip as frame folders) and on one long camera (a
frame folder made by looping the clip). Every variant is the whole command (``python -m jaxface track ...``, the
wall time a user waits), run in turns (plain, ray1, ray2, plain, ...) so that they share the machine's load, after
one untimed warm-up of each that fills the compilation cache; medians over ``--repeats``.

Since tasks (jaxface.scale.tasks) a Ray worker runs several cameras' segments of one frame range in one run_job,
batched: 4 whole cameras on 2 workers are 2 tasks of 2 cameras. ``ray2_percam`` is the engine before tasks (one
camera per task, ``cameras_per_task=1``, through the Python API in a subprocess: ``jaxface track`` has no option
for it) on the 4-camera job, in the same turns; the long job is one camera, where tasks change nothing.

Also recorded, from each Ray run's ``summary.json`` (``run.engine``): Ray's start, the workers' start (pipeline
build + compile from the cache: ``start_s``, of which ``warm_s`` compiles the first task's batch), the tasks (their
cameras), the segments' own time, the merge and batch pass, Ray's overhead per task and per segment (the driver's
time for a task minus the worker's own), the cores each one-CPU worker used (its CPU time / wall time) and each
worker's resident memory after every task (flat = no growth after the first).

    python -m experiments.bench_ray --quick          # 1 repeat, 4 x 120 frames and 1,100 frames (a few minutes)
    python -m experiments.bench_ray --repeats 3      # 4 x 275 frames and 2,200 frames

The footage is written to a temporary folder and deleted (it is third-party data: never into the repository).
Weights: ``--weights`` (default $JAXFACE_WEIGHTS or ~/.cache/jaxface/weights; converted from ../shared into the
temporary folder when missing). Results: experiments/results/bench_ray.json (--out to change)."""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments._common import MALLOC_ENV, RESULTS, hamilton_frames


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _frames_folder(frames, folder: Path, count: int) -> str:
    import cv2

    folder.mkdir(parents=True)
    for i in range(count):
        cv2.imwrite(
            str(folder / f"{i:06d}.jpg"), frames[i % len(frames)], [cv2.IMWRITE_JPEG_QUALITY, 92]
        )
    return str(folder)


def _weights(arg, tmp: Path) -> str:
    from jaxface.weights import default_weights_dir

    folder = Path(arg) if arg else default_weights_dir()
    if (folder / "retinaface").exists() and (folder / "mobilefacenet").exists():
        return str(folder)
    from jaxface._shared import shared_path

    source = shared_path("weights")
    if source is None:
        sys.exit(f"no converted weights in {folder} and no ../shared/weights to convert")
    target = tmp / "weights"
    subprocess.run(
        [sys.executable, "-m", "weights_convert", "all", str(source), str(target)], check=True
    )
    return str(target)


# what ``jaxface track ... --workers N`` does (build the pipeline, run_with_ray with it), with cameras_per_task
_API_DRIVER = """
import json, sys
from dataclasses import asdict
from jaxface.compile_cache import enable_compilation_cache
from jaxface.scale.ray_engine import run_with_ray
from jaxface.pipeline import FacePipeline, PipelineConfig
a = json.loads(sys.argv[1])
enable_compilation_cache()
config = PipelineConfig(scale=None)
pipe = FacePipeline(None, a["weights"], config=config)
kw = {"gallery": None, "weights": a["weights"], "config": asdict(config)}
r = run_with_ray(kw, a["inputs"], a["out"], pipe=pipe, workers=a["workers"], progress=False,
                 cameras_per_task=a["cameras_per_task"], segment_frames=a["segment_frames"],
                 overlap=a["overlap"])
sys.exit(0 if r["status"] == "complete" and not r.get("errors") else 1)
"""


def _api_cmd(inputs, out: Path, weights: str, extra: dict) -> list[str]:
    args = {"inputs": inputs, "out": str(out), "weights": weights, "segment_frames": None}
    args.update(overlap=None, **extra)
    return [sys.executable, "-c", _API_DRIVER, json.dumps(args)]


def _run(inputs, out: Path, weights: str, extra, env: dict) -> dict:
    if out.exists():
        shutil.rmtree(out)
    if isinstance(extra, dict):  # through the Python API (_API_DRIVER)
        cmd = _api_cmd(inputs, out, weights, extra)
    else:
        cmd = [
            sys.executable,
            "-m",
            "jaxface",
            "track",
            *inputs,
            "--out",
            str(out),
            "--weights",
            weights,
            "--quiet",
            *extra,
        ]
    load0 = _load()
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}:\n{r.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    run = summary.get("run", {})
    rec = {"wall_s": round(wall, 3), "load_before": load0, "load_after": _load()}
    engine = run.get("engine")
    if engine:
        segs = engine.get("segments", [])
        rec.update(
            ray_start_s=engine.get("ray_start_s"),
            workers_ready_s=engine.get("workers_ready_s"),
            worker_start=[
                {k: w.get(k) for k in ("start_s", "warm_s", "cache", "rss_mb")}
                for w in engine.get("worker_start", [])
            ],
            segments_s=engine.get("elapsed_segments_s"),
            merge_s=run.get("merge_s"),
            tasks=[t["segments"] for t in engine.get("tasks", [])],
            task_wall_s=[t["worker"]["wall_s"] for t in engine.get("tasks", [])],
            overhead_per_task_s=engine.get("overhead_per_task_s"),
            overhead_per_segment_s=engine.get("overhead_per_segment_s"),
            cores_used=[s["worker"]["cores_used"] for s in segs],
            rss_mb_per_worker={pid: w["rss_mb"] for pid, w in engine.get("per_worker", {}).items()},
            segments=len(segs),
        )
    else:
        rec.update(
            first_step_s=run.get("first_step_s"),
            camera_frames=run.get("camera_frames"),
            timings_s=run.get("timings_s"),
        )
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="1 repeat, short footage (the lead's check)"
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--cam-frames", type=int, default=None, help="frames per camera of the 4-camera job"
    )
    ap.add_argument("--long-frames", type=int, default=None, help="frames of the long camera")
    ap.add_argument("--segment-frames", type=int, default=None, help="segments of the long camera")
    ap.add_argument("--overlap", type=int, default=25)
    ap.add_argument("--weights", default=os.environ.get("JAXFACE_WEIGHTS"))
    ap.add_argument("--only", choices=("cams4", "long"), default=None)
    ap.add_argument(
        "--no-percam",
        action="store_true",
        help="leave out ray2_percam (2 workers, one camera per task: the engine before tasks)",
    )
    ap.add_argument("--out", default=str(RESULTS / "bench_ray.json"))
    args = ap.parse_args(argv)
    repeats = 1 if args.quick else args.repeats
    cam_frames = args.cam_frames or (120 if args.quick else 275)
    long_frames = args.long_frames or (1100 if args.quick else 2200)
    # an even number of segments for two workers
    segment_frames = args.segment_frames or (275 if not args.quick else 275)
    frames = hamilton_frames()
    if not frames:
        sys.exit("../shared/data/videos/fr_short_hamilton_clip.mp4 not found (set JAXFACE_SHARED)")
    tmp = Path(tempfile.mkdtemp(prefix="jaxface_bench_ray_"))
    try:
        weights = _weights(args.weights, tmp)
        env = {
            **os.environ,
            **MALLOC_ENV,
            "JAXFACE_CACHE": str(tmp / "cache"),
            "PYTHONWARNINGS": "ignore",
        }
        cams = [_frames_folder(frames, tmp / f"cam{k}" / "hamilton", cam_frames) for k in range(4)]
        long = [_frames_folder(frames, tmp / "long" / "hamilton_loop", long_frames)]
        jobs = {
            "cams4": (cams, []),
            "long": (
                long,
                ["--segment-frames", str(segment_frames), "--overlap", str(args.overlap)],
            ),
        }
        if args.only:
            jobs = {args.only: jobs[args.only]}
        variants = {
            "plain": lambda seg: [],
            "ray1": lambda seg: ["--workers", "1", *seg],
            "ray2": lambda seg: ["--workers", "2", "--cpus-per-worker", "1", *seg],
        }
        if not args.no_percam:
            variants["ray2_percam"] = lambda seg: {"workers": 2, "cameras_per_task": 1}
        results: dict = {
            "machine": _machine(),
            "settings": {
                "repeats": repeats,
                "cam_frames": cam_frames,
                "long_frames": long_frames,
                "segment_frames": segment_frames,
                "overlap": args.overlap,
                "names": "final (the batch pass runs once, serially, after the merge in every variant)",
            },
            "jobs": {},
        }
        for job, (inputs, seg) in jobs.items():
            # one camera: tasks are one segment each, ray2_percam would be ray2 again
            job_variants = {
                v: m for v, m in variants.items() if job == "cams4" or v != "ray2_percam"
            }
            runs: dict = {v: [] for v in job_variants}
            # untimed: fills the compilation cache (batch 1 for the per-camera engine and the long camera,
            # batch 2 for 2 workers' tasks, batch 4 for the plain process and 1 worker's task)
            for v, make in job_variants.items():
                print(f"[{job}] warm-up {v}", file=sys.stderr)
                _run(inputs, tmp / "out", weights, make(seg), env)
            for r in range(repeats):
                for v, make in job_variants.items():
                    rec = _run(inputs, tmp / "out", weights, make(seg), env)
                    runs[v].append(rec)
                    print(
                        f"[{job}] repeat {r + 1} {v}: {rec['wall_s']:.1f} s, load {rec['load_before']}",
                        file=sys.stderr,
                    )
            med = {v: statistics.median(x["wall_s"] for x in runs[v]) for v in job_variants}
            results["jobs"][job] = {
                "inputs": f"{len(inputs)} camera(s) x {cam_frames if job == 'cams4' else long_frames} frames",
                "median_wall_s": med,
                "speedup_ray2_over_ray1": round(med["ray1"] / med["ray2"], 3),
                "speedup_ray2_over_plain": round(med["plain"] / med["ray2"], 3),
                **(
                    {"speedup_tasks_over_percam": round(med["ray2_percam"] / med["ray2"], 3)}
                    if "ray2_percam" in med
                    else {}
                ),
                "runs": runs,
            }
            print(json.dumps({job: results["jobs"][job]["median_wall_s"]}), file=sys.stderr)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(
                json.dumps(results, indent=2)
            )  # after each job: a stopped run keeps it
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2))
        print(
            json.dumps(
                {
                    j: {k: v for k, v in r.items() if k != "runs"}
                    for j, r in results["jobs"].items()
                },
                indent=1,
            )
        )
        return 0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _machine() -> dict:
    import platform

    return {
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "load_avg": _load(),
    }


if __name__ == "__main__":
    raise SystemExit(main())
