"""``jaxface embed IMAGE... --out FILE.npy``: L2-normalised face embeddings as a float32 ``.npy`` array.

With ``--aligned`` every image is one face crop already aligned to the recogniser's template and of its input size
(112x112, or 112 high x 96 wide for the xiaoccer variant): row i of the output is IMAGE i. Without it, faces are
detected and aligned first, and the output has one row per face; ``FILE.json`` beside it says which image and box
each row comes from.

Exit status: 0 on success; 1 when an image is unreadable or an aligned crop has the wrong size (every such input is
named and nothing is written, so rows always match the inputs); 2 for unusable arguments (missing weights, bad
output path, an output that is also an input, --min-score outside [0, 1]).
"""

import json
import sys
from pathlib import Path

from jaxface._fs import write_text_atomically
from jaxface.commands.common import (
    add_max_pixels_argument,
    add_weights_argument,
    check_min_score,
    check_output_file,
    max_pixels,
    weights_dir,
)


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
    add_max_pixels_argument(p)
    p.set_defaults(run=run)


def run(args) -> int:
    import numpy as np

    from jaxface.images import ImageError, load_photo
    from jaxface.recognizer import CLI_BUCKETS, Recognizer
    from jaxface.weights import WeightsError

    sidecar = args.out.with_suffix(".json")
    try:
        if args.out.suffix != ".npy":
            raise ValueError(f"--out must end in .npy, got {args.out}")
        if not args.out.parent.is_dir():
            raise ValueError(f"output folder {args.out.parent} does not exist")
        check_output_file(args.out, args.inputs, "--out")
        check_output_file(sidecar, args.inputs, "--out's description")
        check_min_score(args.min_score)
        limit = max_pixels(args)
        recognizer = Recognizer(weights_dir(args), args.recognizer, buckets=CLI_BUCKETS)
        detector = None
        if not args.aligned:
            from jaxface.detector import DetectorConfig, FaceDetector

            detector = FaceDetector(
                weights_dir(args), args.detector, DetectorConfig(min_score=args.min_score)
            )
    except (WeightsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    batch = detector.batch_size if detector is not None else 64
    errors, rows, parts, chunk = [], [], [], []

    def flush():
        # once an input is unusable nothing will be written: the rest is only read, to report it too
        if not errors:
            images = [ph.image for _, ph in chunk]
            if args.aligned:
                parts.append(recognizer.embed_aligned(np.stack(images)))
                rows.extend({"row": len(rows) + i, "source": s} for i, (s, _) in enumerate(chunk))
            else:
                sources = [s for s, _ in chunk]
                found = detector.detect(images, sources, min_score=args.min_score)
                for (source, photo), det in zip(chunk, found):
                    if not len(det):
                        print(f"warning: {source}: no face found", file=sys.stderr)
                        continue
                    parts.append(recognizer.embed_image(photo.image, det.landmarks))
                    sx, sy = photo.to_original
                    for i in range(len(det)):
                        rows.append(
                            {
                                "row": len(rows),
                                "source": source,
                                "box": [
                                    round(float(v), 1) for v in det.boxes[i] * [sx, sy, sx, sy]
                                ],
                                "score": round(float(det.scores[i]), 4),
                            }
                        )
        chunk.clear()

    for path in args.inputs:
        try:
            photo = load_photo(path, max_pixels=limit)
        except ImageError as exc:
            errors.append(str(exc))
            continue
        if args.aligned and photo.original_hw != recognizer.input_size:
            h, w = recognizer.input_size
            errors.append(
                f"{path}: aligned crops for {recognizer.name} ({recognizer.config.name}) must be {w}x{h} "
                f"(width x height), got {photo.original_hw[1]}x{photo.original_hw[0]}"
            )
            continue
        chunk.append((str(path), photo))
        if len(chunk) == batch:
            flush()
    if chunk:
        flush()
    embeddings = (
        np.concatenate(parts).astype(np.float32)
        if parts
        else np.zeros((0, recognizer.embedding_size), np.float32)
    )
    if not errors:
        bad = np.flatnonzero(~np.isfinite(embeddings).all(axis=1))
        errors += [f"{rows[i]['source']}: its embedding (row {i}) is not finite" for i in bad]
    if errors:
        for message in errors:
            print(f"error: {message}", file=sys.stderr)
        print(
            f"error: nothing written to {args.out} ({len(errors)} unusable input(s))",
            file=sys.stderr,
        )
        return 1
    description = {
        "recognizer": recognizer.name,
        "variant": recognizer.config.name,
        "embedding_size": recognizer.embedding_size,
        "rows": rows,
    }
    tmp = args.out.with_name(args.out.name + ".partial.npy")
    try:
        np.save(tmp, embeddings)
        write_text_atomically(sidecar, json.dumps(description, indent=2))
        tmp.replace(args.out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        print(f"error: could not write {args.out} and {sidecar}: {exc}", file=sys.stderr)
        return 1
    print(
        f"wrote {embeddings.shape[0]} embedding(s) of {recognizer.embedding_size} values to {args.out} "
        f"(rows described in {sidecar})"
    )
    return 0
