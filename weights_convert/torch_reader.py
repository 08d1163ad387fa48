"""A torch-free, code-free reader for PyTorch checkpoints.

Both serialisations ``torch.save`` has written are read:

* the zip format (torch >= 1.6): an uncompressed zip with ``<top>/data.pkl`` and one ``<top>/data/<key>`` entry of raw
  little-endian bytes per storage;
* the legacy format (torch < 1.6 or ``_use_new_zipfile_serialization=False``): the pickles of a magic number, a protocol
  version, a sys-info dict, the main object and the list of storage keys, followed by each storage as an int64 element
  count and its raw bytes.

The pickles are read by :class:`_PickleMachine`, a small pickle interpreter written for untrusted input (not
:class:`pickle.Unpickler`): a GLOBAL outside the tensor-rebuild functions, the storage classes and plain containers
(a pickled ``nn.Module``, ``os.system``, ``builtins.eval``...) and the opcodes that instantiate classes raise
:class:`UnsafeCheckpointError` before anything runs. Tensors come back as numpy arrays.

Guarantees, for any file:

* every element of every tensor is checked to lie inside its storage (or legacy storage view) for any sign of stride
  and offset, and a tensor may not hold more elements than its storage (no zero-stride amplification);
* the stand-ins a file sees are made fresh for that file and cannot be changed by it (BUILD, SETITEM and APPEND act
  only on the file's own dicts and lists), so nothing one file does reaches the next;
* memory is bounded by the file's size: zip entries read (after decompression) and tensors made each total at most
  ``EXPANSION`` x file size + ``SLACK``; declared lengths are checked against the bytes present before anything is
  allocated; integers are at most 128 bits; REDUCE copies at most as many elements as the pickle has bytes; a
  data.pkl is at most ``MAX_PICKLE_BYTES``;
* nesting is bounded (``MAX_NESTING`` levels; dict keys and set members ``MAX_KEY_NESTING`` deep and ``MAX_KEY_COST``
  items, because CPython hashes nested tuples recursively and segfaults past ~200k levels);
* every failure is a :class:`CheckpointError` naming the file and the problem, never another exception.
"""

import codecs
import collections
import math
import re
import struct
import zipfile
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


# --- bounds: what one file may make this process hold -----------------------------------------------------------
# Every figure below is per file and is checked before the memory is taken.
MAX_PICKLE_BYTES = 64 * 2**20  # a data.pkl (or legacy main pickle) larger than this is refused
EXPANSION = 2  # zip entries read out of a file, and the tensors made from it, total <= EXPANSION * file size + SLACK
SLACK = 2**20
MAX_NESTING = 64  # containers nested deeper than this (a state dict nests 2-4 deep)
MAX_KEY_COST = 4096  # a tuple used as a dict key or set member may hold at most this many items, counted recursively
MAX_KEY_NESTING = (
    16  # ... nested at most this deep (CPython hashes nested tuples recursively, with no guard)
)
MAX_INT_BYTES = 16  # LONG1/LONG4/LONG integers: 128 bits (the legacy magic number needs 77)
MAX_NDIM = 32
MAX_LINE = 2**16  # text opcodes (protocol 0): one argument line
_INT64 = 2**63
_UINT = {2: struct.Struct("<H"), 4: struct.Struct("<I"), 8: struct.Struct("<Q")}
_KEY = re.compile(r"[\w.\-]{1,128}")


def _clip(text: Any, limit: int = 80) -> str:
    """Something from the file, fit to quote in a message (no control characters, no megabytes)."""
    if isinstance(text, str) and text.isprintable() and len(text) <= limit:
        return text
    shown = repr(text[:limit] if isinstance(text, (str, bytes)) else type(text).__name__)
    return shown + ("..." if isinstance(text, (str, bytes)) and len(text) > limit else "")


class _Budget:
    """A byte allowance; ``take`` refuses, naming what asked, once it would be exceeded."""

    def __init__(self, limit: int, source: str, what: str):
        self.left = limit
        self.limit = limit
        self.source = source
        self.what = what

    def take(self, nbytes: int, purpose: str) -> None:
        if nbytes > self.left:
            raise CheckpointError(
                f"{self.source}: {purpose} needs {nbytes} bytes, which would take the {self.what} past "
                f"its bound of {self.limit} bytes (a damaged file or a decompression/expansion bomb)"
            )
        self.left -= nbytes


class _Global:
    """A name the file referred to (GLOBAL/STACK_GLOBAL). Made fresh for every pickle and never handed to Python:
    the machine below dispatches on ``kind``, so nothing a file does to it can reach the next file."""

    __slots__ = ("kind", "qualname")

    def __init__(self, kind: str, qualname: str):
        self.kind = kind
        self.qualname = qualname


class _Storage:
    """A storage referenced by one file's pickle; its bytes are attached once they have been read and checked."""

    __slots__ = ("dtype_name", "key", "numel", "data")

    def __init__(self, dtype_name: str, key: str, numel: int):
        self.dtype_name = dtype_name
        self.key = key
        self.numel = numel
        self.data: np.ndarray | None = None


class _StorageView:
    """Legacy storage view: ``numel`` elements of ``base`` from ``offset``."""

    __slots__ = ("base", "offset", "numel")

    def __init__(self, base: _Storage, offset: int, numel: int):
        self.base = base
        self.offset = offset
        self.numel = numel


class _PendingTensor:
    """A tensor whose every element address was checked against its storage (or view) when it was rebuilt."""

    __slots__ = ("storage", "start", "size", "stride")

    def __init__(self, storage: _Storage, start: int, size: tuple, stride: tuple):
        self.storage = storage
        self.start = start
        self.size = size
        self.stride = stride

    def materialise(self, budget: _Budget) -> np.ndarray:
        data = self.storage.data
        if data is None or data.size != self.storage.numel:
            raise CheckpointError(
                f"{budget.source}: storage {self.storage.key!r} was referenced but never read"
            )
        dtype = data.dtype
        count = math.prod(self.size)
        out_itemsize = 4 if self.storage.dtype_name == "BFloat16Storage" else dtype.itemsize
        budget.take(count * out_itemsize, f"tensor of size {self.size}")
        if count == 0:
            array = np.zeros(self.size, dtype)
        else:
            strides = tuple(
                s * dtype.itemsize if n > 1 else 0 for n, s in zip(self.size, self.stride)
            )
            array = np.lib.stride_tricks.as_strided(
                data[self.start :], shape=self.size, strides=strides, writeable=False
            ).copy()
        if self.storage.dtype_name == "BFloat16Storage":
            array = (array.astype(np.uint32) << 16).view(np.float32)
        return array


# (module, name) -> what the machine does with it. Nothing outside this table is ever looked up, let alone imported.
_ALLOWED: dict[tuple[str, str], str] = {
    ("torch._utils", "_rebuild_tensor_v2"): "rebuild_tensor",
    ("torch._utils", "_rebuild_tensor"): "rebuild_tensor",
    ("torch._utils", "_rebuild_parameter"): "rebuild_parameter",
    ("torch._utils", "_rebuild_parameter_with_state"): "rebuild_parameter",
    ("collections", "OrderedDict"): "OrderedDict",
    ("builtins", "set"): "set",
    ("builtins", "frozenset"): "frozenset",
    ("builtins", "tuple"): "tuple",
    ("builtins", "list"): "list",
    ("builtins", "dict"): "dict",
    ("torch", "Size"): "Size",
}
for _name in _STORAGE_DTYPES:
    _ALLOWED[("torch", _name)] = "storage:" + _name

_PLAIN_KEYS = (str, int, float, bool, bytes, type(None))
_DICTS = (dict, collections.OrderedDict)
_SEQUENCES = (list, tuple)
_UNSAFE_OPS = {
    ord("i"): "INST",
    ord("o"): "OBJ",
    0x81: "NEWOBJ",
    0x92: "NEWOBJ_EX",
    0x82: "EXT1",
    0x83: "EXT2",
    0x84: "EXT4",
}


class _PickleMachine:
    """A pickle interpreter for the opcodes ``torch.save`` emits (protocols 0-5), written for untrusted input.

    Unlike :class:`pickle.Unpickler` it builds only plain containers, strings, numbers and inert stand-ins; it
    never calls a Python callable named by the file (REDUCE dispatches to the handful of rebuilds in ``_ALLOWED``),
    never applies BUILD/SETITEM/APPEND to anything but the file's own plain containers, refuses the opcodes that
    instantiate classes (INST, OBJ, NEWOBJ, NEWOBJ_EX, EXT*), and bounds integer sizes, dict-key nesting, the
    number of elements copied by REDUCE and every length against the bytes actually present.
    """

    def __init__(self, data: bytes, source: str, what: str, start: int = 0, end: int | None = None):
        self.data = data
        self.source = source
        self.what = what
        self.pos = start
        self.end = len(data) if end is None else end
        self.storages: dict[str, _Storage] = {}
        self._globals: dict[tuple[str, str], _Global] = {}
        self._key_costs: dict[int, tuple[Any, int, int]] = {}
        # elements REDUCE may copy (list(x), dict(x)...), and sets (4 units each: a set is ~220 bytes): what the
        # pickle's own bytes allow, so the machine holds under 100 bytes per pickle byte (worst: EMPTY_DICT, 72)
        self._copy_budget = (self.end - start) + 4096
        self._clipped = False
        self._op_pos = start

    # -- errors and raw reads --------------------------------------------------------------------------------
    def error(self, problem: str, unsafe: bool = False) -> CheckpointError:
        cls = UnsafeCheckpointError if unsafe else CheckpointError
        return cls(f"{self.source}: {self.what} at byte {self._op_pos}: {problem}")

    def _take(self, n: int) -> bytes:
        if n < 0:
            raise self.error(f"negative length {n}")
        if n > self.end - self.pos:
            raise self.error(
                f"needs {n} bytes, only {self.end - self.pos} remain (truncated or damaged)"
            )
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def _uint(self, n: int) -> int:
        pos = self.pos
        if n > self.end - pos:
            raise self.error(
                f"needs {n} bytes, only {self.end - pos} remain (truncated or damaged)"
            )
        self.pos = pos + n
        return self.data[pos] if n == 1 else _UINT[n].unpack_from(self.data, pos)[0]

    def _line(self) -> bytes:
        stop = self.data.find(b"\n", self.pos, min(self.end, self.pos + MAX_LINE))
        if stop < 0:
            raise self.error("text argument without its newline (truncated, or longer than 64 KiB)")
        line = self.data[self.pos : stop]
        self.pos = stop + 1
        return line

    def _text(self, raw: bytes, encoding: str = "utf-8") -> str:
        try:
            return raw.decode(encoding, "surrogatepass" if encoding == "utf-8" else "strict")
        except UnicodeDecodeError as exc:
            raise self.error(f"undecodable string ({exc.reason})") from None

    def _int_text(self, line: bytes, long: bool = False) -> int:
        if long and line.endswith(b"L"):
            line = line[:-1]
        if len(line) > 2 * MAX_INT_BYTES + 8:
            raise self.error(f"integer of {len(line)} digits (more than {MAX_INT_BYTES * 8} bits)")
        try:
            return int(line)
        except ValueError:
            raise self.error(f"malformed integer {_clip(line)}") from None

    def _long(self, n: int) -> int:
        if n > MAX_INT_BYTES:
            raise self.error(f"integer of {n} bytes (at most {MAX_INT_BYTES} are accepted)")
        return int.from_bytes(self._take(n), "little", signed=True)

    # -- the stack ---------------------------------------------------------------------------------------------
    def _pop(self):
        if len(self.stack) <= (self.marks[-1] if self.marks else 0):
            raise self.error("stack underflow")
        return self.stack.pop()

    def _top(self):
        if len(self.stack) <= (self.marks[-1] if self.marks else 0):
            raise self.error("stack underflow")
        return self.stack[-1]

    def _pop_mark(self) -> list:
        if not self.marks:
            raise self.error("no MARK on the stack")
        fence = self.marks.pop()
        items = self.stack[fence:]
        del self.stack[fence:]
        return items

    def _memo_get(self, index: int):
        try:
            return self.memo[index]
        except KeyError:
            raise self.error(f"memo entry {index} was never stored") from None

    # -- checks on what the file builds ----------------------------------------------------------------------
    def _check_key(self, key) -> None:
        """Dict keys and set members: plain scalars or tuples of them, cheap and shallow to hash and compare."""
        if type(key) in _PLAIN_KEYS:
            return
        self._key_cost(key, 0)

    def _key_cost(self, key, depth: int) -> int:
        if type(key) in _PLAIN_KEYS:
            return 1
        if type(key) not in (tuple, frozenset):
            raise self.error(f"a {type(key).__name__} used as a dict key or set member")
        known = self._key_costs.get(id(key))
        if known is not None and known[0] is key:
            cost, height = known[1], known[2]
        else:
            if depth >= MAX_KEY_NESTING:
                raise self.error(f"dict key or set member nested deeper than {MAX_KEY_NESTING}")
            cost, height = 1, 0
            for item in key:
                cost += self._key_cost(item, depth + 1)
                if type(item) in (tuple, frozenset):
                    height = max(height, self._key_costs[id(item)][2] + 1)
                if cost > MAX_KEY_COST:
                    raise self.error(f"dict key or set member holds more than {MAX_KEY_COST} items")
            self._key_costs[id(key)] = (key, cost, height)
        if depth + height >= MAX_KEY_NESTING:
            raise self.error(f"dict key or set member nested deeper than {MAX_KEY_NESTING}")
        return cost

    def _copy(self, items, what: str):
        self._copy_budget -= len(items)
        if self._copy_budget < 0:
            raise self.error(
                f"{what} makes more objects than the pickle's size allows (an expansion bomb)"
            )
        return items

    def _new_set(self, items, frozen: bool):
        for item in items:
            self._check_key(item)
        self._copy(range(4), "a set")
        return frozenset(items) if frozen else set(items)

    def _items_of(self, arg, what: str) -> list:
        if type(arg) in _SEQUENCES or type(arg) in (set, frozenset):
            return self._copy(list(arg), what)
        if type(arg) in _DICTS:
            return self._copy(list(arg), what)
        raise self.error(f"{what} expects a list, tuple or set, got {type(arg).__name__}")

    def _int_arg(self, value, what: str, low: int = 0, high: int = _INT64 - 1) -> int:
        if type(value) is not int or not low <= value <= high:
            shown = (
                value if type(value) is int and value.bit_length() < 80 else type(value).__name__
            )
            raise self.error(f"{what} must be an integer in [{low}, {high}], got {shown}")
        return value

    # -- the opcodes that name or call things --------------------------------------------------------------
    def _global(self, module: str, name: str) -> _Global:
        found = self._globals.get((module, name))
        if found is not None:
            return found
        kind = _ALLOWED.get((module, name))
        if kind is None:
            hint = ""
            if not module.startswith(("builtins", "os", "posix", "subprocess", "sys", "torch")):
                hint = (
                    " This looks like a whole pickled Python object (for example torch.save(model)); only state"
                    " dicts of tensors are read. Re-save it with torch.save(model.state_dict(), path)."
                )
            raise UnsafeCheckpointError(
                f"{self.source}: refusing to load {_clip(module)}.{_clip(name)}: only tensor rebuild functions, "
                f"storage classes and plain containers are allowed, and nothing from the file was executed.{hint}"
            )
        found = self._globals[(module, name)] = _Global(kind, f"{module}.{name}")
        return found

    def _persistent(self, pid) -> _Storage | _StorageView:
        if not (type(pid) is tuple and len(pid) in (5, 6) and pid[0] == "storage"):
            shown = f"a {len(pid)}-tuple" if type(pid) is tuple else f"a {type(pid).__name__}"
            raise self.error(
                f"unexpected persistent id ({shown}); expected ('storage', class, key, location, numel)"
            )
        storage_class, key, location, numel = pid[1:5]
        if type(storage_class) is not _Global or not storage_class.kind.startswith("storage:"):
            raise self.error(
                f"persistent id names a storage of unknown class {type(storage_class).__name__}"
            )
        if type(key) is not str or not _KEY.fullmatch(key):
            raise self.error(f"storage key {_clip(key)} is not a short name")
        if type(location) is not str:
            raise self.error(f"storage location is a {type(location).__name__}, expected a string")
        numel = self._int_arg(numel, f"element count of storage {key}")
        dtype_name = storage_class.kind[len("storage:") :]
        storage = self.storages.get(key)
        if storage is None:
            storage = self.storages[key] = _Storage(dtype_name, key, numel)
        elif (storage.dtype_name, storage.numel) != (dtype_name, numel):
            raise self.error(
                f"storage {key} is referenced as {storage.numel} x {storage.dtype_name} and as "
                f"{numel} x {dtype_name}"
            )
        view = pid[5] if len(pid) == 6 else None
        if view is None:
            return storage
        if not (type(view) is tuple and len(view) == 3):
            raise self.error("storage view metadata is not a (key, offset, size) tuple")
        offset = self._int_arg(view[1], f"view offset into storage {key}", 0, numel)
        size = self._int_arg(view[2], f"view size of storage {key}", 0, numel - offset)
        return _StorageView(storage, offset, size)

    def _rebuild_tensor(self, args: tuple) -> _PendingTensor:
        if not 4 <= len(args) <= 7:
            raise self.error(f"tensor rebuild takes 4 to 7 arguments, got {len(args)}")
        storage, offset, size, stride = args[:4]
        if type(storage) is _StorageView:
            base, view_offset, view_numel = storage.base, storage.offset, storage.numel
        elif type(storage) is _Storage:
            base, view_offset, view_numel = storage, 0, storage.numel
        else:
            raise self.error(f"tensor rebuild expected a storage, got {type(storage).__name__}")
        offset = self._int_arg(offset, "tensor storage offset")
        if type(size) is not tuple or type(stride) is not tuple or len(size) != len(stride):
            raise self.error("tensor size and stride must be tuples of the same length")
        if len(size) > MAX_NDIM:
            raise self.error(f"tensor of {len(size)} dimensions (at most {MAX_NDIM})")
        size = tuple(self._int_arg(n, "tensor size", 0, 2**31 - 1) for n in size)
        stride = tuple(self._int_arg(s, "tensor stride", -(2**48), 2**48) for s in stride)
        count = math.prod(size)
        if math.prod(max(n, 1) for n in size) > 2**40:  # numpy refuses such shapes even when empty
            raise self.error(f"tensor of size {size} is too large, even empty")
        if count:
            low = offset + sum((n - 1) * s for n, s in zip(size, stride) if s < 0)
            high = offset + sum((n - 1) * s for n, s in zip(size, stride) if s > 0)
            if low < 0 or high >= view_numel:
                raise self.error(
                    f"tensor of size {size}, stride {stride} at offset {offset} addresses elements "
                    f"{low}..{high}, outside its storage {base.key} of {view_numel} elements"
                )
            if count > view_numel:
                raise self.error(
                    f"tensor of size {size} has {count} elements, more than its storage {base.key} "
                    f"holds ({view_numel}); overlapping or zero strides are not accepted"
                )
        return _PendingTensor(base, view_offset + offset, size, stride)

    def _reduce(self, func, args):
        if type(func) is not _Global:
            raise self.error(f"REDUCE on a {type(func).__name__}, which is not an allowed callable")
        if type(args) is not tuple:
            raise self.error(f"REDUCE arguments are a {type(args).__name__}, expected a tuple")
        kind = func.kind
        if kind == "rebuild_tensor":
            return self._rebuild_tensor(args)
        if kind == "rebuild_parameter":
            if not 1 <= len(args) <= 4 or type(args[0]) is not _PendingTensor:
                raise self.error("parameter rebuild expects a tensor and up to three flags")
            return args[0]
        if kind.startswith("storage:"):
            raise self.error(f"{func.qualname} is a storage class, not a callable")
        if len(args) > 1:
            raise self.error(f"{func.qualname} takes at most one argument, got {len(args)}")
        if kind in ("OrderedDict", "dict"):
            out = collections.OrderedDict() if kind == "OrderedDict" else {}
            if args:
                arg = args[0]
                if type(arg) in _DICTS:
                    pairs = self._copy(list(arg.items()), func.qualname)
                else:
                    pairs = self._items_of(arg, func.qualname)
                for pair in pairs:
                    if type(pair) not in _SEQUENCES or len(pair) != 2:
                        raise self.error(f"{func.qualname} expects (key, value) pairs")
                    self._check_key(pair[0])
                    out[pair[0]] = pair[1]
            return out
        items = self._items_of(args[0], func.qualname) if args else []
        if kind in ("set", "frozenset"):
            return self._new_set(items, frozen=kind == "frozenset")
        if kind == "list":
            return items
        if kind == "Size":
            for n in items:
                self._int_arg(n, "torch.Size entry", -_INT64, _INT64 - 1)
        if kind in ("tuple", "Size"):
            return tuple(items)
        raise self.error(f"{func.qualname} cannot be called")

    # -- the interpreter -------------------------------------------------------------------------------------
    def run(self) -> tuple[Any, int]:
        """Interpret one pickle; returns the object and the position just after its STOP."""
        if self.end - self.pos > MAX_PICKLE_BYTES:
            self.end = self.pos + MAX_PICKLE_BYTES
            self._clipped = True
        self.stack: list = []
        self.marks: list[int] = []
        self.memo: dict[int, Any] = {}
        stack, push, memo = self.stack, self.stack.append, self.memo
        data = self.data
        while True:
            if self.pos >= self.end:
                raise self.error(
                    f"pickle longer than the bound of {MAX_PICKLE_BYTES} bytes"
                    if self._clipped
                    else "pickle ends without STOP (truncated?)"
                )
            self._op_pos = self.pos
            op = data[self.pos]
            self.pos += 1
            if op == 0x72:  # LONG_BINPUT
                memo[self._uint(4)] = self._top()
            elif op == 0x68:  # BINGET
                push(self._memo_get(self._uint(1)))
            elif op == 0x6A:  # LONG_BINGET
                push(self._memo_get(self._uint(4)))
            elif op == 0x71:  # BINPUT
                memo[self._uint(1)] = self._top()
            elif op == 0x94:  # MEMOIZE
                memo[len(memo)] = self._top()
            elif op == 0x4B:  # BININT1
                push(self._uint(1))
            elif op == 0x4D:  # BININT2
                push(self._uint(2))
            elif op == 0x4A:  # BININT
                push(int.from_bytes(self._take(4), "little", signed=True))
            elif op == 0x58:  # BINUNICODE
                push(self._text(self._take(self._uint(4))))
            elif op == 0x8C:  # SHORT_BINUNICODE
                push(self._text(self._take(self._uint(1))))
            elif op == 0x8D:  # BINUNICODE8
                push(self._text(self._take(self._uint(8))))
            elif op == 0x28:  # MARK
                self.marks.append(len(stack))
            elif op == 0x74:  # TUPLE
                push(tuple(self._pop_mark()))
            elif op == 0x29:  # EMPTY_TUPLE
                push(())
            elif op == 0x85:  # TUPLE1
                push((self._pop(),))
            elif op == 0x86:  # TUPLE2
                b = self._pop()
                push((self._pop(), b))
            elif op == 0x87:  # TUPLE3
                c = self._pop()
                b = self._pop()
                push((self._pop(), b, c))
            elif op == 0x52:  # REDUCE
                args = self._pop()
                push(self._reduce(self._pop(), args))
            elif op == 0x51:  # BINPERSID
                push(self._persistent(self._pop()))
            elif op == 0x50:  # PERSID
                push(self._persistent(self._text(self._line(), "ascii")))
            elif op == 0x89:  # NEWFALSE
                push(False)
            elif op == 0x88:  # NEWTRUE
                push(True)
            elif op == 0x4E:  # NONE
                push(None)
            elif op == 0x7D:  # EMPTY_DICT
                push({})
            elif op == 0x5D:  # EMPTY_LIST
                push([])
            elif op == 0x8F:  # EMPTY_SET
                push(self._new_set((), frozen=False))
            elif op == 0x73:  # SETITEM
                value = self._pop()
                key = self._pop()
                self._setitems(self._top(), [key, value])
            elif op == 0x75:  # SETITEMS
                items = self._pop_mark()
                self._setitems(self._top(), items)
            elif op == 0x61:  # APPEND
                value = self._pop()
                self._appends(self._top(), [value])
            elif op == 0x65:  # APPENDS
                items = self._pop_mark()
                self._appends(self._top(), items)
            elif op == 0x90:  # ADDITEMS
                items = self._pop_mark()
                target = self._top()
                if type(target) is not set:
                    raise self.error(f"ADDITEMS on a {type(target).__name__}, expected a set")
                for item in items:
                    self._check_key(item)
                target.update(items)
            elif op == 0x91:  # FROZENSET
                push(self._new_set(self._pop_mark(), frozen=True))
            elif op == 0x6C:  # LIST
                push(self._pop_mark())
            elif op == 0x64:  # DICT
                target: dict = {}
                self._setitems(target, self._pop_mark())
                push(target)
            elif op == 0x62:  # BUILD
                state = self._pop()
                target = self._top()
                if type(target) not in _DICTS or not (state is None or type(state) in _DICTS):
                    raise self.error(
                        f"BUILD sets state on a {type(target).__name__}; only the attributes of a plain "
                        "dict (torch's state_dict metadata) are accepted, and they are dropped"
                    )
            elif op == 0x63:  # GLOBAL
                module = self._text(self._line())
                push(self._global(module, self._text(self._line())))
            elif op == 0x93:  # STACK_GLOBAL
                name = self._pop()
                module = self._pop()
                if type(module) is not str or type(name) is not str:
                    raise self.error("STACK_GLOBAL expects two strings")
                push(self._global(module, name))
            elif op == 0x80:  # PROTO
                version = self._uint(1)
                if version > 5:
                    raise self.error(f"pickle protocol {version} (at most 5 is known)")
            elif op == 0x95:  # FRAME
                self._uint(8)
            elif op == 0x2E:  # STOP
                if len(stack) != 1 or self.marks:
                    raise self.error(
                        f"STOP with {len(stack)} objects and {len(self.marks)} marks on the stack"
                    )
                return stack[0], self.pos
            elif op == 0x47:  # BINFLOAT
                push(struct.unpack(">d", self._take(8))[0])
            elif op == 0x46:  # FLOAT
                try:
                    push(float(self._line()))
                except ValueError:
                    raise self.error("malformed float") from None
            elif op == 0x49:  # INT
                line = self._line()
                push(
                    {b"00": False, b"01": True}.get(line)
                    if line in (b"00", b"01")
                    else self._int_text(line)
                )
            elif op == 0x4C:  # LONG
                push(self._int_text(self._line(), long=True))
            elif op == 0x8A:  # LONG1
                push(self._long(self._uint(1)))
            elif op == 0x8B:  # LONG4
                push(self._long(int.from_bytes(self._take(4), "little", signed=True)))
            elif op == 0x42:  # BINBYTES
                push(self._take(self._uint(4)))
            elif op == 0x43:  # SHORT_BINBYTES
                push(self._take(self._uint(1)))
            elif op == 0x8E:  # BINBYTES8
                push(self._take(self._uint(8)))
            elif op == 0x96:  # BYTEARRAY8
                push(bytearray(self._take(self._uint(8))))
            elif op == 0x54:  # BINSTRING
                push(self._text(self._take(int.from_bytes(self._take(4), "little", signed=True))))
            elif op == 0x55:  # SHORT_BINSTRING
                push(self._text(self._take(self._uint(1))))
            elif op == 0x53:  # STRING
                line = self._line()
                if len(line) < 2 or line[0] != line[-1] or line[:1] not in (b"'", b'"'):
                    raise self.error("STRING argument is not quoted")
                try:
                    push(self._text(codecs.escape_decode(line[1:-1])[0]))
                except ValueError:
                    raise self.error("malformed STRING escape") from None
            elif op == 0x56:  # UNICODE
                push(self._text(self._line(), "raw-unicode-escape"))
            elif op == 0x70:  # PUT
                memo[self._int_text(self._line())] = self._top()
            elif op == 0x67:  # GET
                push(self._memo_get(self._int_text(self._line())))
            elif op == 0x30:  # POP
                if self.marks and self.marks[-1] == len(stack):
                    self.marks.pop()
                else:
                    self._pop()
            elif op == 0x31:  # POP_MARK
                self._pop_mark()
            elif op == 0x32:  # DUP
                push(self._top())
            elif op in _UNSAFE_OPS:
                raise self.error(
                    f"opcode {_UNSAFE_OPS[op]} instantiates a class or uses the extension registry; "
                    "torch.save never writes it and nothing from the file was executed",
                    unsafe=True,
                )
            elif op in (0x97, 0x98):
                raise self.error("out-of-band pickle buffers (protocol 5) are not supported")
            else:
                raise self.error(
                    f"unknown pickle opcode 0x{op:02x} (not a torch checkpoint, or damaged)"
                )

    def _setitems(self, target, items: list) -> None:
        if type(target) not in _DICTS:
            raise self.error(f"SETITEM on a {type(target).__name__}, expected a dict")
        if len(items) % 2:
            raise self.error("SETITEMS with an odd number of items")
        for i in range(0, len(items), 2):
            self._check_key(items[i])
            target[items[i]] = items[i + 1]

    def _appends(self, target, items: list) -> None:
        if type(target) is not list:
            raise self.error(f"APPEND on a {type(target).__name__}, expected a list")
        target.extend(items)


def _materialise(obj, budget: _Budget, memo: dict, depth: int = 0):
    """The unpickled structure with every pending tensor read out; shared objects stay shared, at most once each."""
    kind = type(obj)
    if kind in _PLAIN_KEYS or kind in (set, frozenset, bytearray):
        return obj
    if depth > MAX_NESTING:
        raise CheckpointError(f"{budget.source}: objects nested deeper than {MAX_NESTING}")
    known = memo.get(id(obj))
    if known is not None:
        if known[1] is None:
            raise CheckpointError(f"{budget.source}: a reference cycle through a tuple")
        return known[1]
    if kind is _PendingTensor:
        out = obj.materialise(budget)
    elif kind in _DICTS or kind is list:
        out = kind()
        memo[id(obj)] = (obj, out)
        if kind is list:
            out.extend(_materialise(v, budget, memo, depth + 1) for v in obj)
        else:
            for k, v in obj.items():
                out[k] = _materialise(v, budget, memo, depth + 1)
    elif kind is tuple:
        memo[id(obj)] = (obj, None)
        out = tuple(_materialise(v, budget, memo, depth + 1) for v in obj)
    else:
        what = (
            "a bare storage"
            if kind in (_Storage, _StorageView)
            else f"a reference to {obj.qualname}"
        )
        raise CheckpointError(f"{budget.source}: the checkpoint holds {what} outside any tensor")
    memo[id(obj)] = (obj, out)
    return out


def _read_zip(path: Path, source: str, file_size: int, tensor_budget: _Budget):
    read_budget = _Budget(EXPANSION * file_size + SLACK, source, "bytes read out of the zip")
    with zipfile.ZipFile(path) as archive:
        infos = archive.infolist()
        by_name: dict[str, zipfile.ZipInfo] = {}
        for info in infos:
            if info.filename in by_name:
                raise CheckpointError(f"{source}: zip entry {_clip(info.filename)} appears twice")
            by_name[info.filename] = info
        pickles = [n for n in by_name if n.count("/") == 1 and n.endswith("/data.pkl")]
        if len(pickles) != 1:
            raise CheckpointError(
                f"{source}: zip checkpoint must hold exactly one <top>/data.pkl, found "
                f"{[_clip(n) for n in pickles[:5]]}"
            )
        top = pickles[0].split("/")[0]

        def read_entry(info: zipfile.ZipInfo) -> bytes:
            read_budget.take(info.file_size, f"zip entry {_clip(info.filename)}")
            with archive.open(info) as f:
                raw = f.read(info.file_size + 1)
            if len(raw) != info.file_size:
                raise CheckpointError(
                    f"{source}: zip entry {_clip(info.filename)} holds {len(raw)} bytes, its header "
                    f"says {info.file_size}"
                )
            return raw

        byteorder = "little"
        if f"{top}/byteorder" in by_name:
            info = by_name[f"{top}/byteorder"]
            if info.file_size > 16:
                raise CheckpointError(f"{source}: byteorder entry of {info.file_size} bytes")
            byteorder = read_entry(info).decode("ascii", "replace").strip()
            if byteorder not in ("little", "big"):
                raise CheckpointError(
                    f"{source}: byteorder entry says {_clip(byteorder)!s}, expected 'little' or 'big'"
                )
        info = by_name[pickles[0]]
        if info.file_size > MAX_PICKLE_BYTES:
            raise CheckpointError(
                f"{source}: data.pkl of {info.file_size} bytes is beyond the bound of {MAX_PICKLE_BYTES} bytes"
            )
        pickled = read_entry(info)
        machine = _PickleMachine(pickled, source, "data.pkl")
        obj, end = machine.run()
        if end != len(pickled):
            raise CheckpointError(
                f"{source}: data.pkl has {len(pickled) - end} bytes after its STOP"
            )
        for storage in machine.storages.values():
            entry = f"{top}/data/{storage.key}"
            info = by_name.get(entry)
            if info is None:
                raise CheckpointError(f"{source}: storage entry {entry} is missing")
            dtype = _STORAGE_DTYPES[storage.dtype_name]
            if info.file_size != storage.numel * dtype.itemsize:
                raise CheckpointError(
                    f"{source}: storage entry {entry} holds {info.file_size} bytes, the pickle declares "
                    f"{storage.numel} elements of {storage.dtype_name} ({storage.numel * dtype.itemsize} bytes)"
                )
            raw = read_entry(info)
            if byteorder == "big":
                storage.data = np.frombuffer(raw, dtype.newbyteorder(">")).astype(dtype)
            else:
                storage.data = np.frombuffer(raw, dtype)
        return _materialise(obj, tensor_budget, {})


def _read_legacy(path: Path, source: str, tensor_budget: _Budget):
    raw = path.read_bytes()
    pos = 0

    def load(what: str):
        nonlocal pos
        machine = _PickleMachine(raw, source, what, pos)
        obj, pos = machine.run()
        return obj, machine.storages

    magic, _ = load("magic number")
    if type(magic) is not int or magic != LEGACY_MAGIC_NUMBER:
        raise CheckpointError(f"{source}: not a torch checkpoint (bad magic number)")
    protocol, _ = load("protocol version")
    if type(protocol) is not int or protocol != LEGACY_PROTOCOL_VERSION:
        raise CheckpointError(
            f"{source}: legacy protocol {_clip(protocol)}, expected {LEGACY_PROTOCOL_VERSION}"
        )
    sys_info, _ = load("sys info")
    if type(sys_info) not in _DICTS:
        raise CheckpointError(
            f"{source}: legacy sys-info is a {type(sys_info).__name__}, expected a dict"
        )
    if sys_info.get("little_endian", True) is not True:
        raise CheckpointError(f"{source}: big-endian legacy checkpoints are not supported")
    main, storages = load("main object")
    keys, _ = load("storage key list")
    if type(keys) is not list or not all(type(k) is str for k in keys):
        raise CheckpointError(f"{source}: storage key list missing after the main object")
    if len(set(keys)) != len(keys):
        raise CheckpointError(f"{source}: storage key list names a storage twice")
    if set(keys) != set(storages):
        missing = sorted(set(storages) - set(keys))[:3]
        extra = sorted(set(keys) - set(storages))[:3]
        raise CheckpointError(
            f"{source}: storage key list does not match the storages the pickle references "
            f"(never stored: {[_clip(k) for k in missing]}, never referenced: {[_clip(k) for k in extra]})"
        )
    for key in keys:
        storage = storages[key]
        if len(raw) - pos < 8:
            raise CheckpointError(f"{source}: file ends before storage {key} (truncated?)")
        numel = int.from_bytes(raw[pos : pos + 8], "little", signed=True)
        pos += 8
        if numel != storage.numel:
            raise CheckpointError(
                f"{source}: storage {key} holds {numel} elements by its header, the pickle declares "
                f"{storage.numel}"
            )
        dtype = _STORAGE_DTYPES[storage.dtype_name]
        nbytes = numel * dtype.itemsize
        if nbytes > len(raw) - pos:
            raise CheckpointError(
                f"{source}: storage {key} is truncated ({len(raw) - pos} of {nbytes} bytes)"
            )
        storage.data = np.frombuffer(raw, dtype, count=numel, offset=pos)
        pos += nbytes
    return _materialise(main, tensor_budget, {})


def load_checkpoint(path: str | Path, *, max_tensor_bytes: int | None = None) -> Any:
    """Read a torch checkpoint file into plain Python containers of numpy arrays, without torch.

    Nothing from the file is executed and nothing it does outlives the call. What one file may make the process
    hold is bounded by its own size: zip entries read out of it and the tensors made from it each total at most
    ``EXPANSION`` times the file size plus ``SLACK`` (``max_tensor_bytes`` lowers the second, for a caller that knows
    the model), and the pickle machine's objects grow with the pickle's bytes, not with what they claim.

    Raises:
        FileNotFoundError: the file does not exist.
        UnsafeCheckpointError: the pickle references something outside the allow-list (nothing was executed).
        CheckpointError: the file is not a torch checkpoint, is damaged, or exceeds a bound; the message names the
            file and the problem.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {source}")
    try:
        file_size = path.stat().st_size
        limit = EXPANSION * file_size + SLACK
        if max_tensor_bytes is not None:
            limit = min(limit, max_tensor_bytes)
        tensor_budget = _Budget(limit, source, "tensors made from the file")
        if zipfile.is_zipfile(path):
            return _read_zip(path, source, file_size, tensor_budget)
        with open(path, "rb") as f:
            head = f.read(262)
        if len(head) > 257 and head[257:262] == b"ustar":
            raise CheckpointError(
                f"{source}: tar-format checkpoints (torch < 0.4) are not supported"
            )
        return _read_legacy(path, source, tensor_budget)
    except CheckpointError:
        raise
    except (OSError, MemoryError) as exc:
        raise CheckpointError(f"{source}: could not be read ({type(exc).__name__}: {exc})") from exc
    except Exception as exc:  # noqa: BLE001 - untrusted input: every other failure is a damaged file
        raise CheckpointError(
            f"{source}: not a readable torch checkpoint ({type(exc).__name__}: {_clip(str(exc), 200)})"
        ) from exc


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
