"""Converted weights on disk: one sub-directory per model inside a weights directory.

Format (documented in docs/outputs.md): ``WEIGHTS_DIR/NAME/params.npz`` holds every parameter as a float32 array under its
'/'-joined Flax path (read with ``allow_pickle=False``), and ``WEIGHTS_DIR/NAME/model.json`` records the model kind,
its config, the source checkpoint and its sha256, and the jaxface version that converted it.

On disk ``WEIGHTS_DIR/NAME`` is a relative symlink to a complete version folder ``WEIGHTS_DIR/.NAME.v-XXXXXXXX``;
a conversion writes a new version folder, then swaps the link with one atomic ``os.replace``, then deletes the old
version, so a kill at any moment leaves the old or the new model loadable under ``NAME``. Names starting with '.' are
never models (temp folders, old versions, the lock file); stale ones are deleted by the next conversion into the
folder. A model folder from an older converter (a plain directory) is swapped for the link atomically
(``renameat2(RENAME_EXCHANGE)`` on Linux). Reading validates everything against the model the record claims to be:
names, the record's keys and types, every array's header (dtype float32 and the exact shape from ``jax.eval_shape``)
before its data is read, the sizes, and that every value is finite and within ``MAX_ABS_VALUE``.
"""

import contextlib
import ctypes
import ctypes.util
import errno
import functools
import json
import math
import os
import re
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from jaxface import __version__, compile_cache
from jaxface._fs import current_umask, fsync_dir, write_text_atomically

FORMAT_VERSION = 1
MAX_NAME_LENGTH = 64
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
# The genuine converted models' largest |value| (BatchNorm folded in) is 63.0 (RetinaFace, body/stage1/1/dw/kernel);
# the MobileFaceNets reach 26.2, PFLD 6.4. 1e4 leaves a margin of more than 150x and still refuses values that only
# make sense as corruption (1e30 weights convert and then detect boxes at -5e28 with score 1.0).
MAX_ABS_VALUE = 1e4
MAX_RECORD_BYTES = 1 << 20  # model.json
_NPZ_SLACK = 1 << 20  # zip headers and .npy headers on top of the model's own bytes
_MAX_DEFLATE_RATIO = 1100  # deflate cannot expand more than ~1032:1
_MODEL_FILES = frozenset({"params.npz", "model.json"})
_LOCK_NAME = ".lock"


class WeightsError(ValueError):
    """A weights directory or a converted model in it is missing or unusable."""


def default_weights_dir() -> Path:
    """``$JAXFACE_WEIGHTS`` if set, else the per-user cache ``$XDG_CACHE_HOME/jaxface/weights`` (``~/.cache/...``)."""
    env = os.environ.get("JAXFACE_WEIGHTS")
    if env:
        return Path(env)
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "jaxface" / "weights"


def flatten_params(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    flat = {}
    for key, value in tree.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict):
            flat.update(flatten_params(value, path))
        else:
            flat[path] = np.asarray(value)
    return flat


def unflatten_params(flat: dict[str, Any]) -> dict:
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


# ---- names ------------------------------------------------------------------------------------------------------
def check_name(name: object) -> str:
    """``name`` if it is a plain model name (one folder inside the weights directory), else a WeightsError saying why.

    A model name is 1-64 ASCII letters, digits, '_', '-' or '.', starting with a letter or digit: no path
    separators, no '.' or '..', nothing hidden (names starting with '.' are the converter's own temp folders).
    """
    rule = (
        f"a model name is 1-{MAX_NAME_LENGTH} ASCII letters, digits, '_', '-' or '.', starting with a letter "
        "or digit (it names one folder inside the weights directory)"
    )
    if not isinstance(name, str):
        raise WeightsError(f"model name must be a string, got {type(name).__name__}; {rule}")
    if _NAME_RE.fullmatch(name) and len(name) <= MAX_NAME_LENGTH:
        return name
    if not name:
        why = "it is empty"
    elif name in (".", ".."):
        why = "it names the weights directory itself or its parent"
    elif "\0" in name:
        why = "it contains a NUL character"
    elif any(sep and sep in name for sep in ("/", "\\", os.sep, os.altsep)):
        why = "it contains a path separator" + (" (absolute path)" if os.path.isabs(name) else "")
    elif name.startswith("."):
        why = "it starts with '.' (reserved for the converter's temporary folders)"
    elif len(name) > MAX_NAME_LENGTH:
        why = f"it is {len(name)} characters long"
    elif not name.isascii():
        why = "it contains non-ASCII characters"
    else:
        bad = next((c for c in name if not (c.isalnum() or c in "._-")), name[0])
        why = f"it contains or starts with {bad!r}"
    raise WeightsError(f"invalid model name {name!r}: {why}; {rule}")


# ---- what each kind of model must hold -----------------------------------------------------------------------------
KINDS = ("retinaface", "mobilefacenet", "pfld")


def _config_class_and_example(kind: str):
    if kind == "retinaface":
        from jaxface.models.retinaface import RetinaFaceConfig

        return RetinaFaceConfig, RetinaFaceConfig()
    if kind == "mobilefacenet":
        from jaxface.models.mobilefacenet import MobileFaceNetConfig

        return MobileFaceNetConfig, MobileFaceNetConfig.foamliu()
    if kind == "pfld":
        from jaxface.models.pfld import PFLDConfig

        return PFLDConfig, PFLDConfig()
    raise WeightsError(f"unknown model kind {kind!r}; known kinds: {', '.join(KINDS)}")


def _module_and_input(kind: str, cfg) -> tuple[Any, tuple[int, ...]]:
    if kind == "retinaface":
        from jaxface.models.retinaface import RetinaFace

        return RetinaFace(cfg), (1, 64, 64, 3)
    if kind == "mobilefacenet":
        from jaxface.models.mobilefacenet import MobileFaceNet

        return MobileFaceNet(cfg), (1, *cfg.input_size, 3)
    from jaxface.models.pfld import PFLD

    return PFLD(cfg), (1, cfg.input_size, cfg.input_size, 3)


def _shapes_cache_file(kind: str, cfg) -> "Path | None":
    """Where the expected shapes of (kind, cfg) are kept between processes: a file in the active compilation cache
    folder (jaxface.compile_cache), named by a digest of the kind, the config, the jaxface, flax and jax versions
    and the model code; None when no cache is active."""
    import hashlib

    import flax
    import jax

    folder = compile_cache.active_cache_dir()
    if folder is None:
        return None
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{kind}\n{cfg!r}\n{__version__}\n".encode())
    # parameter names and shapes come from the module system too (both are imported by now: the configs' modules)
    h.update(f"flax {flax.__version__}\njax {jax.__version__}\n".encode())
    for source in sorted((Path(__file__).parent / "models").glob("*.py")):
        h.update(source.read_bytes())
    return Path(folder) / "param_shapes" / f"{kind}-{h.hexdigest()}.json"


def _read_shapes(path: Path):
    """The shapes a cache file holds, or None when it is missing or not exactly a list of [path, [ints]]."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, list) or not data:
        return None
    out = []
    for item in data:
        if not (
            isinstance(item, list)
            and len(item) == 2
            and isinstance(item[0], str)
            and isinstance(item[1], list)
            and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in item[1])
        ):
            return None
        out.append((item[0], tuple(item[1])))
    return tuple(out)


@functools.lru_cache(maxsize=64)
def _expected_shapes_cached(kind: str, cfg) -> tuple[tuple[str, tuple[int, ...]], ...]:
    """The parameter shapes of the model (kind, cfg), from the cache folder when a process before this one worked
    them out (tracing the model's init takes ~1 s per network), else by ``jax.eval_shape`` and written there."""
    cache_file = _shapes_cache_file(kind, cfg)
    if cache_file is not None:
        cached = _read_shapes(cache_file)
        if cached is not None:
            return cached
    shapes = _trace_expected_shapes(kind, cfg)
    if cache_file is not None:
        try:
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomically(cache_file, json.dumps([[k, list(v)] for k, v in shapes]))
        except OSError:
            pass  # an unwritable cache only costs the trace next time
    return shapes


def _trace_expected_shapes(kind: str, cfg) -> tuple[tuple[str, tuple[int, ...]], ...]:
    import jax
    import jax.numpy as jnp

    module, shape = _module_and_input(kind, cfg)
    dummy = jax.ShapeDtypeStruct(shape, jnp.float32)
    tree = jax.eval_shape(module.init, jax.random.PRNGKey(0), dummy)["params"]
    return tuple(
        (
            "/".join(str(getattr(k, "key", k)) for k in path),
            tuple(int(d) for d in leaf.shape),
        )
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
    )


def expected_param_shapes(kind: str, cfg) -> dict[str, tuple[int, ...]]:
    """'/'-joined parameter path -> shape of the Flax model ``kind`` built from ``cfg`` (``jax.eval_shape``, cached)."""
    return dict(_expected_shapes_cached(kind, cfg))


def _json_type(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _type_problems(value: object, like: object, where: str, any_number: bool = False) -> list[str]:
    """What is wrong with ``value`` compared with a genuine config value ``like`` (same JSON types, recursively).

    An integer is demanded where ``like`` is one, unless ``any_number`` (the field is annotated ``float``)."""
    if like is None:
        return []
    if isinstance(like, bool):
        ok, want = isinstance(value, bool), "a boolean"
    elif isinstance(like, int) and not any_number:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = ok and math.isfinite(value) and float(value).is_integer()
        want = "an integer"
    elif isinstance(like, (int, float)):
        ok = (
            isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        )
        want = "a finite number"
    elif isinstance(like, str):
        ok, want = isinstance(value, str), "a string"
    elif isinstance(like, (tuple, list)):
        if not isinstance(value, (list, tuple)):
            return [f"{where}: expected a list, got {_json_type(value)} {value!r:.60}"]
        problems = []
        for i, item in enumerate(value):
            item_like = like[i] if len(like) == len(value) else (like[0] if like else None)
            problems += _type_problems(item, item_like, f"{where}[{i}]", any_number)
        return problems
    else:
        return []
    return [] if ok else [f"{where}: expected {want}, got {_json_type(value)} {value!r:.60}"]


def parse_config(kind: object, config: object, source: str | Path):
    """The model config of ``kind`` from a model.json ``config`` object, checked field by field and built once.

    Raises WeightsError naming ``source`` for an unknown kind, a config that is not an object, unknown or missing
    fields, values of the wrong JSON type, and configs the model code refuses or cannot build.
    """
    import dataclasses

    if not isinstance(kind, str) or kind not in KINDS:
        raise WeightsError(
            f"{source}: unknown model kind {kind!r}; known kinds: {', '.join(KINDS)}"
        )
    if not isinstance(config, dict):
        raise WeightsError(f"{source}: 'config' must be an object, got {_json_type(config)}")
    cls, example = _config_class_and_example(kind)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    problems = [f"unknown field {k!r}" for k in sorted(set(config) - set(fields), key=str)]
    problems += [
        f"missing field {name!r}"
        for name, f in fields.items()
        if name not in config
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    for key, value in config.items():
        if key in fields:
            any_number = "float" in str(fields[key].type)
            problems += _type_problems(value, getattr(example, key), str(key), any_number)
    if problems:
        raise WeightsError(
            f"{source}: the {kind} config is wrong ({len(problems)} problem(s)): "
            + "; ".join(problems)
        )
    try:
        cfg = cls.from_dict(config)
        _expected_shapes_cached(kind, cfg)
    except Exception as exc:  # the model code's own refusal, whatever it raises
        raise WeightsError(
            f"{source}: the config does not describe a buildable {kind} model "
            f"({type(exc).__name__}: {exc})"
        ) from exc
    return cfg


def read_record(path: Path, shown: Path | None = None) -> dict:
    """A model.json record, checked: a JSON object of at most 1 MiB with a supported format_version, a known
    kind and a config object (the config's fields are checked by :func:`parse_config`)."""
    shown = shown or path
    try:
        size = path.stat().st_size
        if size > MAX_RECORD_BYTES:
            raise WeightsError(
                f"{shown}: {size} bytes, a model record is at most {MAX_RECORD_BYTES} bytes"
            )
        with open(path, "rb") as f:
            raw = f.read(MAX_RECORD_BYTES + 1)
    except OSError as exc:
        raise WeightsError(f"{shown}: unreadable model record ({exc})") from exc
    try:
        record = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise WeightsError(f"{shown}: not a JSON model record ({exc})") from exc
    if not isinstance(record, dict):
        raise WeightsError(
            f"{shown}: the model record must be a JSON object, got {_json_type(record)}"
        )
    missing = [k for k in ("format_version", "kind", "config") if k not in record]
    if missing:
        raise WeightsError(f"{shown}: the model record lacks {', '.join(map(repr, missing))}")
    version = record["format_version"]
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise WeightsError(
            f"{shown}: format_version must be a positive integer, got {_json_type(version)} {version!r:.40}"
        )
    if version > FORMAT_VERSION:
        raise WeightsError(
            f"{shown}: format_version {version} was written by a newer jaxface; this one reads format_version "
            f"{FORMAT_VERSION}: upgrade jaxface or convert the checkpoint again with this version"
        )
    if not isinstance(record["kind"], str) or record["kind"] not in KINDS:
        raise WeightsError(
            f"{shown}: unknown model kind {record['kind']!r:.40}; known kinds: {', '.join(KINDS)}"
        )
    if not isinstance(record["config"], dict):
        raise WeightsError(
            f"{shown}: 'config' must be an object, got {_json_type(record['config'])}"
        )
    return record


# ---- values --------------------------------------------------------------------------------------------------------
def value_problems(flat: dict[str, np.ndarray], bound: float = MAX_ABS_VALUE) -> list[str]:
    """One line per parameter with non-finite values or values beyond ``bound`` in absolute value."""
    problems = []
    for key, a in flat.items():
        if not a.size:
            continue
        finite = np.isfinite(a)
        if not finite.all():
            problems.append(f"{key}: {int((~finite).sum())} of {a.size} values are NaN or inf")
            continue
        peak = float(np.abs(a).max())
        if peak > bound:
            problems.append(
                f"{key}: |value| up to {peak:.3g}, beyond the plausible bound {bound:g} "
                f"(genuine models stay below 100)"
            )
    return problems


# ---- reading params.npz, bounded ---------------------------------------------------------------------------------
def _read_member(
    zf: zipfile.ZipFile, info: zipfile.ZipInfo, shape: tuple, shown: Path
) -> np.ndarray:
    key = info.filename[: -len(".npy")]
    nbytes = 4 * math.prod(shape)
    where = f"{shown}: parameter {key!r}"
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise WeightsError(f"{where}: unsupported zip compression {info.compress_type}")
    if info.file_size > nbytes + 65536:
        raise WeightsError(
            f"{where}: the archive declares {info.file_size} bytes, the model's {shape} float32 array "
            f"takes {nbytes}; refusing to read it"
        )
    if info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size:
        raise WeightsError(f"{where}: stored member sizes disagree (the archive is corrupt)")
    if info.compress_type == zipfile.ZIP_DEFLATED and info.file_size > _MAX_DEFLATE_RATIO * max(
        info.compress_size, 1
    ):
        raise WeightsError(f"{where}: implausible compression ratio (the archive is corrupt)")
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            header = np.lib.format.read_array_header_1_0(f, max_header_size=4096)
        elif version in ((2, 0), (3, 0)):
            header = np.lib.format.read_array_header_2_0(f, max_header_size=4096)
        else:
            raise WeightsError(f"{where}: unsupported .npy format version {version}")
        got_shape, fortran, dtype = header
        if dtype.kind != "f" or dtype.itemsize != 4 or dtype.hasobject:
            raise WeightsError(f"{where}: dtype {dtype}, expected float32")
        if tuple(got_shape) != tuple(shape):
            raise WeightsError(
                f"{where}: shape {tuple(got_shape)}, the model expects {tuple(shape)}"
            )
        if info.file_size - f.tell() != nbytes:
            raise WeightsError(
                f"{where}: {info.file_size - f.tell()} data bytes, a {shape} float32 array takes {nbytes}"
            )
        buf = bytearray(nbytes)
        view, done = memoryview(buf), 0
        while done < nbytes:
            n = f.readinto(view[done:])
            if not n:
                raise WeightsError(f"{where}: the data ends early (the archive is truncated)")
            done += n
        f.read(1)  # reaches the member's end: zipfile checks the CRC there
    return (
        np.frombuffer(buf, dtype=dtype)
        .reshape(shape, order="F" if fortran else "C")
        .astype(np.float32, copy=False)
    )


def read_params(path: Path, expected: dict[str, tuple], what: str, shown: Path | None = None):
    """Every parameter of ``expected`` from a params.npz, validated before each array's data is read.

    The file may not be larger than the model's own bytes plus 1 MiB of headers, every member must be a float32
    ``.npy`` of exactly the expected shape (checked from its header), and no member may declare more bytes than
    that shape takes, so a small archive cannot expand into gigabytes.
    """
    shown = shown or path
    model_bytes = sum(4 * math.prod(s) for s in expected.values())
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise WeightsError(f"{shown}: unreadable parameters ({exc})") from exc
    if size == 0:
        raise WeightsError(
            f"{shown}: empty file, expected a .npz archive of {len(expected)} arrays"
        )
    limit = model_bytes + _NPZ_SLACK + 512 * len(expected)
    if size > limit:
        raise WeightsError(
            f"{shown}: {size} bytes, more than the {limit} that the {what} ({model_bytes} bytes of float32) "
            "can take; refusing to read it"
        )
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > 2 * len(expected) + 16:
                raise WeightsError(
                    f"{shown}: {len(infos)} members, the {what} has {len(expected)} parameters"
                )
            members: dict[str, zipfile.ZipInfo] = {}
            problems = []
            for info in infos:
                key = info.filename[: -len(".npy")] if info.filename.endswith(".npy") else None
                if key is None or key not in expected:
                    problems.append(f"unexpected member {info.filename!r}")
                elif key in members:
                    problems.append(f"duplicate member {info.filename!r}")
                else:
                    members[key] = info
            missing = sorted(set(expected) - set(members))
            if missing:
                more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
                problems.append(f"missing parameters {', '.join(missing[:8])}{more}")
            if problems:
                raise WeightsError(
                    f"{shown} does not hold the parameters of the {what} ({len(problems)} problem(s)): "
                    + "; ".join(problems[:20])
                )
            return {
                key: _read_member(zf, info, expected[key], shown) for key, info in members.items()
            }
    except WeightsError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError) as exc:
        raise WeightsError(
            f"{shown}: not a readable .npz archive, truncated or corrupt ({type(exc).__name__}: {exc}); "
            "convert the model again"
        ) from exc
    except Exception as exc:  # zlib.error and whatever else a damaged archive raises
        raise WeightsError(
            f"{shown}: not a readable .npz archive ({type(exc).__name__}: {exc}); convert the model again"
        ) from exc


# ---- writing, atomically -------------------------------------------------------------------------------------------
_STALE_RE = re.compile(
    r"\.(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*?)\.(?:(?P<tag>v|link|old)-[A-Za-z0-9_]+|[a-z0-9_]{8})\Z"
)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _is_model_folder(path: Path) -> bool:
    """A real directory holding nothing but (some of) params.npz and model.json: safe to delete or replace."""
    if path.is_symlink() or not path.is_dir():
        return False
    try:
        return all(
            p.name in _MODEL_FILES and p.is_file() and not p.is_symlink() for p in path.iterdir()
        )
    except OSError:
        return False


def _remove(path: Path) -> None:
    if path.is_symlink():
        path.unlink()
    elif _is_model_folder(path):
        shutil.rmtree(path)


def _clean_stale(weights_dir: Path) -> None:
    """Delete what killed conversions left behind (called under the lock): unreferenced versions, temp links,
    the older converter's temp folders. A moved-aside old model whose name is empty is moved back first."""
    for entry in sorted(weights_dir.iterdir()):
        m = _STALE_RE.fullmatch(entry.name)
        if not m:
            continue
        target = weights_dir / m["name"]
        try:
            if m["tag"] == "v":
                if target.is_symlink() and os.readlink(target) == entry.name:
                    continue
            elif m["tag"] == "old" and not os.path.lexists(target) and _is_model_folder(entry):
                os.rename(entry, target)
                continue
            _remove(entry)
        except OSError:
            pass  # someone else's file or a race: leave it


@contextlib.contextmanager
def _locked(weights_dir: Path):
    """One conversion at a time per weights directory (``flock`` on WEIGHTS_DIR/.lock, released when the process
    dies; no lock where fcntl is unavailable)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    fd = os.open(weights_dir / _LOCK_NAME, os.O_RDONLY | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _write_synced(path: Path, write) -> None:
    with open(path, "xb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def _flat_float32(params: dict, where: str) -> dict[str, np.ndarray]:
    flat, problems = {}, []
    for key, value in flatten_params(params).items():
        a = np.asarray(value)
        if a.dtype.kind not in "fiu" or a.dtype.hasobject:
            problems.append(f"{key}: dtype {a.dtype}, expected numbers")
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            flat[key] = np.ascontiguousarray(a, dtype=np.float32)
    if problems:
        raise WeightsError(f"{where}: parameters that are not numbers: " + "; ".join(problems))
    return flat


def save_model(
    weights_dir: str | Path, name: str, kind: str, params: dict, config: dict, meta: dict
) -> Path:
    """Write the model ``weights_dir/name`` so that a kill at any moment leaves the old or the new one loadable.

    Everything is validated before anything is written: the name (:func:`check_name`), the kind and config
    (:func:`parse_config`), every parameter's presence and shape against the model (``jax.eval_shape``), and
    that all values are finite and within ``MAX_ABS_VALUE``. The new version folder is written and synced, made
    readable as the umask allows (not mkdtemp's 0700), and linked in with one atomic rename; the previous version is
    deleted afterwards. Only ``weights_dir/name`` and the converter's own hidden entries are ever touched.
    """
    weights_dir = Path(weights_dir)
    check_name(name)
    where = f"model {name!r} ({kind})"
    if weights_dir.exists() and not weights_dir.is_dir():
        raise WeightsError(f"weights directory {weights_dir} is a file, expected a directory")
    try:
        config_json = json.loads(json.dumps(config, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"{where}: config is not plain JSON ({exc})") from exc
    cfg = parse_config(kind, config_json, where)
    expected = expected_param_shapes(kind, cfg)
    flat = _flat_float32(params, where)
    problems = [f"missing parameter {k} {expected[k]}" for k in sorted(set(expected) - set(flat))]
    problems += [f"parameter unknown to the model: {k}" for k in sorted(set(flat) - set(expected))]
    problems += [
        f"shape of {k}: {flat[k].shape}, the model expects {expected[k]}"
        for k in sorted(set(flat) & set(expected))
        if tuple(flat[k].shape) != expected[k]
    ]
    problems += value_problems(flat)
    if problems:
        raise WeightsError(
            f"{where}: refusing to write it ({len(problems)} problem(s)): "
            + "; ".join(problems[:20])
        )
    record = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "name": name,
        "config": config_json,
        **meta,
    }
    try:
        text = json.dumps(record, indent=2, sort_keys=True, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"{where}: metadata is not plain JSON ({exc})") from exc
    if len(text) > MAX_RECORD_BYTES:
        raise WeightsError(
            f"{where}: model record of {len(text)} bytes, at most {MAX_RECORD_BYTES}"
        )
    weights_dir.mkdir(parents=True, exist_ok=True)
    target = weights_dir / name
    with _locked(weights_dir):
        _clean_stale(weights_dir)
        old_version = None
        legacy = False
        if target.is_symlink():
            link_text = os.readlink(target)
            m = _STALE_RE.fullmatch(link_text)
            if m and m["tag"] == "v" and m["name"] == name:
                old_version = weights_dir / link_text
        elif target.exists():
            if not _is_model_folder(target):
                raise WeightsError(
                    f"{target} exists and is not a model folder (only params.npz and model.json); "
                    "not replacing it: move it away or pick another --name"
                )
            legacy = True
        version = Path(tempfile.mkdtemp(prefix=f".{name}.v-", dir=weights_dir))
        token = version.name.rsplit("-", 1)[1]
        link = weights_dir / f".{name}.link-{token}"
        linked = False
        try:
            _write_synced(version / "params.npz", lambda f: np.savez(f, **flat))
            _write_synced(version / "model.json", lambda f: f.write(text))
            os.chmod(version, 0o777 & ~current_umask())
            fsync_dir(version)
            os.symlink(version.name, link)
            if legacy:
                if _exchange(link, target):  # target is the new link now, `link` the old folder
                    linked, old_version = True, link
                else:  # no atomic exchange here: the old folder is moved aside, then the link moved in
                    aside = weights_dir / f".{name}.old-{token}"
                    os.rename(target, aside)
                    os.replace(link, target)
                    linked, old_version = True, aside
            else:
                os.replace(link, target)
                linked = True
            fsync_dir(weights_dir)
        except BaseException:
            if not linked:
                for leftover in (link, version):
                    try:
                        if os.path.lexists(leftover):
                            _remove(leftover)
                    except OSError:
                        pass
            raise
        if old_version is not None:
            try:
                _remove(old_version)
            except OSError:
                pass  # deleted by the next conversion
    return target


def _model_folder(weights_dir: Path, name: str) -> Path:
    """``weights_dir/name``, or the old folder a conversion without atomic exchange had moved aside when it was
    killed before linking the new one in (``.NAME.old-*``; the next conversion moves it back)."""
    folder = weights_dir / name
    if not os.path.lexists(folder):
        for aside in sorted(weights_dir.glob(f".{glob_escape(name)}.old-*")):
            m = _STALE_RE.fullmatch(aside.name)
            if m and m["name"] == name and m["tag"] == "old" and _is_model_folder(aside):
                return aside
    return folder


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def list_models(weights_dir: str | Path) -> dict[str, str]:
    """name -> kind of every model in a weights directory ('unreadable' for a broken record); the converter's
    hidden entries (temp and old versions, names starting with '.') are never listed."""
    out = {}
    weights_dir = Path(weights_dir)
    if weights_dir.is_dir():
        names = set()
        for sub in weights_dir.iterdir():
            m = _STALE_RE.fullmatch(sub.name)
            if _NAME_RE.fullmatch(sub.name) and len(sub.name) <= MAX_NAME_LENGTH:
                names.add(sub.name)
            elif m and m["tag"] == "old" and not os.path.lexists(weights_dir / m["name"]):
                names.add(m["name"])
        for name in sorted(names):
            meta = _model_folder(weights_dir, name) / "model.json"
            if meta.is_file():
                try:
                    out[name] = read_record(meta)["kind"]
                except WeightsError:
                    out[name] = "unreadable"
    return out


def load_model(
    weights_dir: str | Path, name: str, kind: str | tuple[str, ...] | None = None
) -> tuple[dict, dict]:
    """Read ``weights_dir/name``: (params as a nested dict of float32 numpy arrays, the model.json record).

    Everything is validated against the model the record claims to be before it reaches XLA: the record (JSON
    object, format_version, kind, config fields and types), each array's header (float32, exact shape) before its
    data, the sizes (the file and each member are capped by the model's own size), and every value (finite, within
    ``MAX_ABS_VALUE``). Every problem raises WeightsError naming the file.
    """
    weights_dir = Path(weights_dir)
    kinds = (kind,) if isinstance(kind, str) else kind
    check_name(name)
    if not weights_dir.is_dir():
        raise WeightsError(
            f"weights directory {weights_dir} does not exist; convert the checkpoints first with "
            f"`python -m weights_convert all ../shared/weights {weights_dir}` (or pass --weights)"
        )
    folder = weights_dir / name
    meta_shown, params_shown = folder / "model.json", folder / "params.npz"
    for attempt in range(2):
        # one snapshot: the link is resolved once, so the record and the arrays come from the same version
        resolved = Path(os.path.realpath(_model_folder(weights_dir, name)))
        meta_path, params_path = resolved / "model.json", resolved / "params.npz"
        if not meta_path.is_file() or not params_path.is_file():
            if attempt == 0 and os.path.lexists(folder):
                continue  # a conversion may have just swapped the version
            available = list_models(weights_dir)
            raise WeightsError(
                f"no converted model {name!r} in {weights_dir} (found: {available or 'nothing'}); convert one with "
                f"`python -m weights_convert {kinds[0] if kinds else '<kind>'} CHECKPOINT {weights_dir} --name {name}`"
            )
        meta = read_record(meta_path, meta_shown)
        if kinds and meta.get("kind") not in kinds:
            raise WeightsError(
                f"{folder} holds a {meta.get('kind')!r} model, expected {' or '.join(kinds)}"
            )
        cfg = parse_config(meta["kind"], meta["config"], meta_shown)
        what = f"{meta['kind']} model of {meta_shown}"
        try:
            flat = read_params(
                params_path, expected_param_shapes(meta["kind"], cfg), what, params_shown
            )
        except WeightsError:
            if attempt == 0 and not params_path.exists():
                continue
            raise
        break
    problems = value_problems(flat)
    if problems:
        raise WeightsError(
            f"{params_shown}: implausible parameter values ({len(problems)} parameter(s)): "
            + "; ".join(problems[:10])
        )
    return unflatten_params(flat), meta
