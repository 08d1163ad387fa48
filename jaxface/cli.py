"""The ``jaxface`` command line: ``main(argv=None) -> int``; nothing is parsed or loaded at import time."""

import argparse
import importlib
import sys

# sub-command name -> module in jaxface.commands (imported only when the CLI runs)
COMMANDS = ("detect", "enroll", "identify", "embed", "track", "train-idnet")


def build_parser() -> argparse.ArgumentParser:
    from jaxface import __version__

    parser = argparse.ArgumentParser(
        prog="jaxface",
        description="Multi-camera face detection, recognition and tracking in JAX/Flax.",
    )
    parser.add_argument("--version", action="version", version=f"jaxface {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"jaxface.commands.{name.replace('-', '_')}")
        except ModuleNotFoundError as exc:
            if exc.name != f"jaxface.commands.{name.replace('-', '_')}":
                raise
            continue
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train-idnet"]:  # its options are the training module's own
        from jaxface.idnet_train import main as train_main

        return int(train_main(argv[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
