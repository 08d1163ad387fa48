"""``python -m tracking DET_TXT... --out DIR``: SORT over MOTChallenge detection files, all at once.

Every input file is one stream of a single batch; one MOTChallenge result file is written per input
(``frame,id,left,top,width,height,1,-1,-1,-1``, two decimals, ids from 1 per file).

Bad input (see ``docs/tracking.md``): a file that cannot be used at all (missing, unreadable,
binary, empty, no usable row, or any bad row with ``--strict``) is reported on stderr with its name
and problem and gets no output; the other files are tracked as usual and the exit status is 1. Bad
rows are otherwise skipped and counted per reason, and reported with their line numbers.

Exit status: 0 all files tracked, 1 at least one file failed, 2 usage error.
"""

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Sequence

import numpy as np

from tracking import motio

# Shapes are kept in a few buckets, so that similar inputs share one compiled program (in this process
# and, through the persistent compilation cache, across runs). Detection slots per frame are rounded
# up to a multiple of _DETECTION_BUCKET.
_DETECTION_BUCKET = 8
# Frames per jitted call: inputs run in chunks of at most _MAX_CHUNK_FRAMES frames (bounded memory);
# shorter inputs are padded to a power of two of at least _FRAME_BUCKET frames (64, 128, 256, 512).
_MAX_CHUNK_FRAMES = 512
_FRAME_BUCKET = 64
# Streams are padded (with empty streams) to 1, 2, 4, 8, then a multiple of _STREAM_BUCKET.
_STREAM_BUCKET = 8


def output_names(paths: Sequence[str]) -> list[str]:
    """Result file names for the inputs: ``<name>.txt``.

    The name is the file's stem, except for a file called ``det.txt``, which is named after its
    folder (``SEQ/det.txt`` and the MOTChallenge layout ``SEQ/det/det.txt`` both give ``SEQ.txt``).

    Raises:
        ValueError: two inputs would get the same name (lists every clash).
    """
    names = []
    for path in paths:
        absolute = os.path.abspath(path)
        stem = os.path.splitext(os.path.basename(absolute))[0]
        if stem == "det":
            folder = os.path.dirname(absolute)
            if os.path.basename(folder) == "det":
                folder = os.path.dirname(folder)
            stem = os.path.basename(folder) or stem
        names.append(stem + ".txt")
    clashes = {}
    for path, name in zip(paths, names, strict=True):
        clashes.setdefault(name, []).append(path)
    clashes = {name: group for name, group in clashes.items() if len(group) > 1}
    if clashes:
        listed = "; ".join(f"{name} <- {', '.join(group)}" for name, group in clashes.items())
        raise ValueError(
            f"inputs would write the same output file: {listed}; rename or split the inputs"
        )
    return names


def _parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="python -m tracking",
        description="Track MOTChallenge detection files with SORT, all files as parallel "
        "streams of one "
        "batch; writes one MOTChallenge result file per input.",
    )
    parser.add_argument(
        "det_files",
        nargs="+",
        metavar="DET_TXT",
        help="detection files: frame,-1,left,top,width,height,score,...",
    )
    parser.add_argument(
        "--out", required=True, metavar="DIR", help="output folder (created if missing)"
    )
    parser.add_argument(
        "--max-age", type=int, default=1, help="frames a track survives unmatched (default: 1)"
    )
    parser.add_argument(
        "--min-hits",
        type=int,
        default=3,
        help="matched frames before a track is reported (default: 3)",
    )
    parser.add_argument(
        "--iou-threshold", type=float, default=0.3, help="minimum IoU of a match (default: 0.3)"
    )
    parser.add_argument(
        "--max-tracks",
        type=int,
        default=64,
        help="track slots per stream; detections beyond are dropped and counted (default: 64)",
    )
    parser.add_argument(
        "--max-detections",
        type=int,
        default=None,
        help="detection slots per frame (default: the largest frame of the inputs, "
        f"rounded up to a multiple of {_DETECTION_BUCKET}); a file with a larger frame fails",
    )
    parser.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default="float64",
        help="filter precision; float64 reproduces the reference output digit for digit "
        "(default: float64)",
    )
    parser.add_argument(
        "--strict",
        action="store_true",
        help="fail a file on its first bad row instead of skipping and counting bad rows",
    )
    parser.add_argument(
        "--summary-json",
        metavar="PATH",
        default=None,
        help="also write the per-file report as JSON",
    )
    parser.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (default: on, in $JAXFACE_CACHE or "
        "~/.cache/jaxface/jax; JAXFACE_CACHE=off also turns it off)",
    )
    return parser.parse_args(argv)


def _round_up(value: int, multiple: int) -> int:
    return max(multiple, -(-value // multiple) * multiple)


def _power_of_two_at_least(value: int) -> int:
    return 1 << max(0, value - 1).bit_length()


def chunk_frames(num_frames: int) -> int:
    """Frames per jitted call for an input of ``num_frames``: 64, 128, 256 or 512."""
    return min(max(_FRAME_BUCKET, _power_of_two_at_least(num_frames)), _MAX_CHUNK_FRAMES)


def stream_bucket(num_streams: int) -> int:
    """Streams per batch for ``num_streams`` inputs: 1, 2, 4, 8, then a multiple of 8."""
    if num_streams <= _STREAM_BUCKET:
        return _power_of_two_at_least(num_streams)
    return _round_up(num_streams, _STREAM_BUCKET)


def _run_chunk(state, boxes_xyxy, scores, valid, *, config):
    """``tracking.run_sequence_with_state`` of one chunk (its jitted ``lax.scan``), ``config`` static by name."""
    from tracking import sort

    return sort._run(config, state, boxes_xyxy, scores, valid)


def _chunk_program(cached: bool):
    """The chunk's program: kept between processes (``jaxface.exported.cached_jit``: traced once, then read back
    from ``<compilation cache>/exported/``, as the job's programs are) when the compilation cache is on, else the
    tracker's own jit."""
    if cached:
        from jaxface.exported import cached_jit

        return cached_jit(_run_chunk, static_argnames=("config",))
    import tracking

    def run(state, boxes_xyxy, scores, valid, *, config):
        return tracking.run_sequence_with_state(config, boxes_xyxy, scores, valid, state)

    return run


def _track_batch(config, sequences, num_frames, cached: bool = False):
    """Run the batch in chunks of frames (``cached``: the chunk's program kept between processes).

    Returns per-stream (frames, ids, boxes_xyxy) of the reported rows
    plus per-stream dropped / invalid counts."""
    import jax  # deferred: keeps `--help` and argument errors fast

    import tracking

    chunk = chunk_frames(num_frames)
    num_chunks = -(-num_frames // chunk)
    boxes, scores, valid = motio.pad_sequences(sequences, config.max_detections, num_chunks * chunk)
    extra = stream_bucket(len(sequences)) - len(sequences)
    if extra:  # empty streams: all detections invalid, never reported
        boxes, scores, valid = (
            np.pad(a, [(0, 0), (0, extra)] + [(0, 0)] * (a.ndim - 2))
            for a in (boxes, scores, valid)
        )
    # built on the host and placed with one transfer: no program to compile
    state = tracking.init_state(config, len(sequences) + extra)
    run = _chunk_program(cached)
    rows = [[] for _ in sequences]
    for index in range(num_chunks):
        frames = slice(index * chunk, (index + 1) * chunk)
        state, outputs = run(state, boxes[frames], scores[frames], valid[frames], config=config)
        reported, ids, track_boxes = jax.device_get(
            (outputs.reported, outputs.ids, outputs.boxes_xyxy)
        )
        for stream, sequence in enumerate(sequences):
            last = min(sequence.num_frames - index * chunk, chunk)
            if last <= 0:
                continue
            frame_idx, slot_idx = np.nonzero(reported[:last, stream])
            rows[stream].append(
                (
                    frame_idx + 1 + index * chunk,
                    ids[:last, stream][frame_idx, slot_idx],
                    track_boxes[:last, stream][frame_idx, slot_idx],
                )
            )
    dropped, invalid = jax.device_get((state.dropped_detections, state.invalid_detections))
    results = []
    for stream_rows in rows:
        if stream_rows:
            frames = np.concatenate([r[0] for r in stream_rows])
            ids = np.concatenate([r[1] for r in stream_rows])
            track_boxes = np.concatenate([r[2] for r in stream_rows]).astype(np.float64)
        else:
            frames, ids, track_boxes = np.zeros(0, int), np.zeros(0, int), np.zeros((0, 4))
        results.append((frames, ids, track_boxes))
    return results, np.asarray(dropped), np.asarray(invalid)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns the exit status (0 ok, 1 a file failed, 2 usage error)."""
    from jaxface.compile_cache import cli_warnings

    with cli_warnings():
        return _main(argv)


def _read_sequences(args, names, report: dict):
    """Read every detection file; a bad one is reported (``report[path]``) and left out. Returns the sequences
    read and their (path, output name)."""
    sequences, good_names = [], []
    for path, name in zip(args.det_files, names, strict=True):
        try:
            sequence = motio.read_detections(path, strict=args.strict)
        except motio.MotFormatError as error:
            print(f"error: {error}", file=sys.stderr)
            report[path] = {"status": "failed", "error": str(error)}
            continue
        limit = args.max_detections
        if limit is not None and sequence.max_detections_per_frame > limit:
            worst = int(np.argmax(np.bincount(sequence.frames)))
            message = (
                f"{path}: frame {worst} has {sequence.max_detections_per_frame} detections; "
                "expected at "
                f"most --max-detections={limit}"
            )
            print(f"error: {message}", file=sys.stderr)
            report[path] = {"status": "failed", "error": message}
            continue
        if sequence.issues.num_skipped or sequence.issues.out_of_order:
            print(f"warning: {path}: {sequence.issues.describe()}", file=sys.stderr)
        sequences.append(sequence)
        good_names.append((path, name))
    return sequences, good_names


def _write_results(args, config, good_names, sequences, tracked, report: dict) -> None:
    """Write each stream's tracks to ``--out`` and its entry of the summary (``report[path]``)."""
    results, dropped, invalid = tracked
    for stream, ((path, name), sequence) in enumerate(zip(good_names, sequences, strict=True)):
        frames, ids, track_boxes = results[stream]
        out_path = os.path.join(args.out, name)
        try:
            motio.write_tracks(out_path, frames, ids, track_boxes)
        except OSError as error:
            message = f"{out_path}: cannot write the result ({error.strerror or error})"
            print(f"error: {path}: {message}", file=sys.stderr)
            report[path] = {"status": "failed", "error": message}
            continue
        issues = sequence.issues
        entry = {
            "status": "ok",
            "output": out_path,
            "frames": sequence.num_frames,
            "detections": int(len(sequence.frames)),
            "rows_written": int(len(frames)),
            "tracks": int(len(np.unique(ids))),
            "skipped_rows": dict(issues.skipped),
            "out_of_order_rows": issues.out_of_order,
            "empty_frames": issues.empty_frames,
            "dropped_detections": int(dropped[stream]),
            "invalid_detections": int(invalid[stream]),
        }
        report[path] = entry
        if entry["dropped_detections"]:
            print(
                f"warning: {path}: {entry['dropped_detections']} detections found no free "
                "track slot "
                f"(--max-tracks={config.max_tracks}); raise --max-tracks",
                file=sys.stderr,
            )
        print(
            f"{path} -> {out_path}: {entry['frames']} frames, "
            f"{entry['detections']} detections, "
            f"{entry['rows_written']} rows, {entry['tracks']} tracks"
        )


def _main(argv: Sequence[str] | None) -> int:
    args = _parse_args(argv)
    try:
        import tracking

        config_kwargs = dict(
            max_age=args.max_age,
            min_hits=args.min_hits,
            iou_threshold=args.iou_threshold,
            max_tracks=args.max_tracks,
            dtype=args.dtype,
        )
        tracking.SortConfig(**config_kwargs)  # validate before reading anything
        if args.max_detections is not None:
            tracking.SortConfig(max_detections=args.max_detections)
        names = output_names(args.det_files)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    report: dict = {}
    timings: dict = {}
    read_start = time.perf_counter()
    sequences, good_names = _read_sequences(args, names, report)
    if sequences:
        max_detections = args.max_detections or _round_up(
            max(s.max_detections_per_frame for s in sequences), _DETECTION_BUCKET
        )
        config = tracking.SortConfig(max_detections=max_detections, **config_kwargs)
        num_frames = max(s.num_frames for s in sequences)
        timings["read_s"] = round(time.perf_counter() - read_start, 4)
        cache_dir = None
        if not args.no_cache:
            from jaxface.compile_cache import enable_compilation_cache

            cache_dir = enable_compilation_cache()
        timings["compilation_cache"] = None if cache_dir is None else str(cache_dir)
        start = time.perf_counter()
        precision = contextlib.nullcontext()
        if config.dtype == "float64":
            import jax

            precision = jax.enable_x64(True)
        with precision:
            results, dropped, invalid = _track_batch(
                config, sequences, num_frames, cached=cache_dir is not None
            )
        elapsed = time.perf_counter() - start
        timings["track_s"] = round(elapsed, 4)
        write_start = time.perf_counter()
        try:
            os.makedirs(args.out, exist_ok=True)
        except OSError as error:
            print(
                f"error: --out {args.out}: cannot create the output folder "
                f"({error.strerror or error})",
                file=sys.stderr,
            )
            return 2
        _write_results(args, config, good_names, sequences, (results, dropped, invalid), report)
        timings["write_s"] = round(time.perf_counter() - write_start, 4)
        print(
            f"tracked {len(sequences)} stream(s) x {num_frames} frames in {elapsed:.2f} s "
            f"(D={config.max_detections}, T={config.max_tracks}, {config.dtype}, compile included"
            f"{'' if cache_dir else '; no compilation cache'})"
        )

    failed = [path for path, entry in report.items() if entry["status"] == "failed"]
    if args.summary_json:
        with open(args.summary_json, "w", encoding="utf-8") as handle:
            json.dump({"files": report, "failed": failed, "timings": timings}, handle, indent=2)
    if failed:
        print(
            f"error: {len(failed)} of {len(args.det_files)} file(s) failed: {', '.join(failed)}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
