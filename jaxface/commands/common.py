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


def weights_dir(args) -> Path:
    return args.weights if args.weights is not None else default_weights_dir()
