"""``python -m weights_convert KIND CHECKPOINT WEIGHTS_DIR [--name NAME]`` and ``python -m weights_convert all FOLDER WEIGHTS_DIR``."""

import argparse
import importlib
import sys
from pathlib import Path

from jaxface.weights import WeightsError, check_name, save_model
from weights_convert.common import (
    ConversionError,
    check_checkpoint_values,
    check_converted_values,
    sha256_of,
)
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
    """Convert one checkpoint into ``weights_dir/name`` (default: the converter's name for it).

    The name is checked before anything is read (a plain folder name, never a path); non-finite checkpoint values
    and implausible converted values are refused before anything is written; the model folder is replaced
    atomically (``jaxface.weights.save_model``).
    """
    module = converter(kind)
    if name is not None:
        check_name(name)
    obj = load_checkpoint(checkpoint) if obj is None else obj
    check_checkpoint_values(obj, str(checkpoint))
    params, config, meta = module.convert(obj, str(checkpoint))
    check_converted_values(params, str(checkpoint), kind)
    digest = sha256_of(checkpoint)
    # a known release's own preprocessing, where it differs from its layout's
    if hasattr(module, "for_release"):
        config, meta = module.for_release(digest, config, meta)
    meta = {"source_checkpoint": checkpoint.name, "source_sha256": digest, **meta}
    from jaxface import __version__

    meta["converted_by"] = f"jaxface {__version__}"
    return save_model(weights_dir, name or module.default_name(obj), kind, params, config, meta)


def name_from_file(path: Path) -> str:
    """A valid model name from a checkpoint's file name: its stem before the first '.', other characters as '_'."""
    stem = path.name.split(".")[0] or path.name.lstrip(".").split(".")[0]
    cleaned = "".join(c if c.isascii() and (c.isalnum() or c in "_-") else "_" for c in stem)
    cleaned = cleaned.lstrip("_-")[:56]
    return cleaned or "model"


def pick_name(wanted: str, path: Path, taken: dict[str, Path]) -> str:
    """The converter's name unless an earlier checkpoint of this run took it; then the file's name; then that with
    a counter. Two checkpoints of one run never write the same model folder."""
    if wanted not in taken:
        return wanted
    base = name_from_file(path)
    candidates = [base] + [f"{base}-{i}" for i in range(2, 1000)]
    return next(c for c in candidates if c not in taken)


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
    if weights_dir.exists() and not weights_dir.is_dir():
        print(
            f"error: weights directory {weights_dir} is a file, expected a folder", file=sys.stderr
        )
        return 2
    taken: dict[str, Path] = {}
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
            wanted = converter(kind).default_name(obj)
            name = pick_name(wanted, path, taken)
            taken[name] = path
            if name != wanted:
                print(
                    f"note: {path.name}: name {wanted!r} is taken by {taken[wanted].name} in this run; "
                    f"writing {name!r}",
                    file=out,
                )
            target = convert_file(kind, path, weights_dir, name, obj)
            print(f"converted {path.name} -> {target} ({kind})", file=out)
        except (CheckpointError, ConversionError, WeightsError, OSError) as exc:
            failures += 1
            print(f"error: {path}: {exc}", file=sys.stderr)
        except Exception as exc:  # one bad file never stops the others
            failures += 1
            print(f"error: {path}: cannot convert ({type(exc).__name__}: {exc})", file=sys.stderr)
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
        if args.name is not None:
            check_name(args.name)
    except WeightsError as exc:
        print(f"error: --name: {exc}", file=sys.stderr)
        return 2
    if args.weights_dir.exists() and not args.weights_dir.is_dir():
        print(
            f"error: weights directory {args.weights_dir} is a file, expected a folder",
            file=sys.stderr,
        )
        return 2
    if not args.checkpoint.is_file():
        print(f"error: {args.checkpoint}: no such checkpoint file", file=sys.stderr)
        return 2
    try:
        target = convert_file(args.kind, args.checkpoint, args.weights_dir, args.name)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (CheckpointError, ConversionError, WeightsError, OSError) as exc:
        print(f"error: {args.checkpoint}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # a damaged checkpoint must end in a message, not a traceback
        print(
            f"error: {args.checkpoint}: cannot convert ({type(exc).__name__}: {exc})",
            file=sys.stderr,
        )
        return 1
    print(f"converted {args.checkpoint} -> {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
