"""A gallery of enrolled people: one SQLite file (Python's stdlib ``sqlite3``; no server) and cosine matching.

File format (``format_version`` 1), three tables:

* ``meta(key TEXT PRIMARY KEY, value TEXT)``: ``format_version``, ``recognizer`` (weights sub-directory name),
  ``variant`` (e.g. ``foamliu-112x112-128d``), ``embedding_size``, ``weights_sha256`` (of the source checkpoint),
  ``created_at``, ``jaxface_version`` and optionally ``threshold`` (a per-gallery matching threshold);
* ``people(id INTEGER PRIMARY KEY, name TEXT UNIQUE COLLATE NOCASE, created_at TEXT)``: names compare
  case-insensitively, so 'Obama' and 'obama' are the same person;
* ``photos(id, person_id -> people.id, source TEXT, sha256 TEXT, embedding BLOB, box TEXT, det_score REAL,
  added_at TEXT, UNIQUE(person_id, sha256))``: one row per enrolled photo; ``embedding`` holds D little-endian
  float32 values (the L2-normalised embedding), ``box`` a JSON ``[x1, y1, x2, y2]`` in source pixels.

Inspect one without jaxface: ``sqlite3 gallery.db 'select name, count(*) from people join photos on
people.id = person_id group by name'``.

Person names: 'unknown' and the group labels of a run, 'unknown-<k>', are reserved (:func:`reserved_name`, checked
by :func:`check_name` in :meth:`Gallery.add_photo`); a gallery holding one (an older jaxface allowed it) is refused by
:meth:`Gallery.open` unless ``allow_reserved`` (listing, removing). Changes made inside :meth:`Gallery.transaction`
are committed all together or not at all.

Matching (:func:`match_embeddings`, pure and jittable): the similarity of a query to a person is the best cosine over
all of that person's enrolled photos; the best person is returned, and a query whose best similarity is below the
threshold is "unknown". A gallery refuses embeddings from another recogniser variant, embedding size or weights
(:meth:`Gallery.check_compatible`), with a message naming both.
"""

import contextlib
import datetime
import json
import os
import re
import sqlite3
import unicodedata
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxface import __version__
from jaxface._sqlite import sqlite_uri

FORMAT_VERSION = 1
UNKNOWN = "unknown"
# The label a run gives the k-th group of faces not in the gallery is GROUP_PREFIX + str(k) (jaxface.batch, which
# may import it from here). A person enrolled under such a name would merge with that group at the next relabel, so
# 'unknown' and every 'unknown-<digits>' are reserved (reserved_name).
GROUP_PREFIX = "unknown-"
_RESERVED = re.compile(f"{re.escape(UNKNOWN)}|{re.escape(GROUP_PREFIX)}[0-9]+")
# Default cosine thresholds per variant, chosen by experiments/eval_recognition.py on ../shared/data/identities plus
# YouTube Faces frames as extra strangers (docs/recognition.md, experiments/results/eval_recognition.json): the middle
# of the range with perfect open-set accuracy and no false accepts (foamliu 0.32-0.55, xiaoccer 0.37-0.55).
DEFAULT_THRESHOLDS = {
    "foamliu": 0.44,
    "xiaoccer": 0.46,
    # No trained 512-d weights could be brought here (the checkpoint is random): not calibrated, recalibrate with
    # experiments/eval_recognition.py before relying on it.
    "insightface": 0.35,
}
FALLBACK_THRESHOLD = 0.35


class GalleryError(ValueError):
    """A gallery file is unusable, or belongs to another recogniser."""


def reserved_name(name: str) -> bool:
    """True for a name no person may have: ``unknown`` (faces below the threshold) and ``unknown-<k>`` for any
    digits k (``unknown-0`` and ``unknown-007`` too: they read as group labels), compared as the gallery compares
    names, ignoring case and surrounding spaces, and also after Unicode compatibility folding (NFKC: full-width
    letters and digits), with format characters (zero-width spaces, direction marks) removed and any dash read as
    '-', so no spelling that displays as a group label gets through."""
    return _RESERVED.fullmatch(_name_key(name)) is not None


def _name_key(name: str) -> str:
    """What a name looks like, for comparing with the reserved labels: NFKC, case-folded, trimmed, without format
    characters, every dash (Unicode Pd, the minus sign) as '-'."""
    text = unicodedata.normalize("NFKC", str(name))
    text = "".join(
        "-" if ch == "\u2212" or unicodedata.category(ch) == "Pd" else ch
        for ch in text
        if unicodedata.category(ch) != "Cf"
    )
    return text.strip().casefold()


def check_name(name: str) -> str:
    """``name`` without surrounding spaces, as a person is stored; GalleryError when it is empty, reserved
    (:func:`reserved_name`) or not text (a lone surrogate: a folder name's byte that is not UTF-8, which SQLite
    cannot store), naming it and why."""
    text = str(name).strip()
    if not text:
        raise GalleryError("person name is empty")
    if any(0xD800 <= ord(ch) <= 0xDFFF for ch in text):
        raise GalleryError(f"person name {text!r} is not text: it holds bytes that are not UTF-8")
    if reserved_name(text):
        if _name_key(text) == UNKNOWN:
            why = "is reserved for faces below the threshold"
        else:
            why = (
                f"is reserved: a run labels the groups of faces not in the gallery {GROUP_PREFIX}1, "
                f"{GROUP_PREFIX}2, ..., and a person of that name would merge with a group"
            )
        raise GalleryError(f"person name {text!r} {why}; choose another name")
    return text


def default_threshold(variant: str) -> float:
    """The documented default threshold of a variant ('foamliu-112x112-128d' or 'foamliu')."""
    return DEFAULT_THRESHOLDS.get(variant.split("-")[0], FALLBACK_THRESHOLD)


def check_threshold(threshold, source: str = "threshold") -> float:
    """``threshold`` as a float; GalleryError unless it is a cosine similarity in [-1, 1] (NaN is refused: it
    would name nobody)."""
    try:
        value = float(threshold)
    except (TypeError, ValueError):
        raise GalleryError(
            f"{source}: expected a cosine similarity in [-1, 1], got {threshold!r}"
        ) from None
    if not -1.0 <= value <= 1.0:
        raise GalleryError(f"{source}: expected a cosine similarity in [-1, 1], got {value}")
    return value


def match_embeddings(queries, gallery, owners, threshold):
    """Best enrolled person for each query (pure, jittable; numpy or jax arrays).

    Args:
        queries: (M, D) embeddings (normalised here).
        gallery: (N, D) enrolled embeddings (normalised here), N >= 1.
        owners: (N,) int person index of each enrolled embedding.
        threshold: scalar cosine threshold.

    Returns:
        person (M,) int index of the best person (-1 when below threshold), similarity (M,) best cosine, known (M,)
        bool.
    """
    import jax.numpy as jnp

    q = queries / jnp.maximum(jnp.linalg.norm(queries, axis=-1, keepdims=True), 1e-12)
    g = gallery / jnp.maximum(jnp.linalg.norm(gallery, axis=-1, keepdims=True), 1e-12)
    sims = q @ g.T  # (M, N); max over photos == max over people of each person's best photo
    best = jnp.argmax(sims, axis=1)
    similarity = jnp.take_along_axis(sims, best[:, None], axis=1)[:, 0]
    known = similarity >= threshold
    person = jnp.where(known, jnp.asarray(owners)[best], -1)
    return person, similarity, known


@dataclass
class MatchResult:
    """Matches of M query embeddings: ``names[i]`` is a person's name or ``'unknown'``."""

    names: list[str]
    person_index: np.ndarray  # (M,) int, -1 for unknown
    similarity: np.ndarray  # (M,) best cosine similarity, also for unknowns
    known: np.ndarray  # (M,) bool
    best_names: list[
        str
    ]  # the closest person even when below the threshold ('' for an empty gallery)
    threshold: float


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS people (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE COLLATE NOCASE,
    created_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS photos (
    id INTEGER PRIMARY KEY,
    person_id INTEGER NOT NULL REFERENCES people(id) ON DELETE CASCADE,
    source TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    embedding BLOB NOT NULL,
    box TEXT,
    det_score REAL,
    added_at TEXT NOT NULL,
    UNIQUE (person_id, sha256)
);
"""
IDENTITY_KEYS = ("recognizer", "variant", "embedding_size", "weights_sha256")
_COLUMNS = {
    "meta": ("key", "value"),
    "people": ("id", "name"),
    "photos": ("id", "person_id", "source", "sha256", "embedding"),
}


class Gallery:
    """One gallery file. Open with :meth:`open` (existing), :meth:`create` (new) or :meth:`open_or_create`.

    >>> g = Gallery.open_or_create("people.db", recognizer.identity)      # doctest: +SKIP
    >>> g.add_photo("obama", embedding, "photos/obama.jpg")               # doctest: +SKIP
    >>> g.match(query_embeddings).names                                   # doctest: +SKIP
    ['obama', 'unknown']
    """

    def __init__(self, path: str | Path, connection: sqlite3.Connection):
        self.path = Path(path)
        self._db = connection
        self._db.execute("PRAGMA foreign_keys = ON")
        self._cache = None
        self._in_transaction = False

    # ---- opening ----------------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, identity: dict, threshold: float | None = None) -> "Gallery":
        """A new gallery for the recogniser described by ``identity`` (:attr:`Recognizer.identity`)."""
        path = Path(path)
        if path.exists():
            raise GalleryError(f"{path} already exists; open it with Gallery.open")
        missing = [k for k in IDENTITY_KEYS if k not in identity]
        if missing:
            raise GalleryError(
                f"recogniser identity lacks {missing}; expected keys {list(IDENTITY_KEYS)}"
            )
        if path.parent and not path.parent.exists():
            raise GalleryError(f"folder {path.parent} does not exist")
        if threshold is not None:
            check_threshold(threshold)

        db = sqlite3.connect(sqlite_uri(path, "rwc"), uri=True)
        with db:
            db.executescript(_SCHEMA)
            rows = {
                "format_version": str(FORMAT_VERSION),
                "recognizer": str(identity["recognizer"]),
                "variant": str(identity["variant"]),
                "embedding_size": str(int(identity["embedding_size"])),
                "weights_sha256": str(identity.get("weights_sha256", "")),
                "created_at": _now(),
                "jaxface_version": __version__,
            }
            if threshold is not None:
                rows["threshold"] = repr(check_threshold(threshold))
            db.executemany("INSERT INTO meta(key, value) VALUES (?, ?)", rows.items())
        return cls(path, db)

    @classmethod
    def open(
        cls,
        path: str | Path,
        identity: dict | None = None,
        *,
        read_only: bool = False,
        allow_reserved: bool = False,
    ) -> "Gallery":
        """An existing gallery; with ``identity`` it must have been made by the same recogniser (else GalleryError
        naming both). ``read_only`` opens it for matching only (a write-protected gallery can be used). A file
        that is not SQLite, damaged, of another schema, with unusable metadata or from a newer jaxface raises
        GalleryError naming the file and what was expected. So does a gallery holding a person under a reserved
        name (:func:`reserved_name`; an older jaxface let ``unknown-<k>`` through), whose faces would merge with a
        run's group of that label, unless ``allow_reserved`` (to list it, or remove those people)."""
        path = Path(path)
        if path.is_dir():
            raise GalleryError(f"gallery {path} is a folder, expected a gallery file")
        if not path.is_file():
            raise GalleryError(
                f"gallery {path} does not exist (create it with `jaxface enroll PEOPLE_DIR --gallery "
                f"{path}`)"
            )
        if not os.access(path, os.R_OK):
            raise GalleryError(f"gallery {path}: cannot read the file (permission denied)")
        if not read_only and not os.access(path, os.W_OK):
            raise GalleryError(
                f"gallery {path}: the file is read-only, and changing the gallery needs write access"
            )
        db = None
        try:
            db = sqlite3.connect(sqlite_uri(path, "ro" if read_only else "rw"), uri=True)
            check = [r[0] for r in db.execute("PRAGMA quick_check")]
            tables = {
                r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
            }
        except sqlite3.DatabaseError as exc:
            if db is not None:
                db.close()
            raise GalleryError(
                f"{path} is not a jaxface gallery (not an SQLite database, or a damaged one: {exc})"
            ) from exc
        if check != ["ok"]:
            db.close()
            raise GalleryError(
                f"{path}: the gallery file is damaged (SQLite integrity check: {'; '.join(check[:3])}); "
                "restore it from a copy or enrol again into a new file"
            )
        if not {"meta", "people", "photos"} <= tables:
            db.close()
            raise GalleryError(
                f"{path} is not a jaxface gallery: expected tables meta, people, photos; found "
                f"{sorted(tables) or 'none'}"
            )
        gallery = cls(path, db)
        try:
            gallery._check_schema()
            if identity is not None:
                gallery.check_compatible(identity)
            if not allow_reserved:
                gallery._check_names()
        except (GalleryError, sqlite3.DatabaseError) as exc:
            db.close()
            if isinstance(exc, GalleryError):
                raise
            raise GalleryError(f"{path}: unreadable gallery ({exc})") from exc
        return gallery

    def _check_schema(self) -> None:
        """GalleryError unless the tables have the columns this jaxface uses and the metadata is usable."""
        problems = []
        for table, wanted in _COLUMNS.items():
            have = {r[1] for r in self._db.execute(f"PRAGMA table_info({table})")}
            missing = [c for c in wanted if c not in have]
            if missing:
                problems.append(f"table {table} lacks column(s) {', '.join(missing)}")
        if problems:
            raise GalleryError(
                f"{self.path} is not a jaxface gallery of format version {FORMAT_VERSION}: "
                + "; ".join(problems)
            )
        meta = self.meta
        version = meta.get("format_version")
        if version is None:
            raise GalleryError(f"{self.path}: gallery metadata lacks format_version")
        if not version.isdigit():
            raise GalleryError(
                f"{self.path}: gallery format version {version!r}, expected the integer {FORMAT_VERSION}"
            )
        if int(version) > FORMAT_VERSION:
            raise GalleryError(
                f"{self.path}: gallery format version {version} was written by a newer jaxface "
                f"({meta.get('jaxface_version', '?')}); this jaxface ({__version__}) reads format version "
                f"{FORMAT_VERSION}: upgrade jaxface to use it"
            )
        if int(version) != FORMAT_VERSION:
            raise GalleryError(
                f"{self.path}: gallery format version {version}, this jaxface reads {FORMAT_VERSION}"
            )
        missing = [k for k in ("recognizer", "variant", "embedding_size") if not meta.get(k)]
        if missing:
            raise GalleryError(f"{self.path}: gallery metadata lacks {', '.join(missing)}")
        size = meta["embedding_size"]
        if not size.isdigit() or int(size) < 1:
            raise GalleryError(
                f"{self.path}: gallery embedding_size must be a positive integer, got {size!r}"
            )
        if "threshold" in meta:
            check_threshold(meta["threshold"], f"{self.path}: stored threshold")

    def _check_names(self) -> None:
        """GalleryError naming every stored person whose name is reserved, and how to fix the gallery."""
        bad = [
            name for (name,) in self._db.execute("SELECT name FROM people") if reserved_name(name)
        ]
        if bad:
            listed = ", ".join(repr(n) for n in sorted(bad)[:10]) + (
                ", ..." if len(bad) > 10 else ""
            )
            raise GalleryError(
                f"{self.path} holds {len(bad)} person(s) under a reserved name ({listed}; an older jaxface "
                f"accepted them): 'unknown' and '{GROUP_PREFIX}<k>' are the labels a run gives faces below the "
                "threshold and groups of people not in the gallery, so these people would merge with them. "
                f"Remove them (`jaxface enroll --gallery {self.path} --remove NAME`) and enrol their photos again "
                "under another name"
            )

    @classmethod
    def open_or_create(
        cls, path: str | Path, identity: dict, threshold: float | None = None
    ) -> "Gallery":
        return (
            cls.open(path, identity)
            if Path(path).exists()
            else cls.create(path, identity, threshold)
        )

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "Gallery":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- metadata ---------------------------------------------------------------------------------------------
    @property
    def meta(self) -> dict[str, str]:
        return dict(self._db.execute("SELECT key, value FROM meta"))

    @property
    def identity(self) -> dict:
        meta = self.meta
        return {
            "recognizer": meta.get("recognizer", "?"),
            "variant": meta.get("variant", "?"),
            "embedding_size": int(meta.get("embedding_size", "0")),
            "weights_sha256": meta.get("weights_sha256", ""),
        }

    @property
    def embedding_size(self) -> int:
        return self.identity["embedding_size"]

    @property
    def threshold(self) -> float:
        """The gallery's own threshold if one was stored, else the variant's documented default."""
        meta = self.meta
        if "threshold" in meta:
            return check_threshold(meta["threshold"], f"{self.path}: stored threshold")
        return default_threshold(meta.get("variant", ""))

    def set_threshold(self, threshold: float | None) -> None:
        with self._writing():
            if threshold is None:
                self._db.execute("DELETE FROM meta WHERE key = 'threshold'")
            else:
                self._db.execute(
                    "INSERT OR REPLACE INTO meta(key, value) VALUES ('threshold', ?)",
                    (repr(check_threshold(threshold)),),
                )

    def check_compatible(self, identity: dict) -> None:
        """Raise GalleryError unless ``identity`` has this gallery's variant, embedding size and weights."""
        mine = self.identity

        def describe(d):
            sha = str(d.get("weights_sha256", ""))[:12] or "?"
            return (
                f"recogniser {d.get('recognizer')!r}, variant {d.get('variant')}, "
                f"{d.get('embedding_size')}-d embeddings, weights sha256 {sha}"
            )

        problems = []
        if str(identity.get("variant")) != mine["variant"]:
            problems.append("model variant")
        if int(identity.get("embedding_size", -1)) != mine["embedding_size"]:
            problems.append("embedding size")
        theirs_sha = str(identity.get("weights_sha256", ""))
        if theirs_sha and mine["weights_sha256"] and theirs_sha != mine["weights_sha256"]:
            problems.append("weights")
        if problems:
            raise GalleryError(
                f"gallery {self.path} was made with {describe(mine)}; the current recogniser is {describe(identity)}"
                f" ({' and '.join(problems)} differ). Embeddings of different models cannot be compared: use "
                f"--recognizer {mine['recognizer']} with this gallery, or enrol into a new gallery file."
            )

    # ---- contents ---------------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def transaction(self):
        """Every change made inside the block (:meth:`add_photo`, :meth:`remove_person`) is committed together at
        its end, or, when an exception leaves the block, none is: the gallery file is as it was before."""
        if self._in_transaction:
            raise GalleryError("a gallery transaction is already open")
        if self._db.in_transaction:  # not ours (each change commits): keep it out of this one
            self._db.commit()
        self._in_transaction = True
        try:
            yield self
        except BaseException:
            self._db.rollback()
            raise
        else:
            self._db.commit()
        finally:
            self._in_transaction = False
            self._cache = None

    @contextlib.contextmanager
    def _writing(self):
        """One change: its own transaction, or a part of the open :meth:`transaction`."""
        if self._in_transaction:
            yield
        else:
            with self._db:
                yield

    def _person_id(self, name: str, create: bool) -> int | None:
        row = self._db.execute("SELECT id FROM people WHERE name = ?", (name,)).fetchone()
        if row is not None:
            return int(row[0])
        if not create:
            return None
        cur = self._db.execute("INSERT INTO people(name, created_at) VALUES (?, ?)", (name, _now()))
        return int(cur.lastrowid)

    def person_name(self, name: str) -> str | None:
        """The stored spelling of ``name`` (names compare case-insensitively), or None."""
        row = self._db.execute("SELECT name FROM people WHERE name = ?", (name,)).fetchone()
        return None if row is None else row[0]

    def find_photo(self, sha256: str) -> list[tuple[str, str]]:
        """(person name, source) of every enrolled photo with this content hash."""
        return list(
            self._db.execute(
                "SELECT people.name, photos.source FROM photos JOIN people ON people.id = photos.person_id "
                "WHERE photos.sha256 = ?",
                (sha256,),
            )
        )

    def add_photo(
        self,
        name: str,
        embedding,
        source: str,
        sha256: str = "",
        box=None,
        det_score: float | None = None,
    ) -> bool:
        """Enrol one embedding (D,) of ``name``; False (nothing written) when that photo (same sha256) is already
        enrolled for this person."""
        name = check_name(name)
        emb = np.asarray(embedding, np.float32).reshape(-1)
        if emb.shape[0] != self.embedding_size:
            raise GalleryError(
                f"embedding has {emb.shape[0]} values, this gallery holds {self.embedding_size}-d "
                f"embeddings ({self.identity['variant']})"
            )
        if not np.all(np.isfinite(emb)):
            raise GalleryError(f"embedding of {source} is not finite")
        emb = emb / max(float(np.linalg.norm(emb)), 1e-12)
        with self._writing():
            pid = self._person_id(name, create=True)
            try:
                self._db.execute(
                    "INSERT INTO photos(person_id, source, sha256, embedding, box, det_score, added_at) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (
                        pid,
                        str(source),
                        sha256 or f"source:{source}",
                        emb.astype("<f4").tobytes(),
                        None if box is None else json.dumps([round(float(v), 2) for v in box]),
                        None if det_score is None else float(det_score),
                        _now(),
                    ),
                )
            except sqlite3.IntegrityError:
                return False
        self._cache = None
        return True

    def remove_person(self, name: str) -> int:
        """Delete a person and all their photos; the number of photos removed (0 if unknown name)."""
        with self._writing():
            pid = self._person_id(name, create=False)
            if pid is None:
                return 0
            n = self._db.execute(
                "SELECT COUNT(*) FROM photos WHERE person_id = ?", (pid,)
            ).fetchone()[0]
            self._db.execute("DELETE FROM photos WHERE person_id = ?", (pid,))
            self._db.execute("DELETE FROM people WHERE id = ?", (pid,))
        self._cache = None
        return int(n)

    def people(self) -> list[tuple[str, int]]:
        """(name, number of photos) for every person, by name."""
        return [
            (r[0], int(r[1]))
            for r in self._db.execute(
                "SELECT people.name, COUNT(photos.id) FROM people LEFT JOIN photos ON photos.person_id = people.id "
                "GROUP BY people.id ORDER BY people.name COLLATE NOCASE"
            )
        ]

    def photos(self, name: str | None = None) -> list[dict]:
        """Every enrolled photo (optionally of one person): name, source, sha256, box, det_score, added_at."""
        query = (
            "SELECT people.name, source, sha256, box, det_score, added_at FROM photos JOIN people ON "
            "people.id = photos.person_id"
        )
        args: tuple = ()
        if name is not None:
            query += " WHERE people.name = ?"
            args = (name,)
        rows = self._db.execute(query + " ORDER BY people.name COLLATE NOCASE, photos.id", args)
        return [
            {
                "name": r[0],
                "source": r[1],
                "sha256": r[2],
                "box": json.loads(r[3]) if r[3] else None,
                "det_score": r[4],
                "added_at": r[5],
            }
            for r in rows
        ]

    def embeddings(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """All enrolled embeddings (N, D) float32, their owner index (N,) into ``names``, and the names.
        GalleryError listing every stored row of the wrong size, with non-finite values or without a person."""
        if self._cache is None:
            people = list(self._db.execute("SELECT id, name FROM people ORDER BY id"))
            index = {pid: i for i, (pid, _) in enumerate(people)}
            rows = list(
                self._db.execute(
                    "SELECT photos.id, person_id, source, embedding, people.name FROM photos LEFT JOIN "
                    "people ON people.id = photos.person_id ORDER BY photos.id"
                )
            )
            d = self.embedding_size
            emb = np.zeros((len(rows), d), np.float32)
            owners = np.zeros((len(rows),), np.int32)
            bad = []
            for i, (photo_id, pid, source, blob, name) in enumerate(rows):
                where = f"photo {photo_id} ({source!r} of {name!r})"
                if pid not in index:
                    bad.append(
                        f"photo {photo_id} ({source!r}) belongs to no person (person_id {pid})"
                    )
                    continue
                if not isinstance(blob, bytes) or len(blob) != 4 * d:
                    size = f"{len(blob)} bytes" if isinstance(blob, bytes) else type(blob).__name__
                    bad.append(f"{where} has {size}, expected {d} float32 values ({4 * d} bytes)")
                    continue
                vec = np.frombuffer(blob, "<f4")
                if not np.all(np.isfinite(vec)):
                    bad.append(f"{where} holds non-finite values (NaN or infinity)")
                    continue
                emb[i] = vec
                owners[i] = index[pid]
            if bad:
                names = sorted({r[4] for r in rows if r[4] is not None})
                hint = (
                    f" (remove with `jaxface enroll --gallery {self.path} --remove NAME`)"
                    if names
                    else ""
                )
                raise GalleryError(
                    f"{self.path}: {len(bad)} unusable stored embedding(s){hint}: "
                    + "; ".join(bad[:5])
                    + ("; ..." if len(bad) > 5 else "")
                )
            self._cache = (emb, owners, [name for _, name in people])
        return self._cache

    def match(self, embeddings, threshold: float | None = None) -> MatchResult:
        """Match (M, D) embeddings: best person by best cosine over their photos, 'unknown' below ``threshold``
        (default: :attr:`threshold`)."""
        threshold = self.threshold if threshold is None else check_threshold(threshold)
        queries = (
            np.asarray(embeddings, np.float32).reshape(-1, self.embedding_size)
            if np.size(embeddings)
            else np.zeros((0, self.embedding_size), np.float32)
        )
        m = queries.shape[0]
        finite = np.isfinite(queries).all(axis=1)
        if not finite.all():
            raise ValueError(
                f"query embedding(s) {np.flatnonzero(~finite).tolist()} of {m} hold non-finite values "
                "(NaN or infinity); they cannot be matched"
            )
        emb, owners, names = self.embeddings()
        if m == 0 or emb.shape[0] == 0:
            return MatchResult(
                [UNKNOWN] * m,
                np.full((m,), -1, np.int32),
                np.full((m,), -1.0, np.float32),
                np.zeros((m,), bool),
                [""] * m,
                threshold,
            )
        # Host-side numpy (the same maths as the jittable match_embeddings): galleries are small.
        q = queries / np.maximum(np.linalg.norm(queries, axis=1, keepdims=True), 1e-12)
        sims = q @ emb.T
        best = np.argmax(sims, axis=1)
        similarity = sims[np.arange(m), best]
        known = similarity >= threshold
        owner = owners[best]
        person = np.where(known, owner, -1).astype(np.int32)
        return MatchResult(
            names=[names[p] if p >= 0 else UNKNOWN for p in person],
            person_index=person,
            similarity=similarity.astype(np.float32),
            known=known,
            best_names=[names[o] for o in owner],
            threshold=threshold,
        )

    def summary(self) -> dict:
        """Everything needed to inspect the gallery: metadata, people with photo counts, totals."""
        people = self.people()
        return {
            "path": str(self.path),
            **self.meta,
            "threshold_in_use": self.threshold,
            "people": [{"name": n, "photos": c} for n, c in people],
            "num_people": len(people),
            "num_photos": sum(c for _, c in people),
        }
