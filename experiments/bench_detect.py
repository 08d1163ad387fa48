"""Detection throughput: RetinaFace + decoding + NMS, jitted, over batches of camera frames, on this machine.

    python -m experiments.bench_detect [--weights DIR] [--repeats 7] [--iters 8]

Each camera count runs in its own process (its own compile and peak memory). Inside it, the batched step and the
one-camera-at-a-time step are timed in alternation, so the batched/unbatched ratio is measured side by side. The
first (compiling) call is reported separately; steady state is the median over repeats.
"""

import argparse
import json
import sys
import time

from experiments._common import (
    hamilton_frames,
    machine,
    median,
    peak_rss_mb,
    run_worker,
    write_results,
)


def _frames(height: int, width: int, count: int):
    """``count`` clip frames resized to the benchmark size (random frames if the clip is shorter or absent)."""
    import cv2
    import numpy as np

    frames = [
        cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA) for f in hamilton_frames(count)
    ]
    rng = np.random.default_rng(0)
    while len(frames) < count:
        frames.append(rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
    return np.stack(frames)


def worker(cameras: int, height: int, width: int, weights, repeats: int, iters: int) -> dict:
    import jax
    import numpy as np

    from jaxface.detector import DetectorConfig, FaceDetector

    det = FaceDetector(weights, config=DetectorConfig(min_score=0.5))
    frames = _frames(height, width, max(cameras, 1) * iters)
    sizes = np.tile(np.array([[height, width]], np.int32), (cameras, 1))

    def run(batch_frames, batch_sizes):
        out = det.detect_arrays(batch_frames, batch_sizes)
        jax.block_until_ready(out)
        return out

    t0 = time.perf_counter()
    run(frames[:cameras], sizes)
    compile_batched = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(frames[:1], sizes[:1])
    compile_single = time.perf_counter() - t0
    batched_ms, single_ms = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(iters):
            run(frames[i * cameras : (i + 1) * cameras], sizes)
        batched_ms.append((time.perf_counter() - t0) * 1000 / (iters * cameras))
        t0 = time.perf_counter()
        for i in range(iters):
            for c in range(cameras):
                run(frames[i * cameras + c][None], sizes[:1])
        single_ms.append((time.perf_counter() - t0) * 1000 / (iters * cameras))
    b, s = median(batched_ms), median(single_ms)
    return {
        "cameras": cameras,
        "size": f"{width}x{height}",
        "compile_s": compile_batched,
        "compile_single_s": compile_single,
        "ms_per_frame": b,
        "camera_frames_per_s": 1000 / b,
        "single_ms_per_frame": s,
        "batched_over_unbatched_speed": s / b,
        "ms_per_frame_repeats": batched_ms,
        "peak_rss_mb": peak_rss_mb(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--weights", default=None, help="weights directory (default: $JAXFACE_WEIGHTS or the cache)"
    )
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--iters", type=int, default=8, help="batches per repeat")
    p.add_argument(
        "--worker", nargs=3, type=int, metavar=("CAMERAS", "H", "W"), help=argparse.SUPPRESS
    )
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(*args.worker, args.weights, args.repeats, args.iters)))
        return 0
    extra = ["--repeats", str(args.repeats), "--iters", str(args.iters)] + (
        ["--weights", args.weights] if args.weights else []
    )
    rows = []
    for cams, h, w in ((1, 360, 640), (4, 360, 640), (8, 360, 640), (4, 320, 320)):
        r = run_worker("experiments.bench_detect", [str(cams), str(h), str(w), *extra])
        rows.append(r)
        print(
            f"{r['size']:>8} x{cams}: {r['ms_per_frame']:6.1f} ms/frame  {r['camera_frames_per_s']:6.1f} frames/s  "
            f"(one at a time {r['single_ms_per_frame']:.1f} ms, batched speed-up {r['batched_over_unbatched_speed']:.2f}x)"
            f"  compile {r['compile_s']:.1f} s  peak RSS {r['peak_rss_mb']:.0f} MB",
            flush=True,
        )
    path = write_results("bench_detect", {"machine": machine(), "rows": rows})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
