"""``jaxface detect IMAGE_OR_DIR...``: faces with box, score and five landmarks per image."""

import json
import sys
from dataclasses import replace
from pathlib import Path

from jaxface._fs import write_text_atomically
from jaxface.commands.common import (
    add_max_pixels_argument,
    add_weights_argument,
    check_min_score,
    check_output_file,
    expand_inputs,
    max_pixels,
    unique_output_names,
    weights_dir,
)


def add_parser(sub) -> None:
    p = sub.add_parser("detect", help="detect faces in images (box, score, five landmarks)")
    p.add_argument(
        "inputs",
        nargs="+",
        type=Path,
        metavar="IMAGE_OR_DIR",
        help="image files or folders of images",
    )
    add_weights_argument(p)
    add_max_pixels_argument(p)
    p.add_argument(
        "--detector",
        default="retinaface",
        help="name of the converted detector (default: retinaface)",
    )
    p.add_argument(
        "--json", type=Path, default=None, metavar="OUT", help="write the results as JSON to OUT"
    )
    p.add_argument(
        "--min-score", type=float, default=0.5, help="minimum face score, 0-1 (default: 0.5)"
    )
    p.add_argument(
        "--draw",
        type=Path,
        default=None,
        metavar="OUTDIR",
        help="save annotated copies of the images into OUTDIR, one per input: its name with .jpg, made "
        "unique with -2, -3, ... (the JSON says which file each became)",
    )
    p.add_argument(
        "--batch-size", type=int, default=4, help="images per compiled batch (default: 4)"
    )
    p.set_defaults(run=run)


def draw_detections(image, det, min_score: float = 0.0):
    import cv2

    out = image.copy()
    for box, score, lmk in zip(det.boxes, det.scores, det.landmarks):
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        cv2.rectangle(out, (x1, y1), (x2, y2), (0, 255, 0), 2)
        cv2.putText(
            out, f"{score:.2f}", (x1, max(0, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 0), 1
        )
        for (x, y), colour in zip(
            lmk, [(255, 0, 0), (0, 0, 255), (0, 255, 255), (255, 0, 255), (0, 255, 0)]
        ):
            cv2.circle(out, (int(round(x)), int(round(y))), 2, colour, -1)
    return out


def run(args) -> int:
    from jaxface.detector import DetectorConfig, FaceDetector
    from jaxface.images import ImageError, load_photo
    from jaxface.weights import WeightsError

    files, errors = expand_inputs(args.inputs)
    try:
        check_min_score(args.min_score)
        limit = max_pixels(args)
        check_output_file(args.json, files, "--json")
        if args.draw is not None and args.draw.exists() and not args.draw.is_dir():
            raise ValueError(f"--draw {args.draw} is a file, expected a folder")
        config = DetectorConfig(min_score=args.min_score)
        detector = FaceDetector(
            weights_dir(args), args.detector, config, batch_size=args.batch_size
        )
    except (WeightsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    results, read_errors = detector.detect_files(files, max_pixels=limit)
    errors += read_errors
    for det in results:
        print(f"{det.source}: {len(det)} face(s)" + (f" ({det.note})" if det.note else ""))
        for box, score in zip(det.boxes, det.scores):
            print(f"  box {box[0]:.1f} {box[1]:.1f} {box[2]:.1f} {box[3]:.1f}  score {score:.3f}")
        if det.truncated:
            print(
                f"  warning: more faces than the capacity of {config.max_faces}; the lowest scores were dropped"
            )
    failed_writes = 0
    drawn: dict[int, str] = {}
    if args.draw is not None:
        import cv2
        import numpy as np

        try:
            args.draw.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"error: cannot create {args.draw}: {exc}", file=sys.stderr)
            return 1
        inputs = {f.resolve() for f in files}
        here = args.draw.resolve()
        # the inputs inside OUTDIR keep their names: drawings never overwrite them
        names = unique_output_names(
            [d.source for d in results], ".jpg", [f.name for f in inputs if f.parent == here]
        )
        for i, (det, name) in enumerate(zip(results, names)):
            target = args.draw / name
            if target.resolve() in inputs:
                errors.append((det.source, f"{target}: not drawn, it would overwrite an input"))
                continue
            try:
                photo = load_photo(det.source, max_pixels=limit)
            except ImageError as exc:
                errors.append((det.source, f"{exc} (while drawing)"))
                continue
            sx, sy = photo.to_original  # boxes are in the file's pixels, the drawing in the image's
            shown = replace(
                det,
                boxes=det.boxes / np.asarray([sx, sy, sx, sy], np.float32),
                landmarks=det.landmarks / np.asarray([sx, sy], np.float32),
            )
            if cv2.imwrite(str(target), draw_detections(photo.image, shown)):
                drawn[i] = str(target)
            else:
                print(f"error: could not write {target}", file=sys.stderr)
                failed_writes += 1
        if drawn:
            print(f"drew {len(drawn)} image(s) into {args.draw}")
    for _source, message in errors:
        print(f"error: {message}", file=sys.stderr)
    if args.json is not None:
        images = []
        for i, d in enumerate(results):
            entry = d.to_json()
            if i in drawn:
                entry["drawn"] = drawn[i]
            images.append(entry)
        payload = {
            "detector": args.detector,
            "min_score": args.min_score,
            "images": images,
            "errors": [{"source": s, "error": m} for s, m in errors],
        }
        try:
            write_text_atomically(args.json, json.dumps(payload, indent=2))
        except OSError as exc:
            print(f"error: could not write {args.json}: {exc}", file=sys.stderr)
            failed_writes += 1
    return 1 if errors or failed_writes else 0
