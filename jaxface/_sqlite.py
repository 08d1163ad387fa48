"""SQLite file names as URIs: the one way jaxface opens an SQLite file.

A path pasted into ``file:{path}?mode=ro`` is parsed as a URI by SQLite: a ``#`` starts the fragment (``run#1/tracks.db``
opens ``run``, and the mode after it is lost, so an empty file ``run`` is created), ``?`` starts the query and
``%41`` is decoded (``r%41`` opens ``rA``). Even a plain ``sqlite3.connect(path)`` takes a path starting with
``file:`` as a URI (this SQLite is built with URI file names on). :func:`sqlite_uri` percent-encodes the absolute path
(every byte outside the unreserved set, so ``#``, ``?``, ``%``, spaces, controls and non-ASCII bytes all stay part of
the file name), so connect with ``sqlite3.connect(sqlite_uri(path, mode), uri=True)``.
"""

import os
import urllib.parse
from pathlib import Path

MODES = ("ro", "rw", "rwc")


def sqlite_uri(path: str | os.PathLike, mode: str, **params: str) -> str:
    """The ``file:`` URI that opens exactly ``path`` (relative to the current folder) with ``mode``: ``ro``
    (read-only, the file must exist), ``rw`` (read-write, must exist) or ``rwc`` (read-write, created when missing:
    what a plain ``sqlite3.connect`` does). Other SQLite URI parameters (``immutable='1'``...) may follow as
    keywords. ValueError for another mode or a path holding a NUL character (no file can have one)."""
    if mode not in MODES:
        raise ValueError(f"SQLite open mode must be one of {', '.join(MODES)}, got {mode!r}")
    # made absolute, not resolved (SQLite follows links as open() does); undecodable file-name bytes (surrogate
    # escapes) come back as they were
    raw = os.fsencode(Path(path).absolute())
    if b"\x00" in raw:
        raise ValueError(f"{os.fsdecode(raw)!r}: a file name cannot contain a NUL character")
    query = urllib.parse.urlencode({"mode": mode, **params}, quote_via=urllib.parse.quote)
    return f"file://{urllib.parse.quote_from_bytes(raw, safe='/')}?{query}"
