"""What a multi-camera task buys a one-CPU Ray worker: the job's CPU and wall time per camera-frame when the same
4 cameras run as 4 jobs of 1 camera (batch 1: the engines before tasks), 2 jobs of 2 (a task of 2: 4 cameras on 2
workers) or 1 job of 4 (a task of 4: the plain process's batch), in ONE process limited to one XLA thread as a
one-CPU worker is (``--xla_cpu_multi_thread_eigen=false``, OpenCV 1 thread), frames in memory (no decoding: the
decoder's cost per frame does not depend on the batch). Variants run in turns after an untimed warm-up of each;
medians over ``--rounds``.

    python experiments/bench_task_batch.py              # 4 cameras x 100 frames of the hamilton clip, 3 rounds

Results: experiments/results/bench_task_batch.json (--out)."""

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

if "--child" not in sys.argv:  # one XLA thread, as in a one-CPU worker: set before JAX is imported
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "multi_thread_eigen" not in f]
    os.environ["XLA_FLAGS"] = " ".join(flags + ["--xla_cpu_multi_thread_eigen=false"])
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.execv(sys.executable, [sys.executable, *sys.argv, "--child"])

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_common import RESULTS, hamilton_frames  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--weights", default=os.environ.get("JAXFACE_WEIGHTS"))
    ap.add_argument("--out", default=str(RESULTS / "bench_task_batch.json"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    import cv2
    import numpy as np

    from jaxface.compile_cache import enable_compilation_cache
    from jaxface.job.loop import run_job
    from jaxface.job.sinks import MemorySink
    from jaxface.pipeline import FacePipeline

    cv2.setNumThreads(1)
    enable_compilation_cache()
    frames = hamilton_frames(args.frames)
    if not frames:
        sys.exit("../shared/data/videos/fr_short_hamilton_clip.mp4 not found (set JAXFACE_SHARED)")
    # 4 cameras: the clip from 4 different starts (different faces on each step, like 4 cameras)
    clip = np.stack(frames)
    cams = [np.roll(clip, -k * len(frames) // 4, axis=0) for k in range(4)]
    pipe = FacePipeline(None, args.weights)

    def job(batch: int):
        rows = 0
        for g in range(0, 4, batch):
            sink = MemorySink()
            group = cams[g : g + batch]
            run_job(
                pipe, group, sink, names=[f"c{g + i}" for i in range(len(group))], progress=False
            )
            rows += sum(len(r) for r in sink.rows)
        return rows

    variants = {"batch1_x4": 1, "batch2_x2": 2, "batch4_x1": 4}
    compile_s = {}
    for (
        name,
        b,
    ) in variants.items():  # untimed: compiles (or loads from the cache) each batch's programs
        t0 = time.perf_counter()
        job(b)
        compile_s[name] = round(time.perf_counter() - t0, 3)
    wall = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    rows = {}
    load = [round(x, 2) for x in os.getloadavg()]
    for _ in range(args.rounds):
        for name, b in variants.items():
            c0, t0 = time.process_time(), time.perf_counter()
            rows[name] = job(b)
            wall[name].append(round(time.perf_counter() - t0, 3))
            cpu[name].append(round(time.process_time() - c0, 3))
    camera_frames = 4 * len(frames)
    out = {
        "settings": {"cameras": 4, "frames": len(frames), "rounds": args.rounds},
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "load_before": load,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "first_run_s": compile_s,
        "rows": rows,
        "wall_s": wall,
        "cpu_s": cpu,
        "median_ms_per_camera_frame": {
            k: {
                "wall": round(1000 * statistics.median(wall[k]) / camera_frames, 2),
                "cpu": round(1000 * statistics.median(cpu[k]) / camera_frames, 2),
            }
            for k in variants
        },
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(json.dumps({k: out[k] for k in ("median_ms_per_camera_frame", "rows", "load_before")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
