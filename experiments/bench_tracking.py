"""Benchmark: batched JAX SORT against a per-stream python/numpy SORT, in stream-frames per second.

Streams are the 11 MOT15 training sequences (public detections), and 8 copies of them for 88
streams. For every batch size S in (1, 11, 88) and every track capacity T:

* ``scan``: ``tracking.run_sequence`` over all frames of the batch in one jitted ``lax.scan``. S=1
  runs each sequence on its own, in chunks of 64 frames with the state carried over (one compilation
  for every sequence); S=11 and S=88 run all frames (1000) in one call, shorter sequences padded
  with empty frames.
* ``online``: ``tracking.step`` called once per frame from python, as a live pipeline calls it.
* ``numpy``: ``experiments/sort_numpy_loop.py``, one python object per stream, run stream after
  stream over the same S streams.

Throughput counts real stream-frames only (the 5,500 frames of the 11 sequences, times 8); padding
is work the batch does but is not counted. Compile time is measured separately
(``lower().compile()``). Every repeat runs all contenders back to back, and the table shows medians
over the repeats: the development machines are shared and noisy, so compare the ratios of one run,
never numbers across runs.

Usage::

    python -m experiments.bench_tracking --repeats 5 --max-tracks 32 64
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import jax
import numpy as np

import tracking
from experiments._common import RESULTS as RESULTS_DIR
from experiments.sort_numpy_loop import NumpySort, split_frames
from jaxface._shared import shared_path
from tracking.motio import pad_sequences, read_detections

CHUNK_FRAMES = 64  # S=1 scan: frames per call
RESULTS = str(RESULTS_DIR / "bench_tracking.json")


def machine() -> dict:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_avg_1m_start": os.getloadavg()[0],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def load_sequences():
    root = shared_path("data", "mot15")
    if root is None:
        raise SystemExit(
            "MOT15 data not found: set JAXFACE_SHARED or place the shared folder at ../shared"
        )
    names = sorted(n for n in os.listdir(root) if os.path.isfile(os.path.join(root, n, "det.txt")))
    return names, [read_detections(os.path.join(root, n, "det.txt")) for n in names]


class ScanContender:
    """``run_sequence`` over a batch; S=1 runs the sequences one by one in fixed-size chunks."""

    def __init__(self, config, sequences, copies, single):
        self.single = single
        run = jax.jit(tracking.run_sequence_with_state, static_argnums=0)
        start = time.perf_counter()
        if single:
            self.batches = []
            for sequence in sequences:
                frames = -(-sequence.num_frames // CHUNK_FRAMES) * CHUNK_FRAMES
                boxes, scores, valid = pad_sequences([sequence], config.max_detections, frames)
                self.batches.append(
                    [
                        tuple(
                            jax.device_put(a[i : i + CHUNK_FRAMES].astype(dtype))
                            for a, dtype in (
                                (boxes, np.float32),
                                (scores, np.float32),
                                (valid, bool),
                            )
                        )
                        for i in range(0, frames, CHUNK_FRAMES)
                    ]
                )
            state = tracking.init_state(config, 1)
            self.state0 = state
            self.compiled = run.lower(config, *self.batches[0][0], state).compile()
        else:
            boxes, scores, valid = pad_sequences(sequences * copies, config.max_detections)
            self.batch = tuple(
                jax.device_put(a)
                for a in (boxes.astype(np.float32), scores.astype(np.float32), valid)
            )
            self.state0 = tracking.init_state(config, boxes.shape[1])
            self.compiled = run.lower(config, *self.batch, self.state0).compile()
        self.compile_s = time.perf_counter() - start
        self.padded_stream_frames = (
            sum(len(chunks) * CHUNK_FRAMES for chunks in self.batches)
            if single
            else int(np.prod(self.batch[2].shape[:2]))
        )

    def __call__(self):
        if self.single:
            last = None
            for chunks in self.batches:
                state = self.state0
                for chunk in chunks:
                    state, last = self.compiled(*chunk, state)
            jax.block_until_ready(last)
        else:
            jax.block_until_ready(self.compiled(*self.batch, self.state0))


class OnlineContender:
    """``tracking.step`` once per frame from python (the whole batch per call)."""

    def __init__(self, config, sequences, copies, single):
        self.config = config
        groups = [[s] for s in sequences] if single else [sequences * copies]
        self.frames = []
        for group in groups:
            boxes, scores, valid = pad_sequences(group, config.max_detections)
            self.frames.append(
                (
                    len(group),
                    [
                        (boxes[f].astype(np.float32), scores[f].astype(np.float32), valid[f])
                        for f in range(boxes.shape[0])
                    ],
                )
            )
        self.padded_stream_frames = sum(n * len(frames) for n, frames in self.frames)
        start = time.perf_counter()
        num_streams, first = self.frames[0][0], self.frames[0][1][0]
        jax.block_until_ready(
            tracking.step(config, tracking.init_state(config, num_streams), *first)
        )
        self.compile_s = time.perf_counter() - start  # first call: trace, compile and one step

    def __call__(self):
        for num_streams, frames in self.frames:
            state = tracking.init_state(self.config, num_streams)
            for frame in frames:
                state, out = tracking.step(self.config, state, *frame)
            jax.block_until_ready(out)


def run_numpy(sequences, copies):
    split = [split_frames(s.frames, s.boxes_xyxy, s.num_frames) for s in sequences]
    for _ in range(copies):
        for frames in split:
            tracker = NumpySort()
            for dets in frames:
                tracker.update(dets)


def timed(fn):
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--repeats", type=int, default=5, help="timed repeats per contender (default 5)"
    )
    parser.add_argument(
        "--streams",
        type=int,
        nargs="+",
        default=[1, 11, 88],
        help="batch sizes: 1, or multiples of 11 (copies of the 11 sequences)",
    )
    parser.add_argument(
        "--max-tracks", type=int, nargs="+", default=[32, 64], help="T values (default 32 64)"
    )
    parser.add_argument(
        "--max-detections",
        type=int,
        default=16,
        help="D (default 16: MOT15 has at most 16 detections per frame)",
    )
    parser.add_argument(
        "--no-online", action="store_true", help="skip the per-frame step() contender"
    )
    parser.add_argument("--out", default=RESULTS, help=f"JSON output (default {RESULTS})")
    args = parser.parse_args(argv)
    for streams in args.streams:
        if streams != 1 and streams % 11:
            parser.error(f"--streams must be 1 or a multiple of 11, received {streams}")

    names, sequences = load_sequences()
    real_per_copy = sum(s.num_frames for s in sequences)
    machine_start = machine()
    print(
        f"{len(sequences)} sequences, {real_per_copy} stream-frames per copy; "
        f"machine: {machine_start}"
    )

    contenders = {}
    for max_tracks in args.max_tracks:
        config = tracking.SortConfig(max_tracks=max_tracks, max_detections=args.max_detections)
        for streams in args.streams:
            single, copies = streams == 1, max(1, streams // 11)
            contenders[("scan", max_tracks, streams)] = ScanContender(
                config, sequences, copies, single
            )
            if not args.no_online:
                contenders[("online", max_tracks, streams)] = OnlineContender(
                    config, sequences, copies, single
                )
    for streams in args.streams:
        copies = max(1, streams // 11)
        contenders[("numpy", None, streams)] = lambda copies=copies: run_numpy(sequences, copies)

    for contender in contenders.values():  # warm-up (after compilation)
        contender()
    times = {key: [] for key in contenders}
    for repeat in range(args.repeats):
        for key, contender in contenders.items():
            times[key].append(timed(contender))
        print(f"repeat {repeat + 1}/{args.repeats} done", flush=True)

    rows = []
    for (kind, max_tracks, streams), runs in times.items():
        copies = max(1, streams // 11)
        real = real_per_copy * copies
        median_s = statistics.median(runs)
        numpy_median = statistics.median(times[("numpy", None, streams)])
        contender = contenders[(kind, max_tracks, streams)]
        rows.append(
            {
                "contender": kind,
                "streams": streams,
                "max_tracks": max_tracks,
                "max_detections": args.max_detections if kind != "numpy" else None,
                "real_stream_frames": real,
                "padded_stream_frames": getattr(contender, "padded_stream_frames", real),
                "compile_s": getattr(contender, "compile_s", 0.0),
                "runs_s": runs,
                "median_s": median_s,
                "min_s": min(runs),
                "stream_frames_per_s": real / median_s,
                "speedup_vs_numpy": numpy_median / median_s,
            }
        )

    print()
    header = (
        f"{'contender':9s} {'S':>3s} {'T':>3s} {'compile s':>9s} {'median s':>9s} "
        f"{'stream-frames/s':>15s} {'x numpy':>8s}"
    )
    print(header)
    print("-" * len(header))
    for row in rows:
        print(
            f"{row['contender']:9s} {row['streams']:3d} {str(row['max_tracks'] or '-'):>3s} "
            f"{row['compile_s']:9.2f} {row['median_s']:9.3f} {row['stream_frames_per_s']:15,.0f} "
            f"{row['speedup_vs_numpy']:8.1f}"
        )
    payload = {
        "command": "python -m experiments.bench_tracking "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": {**machine_start, "load_avg_1m_end": os.getloadavg()[0]},
        "sequences": names,
        "repeats": args.repeats,
        "dtype": "float32",
        "notes": "medians over repeats; real stream-frames only (padding not counted); "
        "shared 2-core machine, numbers are noisy: compare ratios within one run",
        "rows": rows,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as handle:
        json.dump(payload, handle, indent=2)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
