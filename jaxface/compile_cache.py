"""A persistent XLA compilation cache: compiled programs are kept on disk and reused by later runs.

Every ``jaxface`` command and ``python -m tracking`` turn it on (``--no-cache`` turns it off); library users
call :func:`enable_compilation_cache` themselves, because the cache is global JAX configuration and a
library should not change that on import. ``FacePipeline`` and ``FaceDetector`` never enable it.

Where it lives:

* ``$JAXFACE_CACHE`` when set to a path; ``JAXFACE_CACHE=off`` (or ``0``, ``no``, ``false``, ``none``)
  turns it off;
* else ``$XDG_CACHE_HOME/jaxface/jax``, i.e. ``~/.cache/jaxface/jax``.

If ``JAXFACE_CACHE`` is unset and JAX's own cache folder was already configured
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``), that configuration is left as it is.

Every compiled program is cached, however fast it compiled (``jax_persistent_cache_min_compile_time_secs``
and ``jax_persistent_cache_min_entry_size_bytes`` are set to 0): on the 2-core development machine even
the small programs take 0.02-0.1 s each to compile and about a millisecond to load.

Robustness: a folder that cannot be created or written (a file in its place, no permission) gives one
warning and the program runs without the cache. Entries are written to a temporary file and renamed
into place, so processes sharing the folder never see half-written entries; every entry carries a
checksum, and a damaged entry (garbage, truncated, unreadable) gives a warning, is recompiled and
replaced. Warnings are :class:`CompilationCacheWarning` (a ``UserWarning``), each kind shown once.
The folder grows with the number of distinct programs (a few MB each) and can be deleted at any time.
"""

import contextlib
import hashlib
import os
import sys
import tempfile
import threading
import warnings
from pathlib import Path

from jaxface._fs import write_bytes_atomically

ENV_VAR = "JAXFACE_CACHE"
OFF_VALUES = frozenset({"off", "0", "no", "false", "none", "disable", "disabled"})

# Entry layout: MAGIC, 16-byte BLAKE2b digest of the payload, payload (the bytes JAX hands over).
_MAGIC = b"JAXFACE-XLA-1\n"
_DIGEST_SIZE = 16
_SUFFIX = ".xla"

_lock = threading.Lock()
_active: "Path | None" = None
_warned: set[str] = set()
_stats = {"hits": 0, "misses": 0, "writes": 0, "damaged": 0, "write_errors": 0}


class CompilationCacheWarning(UserWarning):
    """The compilation cache could not be used as asked; the program goes on without it."""


def _warn_once(kind: str, message: str) -> None:
    with _lock:
        if kind in _warned:
            return
        _warned.add(kind)
    warnings.warn(f"jaxface: {message}", CompilationCacheWarning, stacklevel=3)


def _count(name: str) -> None:
    with _lock:
        _stats[name] += 1


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/jaxface/jax``, else ``~/.cache/jaxface/jax`` (``$JAXFACE_CACHE`` not consulted)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxface" / "jax"


def configured_cache_dir() -> "Path | None":
    """The folder the environment asks for: ``$JAXFACE_CACHE``, else the default; None when turned off."""
    value = os.environ.get(ENV_VAR)
    if value is None or not value.strip():
        return default_cache_dir()
    if value.strip().lower() in OFF_VALUES:
        return None
    return Path(value).expanduser()


def _usable_folder(path: Path) -> "str | None":
    """Create ``path`` if needed and check that a file can be written in it; the problem, or None."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        return "a file is in the way (expected a folder)"
    except OSError as error:
        return f"cannot create the folder ({error.strerror or error})"
    if not path.is_dir():
        return "a file is in the way (expected a folder)"
    try:
        handle, probe = tempfile.mkstemp(dir=path, prefix=".probe-")
        os.close(handle)
        os.unlink(probe)
    except OSError as error:
        return f"cannot write into the folder ({error.strerror or error})"
    return None


def _entry_name(key: str) -> str:
    # JAX keys are '<module name>-<sha256 hex>'; keep them file-name safe and bounded.
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
    if len(safe) > 200:
        safe = safe[:120] + "-" + hashlib.sha256(key.encode()).hexdigest()
    return safe + _SUFFIX


def _digest(payload: bytes) -> bytes:
    return hashlib.blake2b(payload, digest_size=_DIGEST_SIZE).digest()


def seal(payload: bytes, magic: bytes = _MAGIC) -> bytes:
    """A checksummed entry: ``magic``, the 16-byte BLAKE2b digest of the payload, the payload (the layout of this
    cache's entries and of jaxface.exported's files)."""
    return magic + _digest(payload) + payload


def unseal(data: bytes, magic: bytes = _MAGIC) -> "tuple[bytes | None, str | None]":
    """(payload, None) of an intact :func:`seal` entry, else (None, what is wrong with it)."""
    head = len(magic) + _DIGEST_SIZE
    if not data.startswith(magic):
        return None, f"no {magic[:-1].decode()} header in its {len(data)} bytes"
    if len(data) <= head or data[len(magic) : head] != _digest(data[head:]):
        return None, f"checksum mismatch over its {len(data)} bytes (truncated or altered)"
    return data[head:], None


def _make_cache_class():
    from jax._src.compilation_cache_interface import CacheInterface

    class AtomicFileCache(CacheInterface):
        """Entries as checksummed files, written to a temporary name and renamed into place."""

        def __init__(self, path: Path):
            self._path = path

        def get(self, key: str) -> "bytes | None":
            file = self._path / _entry_name(key)
            try:
                data = file.read_bytes()
            except FileNotFoundError:
                _count("misses")
                return None
            except OSError as error:
                _count("damaged")
                _warn_once(
                    "read",
                    f"cannot read compilation cache entry {file} ({error.strerror or error}); "
                    "compiling instead",
                )
                return None
            payload, problem = unseal(data)
            if problem is not None:
                _count("damaged")
                _warn_once(
                    "damaged",
                    f"compilation cache entry {file} is damaged ({problem}); "
                    "recompiling and replacing it",
                )
                return None
            _count("hits")
            return payload

        def put(self, key: str, value: bytes) -> None:
            file = self._path / _entry_name(key)
            try:
                # an ordinary cache file (0666 less the umask), renamed into place; not worth a sync
                write_bytes_atomically(file, seal(value), durable=False)
                _count("writes")
            except OSError as error:
                _count("write_errors")
                _warn_once(
                    "write",
                    f"cannot write compilation cache entry {file} ({error.strerror or error}); "
                    "going on without saving it",
                )

    return AtomicFileCache


def enable_compilation_cache(path: "str | os.PathLike | None" = None) -> "Path | None":
    """Turn on the persistent compilation cache for this process; returns the folder in use.

    Args:
        path: the cache folder; None (the default) takes ``$JAXFACE_CACHE`` or the per-user default
            (see the module docstring), and respects ``JAXFACE_CACHE=off``.

    Returns:
        The folder, or None when the cache stays off: turned off by ``JAXFACE_CACHE``, left to JAX's
        own configuration, or unusable (then a :class:`CompilationCacheWarning` says why).

    Call it before the first compilation you want cached; calling it again is harmless. It changes
    global JAX configuration (the cache folder and the minimum compile time and entry size to cache).
    """
    global _active
    import jax

    explicit = path is not None or os.environ.get(ENV_VAR, "").strip() != ""
    folder = Path(path).expanduser() if path is not None else configured_cache_dir()
    if folder is None:
        return None
    if not jax.config.jax_enable_compilation_cache:
        return None  # turned off in JAX itself (JAX_ENABLE_COMPILATION_CACHE=false)
    current = jax.config.jax_compilation_cache_dir
    if not explicit and current and _active is None:
        return None  # JAX's own cache is configured; leave it alone
    folder = folder.absolute()
    if _active == folder:
        return folder
    problem = _usable_folder(folder)
    if problem is not None:
        _warn_once(
            f"folder:{folder}",
            f"compilation cache {folder} is not usable: {problem}; running without it "
            f"(set {ENV_VAR}=/another/folder, or {ENV_VAR}=off to silence this)",
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:
        from jax._src import compilation_cache as jax_cache

        cache = _make_cache_class()(folder)
        with jax_cache._cache_initialized_mutex:
            jax_cache._cache = cache
            jax_cache._cache_initialized = True
    except (ImportError, AttributeError, TypeError):  # JAX internals moved: its own file cache
        try:
            from jax._src import compilation_cache as jax_cache

            jax_cache.reset_cache()
        except (ImportError, AttributeError):
            pass
    _active = folder
    return folder


def disable_compilation_cache() -> None:
    """Turn the persistent compilation cache off again for this process (compiled programs stay on disk)."""
    global _active
    import jax

    if _active is None:
        return
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        from jax._src import compilation_cache as jax_cache

        jax_cache.reset_cache()
    except (ImportError, AttributeError):
        pass
    _active = None


@contextlib.contextmanager
def cli_warnings():
    """Within the block, :class:`CompilationCacheWarning` prints as one ``warning: ...`` line on stderr."""
    original = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, CompilationCacheWarning):
            print(f"warning: {message}", file=sys.stderr)
        else:
            original(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        if warnings.showwarning is show:
            warnings.showwarning = original


def active_cache_dir() -> "Path | None":
    """The folder enabled by :func:`enable_compilation_cache` in this process, or None."""
    return _active


def cache_stats() -> dict:
    """Counts of this process: hits, misses, writes, damaged entries met, failed writes."""
    with _lock:
        return dict(_stats)
