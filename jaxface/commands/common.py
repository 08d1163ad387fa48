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
            found = sorted(
                p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
            )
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
