"""``jaxface embed IMAGE... --out FILE.npy``: L2-normalised face embeddings as a float32 ``.npy`` array.

With ``--aligned`` every image is one face crop already aligned to the recogniser's template and of its input size
(112x112, or 112 high x 96 wide for the xiaoccer variant): row i of the output is IMAGE i. Without it, faces are
detected and aligned first, and the output has one row per face; ``FILE.json`` beside it says which image and box
each row comes from.

Exit status: 0 on success; 1 when an image is unreadable or an aligned crop has the wrong size (nothing is written,
so rows always match the inputs); 2 for unusable arguments (missing weights, bad output path).
"""

import json
import sys
from pathlib import Path

from jaxface.commands.common import add_weights_argument, weights_dir


def add_parser(sub) -> None:
    p = sub.add_parser(
        "embed",
        help="face embeddings of images or of aligned crops, saved as .npy",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "inputs",
        nargs="+",
        type=Path,
        metavar="IMAGE",
        help="image files (aligned crops with --aligned)",
    )
    p.add_argument(
        "--out", type=Path, required=True, metavar="FILE.npy", help="output array (N, D) float32"
    )
    p.add_argument(
        "--aligned",
        action="store_true",
        help="inputs are aligned crops of the recogniser's input size (no detection)",
    )
    add_weights_argument(p)
    p.add_argument(
        "--recognizer",
        default="mobilefacenet",
        metavar="NAME",
        help="converted recogniser (default: mobilefacenet)",
    )
    p.add_argument(
        "--detector",
        default="retinaface",
        metavar="NAME",
        help="converted detector, without --aligned (default: retinaface)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=0.5,
        help="minimum face detection score, 0-1 (default: 0.5)",
    )
    p.set_defaults(run=run)


def run(args) -> int:
    import numpy as np

    from jaxface.detector import ImageError, read_image
    from jaxface.recognizer import CLI_BUCKETS, Recognizer
    from jaxface.weights import WeightsError

    if args.out.suffix != ".npy":
        print(f"error: --out must end in .npy, got {args.out}", file=sys.stderr)
        return 2
    if not args.out.parent.is_dir():
        print(f"error: output folder {args.out.parent} does not exist", file=sys.stderr)
        return 2
    try:
        recognizer = Recognizer(weights_dir(args), args.recognizer, buckets=CLI_BUCKETS)
    except (WeightsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    images, sources, errors = [], [], []
    for path in args.inputs:
        try:
            image, _ = read_image(path)
        except (ImageError, OSError) as exc:
            errors.append(str(exc))
            continue
        if args.aligned and image.shape[:2] != recognizer.input_size:
            h, w = recognizer.input_size
            errors.append(
                f"{path}: aligned crops for {recognizer.name} ({recognizer.config.name}) must be {w}x{h} "
                f"(width x height), got {image.shape[1]}x{image.shape[0]}"
            )
            continue
        images.append(image)
        sources.append(str(path))
    if errors:
        for message in errors:
            print(f"error: {message}", file=sys.stderr)
        print(
            f"error: nothing written to {args.out} ({len(errors)} unusable input(s))",
            file=sys.stderr,
        )
        return 1
    rows = []
    if args.aligned:
        embeddings = recognizer.embed_aligned(np.stack(images))
        rows = [{"row": i, "source": s} for i, s in enumerate(sources)]
    else:
        from jaxface.detector import DetectorConfig, FaceDetector

        try:
            detector = FaceDetector(
                weights_dir(args), args.detector, DetectorConfig(min_score=args.min_score)
            )
        except (WeightsError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        parts = []
        for image, source, det in zip(
            images, sources, detector.detect(images, sources, min_score=args.min_score)
        ):
            if not len(det):
                print(f"warning: {source}: no face found", file=sys.stderr)
                continue
            parts.append(recognizer.embed_image(image, det.landmarks))
            for i in range(len(det)):
                rows.append(
                    {
                        "row": len(rows),
                        "source": source,
                        "box": [round(float(v), 1) for v in det.boxes[i]],
                        "score": round(float(det.scores[i]), 4),
                    }
                )
        embeddings = (
            np.concatenate(parts) if parts else np.zeros((0, recognizer.embedding_size), np.float32)
        )
    np.save(args.out, embeddings.astype(np.float32))
    sidecar = args.out.with_suffix(".json")
    sidecar.write_text(
        json.dumps(
            {
                "recognizer": recognizer.name,
                "variant": recognizer.config.name,
                "embedding_size": recognizer.embedding_size,
                "rows": rows,
            },
            indent=2,
        )
    )
    print(
        f"wrote {embeddings.shape[0]} embedding(s) of {recognizer.embedding_size} values to {args.out} "
        f"(rows described in {sidecar})"
    )
    return 0
