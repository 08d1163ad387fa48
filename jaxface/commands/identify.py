"""``jaxface identify IMAGE... --gallery FILE``: detect, align, embed and match every face against a gallery.

Prints one line per face: its box, detection score, the matched name and the cosine similarity, or ``unknown`` (with
the closest person and similarity) when the best similarity is below the threshold. The recogniser is the gallery's
own unless ``--recognizer`` names another, which must be the same model (otherwise refused, naming both).

Exit status: 0 when every image was read, 1 when some image could not be read (the others are still reported), 2 for
unusable arguments (missing or incompatible gallery, missing weights).
"""

import json
import sys
from pathlib import Path

from jaxface.commands.common import add_weights_argument, expand_inputs, weights_dir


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
    p.set_defaults(run=run)


def identify_images(
    images, sources, detector, recognizer, gallery, threshold=None, min_score=0.5
) -> list[dict]:
    """One record per image: {'source', 'faces': [{'box', 'score', 'name', 'similarity', 'known', 'closest'}]}."""
    records = []
    detections = detector.detect(images, sources, min_score=min_score)
    for image, source, det in zip(images, sources, detections):
        faces = []
        if len(det):
            emb = recognizer.embed_image(image, det.landmarks)
            match = gallery.match(emb, threshold)
            for i in range(len(det)):
                faces.append(
                    {
                        "box": [round(float(v), 1) for v in det.boxes[i]],
                        "score": round(float(det.scores[i]), 4),
                        "name": match.names[i],
                        "similarity": round(float(match.similarity[i]), 4),
                        "known": bool(match.known[i]),
                        "closest": match.best_names[i],
                    }
                )
        records.append({"source": source, "faces": faces})
    return records


def run(args) -> int:
    from jaxface.detector import DetectorConfig, FaceDetector, ImageError, read_image
    from jaxface.gallery import Gallery, GalleryError
    from jaxface.recognizer import CLI_BUCKETS, Recognizer
    from jaxface.weights import WeightsError

    if not 0.0 <= args.min_score <= 1.0:
        print(f"error: --min-score must be in [0, 1], got {args.min_score}", file=sys.stderr)
        return 2
    try:
        gallery = Gallery.open(args.gallery)
        recognizer = Recognizer(
            weights_dir(args),
            args.recognizer or gallery.identity["recognizer"],
            buckets=CLI_BUCKETS,
        )
        gallery.check_compatible(recognizer.identity)
        detector = FaceDetector(
            weights_dir(args), args.detector, DetectorConfig(min_score=args.min_score)
        )
    except (GalleryError, WeightsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    threshold = gallery.threshold if args.threshold is None else float(args.threshold)
    files, folder_errors = expand_inputs(args.inputs)
    errors = [message for _, message in folder_errors]
    images, sources = [], []
    for path in files:
        try:
            image, _ = read_image(path)
        except (ImageError, OSError) as exc:
            errors.append(str(exc))
            continue
        images.append(image)
        sources.append(str(path))
    with gallery:
        records = identify_images(
            images, sources, detector, recognizer, gallery, threshold, args.min_score
        )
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
    if args.json is not None:
        payload = {
            "gallery": str(args.gallery),
            "recognizer": recognizer.name,
            "threshold": threshold,
            "images": records,
            "errors": errors,
        }
        args.json.write_text(json.dumps(payload, indent=2))
    return 1 if errors else 0
