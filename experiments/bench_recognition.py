"""Alignment + embedding throughput on this machine: faces per second at batch sizes 1, 8, 32, 128.

    python -m experiments.bench_recognition [--weights DIR] [--repeats 7] [--variants mobilefacenet ...]

Each measurement runs in a fresh worker process (own compile cache; the malloc settings of ENGINEERING.md section 1
for every contender). The timed call is the pure jitted ``embed_faces``: N faces (the 12 real faces of the align.npz
crowd frame, 1024x624, repeated) are aligned from the frame with their five landmarks, preprocessed, embedded and
L2-normalised. The first call is reported as compile time (it includes the first run); then ``--repeats`` timed calls
with ``block_until_ready``, median reported. Parts are timed on their own too: alignment only, and the network on
ready crops (``embed_aligned``). The network's batch chunking (``chunk_size``, a sequential ``lax.map``) is swept at
batch 128 to justify the Recognizer default.

The machine is shared with other jobs while this runs: the 1-minute load average is recorded with each row, and
differences under about 30 % are noise (ENGINEERING.md).
"""

import argparse
import json
import sys
import time
from pathlib import Path

from experiments._common import RESULTS

BATCHES = (1, 8, 32, 128)
# Upstream torch (foamliu MobileFaceNet, network only) on the same machine class, ENGINEERING.md section 8.
TORCH_FACES_PER_S = {1: 47, 8: 103, 32: 99, 128: 47}


def worker(args) -> dict:
    import os

    import jax
    import jax.numpy as jnp
    import numpy as np

    from experiments._common import median
    from jaxface._shared import shared_path
    from jaxface.recognizer import Recognizer, compiled_functions

    rec = Recognizer(args.weights, args.variant, chunk_size=None if args.chunk == 0 else args.chunk)
    align = np.load(shared_path("fixtures", "align.npz"))
    frame = np.load(shared_path("fixtures", "retinaface_crowd_1024x624.npz"))["image_bgr"][None]
    n = args.batch
    lm = np.resize(align["landmarks5"], (n, 5, 2))[None].astype(np.float32)
    valid = np.ones((1, n), bool)
    embed_aligned, embed_faces, align_faces = compiled_functions(rec.config, rec.chunk_size)
    frame_j, lm_j, valid_j = jnp.asarray(frame), jnp.asarray(lm), jnp.asarray(valid)
    if args.part == "end_to_end":
        call = lambda: embed_faces(rec.params, frame_j, lm_j, valid_j)  # noqa: E731
    elif args.part == "align":
        call = lambda: align_faces(frame_j, lm_j, valid_j)[0]  # noqa: E731
    else:
        crops = jnp.asarray(np.asarray(align_faces(frame_j, lm_j, valid_j)[0][0]).astype(np.uint8))
        call = lambda: embed_aligned(rec.params, crops)  # noqa: E731
    t = time.perf_counter()
    jax.block_until_ready(call())
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t)
    med = median(times)
    return {
        "variant": args.variant,
        "model": rec.config.name,
        "part": args.part,
        "batch": n,
        "chunk_size": rec.chunk_size,
        "compile_plus_first_call_s": round(compile_s, 3),
        "median_s": round(med, 4),
        "min_s": round(min(times), 4),
        "faces_per_s": round(n / med, 1),
        "repeats": args.repeats,
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--weights", type=Path, default=None, help="weights directory (default: the per-user one)"
    )
    parser.add_argument(
        "--variants", nargs="+", default=["mobilefacenet", "mobilefacenet_xiaoccer"]
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument(
        "--chunks",
        nargs="+",
        type=int,
        default=[0, 1, 2, 4, 8, 16, 32],
        help="chunk sizes swept at batch 128 (0: no chunking)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_recognition.json")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--variant", default="mobilefacenet", help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--chunk", type=int, default=8, help=argparse.SUPPRESS)
    parser.add_argument("--part", default="end_to_end", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    from jaxface.weights import default_weights_dir

    args.weights = args.weights or default_weights_dir()
    if args.worker:
        print(json.dumps(worker(args)))
        return 0

    from experiments._common import machine, run_worker, write_results
    from jaxface.recognizer import Recognizer

    default_chunk = Recognizer.__init__.__kwdefaults__["chunk_size"]
    script = str(Path(__file__).resolve())
    common = ["--weights", str(args.weights), "--repeats", str(args.repeats)]
    rows = []

    def run(variant, batch, part, chunk):
        row = run_worker(
            script,
            [
                *common,
                "--variant",
                variant,
                "--batch",
                str(batch),
                "--part",
                part,
                "--chunk",
                str(chunk),
            ],
        )
        rows.append(row)
        print(
            f"{row['model']:22s} {part:12s} batch {batch:4d} chunk {str(row['chunk_size']):4s} "
            f"compile {row['compile_plus_first_call_s']:6.2f} s  median {1000 * row['median_s']:8.1f} ms  "
            f"{row['faces_per_s']:7.1f} faces/s  (load {row['load_avg_1m']})",
            flush=True,
        )

    for chunk in args.chunks:  # the chunking sweep, network only, batch 128
        run(args.variants[0], 128, "network", chunk)
    for variant in args.variants:
        for batch in BATCHES:
            run(variant, batch, "end_to_end", default_chunk)
    for batch in BATCHES:
        run(args.variants[0], batch, "align", default_chunk)
    payload = {
        "machine": machine(),
        "default_chunk_size": default_chunk,
        "torch_reference_faces_per_s": TORCH_FACES_PER_S,
        "target": "128 aligned faces embedded in under 1 s",
        "rows": rows,
    }
    path = (
        write_results("bench_recognition", payload)
        if args.out == RESULTS / "bench_recognition.json"
        else (args.out.write_text(json.dumps(payload, indent=2)) and args.out)
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
