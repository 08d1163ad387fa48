"""End-to-end throughput of the multi-camera job (decode, detect, SORT, align + embed, match, rows) on this machine.

    python experiments/bench_pipeline.py [--weights DIR] [--steps 60] [--repeats 3] [--cameras 1 4 8]
    python experiments/bench_pipeline.py --memory 2000   # RSS over a long run: 2000 steps of 4 looping cameras

Every camera is the 640x360 hamilton clip (each camera starts at another frame). Each camera count runs in its own
process; inside it, one warm-up run compiles everything (reported as the first-call time), then runs with
``--recognize-every 5`` and ``--recognize-every 1`` alternate, so their ratio is measured side by side. Steady state
is the median over repeats.
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_common import hamilton_frames, machine, median, peak_rss_mb, run_worker, write_results  # noqa: E402

ENROL = ("lin_manuel_miranda", "alex_lacamoire", "obama")


def _gallery(pipe, path):
    from jaxface._shared import shared_path
    from jaxface.gallery import Gallery
    from jaxface.images import read_image

    gallery = Gallery.create(path, pipe.recognizer.identity)
    for person in ENROL:
        for photo in sorted(shared_path("data", "identities", person).iterdir()):
            image, _ = read_image(photo)
            det = pipe.detector.detect([image])[0]
            if len(det) == 1:
                gallery.add_photo(
                    person, pipe.recognizer.embed_image(image, det.landmarks)[0], str(photo)
                )
    return gallery


class _LoopingCameras:
    """Camera c shows clip frame (start_c + t) mod len: arbitrarily long footage from one clip."""

    def __init__(self, frames, cameras: int, steps: int):
        self.frames, self.cameras, self.steps = frames, cameras, steps

    def camera(self, c: int):
        n = len(self.frames)
        offset = (c * 37) % n

        class _Seq:
            def __len__(_):
                return self.steps

            def __getitem__(_, t):
                return self.frames[(offset + t) % n]

        return _Seq()


def worker(cameras: int, steps: int, repeats: int, weights, memory_steps: int) -> dict:
    from jaxface.job.config import PipelineConfig
    from jaxface.job.loop import run_job
    from jaxface.job.sinks import MemorySink
    from jaxface.pipeline import FacePipeline

    frames = hamilton_frames()
    tmp = tempfile.mkdtemp()
    base = FacePipeline(None, weights)
    gallery = _gallery(base, Path(tmp) / "g.db")

    def run(recognize_every: int, n_steps: int, record_rss: bool = False):
        pipe = FacePipeline(
            gallery, weights, config=PipelineConfig(recognize_every=recognize_every)
        )
        loop = _LoopingCameras(frames, cameras, n_steps)
        sink = MemorySink()
        if record_rss:  # keep no rows: we measure the job's own memory, not a list of results
            rss = []
            sink.write = lambda c, rows, frame=None, scale=1.0: (
                rss.append(peak_rss_mb()) if c == 0 and len(rss) < 10**6 else None
            )
        t0 = time.perf_counter()
        report = run_job(
            pipe,
            [loop.camera(c) for c in range(cameras)],
            sink,
            names=[f"cam{c}" for c in range(cameras)],
            fps=29.97,
            progress=False,
        )
        elapsed = time.perf_counter() - t0
        out = {
            "elapsed_s": elapsed,
            "camera_frames": report["camera_frames"],
            "faces_embedded": report["faces_embedded"],
            "first_step_s": report["first_step_s"],
            "steady_fps": (report["camera_frames"] - cameras)
            / max(elapsed - report["first_step_s"], 1e-9),
        }
        if record_rss:
            out["rss_mb_by_step"] = [rss[i] for i in range(0, len(rss), max(1, len(rss) // 20))] + [
                rss[-1]
            ]
        return out

    t0 = time.perf_counter()
    warm = run(5, 12)
    run(1, 12)  # compiles the embedding buckets that every-frame recognition uses
    compile_s = time.perf_counter() - t0
    if memory_steps:
        return {
            "cameras": cameras,
            "memory": run(5, memory_steps, record_rss=True),
            "peak_rss_mb": peak_rss_mb(),
        }
    every5, every1 = [], []
    for _ in range(repeats):
        every5.append(run(5, steps))
        every1.append(run(1, steps))
    fps5 = median([r["camera_frames"] / r["elapsed_s"] for r in every5])
    fps1 = median([r["camera_frames"] / r["elapsed_s"] for r in every1])
    return {
        "cameras": cameras,
        "steps": steps,
        "first_call_s": warm["first_step_s"],
        "warmup_with_all_compiles_s": compile_s,
        "camera_frames_per_s_every5": fps5,
        "camera_frames_per_s_every1": fps1,
        "speedup_every5_over_every1": fps5 / fps1,
        "faces_embedded_per_run_every5": median([r["faces_embedded"] for r in every5]),
        "faces_embedded_per_run_every1": median([r["faces_embedded"] for r in every1]),
        "peak_rss_mb": peak_rss_mb(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--weights", default=None)
    p.add_argument("--steps", type=int, default=60, help="steps (frames per camera) per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cameras", type=int, nargs="+", default=[1, 4, 8])
    p.add_argument(
        "--memory",
        type=int,
        default=0,
        metavar="STEPS",
        help="instead: RSS over a long 4-camera run",
    )
    p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.steps, args.repeats, args.weights, args.memory)))
        return 0
    extra = [
        "--steps",
        str(args.steps),
        "--repeats",
        str(args.repeats),
        "--memory",
        str(args.memory),
    ]
    if args.weights:
        extra += ["--weights", args.weights]
    if args.memory:
        r = run_worker(__file__, ["4", *extra])
        rss = r["memory"]["rss_mb_by_step"]
        print(
            f"4 cameras, {args.memory} steps: RSS {rss[0]:.0f} MB after the first step, {rss[len(rss) // 2]:.0f} MB "
            f"half way, {rss[-1]:.0f} MB at the end"
        )
        path = write_results("bench_pipeline_memory", {"machine": machine(), **r})
        print(f"wrote {path}")
        return 0
    rows = []
    for cams in args.cameras:
        r = run_worker(__file__, [str(cams), *extra])
        rows.append(r)
        print(
            f"{cams} camera(s) 640x360: {r['camera_frames_per_s_every5']:.1f} camera-frames/s recognising every 5th "
            f"frame, {r['camera_frames_per_s_every1']:.1f} every frame (x{r['speedup_every5_over_every1']:.2f}); "
            f"first call {r['first_call_s']:.1f} s; peak RSS {r['peak_rss_mb']:.0f} MB",
            flush=True,
        )
    path = write_results("bench_pipeline", {"machine": machine(), "rows": rows})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
