"""``jaxface train-idnet ...``: train the identity network (the arguments of ``python -m jaxface.idnet_train``)."""

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train-idnet",
        help="train the identity network (triplet loss, Adam, orbax checkpoints)",
        add_help=False,
    )
    p.add_argument(
        "args",
        nargs=argparse.REMAINDER,
        help="options of python -m jaxface.idnet_train (see --help)",
    )
    p.set_defaults(run=run)


def run(args) -> int:
    from jaxface.idnet_train import main

    return int(main(args.args) or 0)
