"""Arguments every sub-command shares."""

import argparse
from pathlib import Path

from jaxface.weights import default_weights_dir


def add_weights_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--weights",
        type=Path,
        default=None,
        help="weights directory made by `python -m weights_convert` (default: $JAXFACE_WEIGHTS, else "
        f"{default_weights_dir()})",
    )


def expand_inputs(inputs: list[Path]) -> tuple[list[Path], list[tuple[str, str]]]:
    """Files as given, folders expanded to their images in name order; an empty folder is an error
    ((path, message) pairs). Missing or unreadable files are reported when they are read."""
    from jaxface.video import IMAGE_SUFFIXES

    files, errors = [], []
    for path in inputs:
        if path.is_dir():
            try:
                found = sorted(
                    p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                )
            except OSError as exc:
                errors.append(
                    (str(path), f"{path}: cannot list the folder ({exc.strerror or exc})")
                )
                continue
            if not found:
                errors.append(
                    (str(path), f"{path}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
                )
            files.extend(found)
        else:
            files.append(path)
    return files, errors


def weights_dir(args) -> Path:
    return args.weights if args.weights is not None else default_weights_dir()


def add_max_pixels_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--max-pixels",
        type=int,
        default=None,
        metavar="N",
        help="photos of more pixels are detected downscaled to N pixels, with boxes still given in the "
        "photo's own pixels (default: 4194304 = 2048x2048, jaxface.images.PHOTO_MAX_PIXELS)",
    )


def max_pixels(args) -> int:
    """``--max-pixels`` or the default; ValueError for a value below 32 x 32."""
    from jaxface.images import PHOTO_MAX_PIXELS

    value = PHOTO_MAX_PIXELS if getattr(args, "max_pixels", None) is None else args.max_pixels
    if value < 32 * 32:
        raise ValueError(f"--max-pixels must be at least 1024 (32x32), got {value}")
    return int(value)


def check_min_score(value: float) -> None:
    """ValueError unless ``value`` is a detection score in [0, 1] (NaN is refused)."""
    if not 0.0 <= value <= 1.0:  # False for NaN
        raise ValueError(f"--min-score must be a number in [0, 1], got {value}")


def check_threshold(value: float | None) -> None:
    """ValueError unless ``value`` is None or a cosine similarity in [-1, 1] (NaN is refused)."""
    if value is not None and not -1.0 <= value <= 1.0:
        raise ValueError(
            f"--threshold must be a cosine similarity in [-1, 1], got {value} (a threshold above 1 names "
            "nobody, below -1 names everybody, NaN names nobody)"
        )


def check_output_file(path: Path | None, inputs: list[Path], what: str) -> None:
    """ValueError unless ``path`` (if given) can be written: its folder exists, it is not a folder, and it is not
    one of the inputs (which writing would destroy)."""
    if path is None:
        return
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder, expected a file name")
    if not path.parent.is_dir():
        raise ValueError(f"{what} {path}: folder {path.parent} does not exist")
    for source in inputs:
        if path.exists() and source.exists() and path.samefile(source):
            raise ValueError(f"{what} {path} is also an input; writing it would destroy that input")


def unique_output_names(sources: list[str], suffix: str, taken=()) -> list[str]:
    """One file name per source (its stem plus ``suffix``), unique by construction, also on file systems that
    ignore case, and none of the names in ``taken``: a later source whose name is taken gets ``-2``, ``-3``, ...
    ('a/x.jpg', 'b/x.jpg', 'x.png' -> 'x.jpg', 'x-2.jpg', 'x-3.jpg')."""
    taken, names = {t.casefold() for t in taken}, []
    for source in sources:
        stem = Path(source).stem or "image"
        name, k = stem + suffix, 1
        while name.casefold() in taken:
            k += 1
            name = f"{stem}-{k}{suffix}"
        taken.add(name.casefold())
        names.append(name)
    return names


def add_backend_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend",
        choices=("jax", "onnxruntime"),
        default="jax",
        help="what runs the two networks: jax (XLA, default) or onnxruntime (RetinaFace and the recogniser "
        "exported from the converted weights; decoding, NMS, tracking and alignment stay JAX; needs "
        "pip install 'jaxface[onnx]')",
    )


def check_backend(name: str) -> None:
    """ValueError when ``--backend onnxruntime`` is asked for and onnxruntime or onnx cannot be imported."""
    if name == "onnxruntime":
        from jaxface.ort_backend import available

        if not available():
            raise ValueError(
                "--backend onnxruntime needs onnxruntime and onnx: pip install 'jaxface[onnx]'"
            )
