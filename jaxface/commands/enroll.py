"""``jaxface enroll PEOPLE_DIR --gallery FILE``: enrol one sub-folder per person into a gallery file.

Every photo must show exactly one face (``--multi-face largest`` takes the largest instead). What cannot be used is
skipped and reported, and the rest is enrolled:

* files directly in PEOPLE_DIR (not in a person's sub-folder), unreadable or non-image files, empty sub-folders;
* photos with no face (at ``--min-score``) or with several faces;
* a sub-folder whose name equals an earlier one ignoring case and surrounding spaces ('Obama' and 'obama '): the later
  one is skipped (names compare case-insensitively in the gallery);
* a sub-folder named 'unknown' or like a group label of a run, 'unknown-<k>' (any case: jaxface.gallery.reserved_name):
  those name faces below the threshold and groups of people not in the gallery, so such a person would merge with a
  group;
* a photo whose content (sha256) is already enrolled for someone else; one already enrolled for the same person is
  left as it is and counted, not reported as an error (re-running enrol on a folder only adds the new photos).

An existing gallery is updated: new photos are added to the people it already has. A gallery made by another
recogniser (variant, embedding size or weights) is refused with a message naming both, and so is one that holds a
person under a reserved name (an older jaxface let 'unknown-<k>' through): ``--list`` and ``--remove`` still open it.

``--from-run`` adds a run's faces in one transaction: when one of them is unusable (its stored embedding damaged),
the error names it and nothing is added.

Names and paths are printed with control and format characters escaped (U+202E as ``\\u202e``, ESC as ``\\x1b``:
jaxface._text.displayable); the ``--report`` JSON keeps the exact strings.

Exit status: 0 when at least one photo was enrolled (skips are reported as warnings on stderr) or when every photo
was already enrolled; 1 when nothing could be enrolled, when a photo file could not be read (missing permission,
damaged, too large: reported by name, the others are still enrolled) or the report could not be written; 2 for
unusable arguments (missing folder, unusable or incompatible gallery, missing weights, --min-score outside [0, 1],
--threshold outside [-1, 1] or NaN, report folder missing).
"""

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from jaxface._fs import file_sha256, write_text_atomically
from jaxface._text import displayable
from jaxface.commands.common import (
    add_max_pixels_argument,
    add_weights_argument,
    check_min_score,
    check_output_file,
    check_threshold,
    max_pixels,
    weights_dir,
)
from jaxface.video import IMAGE_SUFFIXES


def add_parser(sub) -> None:
    p = sub.add_parser(
        "enroll",
        help="enrol people (one sub-folder of photos each) into a gallery file",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "people_dir",
        type=Path,
        nargs="?",
        metavar="PEOPLE_DIR",
        help="folder with one sub-folder per person, named after the person, holding their photos",
    )
    p.add_argument(
        "--gallery",
        type=Path,
        required=True,
        metavar="FILE",
        help="gallery file (SQLite); created if missing, updated otherwise",
    )
    add_weights_argument(p)
    p.add_argument(
        "--recognizer",
        default=None,
        metavar="NAME",
        help="converted recogniser in the weights directory (default: the gallery's own, else "
        "mobilefacenet)",
    )
    p.add_argument(
        "--detector",
        default="retinaface",
        metavar="NAME",
        help="converted detector (default: retinaface)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=0.5,
        help="minimum face detection score, 0-1 (default: 0.5)",
    )
    p.add_argument(
        "--multi-face",
        choices=("skip", "largest"),
        default="skip",
        help="photos with several faces: skip them (default) or enrol the largest face",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="store this matching threshold (cosine) in the gallery (default: the variant's documented "
        "default, see docs)",
    )
    p.add_argument(
        "--list", action="store_true", help="print the gallery's contents and exit (no PEOPLE_DIR)"
    )
    p.add_argument(
        "--remove",
        metavar="NAME",
        action="append",
        default=[],
        help="remove a person and their photos from the gallery (repeatable; no PEOPLE_DIR needed)",
    )
    p.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="OUT.json",
        help="also write what was enrolled and skipped as JSON",
    )
    p.add_argument(
        "--from-run",
        type=Path,
        default=None,
        metavar="OUTDIR",
        help="enrol a group of a finished `jaxface track` run instead of a photo folder: with --group "
        "unknown-<k> and --name NAME, the group's best faces are added to the gallery as NAME",
    )
    p.add_argument(
        "--group", default=None, metavar="LABEL", help="the group label, with --from-run"
    )
    p.add_argument(
        "--name", default=None, metavar="NAME", help="the person's name, with --from-run"
    )
    add_max_pixels_argument(p)
    p.set_defaults(run=run, compiles=_compiles)


def _compiles(args) -> bool:
    """Only enrolling photos runs the networks; --list, --remove and --from-run (stored embeddings) start no JAX."""
    return not (args.list or args.remove or args.from_run is not None)


def say(text, file=None) -> None:
    """Print one line for a person to read: names and paths in it have their control and format characters
    escaped (:func:`jaxface._text.displayable`), so a folder name cannot move the cursor or reverse the line."""
    print(displayable(text), file=file if file is not None else sys.stdout)


def run_from_run(args) -> int:
    """``enroll --from-run OUTDIR --group LABEL --name NAME --gallery FILE`` (no frame is decoded)."""
    from jaxface.batch import BatchError, enroll_from_run
    from jaxface.gallery import GalleryError, check_name
    from jaxface.trackstore import StoreError

    if args.people_dir is not None:
        say("error: give either PEOPLE_DIR or --from-run OUTDIR, not both", sys.stderr)
        return 2
    if not args.group or not args.name or not args.name.strip():
        say("error: --from-run needs --group LABEL and --name NAME", sys.stderr)
        return 2
    try:
        name = check_name(args.name)
    except GalleryError as exc:
        say(f"error: --name: {exc}", sys.stderr)
        return 2
    try:
        result = enroll_from_run(args.from_run, args.group, name, args.gallery)
    except (BatchError, StoreError, GalleryError, ValueError, OSError) as exc:
        say(f"error: {exc}", sys.stderr)
        return 2
    say(
        f"enrolled {result['added']} face(s) of {args.group} ({result['tracks']} track(s)) as "
        f"{name} in {args.gallery}; {result['already_enrolled']} already there. Name the run "
        f"again with `jaxface relabel {args.from_run} --gallery {args.gallery}`"
    )
    return 0


@dataclass
class EnrollReport:
    enrolled: dict[str, list[str]] = field(default_factory=dict)  # name -> photo paths
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (path, reason)
    already: list[tuple[str, str]] = field(
        default_factory=list
    )  # (path, person) enrolled by an earlier run
    new_people: list[str] = field(default_factory=list)
    unreadable: list[str] = field(
        default_factory=list
    )  # photo files that could not be read (also in skipped)

    def skip(self, path, reason: str) -> None:
        self.skipped.append((str(path), reason))

    @property
    def num_enrolled(self) -> int:
        return sum(len(v) for v in self.enrolled.values())

    def to_json(self) -> dict:
        return {
            "enrolled": self.enrolled,
            "new_people": self.new_people,
            "skipped": [{"path": p, "reason": r} for p, r in self.skipped],
            "already_enrolled": [{"path": p, "name": n} for p, n in self.already],
            "num_enrolled": self.num_enrolled,
            "num_skipped": len(self.skipped),
            "num_unreadable": len(self.unreadable),
        }


def person_folders(people_dir: Path, report: EnrollReport) -> list[tuple[str, Path, list[Path]]]:
    """(name, folder, photo files) per usable person folder; everything else is reported as skipped."""
    from jaxface.gallery import GalleryError, check_name

    people = []
    seen: dict[str, Path] = {}
    try:
        entries = sorted(people_dir.iterdir(), key=lambda p: p.name)
    except OSError as exc:
        report.skip(people_dir, f"cannot list the folder ({exc.strerror or exc})")
        report.unreadable.append(str(people_dir))
        return []
    for entry in entries:
        if entry.name.startswith("."):
            continue
        if not entry.is_dir():
            report.skip(
                entry,
                "not inside a person's sub-folder (PEOPLE_DIR must hold one folder per person)",
            )
            continue
        name = " ".join(entry.name.split())
        key = name.casefold()
        if not name:
            report.skip(entry, "folder name is empty after trimming spaces")
            continue
        # 'unknown', the group labels 'unknown-<k>', names with bytes that are not UTF-8
        try:
            check_name(name)
        except GalleryError as exc:
            report.skip(entry, f"{exc} (rename the folder)")
            continue
        if key in seen:
            report.skip(
                entry,
                f"duplicate name: '{name}' is the same person as folder {seen[key]} (names compare "
                "case-insensitively); merge or rename the folders",
            )
            continue
        seen[key] = entry
        try:
            files = sorted(
                p for p in entry.rglob("*") if p.is_file() and not p.name.startswith(".")
            )
        except OSError as exc:
            report.skip(entry, f"cannot list the folder ({exc.strerror or exc})")
            report.unreadable.append(str(entry))
            continue
        if not files:
            report.skip(entry, "empty folder: no photos")
            continue
        people.append((name, entry, files))
    return people


def _largest(boxes) -> int:
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return int(areas.argmax())


def enroll_folder(
    people_dir: Path,
    gallery,
    detector,
    recognizer,
    *,
    min_score: float = 0.5,
    multi_face: str = "skip",
    out=None,
    max_pixels: int | None = None,
) -> EnrollReport:
    """Enrol every usable photo of ``people_dir`` into ``gallery``; returns what was enrolled and skipped."""
    out = out if out is not None else sys.stdout
    import numpy as np

    from jaxface.gallery import GalleryError
    from jaxface.images import PHOTO_MAX_PIXELS, ImageError, load_photo

    limit = PHOTO_MAX_PIXELS if max_pixels is None else max_pixels
    report = EnrollReport()
    for name, folder, files in person_folders(people_dir, report):
        stored = gallery.person_name(name)
        images, sources, hashes, scales = [], [], [], []
        for path in files:
            if path.suffix.lower() not in IMAGE_SUFFIXES:
                report.skip(
                    path, f"not an image file (expected one of {', '.join(IMAGE_SUFFIXES)})"
                )
                continue
            try:
                photo = load_photo(path, max_pixels=limit)
                digest = file_sha256(path)
            except (ImageError, OSError) as exc:
                report.skip(path, f"unreadable: {exc}")
                report.unreadable.append(str(path))
                continue
            owners = gallery.find_photo(digest)
            if digest in hashes:
                report.skip(
                    path, f"same photo as {sources[hashes.index(digest)]} (identical content)"
                )
                continue
            if owners:
                who, src = owners[0]
                if who.casefold() == name.casefold():
                    report.already.append((str(path), who))
                else:
                    report.skip(path, f"the same photo is already enrolled as {who!r} (from {src})")
                continue
            images.append(photo.image)
            sources.append(path)
            hashes.append(digest)
            scales.append(photo.to_original)
        if not images:
            if not any(p == str(f) for f in files for p, _ in report.already):
                report.skip(folder, f"no usable photo for '{name}'")
            continue
        detections = detector.detect(images, [str(s) for s in sources], min_score=min_score)
        crops, chosen = [], []
        for image, path, digest, det, (sx, sy) in zip(images, sources, hashes, detections, scales):
            n = len(det)
            if n == 0:
                report.skip(path, f"no face found (detection score >= {min_score})")
                continue
            if n > 1 and multi_face == "skip":
                report.skip(
                    path,
                    f"{n} faces found; a photo must show one face (or use --multi-face largest)",
                )
                continue
            i = _largest(det.boxes) if n > 1 else 0
            crops.append(recognizer.align_image(image, det.landmarks[i : i + 1])[0])
            box = det.boxes[i] * np.asarray([sx, sy, sx, sy])  # in the file's own pixels
            chosen.append((path, digest, box, float(det.scores[i])))
        if not crops:
            continue
        embeddings = recognizer.embed_aligned(np.stack(crops))
        added = []
        for emb, (path, digest, box, score) in zip(embeddings, chosen):
            try:
                if gallery.add_photo(name, emb, str(path), digest, box, score):
                    added.append(str(path))
            except GalleryError as exc:  # e.g. a non-finite embedding: never stored
                report.skip(path, f"not enrolled: {exc}")
        if added:
            report.enrolled.setdefault(stored or name, []).extend(added)
            if stored is None:
                report.new_people.append(name)
    return report


def print_gallery(gallery, out=None) -> None:
    """The gallery's contents, names escaped (:func:`say`); a person under a reserved name (from an older jaxface)
    is marked, with how to remove them."""
    from jaxface.gallery import reserved_name

    out = out if out is not None else sys.stdout
    info = gallery.summary()
    say(f"gallery {info['path']}: {info['num_people']} people, {info['num_photos']} photos", out)
    say(
        f"  recognizer {info.get('recognizer')} ({info.get('variant')}, {info.get('embedding_size')}-d), "
        f"threshold {info['threshold_in_use']:.3f}, created {info.get('created_at')}",
        out,
    )
    for person in info["people"]:
        mark = (
            " (reserved name: runs refuse this gallery until it is removed with --remove)"
            if reserved_name(person["name"])
            else ""
        )
        say(f"  {person['name']}: {person['photos']} photo(s){mark}", out)


def run(args) -> int:
    from jaxface.gallery import Gallery, GalleryError
    from jaxface.recognizer import CLI_BUCKETS, DEFAULT_RECOGNIZER, Recognizer
    from jaxface.weights import WeightsError

    if args.from_run is not None:
        return run_from_run(args)
    if args.group is not None or args.name is not None:
        say("error: --group and --name go with --from-run OUTDIR", sys.stderr)
        return 2
    if args.list or args.remove:
        try:
            # a gallery holding reserved names (an older jaxface's) can still be listed and cleaned
            gallery = Gallery.open(args.gallery, read_only=not args.remove, allow_reserved=True)
        except GalleryError as exc:
            say(f"error: {exc}", sys.stderr)
            return 2
        with gallery:
            for name in args.remove:
                if gallery.person_name(name) is None:
                    say(f"warning: no person named {name!r} in {args.gallery}", sys.stderr)
                    continue
                say(f"removed {name}: {gallery.remove_person(name)} photo(s)")
            if args.list:
                print_gallery(gallery)
        if args.people_dir is None:
            return 0
    if args.people_dir is None:
        say("error: PEOPLE_DIR is required (or use --list / --remove)", sys.stderr)
        return 2
    if not args.people_dir.is_dir():
        say(
            f"error: {args.people_dir} is not a folder (expected one sub-folder of photos per person)",
            sys.stderr,
        )
        return 2
    try:
        check_min_score(args.min_score)
        check_threshold(args.threshold)
        limit = max_pixels(args)
        check_output_file(args.report, [], "--report")
    except ValueError as exc:
        say(f"error: {exc}", sys.stderr)
        return 2
    try:
        name = args.recognizer
        if name is None and args.gallery.exists():
            with Gallery.open(args.gallery) as existing:
                name = existing.identity["recognizer"]
        recognizer = Recognizer(weights_dir(args), name or DEFAULT_RECOGNIZER, buckets=CLI_BUCKETS)
        gallery = Gallery.open_or_create(args.gallery, recognizer.identity, args.threshold)
        if args.threshold is not None:
            gallery.set_threshold(args.threshold)
        from jaxface.detector import DetectorConfig, FaceDetector

        detector = FaceDetector(
            weights_dir(args), args.detector, DetectorConfig(min_score=args.min_score)
        )
    except (GalleryError, WeightsError, ValueError) as exc:
        say(f"error: {exc}", sys.stderr)
        return 2
    with gallery:
        report = enroll_folder(
            args.people_dir,
            gallery,
            detector,
            recognizer,
            min_score=args.min_score,
            multi_face=args.multi_face,
            max_pixels=limit,
        )
        for person, photos in report.enrolled.items():
            tag = " (new)" if person in report.new_people else " (added to existing person)"
            say(f"enrolled {person}: {len(photos)} photo(s){tag}")
        for path, reason in report.skipped:
            say(f"warning: skipped {path}: {reason}", sys.stderr)
        if report.already:
            say(f"{len(report.already)} photo(s) were already enrolled (unchanged)")
        info = gallery.summary()
        say(
            f"gallery {args.gallery}: {info['num_people']} people, {info['num_photos']} photos "
            f"({report.num_enrolled} enrolled now, {len(report.skipped)} skipped)"
        )
    failed = 0
    if args.report is not None:
        try:
            write_text_atomically(args.report, json.dumps(report.to_json(), indent=2))
        except OSError as exc:
            say(f"error: could not write {args.report}: {exc}", sys.stderr)
            failed += 1
    if report.num_enrolled == 0 and (report.skipped or not report.already):
        say("error: nothing was enrolled", sys.stderr)
        return 1
    if report.unreadable:
        say(
            f"error: {len(report.unreadable)} file(s) or folder(s) could not be read: "
            + ", ".join(report.unreadable),
            sys.stderr,
        )
        return 1
    return 1 if failed else 0
