"""Traced programs kept between processes: a ``jax.jit`` whose trace is saved with ``jax.export``.

The persistent compilation cache (:mod:`jaxface.compile_cache`) saves the *compile* of a program, but every new
process still traces and lowers it before it can even look the compile up: on the 2-core development machine the
job's detection + tracking step takes ~1.0 s to trace and ~0.3 s to lower, the embedding ~0.7 s, against ~0.3 s to
load its compiled program. :func:`cached_jit` is ``jax.jit`` plus one more layer: the first process that calls it
with some static arguments and argument shapes exports the traced program (``jax.export``: StableHLO plus the
argument and result structure), writes it under ``<compilation cache>/exported/``, and calls it; later processes
read it back (~10 ms) and call it, so they skip the trace and the lowering and go straight to the compilation cache.

What keys a saved program: the function (module and name), its static arguments (``repr``), the structure,
shapes, dtypes and multi-device shardings of its array arguments, the jax and jaxlib versions, the platform and
device count, the precision flags that change a trace, and a digest of every source file of the ``jaxface`` and
``tracking`` packages, so any change of the code traces afresh. It is on exactly when the compilation cache is on
(``enable_compilation_cache``; ``JAXFACE_CACHE=off`` turns both off), and falls back to the plain ``jax.jit`` when
a program cannot be exported or read: an unreadable or damaged file is traced again and replaced (counted in
:func:`stats`), an unwritable folder only costs the trace next time. Results are the same program's results: the
exported module is the one ``jax.jit`` lowers, compiled by the same XLA (the tests compare the job's rows with
the cache on and off byte for byte).

Argument and result pytrees may hold dicts, lists, tuples and NamedTuples (registered for serialization here,
by their module and name, when first met); anything else falls back to ``jax.jit``.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import struct
import threading
from pathlib import Path

import jax

import jaxface
from jaxface import compile_cache
from jaxface._fs import write_bytes_atomically
from jaxface.compile_cache import seal, unseal

_SUBDIR = "exported"
_MAGIC = b"JAXFACE-EXPORT-1\n"
_SUFFIX = ".jaxexp"

_lock = threading.Lock()
_registered: dict[type, str] = {}
_stats = {"loaded": 0, "exported": 0, "written": 0, "damaged": 0, "fallbacks": 0}


def stats() -> dict:
    """Counts of this process: programs loaded from files, exported, written, damaged files met, fallbacks."""
    with _lock:
        return dict(_stats)


def _count(name: str) -> None:
    with _lock:
        _stats[name] += 1


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    """A digest of every Python source of the packages whose code a trace runs (jaxface, tracking)."""
    import tracking

    h = hashlib.blake2b(digest_size=16)
    for package in (jaxface, tracking):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def _environment_key() -> str:
    import jaxlib

    devices = jax.devices()
    return "\n".join(
        (
            jax.__version__,
            getattr(jaxlib, "__version__", "?"),
            jax.default_backend(),
            str(len(devices)),
            str(sorted({d.device_kind for d in devices})),
            str(jax.config.jax_enable_x64),
            str(jax.config.jax_default_matmul_precision),
            _source_digest(),
        )
    )


def _is_namedtuple(t) -> bool:
    return isinstance(t, type) and issubclass(t, tuple) and hasattr(t, "_fields")


def _node_types(treedef, found: set) -> set:
    """Every node type in a treedef (walked through its children)."""
    data = treedef.node_data()
    if data is not None:
        found.add(data[0])
    for child in treedef.children():
        _node_types(child, found)
    return found


def _register(t: type) -> str:
    """Register NamedTuple ``t`` for jax.export serialization (once); its serialized name."""
    with _lock:
        if t in _registered:
            return _registered[t]
        name = f"{t.__module__}:{t.__qualname__}"
        jax.export.register_namedtuple_serialization(t, serialized_name=name)
        _registered[t] = name
        return name


def _serializable_types(*treedefs) -> list[str] | None:
    """Names of the NamedTuple types in ``treedefs``, registered; None when a node type cannot be serialized."""
    names = set()
    for treedef in treedefs:
        for t in _node_types(treedef, set()):
            if t in (dict, list, tuple, type(None)):
                continue
            if not _is_namedtuple(t):
                return None
            names.add(_register(t))
    return sorted(names)


def _register_named(names) -> None:
    """Import and register the NamedTuple types a saved program names (``module:qualname``)."""
    for name in names:
        module, _, qualname = name.partition(":")
        obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
        if not _is_namedtuple(obj):
            raise TypeError(f"{name} is not a NamedTuple")
        _register(obj)


def _quick(leaf):
    """What tells one argument leaf's program apart within this process: shape, dtype, weak type and sharding of an
    array; the type alone of a Python scalar (jit traces it as a weakly typed value)."""
    shape = getattr(leaf, "shape", None)
    if shape is None:
        return (type(leaf),)
    return (shape, leaf.dtype, getattr(leaf, "weak_type", False), getattr(leaf, "sharding", None))


def _device_of(leaves):
    """The device of a one-device call: that of the first array argument (committed or not), else the default."""
    for leaf in leaves:
        sharding = getattr(leaf, "sharding", None)
        if sharding is not None:
            devices = sharding.device_set
            return next(iter(devices)) if len(devices) == 1 else None
    return jax.devices()[0]


def _spec(leaf):
    """(ShapeDtypeStruct for jax.export, hashable description) of one argument leaf."""
    aval = jax.typeof(leaf)
    sharding = getattr(leaf, "sharding", None)
    if sharding is None or len(sharding.device_set) <= 1:
        sharding = None
    struct_ = jax.ShapeDtypeStruct(
        aval.shape, aval.dtype, weak_type=aval.weak_type, sharding=sharding
    )
    described = None
    if sharding is not None:
        spec = getattr(sharding, "spec", None)
        mesh = getattr(sharding, "mesh", None)
        if spec is None or mesh is None:
            raise TypeError(f"unsupported sharding {type(sharding).__name__}")
        described = (str(spec), tuple(mesh.shape.items()))
    return struct_, (tuple(aval.shape), str(aval.dtype), bool(aval.weak_type), described)


def _pack(header: dict, blob: bytes) -> bytes:
    """A file's bytes: a checksummed entry (jaxface.compile_cache.seal) of the header's length, the header (JSON)
    and the serialized program."""

    head = json.dumps(header, sort_keys=True).encode()
    return seal(struct.pack("<I", len(head)) + head + blob, _MAGIC)


def _unpack(data: bytes) -> tuple[dict, bytes] | None:
    """(header, serialized program) of a file's bytes, or None when they are not an intact file of ours."""

    payload, _ = unseal(data, _MAGIC)
    if payload is None or len(payload) < 4:
        return None
    (n,) = struct.unpack("<I", payload[:4])
    try:
        header = json.loads(payload[4 : 4 + n])
    except ValueError:
        return None
    if not isinstance(header, dict):
        return None
    return header, payload[4 + n :]


class CachedJit:
    """``jax.jit(fun, static_argnames=...)`` whose traced programs are saved and reloaded (see the module)."""

    def __init__(self, fun, static_argnames=()):
        self._fun = fun
        self._static = tuple(static_argnames)
        self._jitted = jax.jit(fun, static_argnames=self._static)
        self._calls: dict = {}  # quick key -> callable
        self._by_file: dict = {}  # saved program's file -> callable
        self._plain_used = False
        functools.update_wrapper(self, fun)

    def __getattr__(self, name):  # lower, trace, eval_shape, clear_cache ... of the plain jit
        return getattr(self._jitted, name)

    def _cache_size(self) -> int:
        """Programs this function holds in this process: the saved ones in use, plus the plain jit's when it ran
        (jax.jit's count covers every jit of the same Python function)."""
        saved = sum(c is not self._jitted for c in self._by_file.values())
        return saved + (self._jitted._cache_size() if self._plain_used else 0)

    def bind(self, **static) -> BoundCachedJit:
        """This function with some static arguments given (like ``functools.partial``)."""
        return BoundCachedJit(self, static)

    def __call__(self, *args, **kwargs):

        folder = compile_cache.active_cache_dir()
        if folder is None or set(kwargs) - set(self._static):
            return self._plain(*args, **kwargs)
        leaves, treedef = jax.tree.flatten(args)
        if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
            return self._plain(*args, **kwargs)  # called inside another trace: inlined there
        try:
            # what this process has seen already is found by a cheap key (the sharding object itself)
            quick = (tuple(sorted(kwargs.items())), treedef, tuple(map(_quick, leaves)))
            call = self._calls.get(quick)
        except TypeError:
            _count("fallbacks")
            return self._plain(*args, **kwargs)
        if call is None:
            try:
                specs = [_spec(leaf) for leaf in leaves]
            except TypeError:  # an argument jax.export cannot describe: the plain jit
                _count("fallbacks")
                call = self._jitted
            else:
                call = self._program(Path(folder), kwargs, treedef, specs, _device_of(leaves))
            self._calls[quick] = call
        return self._plain(*args, **kwargs) if call is self._jitted else call(*args)

    def _plain(self, *args, **kwargs):
        self._plain_used = True
        return self._jitted(*args, **kwargs)

    # ---- one program ------------------------------------------------------------------------------------------
    def _file(self, folder: Path, kwargs, treedef, specs) -> Path:
        h = hashlib.blake2b(digest_size=20)
        for part in (
            f"{self._fun.__module__}.{self._fun.__qualname__}",
            repr(sorted(kwargs.items())),
            str(treedef),
            repr([d for _, d in specs]),
            _environment_key(),
        ):
            h.update(part.encode())
            h.update(b"\0")
        return folder / _SUBDIR / f"{self._fun.__name__}-{h.hexdigest()}{_SUFFIX}"

    def _program(self, folder: Path, kwargs, treedef, specs, device):
        """The callable for one key: the saved program, else a new export (saved), else the plain jit.

        A one-device program is pinned to the device its arguments are on (``device``): the exported call is
        lowered with the arguments' shardings, so arguments that are committed on one call and not on another
        would otherwise compile it twice."""
        try:
            path = self._file(folder, kwargs, treedef, specs)
        except Exception:  # no key, no file: the plain jit
            _count("fallbacks")
            return self._jitted
        if (path, device) in self._by_file:  # another quick key of the same program: one jit
            return self._by_file[(path, device)]
        exported = self._load(path)
        if exported is None:
            exported = self._export(path, kwargs, treedef, specs)
        if exported is None:
            _count("fallbacks")
            call = self._jitted
        elif exported.nr_devices == 1 and device is not None:
            call = jax.jit(exported.call, in_shardings=jax.sharding.SingleDeviceSharding(device))
        else:
            call = jax.jit(exported.call)
        self._by_file[(path, device)] = call
        return call

    def _load(self, path: Path):
        try:
            data = path.read_bytes()
        except OSError:
            return None
        unpacked = _unpack(data)
        try:
            if unpacked is None:
                raise ValueError("not an intact file")
            header, blob = unpacked
            _register_named(header.get("namedtuples", []))
            exported = jax.export.deserialize(bytearray(blob))
        except Exception:  # damaged or from elsewhere: traced again and replaced
            _count("damaged")
            return None
        _count("loaded")
        return exported

    def _export(self, path: Path, kwargs, treedef, specs):
        try:
            structs = jax.tree.unflatten(treedef, [s for s, _ in specs])
            exported = jax.export.export(jax.jit(functools.partial(self._fun, **kwargs)))(*structs)
            names = _serializable_types(exported.in_tree, exported.out_tree)
            if names is None:
                return None
            blob = exported.serialize()
        except Exception:  # cannot be exported: the plain jit
            return None
        _count("exported")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_bytes_atomically(path, _pack({"namedtuples": names}, bytes(blob)))
            _count("written")
        except OSError:
            pass  # an unwritable folder only costs the trace next time
        return exported


class BoundCachedJit:
    """A :class:`CachedJit` with static arguments given; ``_cache_size`` is the function's."""

    def __init__(self, cached: CachedJit, static: dict):
        self.cached, self.static = cached, dict(static)

    def __call__(self, *args, **kwargs):
        return self.cached(*args, **self.static, **kwargs)

    def _cache_size(self) -> int:
        return self.cached._cache_size()


def cached_jit(fun=None, *, static_argnames=()):
    """``jax.jit`` with the traced program kept between processes (module docstring); a decorator too:
    ``@cached_jit(static_argnames=("config",))``."""
    if fun is None:
        return functools.partial(cached_jit, static_argnames=static_argnames)
    return CachedJit(fun, static_argnames)
