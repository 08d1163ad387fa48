"""``jaxface track INPUT... --gallery FILE --out OUTDIR``: the multi-camera job."""

import argparse
import json
import math
import sys
from pathlib import Path

from jaxface.commands.common import (
    add_backend_argument,
    add_weights_argument,
    check_backend,
    weights_dir,
)


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected an integer >= {low}, got {text!r}"
            ) from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
        return value

    return parse


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _scale(text: str) -> float | None:
    """``--scale``: ``auto`` (None: each camera's own, see jaxface.job.cameras.choose_scale) or a factor in [0.05, 4]."""
    if text.strip().lower() == "auto":
        return None
    value = _finite_float(text)
    if not 0.05 <= value <= 4.0:
        raise argparse.ArgumentTypeError(f"expected auto or a factor in [0.05, 4], got {text!r}")
    return value


def _fps(text: str) -> float:
    value = _finite_float(text)
    if not 0 < value <= 1000:
        raise argparse.ArgumentTypeError(f"expected frames per second in (0, 1000], got {text!r}")
    return value


def add_parser(sub) -> None:
    p = sub.add_parser(
        "track",
        help="track faces in videos / frame folders (one per camera) and name them from a gallery",
        description="Each INPUT is a camera: a video file or a folder of frames in name order. All cameras advance "
        "together; every step processes one frame of every camera as one batch.",
    )
    p.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="video files or folders of frames, one per camera",
    )
    p.add_argument(
        "--gallery",
        type=Path,
        default=None,
        help="gallery file made by `jaxface enroll` (without it, faces are still embedded and people "
        "are grouped as unknown-1, unknown-2, ...; with --online every track is 'unknown')",
    )
    p.add_argument("--out", type=Path, required=True, metavar="OUTDIR", help="output folder")
    add_weights_argument(p)
    add_backend_argument(p)
    p.add_argument(
        "--recognizer",
        default="mobilefacenet",
        help="converted recogniser name (default: mobilefacenet)",
    )
    p.add_argument(
        "--detector", default="retinaface", help="converted detector name (default: retinaface)"
    )
    p.add_argument(
        "--recognize-every",
        type=_int_at_least(1),
        default=5,
        metavar="N",
        help="recognise all live tracks every N frames; new tracks are recognised at birth (default: 5)",
    )
    p.add_argument(
        "--detect-every",
        type=_int_at_least(1),
        default=1,
        metavar="N",
        help="run the detector every N frames, Kalman prediction in between (default: 1)",
    )
    p.add_argument(
        "--threshold",
        type=_finite_float,
        default=None,
        help="cosine similarity threshold for a name (default: the gallery's)",
    )
    p.add_argument(
        "--min-score",
        type=_finite_float,
        default=0.5,
        help="minimum face detection score (default: 0.5)",
    )
    p.add_argument(
        "--max-faces",
        type=_int_at_least(1),
        default=32,
        help="face capacity per camera and frame (default: 32, at most 1024)",
    )
    p.add_argument(
        "--max-tracks",
        type=_int_at_least(1),
        default=64,
        help="track capacity per camera (default: 64, at most 1024)",
    )
    p.add_argument(
        "--max-age", type=_int_at_least(0), default=1, help="SORT max_age in frames (default: 1)"
    )
    p.add_argument(
        "--min-hits", type=_int_at_least(0), default=3, help="SORT min_hits (default: 3)"
    )
    p.add_argument(
        "--retry-unknown",
        action="store_true",
        help="also recognise still-unknown tracks on every frame (default: off, as the framework)",
    )
    p.add_argument(
        "--scale",
        type=_scale,
        default=None,
        metavar="auto|F",
        help="resize camera frames by F before processing (0.05-4; outputs stay in input pixels); default auto: "
        "per camera, from the median face height of its first 8 frames, faces under 32 px enlarged by 1.5, 2, 3 "
        "or 4 (processed frames up to 1920x1080 pixels), larger ones kept at 1 (summary.json run.processing)",
    )
    p.add_argument(
        "--idnet",
        default=None,
        metavar="DIR",
        help="trained identity-network weights (python -m jaxface.idnet_train); links a new unnamed track "
        "to a recently lost named track of the same camera by appearance (default: off)",
    )
    p.add_argument(
        "--idnet-link-threshold",
        type=_finite_float,
        default=0.9,
        help="appearance cosine similarity needed for such a link (default: 0.9)",
    )
    p.add_argument(
        "--fps",
        type=_fps,
        default=None,
        help="frame rate of frame folders (default: 25) or override, in (0, 1000]",
    )
    p.add_argument("--video", action="store_true", help="also write an annotated video per camera")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run in OUTDIR from its checkpoint (refused unless inputs, options, "
        "gallery and weights are the run's own)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="start again in a non-empty OUTDIR: delete the files a jaxface job writes there (its CSVs, videos, "
        "summary, track store and checkpoint; other files, and the job's own inputs, stay)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=_int_at_least(1),
        default=100,
        metavar="N",
        help="flush outputs and save a resumable checkpoint every N steps (default: 100)",
    )
    p.add_argument(
        "--max-frames",
        type=_int_at_least(1),
        default=None,
        help="stop after this many steps (>= 1)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument(
        "--online",
        action="store_true",
        help="keep the names decided while the job ran (default: at the end every track is named from all its "
        "faces and unnamed people are grouped across cameras as unknown-1, unknown-2, ...; docs/batch.md)",
    )
    p.add_argument(
        "--segment-frames",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="cut each camera into time segments of N frames, processed one after another (or by Ray workers) "
        "and stitched into one run's outputs: ids consistent per camera, identity evidence merged before the "
        "batch pass; --resume keeps finished segments (docs/scale.md)",
    )
    p.add_argument(
        "--overlap",
        type=_int_at_least(0),
        default=None,
        metavar="K",
        help="frames each segment also decodes before its own, where its tracks are matched with the segment "
        "before it (default: 25; must be less than --segment-frames)",
    )
    p.add_argument(
        "--cameras-per-task",
        type=_int_at_least(1),
        default=None,
        metavar="M",
        help="with --segment-frames or --ray/--workers: at most M cameras' segments of one frame range run "
        "together in one task, batched through one compiled step (default: all of them, or whole cameras "
        "split evenly over the workers; 1: one camera per task; docs/scale.md)",
    )
    p.add_argument(
        "--cpu-devices",
        type=_cpu_devices_value,
        default=None,
        metavar="auto|N",
        help="host devices the camera axis of the compiled step is split over on CPU (jax.sharding; rows are the "
        "same as on one device): auto (default) uses min(cores, cameras, 8) with --backend jax and 1 with "
        "onnxruntime; JAX_NUM_CPU_DEVICES, when set, decides instead; Ray workers use their own CPUs",
    )
    _add_ray_arguments(p)
    p.set_defaults(run=run)


MAX_CPU_DEVICES = 8  # automatic host devices at most (more cameras than that share devices)


def _cpu_devices_value(text: str) -> int | None:
    """``--cpu-devices``: ``auto`` (None) or an integer in [1, 64]."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected auto or an integer in [1, 64], got {text!r}"
        ) from None
    if not 1 <= value <= 64:
        raise argparse.ArgumentTypeError(f"expected auto or an integer in [1, 64], got {value}")
    return value


def choose_cpu_devices(requested: int | None, num_inputs: int, backend: str, cores: int) -> int:
    """The host-device count for ``--cpu-devices`` (None: automatic, see its help)."""
    if requested is not None:
        return requested
    if backend != "jax":
        return 1  # onnxruntime runs the networks on its own threads; the JAX part is small
    return max(1, min(cores, num_inputs, MAX_CPU_DEVICES))


def _set_cpu_devices(args) -> int | None:
    """Give this process the host devices ``--cpu-devices`` asks for, before JAX starts its backends; returns the
    count set, or None when left as it is (JAX_NUM_CPU_DEVICES set, or JAX already started in this process: then an
    explicit request that cannot be honoured is said)."""
    import os

    from jaxface.ort_backend import default_threads

    if os.environ.get("JAX_NUM_CPU_DEVICES"):
        return None
    n = choose_cpu_devices(args.cpu_devices, len(args.inputs), args.backend, default_threads())
    import jax
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        have = jax.local_device_count("cpu") if jax.default_backend() == "cpu" else None
        if args.cpu_devices is not None and have is not None and have != n:
            print(
                f"note: --cpu-devices {n} not applied: JAX already runs with {have} host device(s) in "
                "this process (set JAX_NUM_CPU_DEVICES before it starts)",
                file=sys.stderr,
            )
        return None
    jax.config.update("jax_num_cpu_devices", n)
    return n


def _positive_float(text: str) -> float:
    value = _finite_float(text)
    if not 0 < value <= 1024:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1024], got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    value = _finite_float(text)
    if not 0 <= value <= 1024:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1024], got {text!r}")
    return value


def _add_ray_arguments(p) -> None:
    """--ray [ADDRESS], --workers, --cpus-per-worker, --gpus-per-worker (jaxface.scale.ray_engine, docs/scale.md)."""
    g = p.add_argument_group(
        "Ray engine (pip install 'jaxface[ray]'; docs/scale.md)",
        "segments (--segment-frames) or whole cameras run on Ray workers that load and compile the pipeline once "
        "each; the outputs are merged into OUTDIR as one process writes them",
    )
    g.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run on Ray: without ADDRESS start a local instance (127.0.0.1 only, no dashboard), else connect "
        "to a running cluster (HOST:PORT of `ray start --head`, ray://HOST:PORT or auto). Put it after the "
        "inputs, or write --ray=ADDRESS",
    )
    g.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="Ray workers (implies --ray; default 1); on a local instance N x --cpus-per-worker must fit the cores",
    )
    g.add_argument(
        "--cpus-per-worker",
        type=_positive_float,
        default=1.0,
        metavar="C",
        help="CPUs each worker holds; XLA's threads are limited to them (default: 1)",
    )
    g.add_argument(
        "--gpus-per-worker",
        type=_non_negative_float,
        default=0.0,
        metavar="G",
        help="GPUs each worker holds, fractions share one (default: 0, CPU only)",
    )


def _run_options(args, plain: bool = False):
    """The run's :class:`~jaxface.job.options.RunOptions` from the flags (``plain``: also the flags only a run in
    one pass takes: --video, --checkpoint-every, --max-frames)."""
    from jaxface.job.options import RunOptions

    extra = (
        dict(video=args.video, checkpoint_every=args.checkpoint_every, max_frames=args.max_frames)
        if plain
        else {}
    )
    return RunOptions(
        fps=args.fps,
        resume=args.resume,
        force=args.force,
        online=args.online,
        progress=False if args.quiet else None,
        **extra,
    )


def _segment_options(args):
    """--segment-frames / --overlap / --cameras-per-task as :class:`~jaxface.scale.segments.SegmentOptions`."""
    from jaxface.scale.segments import DEFAULT_OVERLAP, SegmentOptions

    overlap = getattr(args, "overlap", None)
    return SegmentOptions(
        segment_frames=getattr(args, "segment_frames", None),
        overlap=DEFAULT_OVERLAP if overlap is None else overlap,
        cameras_per_task=getattr(args, "cameras_per_task", None),
    )


def _run_ray(args, pipe, config) -> int:
    """The job on Ray (jaxface.scale.ray_engine.run_with_ray); exit codes as for the single-process job."""
    from dataclasses import asdict

    from jaxface.rundir import JobError, OutputError
    from jaxface.scale.ray_engine import RayOptions, run_with_ray

    refused = [o for o, v in (("--video", args.video), ("--max-frames", args.max_frames)) if v]
    if refused:
        print(f"error: {', '.join(refused)} cannot be used with --ray/--workers", file=sys.stderr)
        return 2
    if getattr(args, "overlap", None) is not None and getattr(args, "segment_frames", None) is None:
        print("error: --overlap needs --segment-frames", file=sys.stderr)
        return 2
    address = args.ray if args.ray not in (None, "", "local") else None
    pipeline_kwargs = {
        "gallery": None if args.gallery is None else str(args.gallery.absolute()),
        "weights": str(Path(weights_dir(args)).absolute()),
        "recognizer": args.recognizer,
        "detector": args.detector,
        "config": asdict(config),
    }
    try:
        report = run_with_ray(
            pipeline_kwargs,
            args.inputs,
            args.out,
            options=_run_options(args),
            segmenting=_segment_options(args),
            engine_options=RayOptions(
                workers=args.workers or 1,
                cpus_per_worker=args.cpus_per_worker,
                gpus_per_worker=args.gpus_per_worker,
                address=address,
            ),
            pipe=pipe,
        )
    except (OutputError, JobError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        engine = report.get("engine", {})
        print(
            json.dumps(
                {
                    "status": report["status"],
                    "camera_frames": report.get("camera_frames"),
                    "camera_frames_per_s": report.get("camera_frames_per_s"),
                    "errors": report.get("errors"),
                    "failed_cameras": report.get("failed_cameras"),
                    "segments": engine.get("segments_total"),
                    "segments_skipped": engine.get("segments_skipped"),
                    "segments_failed": len(engine.get("failed", [])),
                }
            )
        )
    if report["status"] == "interrupted":
        print(
            f"interrupted: continue with the same command and --resume ({args.out})",
            file=sys.stderr,
        )
        return 130
    ok = report["status"] == "complete" and not report.get("errors")
    return 0 if ok and not report.get("engine", {}).get("failed") else 1


def _run_segmented(args, pipe) -> int:
    """The job in time segments in this process (jaxface.scale.local.run_segmented); exit codes as for the job."""
    from jaxface.rundir import JobError, OutputError
    from jaxface.scale.local import run_segmented

    refused = [o for o, v in (("--video", args.video), ("--max-frames", args.max_frames)) if v]
    if refused:
        print(f"error: {', '.join(refused)} cannot be used with --segment-frames", file=sys.stderr)
        return 2
    try:
        report = run_segmented(
            pipe,
            args.inputs,
            args.out,
            options=_run_options(args),
            segmenting=_segment_options(args),
        )
    except (OutputError, JobError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        keys = ("status", "camera_frames", "camera_frames_per_s", "errors", "failed_cameras")
        print(json.dumps({k: report.get(k) for k in keys + ("segments_run", "segments_kept")}))
    if report["status"] == "interrupted":
        print(
            f"interrupted: finished segments are kept in {args.out}; continue with the same command and "
            "--resume",
            file=sys.stderr,
        )
        return 130
    return 0 if report["status"] == "complete" and not report["errors"] else 1


def run(args) -> int:
    from jaxface.gallery import GalleryError
    from jaxface.job.config import PipelineConfig
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_to_directory
    from jaxface.rundir import JobError, OutputError
    from jaxface.weights import WeightsError

    if args.resume and args.force:
        print("error: --resume and --force exclude each other", file=sys.stderr)
        return 2
    # segment options are refused before any model loads
    uses_ray = args.ray is not None or args.workers is not None
    if args.cameras_per_task is not None and args.segment_frames is None and not uses_ray:
        print(
            "error: --cameras-per-task needs --segment-frames or --ray/--workers (a plain run batches all "
            "cameras in one step)",
            file=sys.stderr,
        )
        return 2
    if args.segment_frames is not None or args.overlap is not None:
        from jaxface.scale.segments import DEFAULT_OVERLAP

        overlap = DEFAULT_OVERLAP if args.overlap is None else args.overlap
        if args.segment_frames is None:
            print("error: --overlap needs --segment-frames", file=sys.stderr)
            return 2
        if overlap >= args.segment_frames:
            print(
                f"error: --overlap ({overlap} frames) must be less than --segment-frames "
                f"({args.segment_frames}): each segment must own frames beyond its overlap",
                file=sys.stderr,
            )
            return 2
    try:
        config = PipelineConfig(
            recognize_every=args.recognize_every,
            detect_every=args.detect_every,
            min_face_score=args.min_score,
            max_faces=args.max_faces,
            max_tracks=args.max_tracks,
            max_age=args.max_age,
            min_hits=args.min_hits,
            threshold=args.threshold,
            retry_unknown=args.retry_unknown,
            scale=args.scale,
            idnet=args.idnet,
            idnet_link_threshold=args.idnet_link_threshold,
            backend=args.backend,
        )
        check_backend(args.backend)
        if args.gallery is not None and not args.gallery.is_file():
            raise GalleryError(
                f"gallery file {args.gallery} does not exist; make one with `jaxface enroll`"
            )
        on_ray = args.ray is not None or args.workers is not None
        if on_ray:  # engine values and the cluster's address are refused before any model loads
            from jaxface.scale.ray_engine import check_address, check_engine_arguments

            address = args.ray if args.ray not in (None, "", "local") else None
            check_engine_arguments(
                args.workers or 1, args.cpus_per_worker, args.gpus_per_worker, 2, address
            )
            if address is not None:
                check_address(address)
        if not on_ray:  # a Ray worker's devices follow its own CPUs (jaxface.scale.ray_engine)
            _set_cpu_devices(args)
        pipe = FacePipeline(args.gallery, weights_dir(args), args.recognizer, args.detector, config)
    except (ValueError, WeightsError, GalleryError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if on_ray:
        return _run_ray(args, pipe, config)
    if args.segment_frames is not None:
        return _run_segmented(args, pipe)
    try:
        report = run_to_directory(pipe, args.inputs, args.out, _run_options(args, plain=True))
    except (OutputError, JobError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(
            json.dumps(
                {
                    k: report[k]
                    for k in (
                        "status",
                        "steps",
                        "camera_frames",
                        "camera_frames_per_s",
                        "errors",
                        "failed_cameras",
                    )
                }
            )
        )
    if report["status"] == "interrupted":
        print(
            f"interrupted: outputs so far are in {args.out}; continue with the same command and --resume",
            file=sys.stderr,
        )
        return 130
    return 0 if report["status"] == "complete" and not report["errors"] else 1
