"""``jaxface relabel OUTDIR [--gallery FILE] [--threshold T]``: name a finished run again from its track store."""

import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "relabel",
        help="re-match a finished run's stored faces against a (changed) gallery and rewrite its outputs",
        description="Re-matches every stored recognition of OUTDIR/tracks.db against the gallery, decides each "
        "track's final name, regroups the unnamed tracks (unknown-1, unknown-2, ...) and rewrites the CSVs, "
        "summary.json, tracks.db and the report page together, without decoding a frame. The result is what `jaxface track` with "
        "that gallery writes (exactly, unless the run used --retry-unknown or --idnet, whose recognitions depend "
        "on the gallery).",
    )
    p.add_argument(
        "out_dir", type=Path, metavar="OUTDIR", help="the folder of a finished `jaxface track`"
    )
    p.add_argument(
        "--gallery",
        type=Path,
        default=None,
        help="gallery file (default: the run's own gallery, as recorded in tracks.db)",
    )
    p.add_argument(
        "--no-gallery",
        action="store_true",
        help="match against no gallery: every track with a face goes to a group",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="cosine similarity threshold for a name (default: the gallery's)",
    )
    p.add_argument(
        "--group-threshold",
        type=float,
        default=None,
        help="cosine similarity at which two tracks' mean faces join one group (default: the recogniser's "
        "gallery threshold, recorded in tracks.db)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(run=run, compiles=lambda args: False)  # no network runs: no JAX to start


def run(args) -> int:
    import sqlite3

    from jaxface.batch import BatchError, relabel
    from jaxface.gallery import GalleryError
    from jaxface.rundir import RunFolderError
    from jaxface.trackstore import StoreError

    if args.gallery is not None and args.no_gallery:
        print("error: --gallery and --no-gallery exclude each other", file=sys.stderr)
        return 2
    try:
        info = relabel(
            args.out_dir,
            args.gallery,
            threshold=args.threshold,
            no_gallery=args.no_gallery,
            group_threshold=args.group_threshold,
        )
    except (BatchError, StoreError, GalleryError, RunFolderError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (
        TypeError,
        ValueError,
        KeyError,
        IndexError,
        AttributeError,
        sqlite3.DatabaseError,
    ) as exc:
        # a run folder is untrusted input: values of a type or shape the job never writes (docs/guarantees.md)
        print(
            f"error: {args.out_dir}: its track store or summary holds values jaxface does not write "
            f"({type(exc).__name__}: {exc}); the outputs keep their earlier labels",
            file=sys.stderr,
        )
        return 2
    except OSError as exc:
        print(
            f"error: rewriting {args.out_dir} failed: {exc}; the outputs are consistent (the old or the new "
            "labels everywhere); run `jaxface relabel` again",
            file=sys.stderr,
        )
        return 1
    if not args.quiet:
        print(json.dumps({k: info[k] for k in ("tracks", "named_tracks", "groups", "elapsed_s")}))
    return 0
