"""``jaxface identify IMAGE... --gallery FILE``: detect, align, embed and match every face against a gallery.

Prints one line per face: its box, detection score, the matched name and the cosine similarity, or ``unknown`` (with
the closest person and similarity) when the best similarity is below the threshold. The recogniser is the gallery's
own unless ``--recognizer`` names another, which must be the same model (otherwise refused, naming both).

Exit status: 0 when every image was read, 1 when some image could not be read (the others are still reported), 2 for
unusable arguments (missing, damaged or incompatible gallery, missing weights, threshold outside [-1, 1], output
folder missing).
"""

import csv
import io
import json
import sys
from pathlib import Path

from jaxface._fs import write_text_atomically
from jaxface._text import spreadsheet_safe
from jaxface.commands.common import (
    add_max_pixels_argument,
    add_weights_argument,
    check_min_score,
    check_output_file,
    check_threshold,
    expand_inputs,
    max_pixels,
    weights_dir,
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "identify",
        help="name the faces in images using a gallery of enrolled people",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "inputs", nargs="+", type=Path, metavar="IMAGE", help="image files or folders of images"
    )
    p.add_argument(
        "--gallery",
        type=Path,
        required=True,
        metavar="FILE",
        help="gallery made by `jaxface enroll`",
    )
    add_weights_argument(p)
    p.add_argument(
        "--recognizer",
        default=None,
        metavar="NAME",
        help="converted recogniser (default: the one that made the gallery)",
    )
    p.add_argument(
        "--detector",
        default="retinaface",
        metavar="NAME",
        help="converted detector (default: retinaface)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="cosine similarity below which a face is 'unknown' (default: the gallery's threshold, else "
        "the variant's documented default)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=0.5,
        help="minimum face detection score, 0-1 (default: 0.5)",
    )
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="OUT",
        help="also write the results as JSON to OUT",
    )
    p.add_argument(
        "--csv",
        type=Path,
        default=None,
        metavar="OUT",
        help="also write one row per face as CSV to OUT (columns: "
        + ", ".join(CSV_COLUMNS)
        + "; names and paths starting with =, +, -, @ are prefixed with a quote)",
    )
    add_max_pixels_argument(p)
    p.set_defaults(run=run)


def identify_images(
    images, sources, detector, recognizer, gallery, threshold=None, min_score=0.5, to_original=None
) -> list[dict]:
    """One record per image: {'source', 'faces': [{'box', 'score', 'name', 'similarity', 'known', 'closest'}]},
    plus 'error' when its faces could not be matched (non-finite embeddings). ``to_original``: per image the (x, y)
    factors from image pixels to the file's pixels (:attr:`jaxface.images.Photo.to_original`) for the boxes."""
    records = []
    detections = detector.detect(images, sources, min_score=min_score)
    to_original = to_original or [(1.0, 1.0)] * len(images)
    for image, source, det, (sx, sy) in zip(images, sources, detections, to_original):
        faces = []
        if len(det):
            emb = recognizer.embed_image(image, det.landmarks)
            try:
                match = gallery.match(emb, threshold)
            except ValueError as exc:
                records.append({"source": source, "faces": [], "error": f"{source}: {exc}"})
                continue
            for i in range(len(det)):
                box = det.boxes[i] * [sx, sy, sx, sy]
                faces.append(
                    {
                        "box": [round(float(v), 1) for v in box],
                        "score": round(float(det.scores[i]), 4),
                        "name": match.names[i],
                        "similarity": round(float(match.similarity[i]), 4),
                        "known": bool(match.known[i]),
                        "closest": match.best_names[i],
                    }
                )
        records.append({"source": source, "faces": faces})
    return records


CSV_COLUMNS = (
    "source",
    "face",
    "x1",
    "y1",
    "x2",
    "y2",
    "score",
    "name",
    "similarity",
    "known",
    "closest",
)


def csv_rows(records) -> list[list]:
    """One row per face; text cells made spreadsheet-safe (a leading =, +, -, @ gets a quote)."""
    rows = []
    for rec in records:
        for i, face in enumerate(rec["faces"]):
            rows.append(
                [spreadsheet_safe(rec["source"]), i, *face["box"], face["score"]]
                + [spreadsheet_safe(face["name"]), face["similarity"], int(face["known"])]
                + [spreadsheet_safe(face["closest"])]
            )
    return rows


def run(args) -> int:
    from jaxface.detector import DetectorConfig, FaceDetector
    from jaxface.gallery import Gallery, GalleryError
    from jaxface.images import ImageError, load_photo
    from jaxface.recognizer import CLI_BUCKETS, Recognizer
    from jaxface.weights import WeightsError

    files, folder_errors = expand_inputs(args.inputs)
    gallery = None
    try:
        check_min_score(args.min_score)
        check_threshold(args.threshold)
        limit = max_pixels(args)
        check_output_file(args.json, files, "--json")
        check_output_file(args.csv, files, "--csv")
        gallery = Gallery.open(args.gallery, read_only=True)
        recognizer = Recognizer(
            weights_dir(args),
            args.recognizer or gallery.identity["recognizer"],
            buckets=CLI_BUCKETS,
        )
        gallery.check_compatible(recognizer.identity)
        gallery.embeddings()  # a damaged stored row is reported before any photo is read
        detector = FaceDetector(
            weights_dir(args), args.detector, DetectorConfig(min_score=args.min_score)
        )
    except (GalleryError, WeightsError, ValueError) as exc:
        if gallery is not None:
            gallery.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    threshold = gallery.threshold if args.threshold is None else float(args.threshold)
    errors = [message for _, message in folder_errors]
    records = []
    with gallery:
        chunk = []

        def flush():
            records.extend(
                identify_images(
                    [ph.image for _, ph in chunk],
                    [src for src, _ in chunk],
                    detector,
                    recognizer,
                    gallery,
                    threshold,
                    args.min_score,
                    [ph.to_original for _, ph in chunk],
                )
            )
            chunk.clear()

        for path in files:  # batch_size photos in memory at a time
            try:
                chunk.append((str(path), load_photo(path, max_pixels=limit)))
            except ImageError as exc:
                errors.append(str(exc))
                continue
            if len(chunk) == detector.batch_size:
                flush()
        if chunk:
            flush()
    errors += [rec.pop("error") for rec in records if "error" in rec]
    for rec in records:
        print(f"{rec['source']}: {len(rec['faces'])} face(s)")
        for face in rec["faces"]:
            x1, y1, x2, y2 = face["box"]
            if face["known"]:
                who = f"{face['name']} (similarity {face['similarity']:.3f})"
            else:
                closest = f", closest {face['closest']}" if face["closest"] else ""
                who = f"unknown (best similarity {face['similarity']:.3f}{closest})"
            print(f"  box {x1:.0f} {y1:.0f} {x2:.0f} {y2:.0f}  score {face['score']:.3f}  -> {who}")
    for message in errors:
        print(f"error: {message}", file=sys.stderr)
    failed_writes = 0
    if args.json is not None:
        payload = {
            "gallery": str(args.gallery),
            "recognizer": recognizer.name,
            "threshold": threshold,
            "images": records,
            "errors": errors,
        }
        try:
            write_text_atomically(args.json, json.dumps(payload, indent=2))
        except OSError as exc:
            print(f"error: could not write {args.json}: {exc}", file=sys.stderr)
            failed_writes += 1
    if args.csv is not None:
        out = io.StringIO()
        writer = csv.writer(out)
        writer.writerow(CSV_COLUMNS)
        writer.writerows(csv_rows(records))
        try:
            write_text_atomically(args.csv, out.getvalue())
        except OSError as exc:
            print(f"error: could not write {args.csv}: {exc}", file=sys.stderr)
            failed_writes += 1
    return 1 if errors or failed_writes else 0
