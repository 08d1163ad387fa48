"""Hostile checkpoints, crafted opcode by opcode in both formats: every one is refused with CheckpointError naming
the file and the problem, none crashes the process, runs code, reads outside the file or poisons the next file."""

import json
import os
import pickle
import re
import shutil
import struct
import subprocess
import sys
import textwrap
import zipfile

import numpy as np
import pytest
from conftest import require_shared
from reader_craft import (
    GOOD,
    OD,
    REBUILD,
    W6,
    call,
    g,
    i,
    od,
    pid,
    pkl,
    state,
    t,
    tensor,
    u,
    write,
    write_legacy,
    write_zip,
)

from weights_convert.torch_reader import CheckpointError, UnsafeCheckpointError, load_checkpoint

FORMATS = ["zip", "legacy"]


def refused(path, match: str, cls=CheckpointError) -> str:
    with pytest.raises(cls) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert str(path) in message, message
    assert re.search(match, message), message
    return message


def good_still_reads(tmp_path, fmt: str):
    path = write(fmt, tmp_path / f"good_after.{fmt}", GOOD, {"0": W6.tobytes()})
    np.testing.assert_array_equal(load_checkpoint(path)["layer.weight"], W6.reshape(2, 3))


# --- 1. strides, offsets and sizes: every element's address is checked, for any sign -----------------------------

BAD_VIEWS = {
    "stride -2**40 (segfaulted before)": dict(size=(2,), stride=(-(2**40),), offset=0),
    "negative stride below the start": dict(size=(3,), stride=(-1,), offset=1),
    "negative stride, offset in range": dict(size=(2, 3), stride=(-3, 1), offset=0),
    "negative offset": dict(size=(2,), stride=(1,), offset=-1),
    "offset past the end": dict(size=(1,), stride=(1,), offset=6),
    "huge offset": dict(size=(1,), stride=(1,), offset=2**62),
    "huge positive stride": dict(size=(2,), stride=(2**40,), offset=0),
    "stride one too far": dict(size=(2, 3), stride=(3, 2), offset=0),
    "zero stride amplifies 6 elements to 10**9": dict(size=(10**9,), stride=(0,), offset=0),
    "zero stride, small but larger than storage": dict(size=(7,), stride=(0,), offset=0),
    "overlapping strides, more elements than storage": dict(size=(4, 3), stride=(1, 1), offset=0),
    "negative size": dict(size=(-1, 6), stride=(6, 1), offset=0),
    "huge size": dict(size=(2**40,), stride=(1,), offset=0),
    "huge size times zero": dict(size=(0, 2**62), stride=(1, 1), offset=0),
    "empty but numpy-impossible": dict(size=(0, 2**31 - 1, 2**31 - 1), stride=(0, 0, 0), offset=0),
    "33 dimensions": dict(size=(1,) * 33, stride=(1,) * 33, offset=0),
    "size and stride lengths differ": dict(size=(2, 3), stride=(3,), offset=0),
    "stride beyond int64": dict(size=(2,), stride=(2**70,), offset=0),
}


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("case", list(BAD_VIEWS))
def test_out_of_storage_views_are_refused(tmp_path, fmt, case):
    path = write(
        fmt,
        tmp_path / f"view.{fmt}",
        pkl(state({"w": tensor(**BAD_VIEWS[case])})),
        {"0": W6.tobytes()},
    )
    refused(
        path,
        r"outside its storage|more than its storage|tensor (size|stride|storage offset)|dimensions|same length|too large",
    )


@pytest.mark.parametrize("fmt", FORMATS)
def test_in_bounds_views_read_the_right_elements(tmp_path, fmt):
    views = {
        "t": tensor(size=(3, 2), stride=(1, 3)),  # a transpose
        "rev": tensor(size=(3,), stride=(-1,), offset=5),  # negative stride that stays inside
        "rows": tensor(size=(2, 3), stride=(-3, 1), offset=3),
        "scalar": tensor(size=(), stride=(), offset=4),
        "empty": tensor(size=(0, 5), stride=(5, 1), offset=0),
        "last": tensor(
            size=(1, 1), stride=(2**40, -(2**40)), offset=5
        ),  # strides of size-1 dims are never used
    }
    path = write(fmt, tmp_path / f"views.{fmt}", pkl(state(views)), {"0": W6.tobytes()})
    out = load_checkpoint(path)
    np.testing.assert_array_equal(out["t"], W6.reshape(2, 3).T)
    np.testing.assert_array_equal(out["rev"], [5, 4, 3])
    np.testing.assert_array_equal(out["rows"], [[3, 4, 5], [0, 1, 2]])
    assert out["scalar"].shape == () and out["scalar"] == 4
    assert out["empty"].shape == (0, 5)
    assert out["last"].shape == (1, 1) and out["last"][0, 0] == 5
    assert all(v.flags.owndata and v.flags.writeable for v in out.values())


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    "bad",
    [
        t(i(2), u("3")),  # a string in a size
        t(i(2), pickle.NEWTRUE),  # a bool is not a size
        t(i(2), pickle.BINFLOAT + struct.pack(">d", 3.0)),
        pickle.NONE,
        u("(2, 3)"),
    ],
    ids=["str", "bool", "float", "none", "string"],
)
def test_sizes_of_the_wrong_type_are_refused(tmp_path, fmt, bad):
    body = call(REBUILD, pid(), i(0), bad, t(i(3), i(1)), pickle.NEWFALSE, od())
    path = write(fmt, tmp_path / f"size.{fmt}", pkl(state({"w": body})), {"0": W6.tobytes()})
    refused(path, r"tensor size|same length")


# --- 2. element counts that do not match, storages that do not exist ---------------------------------------------


@pytest.mark.parametrize("fmt", FORMATS)
def test_storage_shorter_than_declared(tmp_path, fmt):
    path = write(fmt, tmp_path / f"short.{fmt}", GOOD, {"0": W6[:5].tobytes()})
    refused(path, r"declares|pickle declares|truncated")


def test_zip_storage_longer_than_declared(tmp_path):
    path = write_zip(tmp_path / "long.zip", GOOD, {"0": np.arange(7, dtype=np.float32).tobytes()})
    refused(path, r"holds 28 bytes, the pickle declares 6 elements")


def test_zip_storage_not_a_whole_number_of_elements(tmp_path):
    path = write_zip(tmp_path / "odd.zip", GOOD, {"0": W6.tobytes()[:-1]})
    refused(path, r"holds 23 bytes")


def test_legacy_header_count_differs_from_the_pickle(tmp_path):
    path = write_legacy(tmp_path / "n.pth", GOOD, {"0": W6.tobytes()}, numel=5)
    refused(path, r"holds 5 elements by its header, the pickle declares 6")
    path = write_legacy(tmp_path / "huge.pth", GOOD, {"0": W6.tobytes()}, numel=2**60)
    refused(path, r"header")


@pytest.mark.parametrize("fmt", FORMATS)
def test_missing_storage(tmp_path, fmt):
    path = write(
        fmt, tmp_path / f"missing.{fmt}", pkl(state({"w": tensor(key="7")})), {"0": W6.tobytes()}
    )
    refused(path, r"storage entry archive/data/7 is missing|does not match")


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    "second",
    [dict(numel=12), dict(cls="DoubleStorage", numel=3)],
    ids=["count", "class"],
)
def test_one_key_two_declarations(tmp_path, fmt, second):
    body = state({"a": tensor(), "b": tensor(size=(3,), **second)})
    path = write(fmt, tmp_path / f"twice.{fmt}", pkl(body), {"0": W6.tobytes()})
    refused(path, r"storage 0 is referenced as 6 x FloatStorage and as")


def test_legacy_key_list_mismatches(tmp_path):
    raw = {"0": W6.tobytes()}
    refused(
        write_legacy(tmp_path / "dup.pth", GOOD, raw, keys=["0", "0"]), r"names a storage twice"
    )
    refused(
        write_legacy(tmp_path / "extra.pth", GOOD, raw, keys=["0", "9"]),
        r"never referenced: \['9'\]",
    )
    refused(write_legacy(tmp_path / "none.pth", GOOD, raw, keys=[]), r"never stored: \['0'\]")
    refused(write_legacy(tmp_path / "ints.pth", GOOD, raw, keys=[0]), r"key list")


@pytest.mark.parametrize(
    "view",
    [
        t(u("v"), i(4), i(3)),  # 4 + 3 > 6
        t(u("v"), i(-1), i(2)),
        t(u("v"), i(0)),
        u("v"),
    ],
    ids=["past-end", "negative", "short", "string"],
)
def test_legacy_storage_views_are_checked(tmp_path, view):
    body = state({"w": tensor(storage=pid(view=view), size=(1,))})
    refused(write_legacy(tmp_path / "view.pth", pkl(body), {"0": W6.tobytes()}), r"view")


def test_legacy_storage_view_bounds_the_tensor(tmp_path):
    inside = state({"w": tensor(storage=pid(view=t(u("v"), i(2), i(3))), size=(3,), offset=0)})
    out = load_checkpoint(write_legacy(tmp_path / "view.pth", pkl(inside), {"0": W6.tobytes()}))
    np.testing.assert_array_equal(out["w"], [2, 3, 4])
    past = state({"w": tensor(storage=pid(view=t(u("v"), i(2), i(3))), size=(3,), offset=1)})
    refused(
        write_legacy(tmp_path / "past.pth", pkl(past), {"0": W6.tobytes()}),
        r"outside its storage 0 of 3",
    )


# --- 3. state injection: nothing the file does outlives it, nothing outside its own containers changes -----------

INJECTIONS = {
    "BUILD on a storage class": g("torch", "FloatStorage")
    + pickle.EMPTY_DICT
    + u("name")
    + u("DoubleStorage")
    + pickle.SETITEM
    + pickle.BUILD,
    "BUILD slot state on a rebuild function": REBUILD
    + t(pickle.NONE, pickle.EMPTY_DICT + u("__defaults__") + t(i(1)) + pickle.SETITEM)
    + pickle.BUILD,
    "BUILD on OrderedDict itself": OD
    + pickle.EMPTY_DICT
    + u("fromkeys")
    + i(1)
    + pickle.SETITEM
    + pickle.BUILD,
    "BUILD on a tensor": tensor()
    + pickle.EMPTY_DICT
    + u("size")
    + t(i(1))
    + pickle.SETITEM
    + pickle.BUILD,
    "BUILD on a storage": pid()
    + pickle.EMPTY_DICT
    + u("numel")
    + i(99)
    + pickle.SETITEM
    + pickle.BUILD,
    "BUILD with a non-dict state": od() + i(3) + pickle.BUILD,
    "SETITEM on a storage class": g("torch", "FloatStorage") + u("name") + u("x") + pickle.SETITEM,
    "SETITEM on a tensor": tensor() + i(0) + i(1) + pickle.SETITEM,
    "APPEND to a rebuild function": REBUILD + i(1) + pickle.APPEND,
    "APPENDS to a dict": pickle.EMPTY_DICT + pickle.MARK + i(1) + pickle.APPENDS,
    "ADDITEMS to a list": pickle.EMPTY_LIST + pickle.MARK + i(1) + pickle.ADDITEMS,
    "SETITEMS with an odd count": pickle.EMPTY_DICT + pickle.MARK + i(1) + pickle.SETITEMS,
}


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("case", list(INJECTIONS))
def test_state_injection_is_refused_and_leaves_nothing_behind(tmp_path, fmt, case):
    body = t(INJECTIONS[case], state({"w": tensor()}))
    path = write(fmt, tmp_path / f"inject.{fmt}", pkl(body), {"0": W6.tobytes()})
    refused(path, r"BUILD|SETITEM|APPEND|ADDITEMS|odd number")
    good_still_reads(tmp_path, fmt)


# --- 4. REDUCE on allowed callables with odd arguments ---------------------------------------------------------

ODD_CALLS = {
    "OrderedDict(5)": call(OD, i(5)),
    "OrderedDict([(1,)])": call(OD, pickle.EMPTY_LIST + t(i(1)) + pickle.APPEND),
    "OrderedDict(a, b)": call(OD, pickle.EMPTY_LIST, pickle.EMPTY_LIST),
    "set([[]])": call(g("builtins", "set"), pickle.EMPTY_LIST + pickle.EMPTY_LIST + pickle.APPEND),
    "frozenset({tensor})": call(g("builtins", "frozenset"), t(tensor())),
    "tuple(None)": call(g("builtins", "tuple"), pickle.NONE),
    "list('abc')": call(g("builtins", "list"), u("abc")),
    "dict with a list key": call(g("builtins", "dict"), t(t(pickle.EMPTY_LIST, i(1)))),
    "torch.Size(['a'])": call(g("torch", "Size"), t(u("a"))),
    "rebuild with 3 args": call(REBUILD, pid(), i(0), t(i(6))),
    "rebuild with 8 args": call(REBUILD, pid(), i(0), t(i(6)), t(i(1)), *[pickle.NONE] * 4),
    "rebuild on an int": call(REBUILD, i(5), i(0), t(i(6)), t(i(1))),
    "rebuild on a string key": call(REBUILD, u("0"), i(0), t(i(6)), t(i(1))),
    "parameter of a dict": call(
        g("torch._utils", "_rebuild_parameter"), pickle.EMPTY_DICT, pickle.NEWFALSE
    ),
    "calling a storage class": call(g("torch", "FloatStorage"), i(6)),
    "REDUCE on a string": u("os.system") + t(u("true")) + pickle.REDUCE,
    "REDUCE on None": pickle.NONE + pickle.EMPTY_TUPLE + pickle.REDUCE,
    "REDUCE args not a tuple": OD + pickle.EMPTY_LIST + pickle.REDUCE,
    "a bare storage in the output": pid(),
    "a class in the output": OD,
    "dict key that is a tensor": pickle.EMPTY_DICT + tensor() + i(1) + pickle.SETITEM,
}


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("case", list(ODD_CALLS))
def test_odd_calls_of_allowed_callables_are_refused(tmp_path, fmt, case):
    path = write(
        fmt,
        tmp_path / f"call.{fmt}",
        pkl(t(ODD_CALLS[case], state({"w": tensor()}))),
        {"0": W6.tobytes()},
    )
    refused(
        path,
        r"expects|takes|REDUCE|rebuild|not a callable|outside any tensor|dict key|set member|Size|arguments",
    )


# --- 5. memo tricks -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "body,match",
    [
        (pickle.BINGET + b"\x07", r"memo entry 7 was never stored"),
        (pickle.LONG_BINGET + struct.pack("<I", 2**32 - 1), r"memo entry 4294967295"),
        (pickle.GET + b"-1\n", r"memo entry -1"),
        (pickle.BINPUT + b"\x00", r"stack underflow"),
        (pickle.MARK + pickle.MEMOIZE, r"stack underflow"),
        (pickle.NONE + pickle.PUT + b"x\n", r"malformed integer"),
    ],
    ids=["binget", "long_binget", "get", "put-empty", "memoize-at-mark", "put-text"],
)
def test_memo_tricks(tmp_path, body, match):
    refused(write_zip(tmp_path / "memo.zip", pkl(body), {}), match)


def test_memo_index_near_2_to_32_costs_nothing(tmp_path):
    # the C unpickler sizes its memo array by the largest index: 4 billion slots from 10 bytes
    body = (
        od() + pickle.LONG_BINPUT + struct.pack("<I", 2**32 - 2) + pickle.POP + pickle.LONG_BINGET
    )
    body += struct.pack("<I", 2**32 - 2)
    assert load_checkpoint(write_zip(tmp_path / "memo.zip", pkl(body), {})) == {}


def test_shared_and_cyclic_structures(tmp_path):
    # 60 levels of [x, x]: 2**60 paths, but every object is read out once and stays shared
    body = pickle.EMPTY_LIST + pickle.BINPUT + b"\x00" + pickle.POP
    for _ in range(60):
        body += pickle.EMPTY_LIST + pickle.MARK + pickle.BINGET + b"\x00" + pickle.BINGET + b"\x00"
        body += pickle.APPENDS + pickle.BINPUT + b"\x00" + pickle.POP
    body += pickle.BINGET + b"\x00"
    out = load_checkpoint(write_zip(tmp_path / "dag.zip", pkl(body), {}))
    assert out[0] is out[1]
    # a list that holds itself comes back holding itself
    loop = pickle.EMPTY_LIST + pickle.BINPUT + b"\x00" + pickle.BINGET + b"\x00" + pickle.APPEND
    out = load_checkpoint(write_zip(tmp_path / "loop.zip", pkl(loop), {}))
    assert out[0] is out
    # a cycle through a tuple cannot be rebuilt
    cyc = pickle.EMPTY_LIST + pickle.BINPUT + b"\x00" + pickle.TUPLE1 + pickle.BINPUT + b"\x01"
    cyc += pickle.BINGET + b"\x00" + pickle.BINGET + b"\x01" + pickle.APPEND + pickle.POP
    refused(write_zip(tmp_path / "cyc.zip", pkl(cyc), {}), r"reference cycle")


# --- 6. persistent ids of the wrong shape or type ----------------------------------------------------------------

BAD_PIDS = {
    "a string": u("storage") + pickle.BINPERSID,
    "a 4-tuple": t(u("storage"), g("torch", "FloatStorage"), u("0"), u("cpu")) + pickle.BINPERSID,
    "a 7-tuple": t(
        u("storage"), g("torch", "FloatStorage"), u("0"), u("cpu"), i(6), pickle.NONE, pickle.NONE
    )
    + pickle.BINPERSID,
    "not 'storage'": t(u("module"), g("torch", "FloatStorage"), u("0"), u("cpu"), i(6))
    + pickle.BINPERSID,
    "class is OrderedDict": t(u("storage"), OD, u("0"), u("cpu"), i(6)) + pickle.BINPERSID,
    "class is a string": t(u("storage"), u("FloatStorage"), u("0"), u("cpu"), i(6))
    + pickle.BINPERSID,
    "key is an int": t(u("storage"), g("torch", "FloatStorage"), i(0), u("cpu"), i(6))
    + pickle.BINPERSID,
    "key with a path": pid(key="../../etc/passwd"),
    "key of 1000 chars": pid(key="7" * 1000),
    "location is an int": t(u("storage"), g("torch", "FloatStorage"), u("0"), i(0), i(6))
    + pickle.BINPERSID,
    "negative numel": pid(numel=-6),
    "numel 2**63": pid(numel=2**63),
    "numel is a float": t(
        u("storage"),
        g("torch", "FloatStorage"),
        u("0"),
        u("cpu"),
        pickle.BINFLOAT + b"@\x18" + b"\0" * 6,
    )
    + pickle.BINPERSID,
    "text PERSID": pickle.PERSID + b"0\n",
}


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("case", list(BAD_PIDS))
def test_bad_persistent_ids(tmp_path, fmt, case):
    path = write(
        fmt,
        tmp_path / f"pid.{fmt}",
        pkl(state({"w": tensor(storage=BAD_PIDS[case])})),
        {"0": W6.tobytes()},
    )
    refused(path, r"persistent id|storage key|storage location|element count|unknown class")


# --- 7. dtypes --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_storage_dtype_reads(tmp_path, fmt):
    cases = {
        "DoubleStorage": np.arange(6, dtype="<f8"),
        "HalfStorage": np.arange(6, dtype="<f2"),
        "LongStorage": np.arange(-3, 3, dtype="<i8"),
        "IntStorage": np.arange(-3, 3, dtype="<i4"),
        "ShortStorage": np.arange(-3, 3, dtype="<i2"),
        "CharStorage": np.arange(-3, 3, dtype="i1"),
        "ByteStorage": np.arange(250, 256, dtype="u1"),
        "BoolStorage": np.array([1, 0, 1, 1, 0, 0], dtype="?"),
        "BFloat16Storage": (np.arange(6, dtype=np.float32).view(np.uint32) >> 16).astype("<u2"),
    }
    body = state({name: tensor(key=str(k), size=(6,), cls=name) for k, name in enumerate(cases)})
    raw = {str(k): v.tobytes() for k, v in enumerate(cases.values())}
    if (
        fmt == "legacy"
    ):  # element counts in the legacy headers depend on the item size: write by hand
        path = tmp_path / "dtypes.pth"
        write_legacy(path, pkl(body), {}, keys=[])
        blob = bytearray(path.read_bytes())
        blob = blob[: blob.rindex(pickle.PROTO)]
        blob += pickle.dumps(sorted(raw), protocol=2)
        for key in sorted(raw):
            blob += struct.pack("<q", 6) + raw[key]
        path.write_bytes(bytes(blob))
    else:
        path = write_zip(tmp_path / "dtypes.zip", pkl(body), raw)
    out = load_checkpoint(path)
    for name, expected in cases.items():
        if name == "BFloat16Storage":
            np.testing.assert_array_equal(out[name], np.arange(6, dtype=np.float32))
        else:
            assert out[name].dtype == expected.dtype.newbyteorder("="), name
            np.testing.assert_array_equal(out[name], expected, err_msg=name)


@pytest.mark.parametrize("fmt", FORMATS)
def test_unknown_storage_class_is_refused(tmp_path, fmt):
    path = write(
        fmt,
        tmp_path / f"cplx.{fmt}",
        pkl(state({"w": tensor(cls="ComplexFloatStorage")})),
        {"0": W6.tobytes()},
    )
    refused(path, r"refusing to load torch.ComplexFloatStorage", UnsafeCheckpointError)


def test_big_endian_zip(tmp_path):
    path = write_zip(tmp_path / "be.zip", GOOD, {"0": W6.astype(">f4").tobytes()}, byteorder="big")
    out = load_checkpoint(path)["layer.weight"]
    np.testing.assert_array_equal(out, W6.reshape(2, 3))
    assert out.dtype == np.float32
    refused(
        write_zip(tmp_path / "mid.zip", GOOD, {"0": W6.tobytes()}, byteorder="middle"), r"byteorder"
    )
    refused(
        write_zip(tmp_path / "long.zip", GOOD, {"0": W6.tobytes()}, byteorder="l" * 100),
        r"byteorder",
    )


def test_big_endian_legacy_is_refused(tmp_path):
    info = {"protocol_version": 1001, "little_endian": False}
    refused(
        write_legacy(tmp_path / "be.pth", GOOD, {"0": W6.tobytes()}, sys_info=info), r"big-endian"
    )
    refused(write_legacy(tmp_path / "si.pth", GOOD, {"0": W6.tobytes()}, sys_info=[1]), r"sys-info")
    refused(write_legacy(tmp_path / "mg.pth", GOOD, {"0": W6.tobytes()}, magic=12345), r"magic")


# --- 8. huge strings, bytes and integers: lengths are checked against the bytes present -----------------------------

HUGE = {
    "BINUNICODE8 of 2**62": pickle.BINUNICODE8 + struct.pack("<Q", 2**62) + b"abc",
    "BINBYTES8 of 2**40": pickle.BINBYTES8 + struct.pack("<Q", 2**40) + b"abc",
    "BYTEARRAY8 of 2**40": pickle.BYTEARRAY8 + struct.pack("<Q", 2**40) + b"abc",
    "BINUNICODE of 2**32-1": pickle.BINUNICODE + struct.pack("<I", 2**32 - 1) + b"abc",
    "BINSTRING of -5": pickle.BINSTRING + struct.pack("<i", -5) + b"abc",
    "LONG4 of 2**31-1 bytes": pickle.LONG4 + struct.pack("<i", 2**31 - 1) + b"abc",
    "LONG4 of -1 bytes": pickle.LONG4 + struct.pack("<i", -1),
    "LONG1 of 255 bytes": pickle.LONG1 + b"\xff" + b"\x01" * 255,
    "LONG of 10000 digits": pickle.LONG + b"9" * 10000 + b"L\n",
    "INT of 5000 digits": pickle.INT + b"9" * 5000 + b"\n",
    "a text line without end": pickle.UNICODE + b"x" * 70000,
    "FRAME of 2**60": pickle.FRAME + struct.pack("<Q", 2**60),
    "protocol 9": pickle.PROTO + b"\x09",
    "undecodable utf-8": pickle.SHORT_BINUNICODE + b"\x02\xff\xfe",
}


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("case", list(HUGE))
def test_huge_or_broken_literals(tmp_path, fmt, case):
    path = write(fmt, tmp_path / f"huge.{fmt}", pkl(HUGE[case]), {})
    refused(path, r"remain|negative length|integer|without its newline|protocol|undecodable|STOP")


def test_literals_of_every_protocol_read(tmp_path):
    body = t(
        pickle.INT + b"01\n",
        pickle.INT + b"-12\n",
        pickle.LONG + b"123456789012345678901234567890L\n",
        pickle.FLOAT + b"2.5\n",
        pickle.STRING + b"'py2 str'\n",
        pickle.SHORT_BINSTRING + b"\x03abc",
        pickle.UNICODE + b"caf\\u00e9\n",
        pickle.SHORT_BINBYTES + b"\x02hi",
        pickle.SHORT_BINUNICODE + b"\x02ok",
        i(2**70),
        pickle.EMPTY_SET + pickle.MARK + i(1) + i(2) + pickle.ADDITEMS,
        pickle.MARK + u("a") + pickle.FROZENSET,
        g("torch", "Size") + t(t(i(2), i(3))) + pickle.REDUCE,
        pickle.MARK + u("k") + i(1) + pickle.DICT,
        pickle.MARK + i(1) + pickle.LIST,
        pickle.NONE
        + pickle.POP
        + u("collections")
        + u("OrderedDict")
        + pickle.STACK_GLOBAL
        + pickle.EMPTY_TUPLE
        + pickle.REDUCE,
    )
    out = load_checkpoint(write_zip(tmp_path / "lit.zip", pkl(body), {}))
    assert out == (
        True,
        -12,
        123456789012345678901234567890,
        2.5,
        "py2 str",
        "abc",
        "café",
        b"hi",
        "ok",
        2**70,
        {1, 2},
        frozenset({"a"}),
        (2, 3),
        {"k": 1},
        [1],
        {},
    )


# --- 9. deep nesting and hash bombs: the C-level recursions that segfault CPython are never reached ------------------


def crashers(n: int) -> dict[str, bytes | None]:
    return {
        # hashing a tuple nested n deep overflows the C stack (segfault) in CPython 3.11
        "deep tuple as a dict key": pickle.EMPTY_DICT
        + pickle.EMPTY_TUPLE
        + pickle.TUPLE1 * n
        + i(1)
        + pickle.SETITEM,
        "deep tuple in a set": pickle.EMPTY_SET
        + pickle.MARK
        + pickle.EMPTY_TUPLE
        + pickle.TUPLE1 * n
        + pickle.ADDITEMS,
        "deep tuple in frozenset()": g("builtins", "frozenset")
        + pickle.EMPTY_TUPLE
        + pickle.TUPLE1 * n
        + pickle.TUPLE1
        + pickle.TUPLE1
        + pickle.REDUCE,
        "deep lists": pickle.EMPTY_LIST * n + pickle.APPEND * (n - 1),
        "deep dicts": (pickle.EMPTY_DICT + i(0)) * (n // 10)
        + pickle.EMPTY_DICT
        + pickle.SETITEM * (n // 10),
        "deep marks": pickle.MARK * n + pickle.TUPLE * n,
        # a key that is wide at every level: hashing it walks 1000**3 items
        "wide key": pickle.EMPTY_DICT
        + pickle.EMPTY_TUPLE
        + pickle.BINPUT
        + b"\x00"
        + pickle.POP
        + (
            pickle.MARK
            + (pickle.BINGET + b"\x00") * 1000
            + pickle.TUPLE
            + pickle.BINPUT
            + b"\x00"
            + pickle.POP
        )
        * 3
        + pickle.BINGET
        + b"\x00"
        + i(1)
        + pickle.SETITEM,
        "stride -2**40 (segfaulted before)": None,
    }


def _crasher_files(tmp_path, n: int) -> list:
    paths = []
    for k, body in enumerate(crashers(n).values()):
        raw = {}
        if body is None:
            body, raw = state({"w": tensor(size=(2,), stride=(-(2**40),))}), {"0": W6.tobytes()}
        paths.append(write_zip(tmp_path / f"crash{k}.zip", pkl(body), raw))
        paths.append(write_legacy(tmp_path / f"crash{k}.pth", pkl(body), raw))
    return paths


_CHILD = textwrap.dedent(
    """
    import json, resource, sys
    from weights_convert.torch_reader import CheckpointError, load_checkpoint
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = []
    for path in sys.argv[1:]:
        try:
            load_checkpoint(path)
            out.append([path, "read", ""])
        except CheckpointError as exc:
            out.append([path, "CheckpointError", str(exc)])
        except BaseException as exc:
            out.append([path, type(exc).__name__, str(exc)[:300]])
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base
    print(json.dumps({"results": out, "rss_growth_kib": grown}))
    """
)


def run_child(paths) -> dict:
    """Load files in a fresh interpreter: a crash there is a failed test here, not a dead test run."""
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, (
        f"reader process died with {proc.returncode}: {proc.stderr[-2000:]}"
    )
    return json.loads(proc.stdout.splitlines()[-1])


def _check_crashers(tmp_path, n: int):
    report = run_child(_crasher_files(tmp_path, n))
    for path, outcome, message in report["results"]:
        assert outcome == "CheckpointError", (path, outcome, message)
        assert path in message
        assert re.search(r"nested deeper|holds more than|outside its storage", message), message


def test_deep_nesting_and_hash_bombs_give_errors_not_crashes(tmp_path):
    _check_crashers(tmp_path, 20_000)


@pytest.mark.slow
def test_deep_nesting_at_the_depth_that_segfaults_cpython(tmp_path):
    _check_crashers(tmp_path, 300_000)  # hash() of a 200k-deep tuple already segfaults CPython 3.11


# --- 10. memory bombs: what a file may expand to is bounded by its size ----------------------------------------------

RSS_BOUND_MIB = (
    64  # peak RSS growth allowed while reading all the bombs below (each file is at most ~1 MiB)
)


def _bombs(tmp_path) -> list:
    big = 256 * 2**20
    paths = [
        # storage that inflates 1000x: 256 MiB of zeros in about 250 KiB
        write_zip(
            tmp_path / "inflate.zip",
            pkl(state({"w": tensor(size=(big // 4,), numel=big // 4)})),
            {"0": bytes(big)},
            compression=zipfile.ZIP_DEFLATED,
        ),
        # data.pkl holding a 256 MiB string, deflated
        write_zip(
            tmp_path / "pklbomb.zip",
            pkl(pickle.BINUNICODE8 + struct.pack("<Q", big) + b"a" * big),
            {},
            compression=zipfile.ZIP_DEFLATED,
        ),
        # a legacy storage header claiming 2**40 elements
        write_legacy(tmp_path / "header.pth", GOOD, {"0": W6.tobytes()}, numel=2**40),
    ]
    # 1 MiB of storage read out 400 times by full-size views: 400 MiB from a 1 MiB file
    n = 2**18
    many = {f"w{k}": tensor(size=(n,), numel=n) for k in range(400)}
    raw = {"0": np.zeros(n, np.float32).tobytes()}
    paths.append(write_zip(tmp_path / "views.zip", pkl(state(many)), raw))
    paths.append(write_legacy(tmp_path / "views.pth", pkl(state(many)), raw))
    # list(x) on a 10**5-element list, 2000 times, each call four bytes of pickle
    body = (
        pickle.MARK
        + pickle.NONE * 10**5
        + pickle.LIST
        + pickle.BINPUT
        + b"\x00"
        + g("builtins", "list")
    )
    body += pickle.BINPUT + b"\x01" + pickle.MARK
    body += (
        pickle.BINGET + b"\x01" + pickle.BINGET + b"\x00" + pickle.TUPLE1 + pickle.REDUCE
    ) * 2000
    paths.append(write_zip(tmp_path / "copies.zip", pkl(body + pickle.LIST), {}))
    # the C unpickler's memo array sized by an index: 2**32-1 slots from a few bytes
    memo = pickle.NONE + pickle.LONG_BINPUT + struct.pack("<I", 2**32 - 1)
    memo += pickle.LONG_BINPUT + struct.pack("<I", 2**31)
    paths.append(write_zip(tmp_path / "memo.zip", pkl(memo), {}))
    return paths


def test_memory_bombs_are_refused_within_a_stated_bound(tmp_path):
    paths = _bombs(tmp_path)
    assert max(p.stat().st_size for p in paths) < 2**21
    report = run_child(paths)
    outcomes = {os.path.basename(p): (o, m) for p, o, m in report["results"]}
    for name in ("inflate.zip", "pklbomb.zip", "views.zip", "views.pth"):
        assert outcomes[name][0] == "CheckpointError", outcomes[name]
        assert re.search(r"bound of \d+ bytes|MAX_PICKLE|bomb", outcomes[name][1]), outcomes[name]
    assert re.search(r"header", outcomes["header.pth"][1])
    assert re.search(r"expansion bomb", outcomes["copies.zip"][1])
    assert outcomes["memo.zip"][0] in ("read", "CheckpointError")
    assert report["rss_growth_kib"] < RSS_BOUND_MIB * 1024, report["rss_growth_kib"]


def test_compressed_entries_within_the_bound_still_read(tmp_path):
    path = write_zip(
        tmp_path / "deflated.zip", GOOD, {"0": W6.tobytes()}, compression=zipfile.ZIP_DEFLATED
    )
    np.testing.assert_array_equal(load_checkpoint(path)["layer.weight"], W6.reshape(2, 3))


def test_caller_bound_on_tensor_bytes(tmp_path):
    path = write_zip(tmp_path / "ok.zip", GOOD, {"0": W6.tobytes()})
    assert load_checkpoint(path, max_tensor_bytes=24)["layer.weight"].nbytes == 24
    with pytest.raises(CheckpointError, match="bound of 23 bytes"):
        load_checkpoint(path, max_tensor_bytes=23)


# --- 11. zip structure tricks ---------------------------------------------------------------------------------------


def test_zip_duplicate_names(tmp_path):
    path = tmp_path / "dup.zip"
    with pytest.warns(UserWarning, match="Duplicate name"):
        write_zip(
            path,
            GOOD,
            {"0": W6.tobytes()},
            extra={"archive/data/0": np.ones(6, np.float32).tobytes()},
        )
    refused(path, r"appears twice")


@pytest.mark.parametrize(
    "extra,match",
    [
        ({"other/data.pkl": GOOD}, r"exactly one <top>/data.pkl"),
        (
            {"archive/sub/data.pkl": GOOD, "x/y/data.pkl": GOOD, "other/data.pkl": b""},
            r"exactly one",
        ),
    ],
    ids=["two-tops", "three-more"],
)
def test_zip_two_pickles(tmp_path, extra, match):
    refused(write_zip(tmp_path / "two.zip", GOOD, {"0": W6.tobytes()}, extra=extra), match)


def test_zip_path_tricks_are_only_names(tmp_path):
    # an entry name with ../ is a name inside the archive, never a path on disk; a key that tries one is refused
    body = pkl(state({"w": tensor(storage=pid(key="../0"))}))
    refused(write_zip(tmp_path / "dots.zip", body, {"../0": W6.tobytes()}), r"storage key")
    nested = write_zip(tmp_path / "nested.zip", GOOD, {"0": W6.tobytes()}, top="a/b")
    refused(nested, r"exactly one <top>/data.pkl")
    absolute = write_zip(tmp_path / "abs.zip", GOOD, {}, extra={"/archive/data/0": W6.tobytes()})
    refused(absolute, r"storage entry archive/data/0 is missing")


def test_zip_without_pickle_or_with_junk_pickle(tmp_path):
    path = tmp_path / "nopkl.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data/0", W6.tobytes())
    refused(path, r"exactly one <top>/data.pkl")
    refused(write_zip(tmp_path / "junk.zip", b"\xff\xfe junk", {}), r"unknown pickle opcode 0xff")
    refused(
        write_zip(tmp_path / "trail.zip", GOOD + b"xx", {"0": W6.tobytes()}),
        r"2 bytes after its STOP",
    )


class _Unseekable:
    """A write-only stream: zipfile then writes data descriptors after each entry (flag bit 3)."""

    def __init__(self):
        self.buf = bytearray()

    def write(self, b):
        self.buf += b
        return len(b)

    def flush(self):
        pass


def test_zip_with_data_descriptors_reads(tmp_path):
    stream = _Unseekable()
    with zipfile.ZipFile(stream, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("archive/data.pkl", GOOD)
        with z.open("archive/data/0", "w") as f:
            f.write(W6.tobytes())
    path = tmp_path / "dd.zip"
    path.write_bytes(bytes(stream.buf))
    with zipfile.ZipFile(path) as z:
        assert all(info.flag_bits & 0x08 for info in z.infolist())
    np.testing.assert_array_equal(load_checkpoint(path)["layer.weight"], W6.reshape(2, 3))


def _patch_central(path, name: str, field_offset: int, fmt: str, value):
    """Overwrite one field of NAME's central directory record (offsets from the record's start)."""
    blob = bytearray(path.read_bytes())
    start = 0
    while True:
        at = blob.find(b"PK\x01\x02", start)
        if at < 0:
            raise AssertionError(name)
        n = struct.unpack_from("<H", blob, at + 28)[0]
        if blob[at + 46 : at + 46 + n] == name.encode():
            struct.pack_into(fmt, blob, at + field_offset, value)
            path.write_bytes(bytes(blob))
            return
        start = at + 4


@pytest.mark.parametrize(
    "field,fmt,value,match",
    [
        (
            24,
            "<I",
            10**6,
            r"holds 24 bytes, its header says 1000000|declares",
        ),  # uncompressed size lies (bigger)
        (24, "<I", 2**32 - 2, r"bound of|declares"),
        (16, "<I", 0xDEADBEEF, r"CRC|Bad"),  # CRC of the storage wrong: the bytes were damaged
        (8, "<H", 1, r"encrypt|password"),  # the encrypted flag
        (10, "<H", 99, r"compression|not a readable"),  # an unknown compression method
    ],
    ids=["size-bigger", "size-huge", "crc", "encrypted", "method"],
)
def test_zip_header_lies(tmp_path, field, fmt, value, match):
    path = write_zip(tmp_path / "lie.zip", GOOD, {"0": W6.tobytes()})
    _patch_central(path, "archive/data/0", field, fmt, value)
    refused(path, match)


def test_zip_overlapping_entries_are_refused(tmp_path):
    # 300 central directory records aliasing one 1 MiB local entry would be 300 MiB read from a 1 MiB file
    n = 2**18
    keys = [str(k) for k in range(300)]
    body = pkl(state({f"w{k}": tensor(key=k, size=(n,), numel=n) for k in keys}))
    path = write_zip(tmp_path / "alias.zip", body, {"0": np.zeros(n, np.float32).tobytes()})
    blob = path.read_bytes()
    at, eocd = blob.find(b"PK\x01\x02"), blob.rfind(b"PK\x05\x06")
    records = _records(blob[at:eocd])
    (storage,) = [r for r in records if r[46:] == b"archive/data/0"]
    for k in keys[1:]:
        name = f"archive/data/{k}".encode()
        rec = bytearray(storage[:46]) + name
        struct.pack_into("<H", rec, 28, len(name))
        records.append(bytes(rec))
    cd = b"".join(records)
    tail = bytearray(blob[eocd : eocd + 22])
    struct.pack_into("<HHII", tail, 8, len(records), len(records), len(cd), at)
    path.write_bytes(blob[:at] + cd + bytes(tail))
    refused(path, r"bound of|differ|Overlapped")


def _records(cd: bytes) -> list[bytes]:
    out, cursor = [], 0
    while cursor + 46 <= len(cd) and cd[cursor : cursor + 4] == b"PK\x01\x02":
        n_name, n_extra, n_comment = struct.unpack_from("<HHH", cd, cursor + 28)
        size = 46 + n_name + n_extra + n_comment
        out.append(bytes(cd[cursor : cursor + size]))
        cursor += size
    return out


# --- 12. truncation at every byte --------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", FORMATS)
def test_truncation_at_every_byte(tmp_path, fmt):
    full = write(fmt, tmp_path / f"full.{fmt}", GOOD, {"0": W6.tobytes()}).read_bytes()
    path = tmp_path / f"cut.{fmt}"
    for n in range(len(full)):
        path.write_bytes(full[:n])
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(path)
        assert str(path) in str(info.value), (n, info.value)
    path.write_bytes(full)
    np.testing.assert_array_equal(load_checkpoint(path)["layer.weight"], W6.reshape(2, 3))


# --- 13. the code-execution payloads: refused before anything runs ------------------------------------------------


def _payloads(marker) -> dict[str, bytes]:
    cmd = u(f"touch {marker}")
    py = u(f"open({str(marker)!r}, 'w').close()")
    code = {
        f"{m}.{n}": call(g(m, n), *args)
        for m, n, args in [
            ("os", "system", [cmd]),
            ("posix", "system", [cmd]),
            ("nt", "system", [cmd]),
            ("subprocess", "Popen", [t(u("touch"), u(str(marker)))]),
            ("subprocess", "call", [t(u("touch"), u(str(marker)))]),
            ("subprocess", "check_output", [t(u("touch"), u(str(marker)))]),
            ("builtins", "eval", [py]),
            ("builtins", "exec", [py]),
            ("builtins", "compile", [py, u("x"), u("exec")]),
            ("builtins", "__import__", [u("os")]),
            ("builtins", "getattr", [g("builtins", "set"), u("__init__")]),
            ("builtins", "open", [u(str(marker)), u("w")]),
            ("builtins", "breakpoint", []),
            ("importlib", "import_module", [u("os")]),
            ("runpy", "run_path", [u(str(marker))]),
            ("pickle", "loads", [pickle.SHORT_BINBYTES + b"\x01."]),
            ("_pickle", "loads", [pickle.SHORT_BINBYTES + b"\x01."]),
            ("marshal", "loads", [pickle.SHORT_BINBYTES + b"\x01N"]),
            ("types", "FunctionType", [pickle.NONE, pickle.EMPTY_DICT]),
            ("shutil", "rmtree", [u(str(marker.parent / "nothing"))]),
            ("operator", "attrgetter", [u("system")]),
            ("functools", "partial", [g("os", "system"), cmd]),
            ("ctypes", "CDLL", [u("libc.so.6")]),
            ("numpy", "load", [u(str(marker))]),
            ("torch", "load", [u(str(marker))]),
            (
                "torch._utils",
                "_rebuild_from_type_v2",
                [g("os", "system"), pickle.NONE, t(cmd), pickle.EMPTY_DICT],
            ),
            ("torch.nn.modules.module", "Module", []),
            ("collections", "OrderedDict.fromkeys", [t(u("a"))]),
            ("torch._utils", "_rebuild_tensor_v2.__globals__", []),
        ]
    }
    code["STACK_GLOBAL os.system"] = (
        u("os") + u("system") + pickle.STACK_GLOBAL + t(cmd) + pickle.REDUCE
    )
    code["INST os.system"] = pickle.MARK + cmd + pickle.INST + b"os\nsystem\n"
    code["OBJ"] = pickle.MARK + g("os", "system") + cmd + pickle.OBJ
    code["NEWOBJ"] = g("builtins", "set") + pickle.EMPTY_TUPLE + pickle.NEWOBJ
    code["NEWOBJ_EX"] = (
        g("builtins", "set") + pickle.EMPTY_TUPLE + pickle.EMPTY_DICT + pickle.NEWOBJ_EX
    )
    code["EXT1"] = pickle.EXT1 + b"\x01" + t(cmd) + pickle.REDUCE
    code["EXT2"] = pickle.EXT2 + b"\x01\x00"
    code["EXT4"] = pickle.EXT4 + b"\x01\x00\x00\x00"
    return code


def test_code_execution_payloads_are_refused(tmp_path):
    marker = tmp_path / "pwned"
    payloads = _payloads(marker)
    assert len(payloads) >= 30
    for fmt in FORMATS:
        for name, body in payloads.items():
            path = write(fmt, tmp_path / f"payload.{fmt}", pkl(state({"x": body})), {})
            try:
                load_checkpoint(path)
            except UnsafeCheckpointError as exc:
                assert str(path) in str(exc), (name, exc)
                assert "nothing from the file was executed" in str(exc), (name, exc)
            else:
                raise AssertionError(f"{name} ({fmt}) was not refused")
            assert not marker.exists(), name


# --- 14. one file can no longer poison the next -----------------------------------------------------------------


def _poisons() -> dict[str, bytes]:
    """Pickles that, under the old shared-stand-in reader, rewrote state that outlived them."""
    storage_class = (
        g("torch", "FloatStorage")
        + pickle.EMPTY_DICT
        + u("name")
        + u("DoubleStorage")
        + pickle.SETITEM
    )
    rebuild = REBUILD + t(
        pickle.NONE, pickle.EMPTY_DICT + u("__defaults__") + t(i(0)) + pickle.SETITEM
    )
    return {
        "0_storage_class.pth": pkl(state({"p": storage_class + pickle.BUILD})),
        "0_rebuild.pth": pkl(state({"p": rebuild + pickle.BUILD})),
        "0_long.pth": pkl(
            state(
                {
                    "p": g("torch", "LongStorage")
                    + pickle.EMPTY_DICT
                    + u("name")
                    + u("ByteStorage")
                    + pickle.SETITEM
                    + pickle.BUILD
                }
            )
        ),
    }


def _params(model_dir) -> dict[str, bytes]:
    with np.load(model_dir / "params.npz") as npz:
        return {
            k: npz[k].dtype.str.encode() + str(npz[k].shape).encode() + npz[k].tobytes()
            for k in npz.files
        }


def test_poison_then_genuine_in_one_run(tmp_path):
    from weights_convert.__main__ import convert_folder

    genuine = require_shared("weights", "mobilefacenet_foamliu_112x112.pt")
    alone_src, mixed_src = tmp_path / "alone", tmp_path / "mixed"
    alone_src.mkdir()
    mixed_src.mkdir()
    shutil.copy(genuine, alone_src / genuine.name)
    shutil.copy(genuine, mixed_src / genuine.name)
    for fmt in FORMATS:  # poisons of both formats, all sorted before the genuine file
        for name, body in _poisons().items():
            write(fmt, mixed_src / f"0{fmt}{name}", body, {})
    assert sorted(os.listdir(mixed_src))[-1] == genuine.name
    log = __import__("io").StringIO()
    assert convert_folder(alone_src, tmp_path / "w_alone", out=log) == 0, log.getvalue()
    status = convert_folder(mixed_src, tmp_path / "w_mixed", out=log)
    assert status == 1  # the poison files failed, and say so
    (model,) = [
        p for p in (tmp_path / "w_alone").iterdir() if p.is_dir() and not p.name.startswith(".")
    ]
    alone, mixed = _params(model), _params(tmp_path / "w_mixed" / model.name)
    assert alone.keys() == mixed.keys()
    assert all(alone[k] == mixed[k] for k in alone), [k for k in alone if alone[k] != mixed[k]][:5]
    meta_alone = json.loads((model / "model.json").read_text())
    meta_mixed = json.loads((tmp_path / "w_mixed" / model.name / "model.json").read_text())
    assert meta_alone["source_sha256"] == meta_mixed["source_sha256"]


def test_poison_then_good_in_one_process(tmp_path):
    for fmt in FORMATS:
        for name, body in _poisons().items():
            refused(write(fmt, tmp_path / f"{name}.{fmt}", body, {}), r"BUILD")
            good_still_reads(tmp_path, fmt)
