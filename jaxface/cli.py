"""The ``jaxface`` command line: ``main(argv=None) -> int``; nothing is parsed or loaded at import time."""

import argparse
import importlib
import sys

# sub-command name -> module in jaxface.commands (imported only when the CLI runs)
COMMANDS = ("detect", "enroll", "identify", "embed", "track", "relabel", "train-idnet")
_NO_CACHE_HELP = (
    "do not use the persistent compilation cache (default: on, in $JAXFACE_CACHE or "
    "~/.cache/jaxface/jax; JAXFACE_CACHE=off also turns it off)"
)


def build_parser() -> argparse.ArgumentParser:
    from jaxface import __version__

    parser = argparse.ArgumentParser(
        prog="jaxface",
        description="Multi-camera face detection, recognition and tracking in JAX/Flax.",
    )
    parser.add_argument("--version", action="version", version=f"jaxface {__version__}")
    parser.add_argument("--no-cache", action="store_true", help=_NO_CACHE_HELP)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"jaxface.commands.{name.replace('-', '_')}")
        except ModuleNotFoundError as exc:
            if exc.name != f"jaxface.commands.{name.replace('-', '_')}":
                raise
            continue
        module.add_parser(sub)
        command = sub.choices.get(name)
        if command is not None and "--no-cache" not in command._option_string_actions:
            # also accepted after the command name; SUPPRESS keeps the global flag's value
            command.add_argument(
                "--no-cache", action="store_true", default=argparse.SUPPRESS, help=_NO_CACHE_HELP
            )
    return parser


def _start_cache(no_cache: bool) -> None:
    """The persistent compilation cache for this command (``jaxface.compile_cache``), unless turned off."""
    if no_cache:
        return
    from jaxface.compile_cache import enable_compilation_cache

    enable_compilation_cache()


def main(argv: list[str] | None = None) -> int:
    from jaxface.compile_cache import cli_warnings

    argv = sys.argv[1:] if argv is None else list(argv)
    no_cache = argv[:1] == ["--no-cache"]
    if argv[no_cache : no_cache + 1] == [
        "train-idnet"
    ]:  # its options are the training module's own
        from jaxface.idnet_train import main as train_main

        rest = argv[no_cache + 1 :]
        with cli_warnings():
            _start_cache(no_cache or "--no-cache" in rest)
            return int(train_main([a for a in rest if a != "--no-cache"]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli_warnings():
        try:
            # the persistent compilation cache (which starts JAX) only for a command that compiles
            if getattr(args, "compiles", lambda a: True)(args):
                _start_cache(args.no_cache)
            return int(args.run(args) or 0)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130


if __name__ == "__main__":
    sys.exit(main())
