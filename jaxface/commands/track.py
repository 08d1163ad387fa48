"""``jaxface track INPUT... --gallery FILE --out OUTDIR``: the multi-camera job."""

import json
import sys
from pathlib import Path

from jaxface.commands.common import add_weights_argument, weights_dir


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
        help="gallery file made by `jaxface enroll` (without it every track is 'unknown')",
    )
    p.add_argument("--out", type=Path, required=True, metavar="OUTDIR", help="output folder")
    add_weights_argument(p)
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
        type=int,
        default=5,
        metavar="N",
        help="recognise all live tracks every N frames; new tracks are recognised at birth (default: 5)",
    )
    p.add_argument(
        "--detect-every",
        type=int,
        default=1,
        metavar="N",
        help="run the detector every N frames, Kalman prediction in between (default: 1)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="cosine similarity threshold for a name (default: the gallery's)",
    )
    p.add_argument(
        "--min-score", type=float, default=0.5, help="minimum face detection score (default: 0.5)"
    )
    p.add_argument(
        "--max-faces", type=int, default=32, help="face capacity per camera and frame (default: 32)"
    )
    p.add_argument(
        "--max-tracks", type=int, default=64, help="track capacity per camera (default: 64)"
    )
    p.add_argument("--max-age", type=int, default=1, help="SORT max_age in frames (default: 1)")
    p.add_argument("--min-hits", type=int, default=3, help="SORT min_hits (default: 3)")
    p.add_argument(
        "--retry-unknown",
        action="store_true",
        help="also recognise still-unknown tracks on every frame (default: off, as the framework)",
    )
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="resize camera frames by this factor before processing; outputs stay in input pixels",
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
        type=float,
        default=0.9,
        help="appearance cosine similarity needed for such a link (default: 0.9)",
    )
    p.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frame rate of frame folders (default: 25) or override",
    )
    p.add_argument("--video", action="store_true", help="also write an annotated video per camera")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run in OUTDIR from its checkpoint",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=100,
        metavar="N",
        help="flush outputs and save a resumable checkpoint every N steps (default: 100)",
    )
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many steps")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(run=run)


def run(args) -> int:
    from jaxface.gallery import GalleryError
    from jaxface.pipeline import FacePipeline, PipelineConfig
    from jaxface.runner import OutputError, run_to_directory
    from jaxface.weights import WeightsError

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
        )
        if args.gallery is not None and not args.gallery.is_file():
            raise GalleryError(
                f"gallery file {args.gallery} does not exist; make one with `jaxface enroll`"
            )
        pipe = FacePipeline(args.gallery, weights_dir(args), args.recognizer, args.detector, config)
    except (ValueError, WeightsError, GalleryError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        report = run_to_directory(
            pipe,
            args.inputs,
            args.out,
            video=args.video,
            resume=args.resume,
            progress=False if args.quiet else None,
            fps=args.fps,
            checkpoint_every=args.checkpoint_every,
            max_frames=args.max_frames,
        )
    except OutputError as exc:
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
            f"interrupted: outputs so far are in {args.out}; continue with --resume",
            file=sys.stderr,
        )
        return 130
    return 0 if report["status"] == "complete" and not report["errors"] else 1
