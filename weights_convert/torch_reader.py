"""A torch-free, code-free reader for PyTorch checkpoints.

Both serialisations ``torch.save`` has written are read:

* the zip format (torch >= 1.6): an uncompressed zip with ``<top>/data.pkl`` and one ``<top>/data/<key>`` entry of raw
  little-endian bytes per storage;
* the legacy format (torch < 1.6 or ``_use_new_zipfile_serialization=False``): the pickles of a magic number, a protocol
  version, a sys-info dict, the main object and the list of storage keys, followed by each storage as an int64 element
  count and its raw bytes.

The pickles are read by a restricted :class:`pickle.Unpickler` whose ``find_class`` admits only the tensor-rebuild
functions, the storage classes and plain containers. Anything else (a pickled ``nn.Module``, ``os.system``,
``builtins.eval``...) raises :class:`UnsafeCheckpointError` before any of it can run. Tensors come back as numpy arrays.
"""

import collections
import io
import pickle
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

LEGACY_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C  # torch/serialization.py MAGIC_NUMBER
LEGACY_PROTOCOL_VERSION = 1001

# Storage class name -> numpy dtype. bfloat16 has no numpy dtype: read as uint16 and widened to float32.
_STORAGE_DTYPES: dict[str, np.dtype] = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype("<u2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}


class CheckpointError(ValueError):
    """A checkpoint file could not be read."""


class UnsafeCheckpointError(CheckpointError):
    """The checkpoint's pickle asks for a Python object outside the allow-list; nothing from it was run."""


@dataclass(frozen=True)
class _StorageClass:
    name: str

    @property
    def dtype(self) -> np.dtype:
        return _STORAGE_DTYPES[self.name]


class _Storage:
    """A storage referenced by the pickle; its bytes are attached once they have been read."""

    def __init__(self, storage_class: _StorageClass, key: str, numel: int):
        self.storage_class = storage_class
        self.key = key
        self.numel = numel
        self.data: np.ndarray | None = None


@dataclass
class _PendingTensor:
    storage: _Storage
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]
    view_offset: int = 0

    def materialise(self) -> np.ndarray:
        data = self.storage.data
        if data is None:
            raise CheckpointError(f"storage {self.storage.key!r} was referenced but never read")
        itemsize = data.dtype.itemsize
        start = self.view_offset + self.offset
        needed = start + (
            1 + sum((n - 1) * s for n, s in zip(self.size, self.stride)) if all(self.size) else 0
        )
        if needed > data.size:
            raise CheckpointError(
                f"tensor of size {self.size} at offset {start} needs {needed} elements, storage "
                f"{self.storage.key!r} has {data.size}"
            )
        if not all(self.size):
            array = np.zeros(self.size, data.dtype)
        else:
            array = np.lib.stride_tricks.as_strided(
                data[start:], shape=self.size, strides=tuple(s * itemsize for s in self.stride)
            ).copy()
        if self.storage.storage_class.name == "BFloat16Storage":
            array = (array.astype(np.uint32) << 16).view(np.float32)
        return array


def _rebuild_tensor(storage, storage_offset, size, stride, *_unused):
    if not isinstance(storage, (_Storage, _StorageView)):
        raise CheckpointError(f"tensor rebuild expected a storage, got {type(storage).__name__}")
    view_offset = 0
    if isinstance(storage, _StorageView):
        view_offset, storage = storage.offset, storage.base
    return _PendingTensor(storage, int(storage_offset), tuple(size), tuple(stride), view_offset)


def _rebuild_parameter(data, *_unused):
    return data


@dataclass
class _StorageView:
    base: _Storage
    offset: int


# (module, name) -> the inert stand-in the unpickler returns. Nothing outside this table is ever imported.
_ALLOWED: dict[tuple[str, str], Any] = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "tuple"): tuple,
    ("builtins", "list"): list,
    ("builtins", "dict"): dict,
    ("torch", "Size"): tuple,
}
for _name in _STORAGE_DTYPES:
    _ALLOWED[("torch", _name)] = _StorageClass(_name)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str, storages: dict[str, _Storage], load_zip_storage=None):
        super().__init__(file, encoding="utf-8")
        self._source = source
        self._storages = storages
        self._load_zip_storage = load_zip_storage

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            pass
        hint = ""
        if not module.startswith(("builtins", "os", "posix", "subprocess", "sys", "torch")):
            hint = (
                " This looks like a whole pickled Python object (for example torch.save(model)); only state"
                " dicts of tensors are read. Re-save it with torch.save(model.state_dict(), path)."
            )
        raise UnsafeCheckpointError(
            f"{self._source}: refusing to load {module}.{name}: only tensor rebuild functions, storage "
            f"classes and plain containers are allowed, and nothing from the file was executed.{hint}"
        )

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise CheckpointError(f"{self._source}: unexpected persistent id {pid!r:.80}")
        storage_class, key, _location, numel = pid[1:5]
        if not isinstance(storage_class, _StorageClass):
            raise CheckpointError(f"{self._source}: storage of unknown class {storage_class!r:.80}")
        key = str(key)
        storage = self._storages.get(key)
        if storage is None:
            storage = _Storage(storage_class, key, int(numel))
            if self._load_zip_storage is not None:
                storage.data = self._load_zip_storage(storage)
            self._storages[key] = storage
        view = pid[5] if len(pid) > 5 else None
        if view is not None:  # legacy storage views: (view_key, offset, view_size)
            return _StorageView(storage, int(view[1]))
        return storage


def _materialise(obj):
    if isinstance(obj, _PendingTensor):
        return obj.materialise()
    if isinstance(obj, collections.OrderedDict):
        return collections.OrderedDict((k, _materialise(v)) for k, v in obj.items())
    if isinstance(obj, dict):
        return {k: _materialise(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_materialise(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_materialise(v) for v in obj)
    return obj


def _read_zip(path: Path, source: str):
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        pickles = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise CheckpointError(
                f"{source}: zip checkpoint must hold exactly one <top>/data.pkl, found {pickles}"
            )
        top = pickles[0].split("/")[0]
        byteorder = "little"
        if f"{top}/byteorder" in names:
            byteorder = archive.read(f"{top}/byteorder").decode().strip()

        def load_storage(storage: _Storage) -> np.ndarray:
            entry = f"{top}/data/{storage.key}"
            if entry not in names:
                raise CheckpointError(f"{source}: storage entry {entry} is missing")
            raw = archive.read(entry)
            dtype = storage.storage_class.dtype
            if byteorder == "big":
                dtype = dtype.newbyteorder(">")
            data = np.frombuffer(raw, dtype=dtype)
            if data.size < storage.numel:
                raise CheckpointError(
                    f"{source}: storage {storage.key} holds {data.size} elements, expected {storage.numel}"
                )
            return data.astype(dtype.newbyteorder("<"), copy=False)

        storages: dict[str, _Storage] = {}
        unpickler = _RestrictedUnpickler(
            io.BytesIO(archive.read(pickles[0])), source, storages, load_storage
        )
        return _materialise(unpickler.load())


def _read_legacy(path: Path, source: str):
    with open(path, "rb") as f:
        storages: dict[str, _Storage] = {}

        def load(stream_storages=None):
            return _RestrictedUnpickler(
                f, source, storages if stream_storages is None else stream_storages
            ).load()

        magic = load({})
        if magic != LEGACY_MAGIC_NUMBER:
            raise CheckpointError(f"{source}: not a torch checkpoint (bad magic number)")
        protocol = load({})
        if protocol != LEGACY_PROTOCOL_VERSION:
            raise CheckpointError(
                f"{source}: legacy protocol {protocol}, expected {LEGACY_PROTOCOL_VERSION}"
            )
        sys_info = load({})
        if isinstance(sys_info, dict) and not sys_info.get("little_endian", True):
            raise CheckpointError(f"{source}: big-endian legacy checkpoints are not supported")
        main = load()
        keys = load({})
        if not isinstance(keys, list):
            raise CheckpointError(f"{source}: storage key list missing after the main object")
        for key in keys:
            storage = storages.get(str(key))
            if storage is None:
                raise CheckpointError(f"{source}: storage {key} listed but never referenced")
            header = f.read(8)
            if len(header) != 8:
                raise CheckpointError(f"{source}: file ends before storage {key} (truncated?)")
            (numel,) = struct.unpack("<q", header)
            dtype = storage.storage_class.dtype
            raw = f.read(numel * dtype.itemsize)
            if len(raw) != numel * dtype.itemsize:
                raise CheckpointError(
                    f"{source}: storage {key} is truncated ({len(raw)} of {numel * dtype.itemsize} bytes)"
                )
            storage.data = np.frombuffer(raw, dtype=dtype)
        return _materialise(main)


def load_checkpoint(path: str | Path) -> Any:
    """Read a torch checkpoint file into plain Python containers of numpy arrays, without torch.

    Raises:
        FileNotFoundError: the file does not exist.
        UnsafeCheckpointError: the pickle references something outside the allow-list (nothing was executed).
        CheckpointError: the file is not a torch checkpoint or is damaged.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {source}")
    try:
        if zipfile.is_zipfile(path):
            return _read_zip(path, source)
        with open(path, "rb") as f:
            head = f.read(262)
        if len(head) > 257 and head[257:262] == b"ustar":
            raise CheckpointError(
                f"{source}: tar-format checkpoints (torch < 0.4) are not supported"
            )
        return _read_legacy(path, source)
    except (pickle.UnpicklingError, EOFError, struct.error, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{source}: not a readable torch checkpoint ({exc})") from exc


def is_tensor_dict(obj: Any) -> bool:
    return (
        isinstance(obj, dict) and bool(obj) and all(isinstance(v, np.ndarray) for v in obj.values())
    )


def extract_state_dict(
    obj: Any, prefer: tuple[str, ...] = ("state_dict", "net_state_dict", "model")
) -> dict[str, np.ndarray]:
    """The flat ``name -> array`` state dict inside a checkpoint, with any ``module.`` prefix removed.

    Plain state dicts are returned as they are; nested checkpoints (``{'epoch', 'state_dict'}``...) are searched under
    the preferred keys first, then for the one entry that is a state dict.
    """
    if is_tensor_dict(obj):
        return strip_prefix(obj)
    if isinstance(obj, dict):
        for key in prefer:
            if key in obj and is_tensor_dict(obj[key]):
                return strip_prefix(obj[key])
        found = [k for k, v in obj.items() if is_tensor_dict(v)]
        if len(found) == 1:
            return strip_prefix(obj[found[0]])
        if found:
            raise CheckpointError(
                f"checkpoint holds several state dicts {found}; say which one to use"
            )
    raise CheckpointError("checkpoint holds no state dict of tensors")


def strip_prefix(state: dict[str, np.ndarray], prefix: str = "module.") -> dict[str, np.ndarray]:
    if state and all(k.startswith(prefix) for k in state):
        return {k[len(prefix) :]: v for k, v in state.items()}
    return dict(state)
