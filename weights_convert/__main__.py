"""``python -m weights_convert KIND CHECKPOINT WEIGHTS_DIR [--name NAME]`` and ``python -m weights_convert all FOLDER WEIGHTS_DIR``."""

import argparse
import importlib
import sys
from pathlib import Path

from jaxface.weights import WeightsError, save_model
from weights_convert.common import ConversionError, sha256_of
from weights_convert.torch_reader import CheckpointError, load_checkpoint

# kind -> module with KIND, matches(obj) -> bool, default_name(obj) -> str, convert(obj, source) -> (params, config, meta)
CONVERTERS = {
    "retinaface": "weights_convert.retinaface",
    "pfld": "weights_convert.pfld",
    "mobilefacenet": "weights_convert.mobilefacenet",
}
CHECKPOINT_SUFFIXES = (".pth", ".pt", ".ckpt", ".tar", ".bin", ".pkl")


def converter(kind: str):
    return importlib.import_module(CONVERTERS[kind])


def available_kinds() -> list[str]:
    kinds = []
    for kind in CONVERTERS:
        try:
            converter(kind)
            kinds.append(kind)
        except ImportError:
            pass
    return kinds


def convert_file(
    kind: str, checkpoint: Path, weights_dir: Path, name: str | None = None, obj=None
) -> Path:
    module = converter(kind)
    obj = load_checkpoint(checkpoint) if obj is None else obj
    params, config, meta = module.convert(obj, str(checkpoint))
    meta = {"source_checkpoint": checkpoint.name, "source_sha256": sha256_of(checkpoint), **meta}
    from jaxface import __version__

    meta["converted_by"] = f"jaxface {__version__}"
    return save_model(weights_dir, name or module.default_name(obj), kind, params, config, meta)


def convert_folder(folder: Path, weights_dir: Path, out=None) -> int:
    out = out if out is not None else sys.stdout
    files = sorted(
        p for p in folder.iterdir() if p.is_file() and p.name.endswith(CHECKPOINT_SUFFIXES)
    )
    if not files:
        print(
            f"error: no checkpoint files ({', '.join(CHECKPOINT_SUFFIXES)}) in {folder}",
            file=sys.stderr,
        )
        return 2
    taken: set[str] = set()
    failures = 0
    for path in files:
        try:
            obj = load_checkpoint(path)
            kinds = [k for k in available_kinds() if converter(k).matches(obj)]
            if not kinds:
                print(
                    f"skipped {path}: not a checkpoint of a known architecture ({', '.join(CONVERTERS)})",
                    file=out,
                )
                continue
            kind = kinds[0]
            name = converter(kind).default_name(obj)
            if name in taken:
                name = path.name.split(".")[0]
            target = convert_file(kind, path, weights_dir, name, obj)
            taken.add(name)
            print(f"converted {path.name} -> {target} ({kind})", file=out)
        except (CheckpointError, ConversionError, WeightsError, OSError) as exc:
            failures += 1
            print(f"error: {path}: {exc}", file=sys.stderr)
    return 1 if failures else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m weights_convert", description=__doc__)
    sub = parser.add_subparsers(dest="kind", required=True)
    for kind in CONVERTERS:
        p = sub.add_parser(kind, help=f"convert one {kind} checkpoint")
        p.add_argument(
            "checkpoint", type=Path, help="the PyTorch checkpoint file (zip or legacy format)"
        )
        p.add_argument(
            "weights_dir", type=Path, help="weights directory; the model goes to WEIGHTS_DIR/NAME/"
        )
        p.add_argument(
            "--name",
            default=None,
            help=f"sub-directory name (default: {kind}, or the variant's name)",
        )
    p = sub.add_parser("all", help="convert every recognised checkpoint found in a folder")
    p.add_argument("folder", type=Path, help="folder of checkpoints, e.g. ../shared/weights")
    p.add_argument(
        "weights_dir",
        type=Path,
        nargs="?",
        default=None,
        help="weights directory (default: $JAXFACE_WEIGHTS, else the per-user cache)",
    )
    args = parser.parse_args(argv)
    if args.kind == "all":
        if not args.folder.is_dir():
            print(f"error: {args.folder} is not a folder", file=sys.stderr)
            return 2
        from jaxface.weights import default_weights_dir

        return convert_folder(args.folder, args.weights_dir or default_weights_dir())
    try:
        target = convert_file(args.kind, args.checkpoint, args.weights_dir, args.name)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (CheckpointError, ConversionError, WeightsError, OSError) as exc:
        print(f"error: {args.checkpoint}: {exc}", file=sys.stderr)
        return 1
    print(f"converted {args.checkpoint} -> {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
