"""Hand-made torch checkpoints for the reader tests: pickle opcodes written byte by byte, never with torch.

Every builder returns the opcode bytes of one object, so hostile variants are a one-line change of a good file.
"""

import io
import pickle
import struct
import zipfile

import numpy as np

OD = pickle.GLOBAL + b"collections\nOrderedDict\n"
REBUILD = pickle.GLOBAL + b"torch._utils\n_rebuild_tensor_v2\n"


def u(text: str) -> bytes:
    raw = text.encode()
    return pickle.BINUNICODE + struct.pack("<I", len(raw)) + raw


def i(n: int) -> bytes:
    if 0 <= n < 256:
        return pickle.BININT1 + bytes([n])
    if -(2**31) <= n < 2**31:
        return pickle.BININT + struct.pack("<i", n)
    raw = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return pickle.LONG1 + bytes([len(raw)]) + raw


def g(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def t(*items: bytes) -> bytes:
    return pickle.MARK + b"".join(items) + pickle.TUPLE


def call(func: bytes, *args: bytes) -> bytes:
    return func + t(*args) + pickle.REDUCE


def od() -> bytes:
    return OD + pickle.EMPTY_TUPLE + pickle.REDUCE


def pid(key="0", numel=6, cls="FloatStorage", location="cpu", view=None) -> bytes:
    parts = [u("storage"), g("torch", cls), u(key), u(location), i(numel)]
    if view is not None:
        parts.append(view)
    return t(*parts) + pickle.BINPERSID


def contiguous(size) -> tuple[int, ...]:
    stride, acc = [], 1
    for n in reversed(size):
        stride.insert(0, acc)
        acc *= n
    return tuple(stride)


def tensor(key="0", size=(2, 3), stride=None, offset=0, numel=6, cls="FloatStorage", storage=None):
    stride = contiguous(size) if stride is None else stride
    return call(
        REBUILD,
        pid(key, numel, cls) if storage is None else storage,
        i(offset),
        t(*map(i, size)),
        t(*map(i, stride)),
        pickle.NEWFALSE,
        od(),
    )


def state(entries: dict[str, bytes]) -> bytes:
    body = b"".join(u(k) + v for k, v in entries.items())
    return od() + pickle.MARK + body + pickle.SETITEMS


def pkl(body: bytes) -> bytes:
    return pickle.PROTO + b"\x02" + body + pickle.STOP


def write_zip(
    path,
    data_pkl: bytes,
    storages: dict[str, bytes],
    *,
    compression=zipfile.ZIP_STORED,
    byteorder: str | None = "little",
    top="archive",
    extra: dict[str, bytes] | None = None,
):
    with zipfile.ZipFile(path, "w", compression) as z:
        z.writestr(f"{top}/data.pkl", data_pkl)
        if byteorder is not None:
            z.writestr(f"{top}/byteorder", byteorder)
        for key, raw in storages.items():
            z.writestr(f"{top}/data/{key}", raw)
        z.writestr(f"{top}/version", "3\n")
        for name, raw in (extra or {}).items():
            z.writestr(name, raw)
    return path


def write_legacy(
    path,
    main_pkl: bytes,
    storages: dict[str, bytes],
    *,
    itemsize=4,
    keys=None,
    numel=None,
    sys_info=None,
    magic=0x1950A86A20F9469CFC6C,
):
    buf = io.BytesIO()
    pickle.dump(magic, buf, protocol=2)
    pickle.dump(1001, buf, protocol=2)
    pickle.dump(
        {"protocol_version": 1001, "little_endian": True} if sys_info is None else sys_info,
        buf,
        protocol=2,
    )
    buf.write(main_pkl)
    keys = sorted(storages) if keys is None else keys
    pickle.dump(keys, buf, protocol=2)
    for key in keys:
        raw = storages.get(key, b"")
        count = len(raw) // itemsize if numel is None else numel
        buf.write(struct.pack("<q", count))
        buf.write(raw)
    path.write_bytes(buf.getvalue())
    return path


def write(fmt: str, path, main_pkl: bytes, storages: dict[str, bytes], **kw):
    return (write_zip if fmt == "zip" else write_legacy)(path, main_pkl, storages, **kw)


W6 = np.arange(6, dtype=np.float32)
GOOD = pkl(state({"layer.weight": tensor()}))
