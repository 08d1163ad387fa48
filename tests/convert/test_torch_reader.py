"""The torch-free checkpoint reader: every file in ../shared/weights, both formats, hostile pickles refused."""

import collections
import io
import pickle
import struct
import zipfile

import numpy as np
import pytest
from conftest import require_shared

from weights_convert.torch_reader import (
    CheckpointError,
    UnsafeCheckpointError,
    extract_state_dict,
    load_checkpoint,
)

# trainable parameter counts published in ../shared/README.md (BatchNorm running stats not counted)
PUBLISHED_PARAMS = {"retinaface_mnet025.pth": 426_608, "mobilefacenet_foamliu_112x112.pt": 999_936}


def _trainable(state):
    return sum(
        v.size
        for k, v in state.items()
        if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
    )


@pytest.mark.parametrize(
    "name",
    [
        "retinaface_mnet025.pth",
        "retinaface_mnet025_retrained_zip.pth",
        "mobilefacenet_foamliu_112x112.pt",
        "mobilefacenet_xiaoccer_112x96.ckpt",
        "mobilefacenet512_random_init.pth",
        "pfld_random_init.pth.tar",
        "pfld_random_init_legacy.pth.tar",
    ],
)
def test_reads_every_shared_checkpoint(name):
    obj = load_checkpoint(require_shared("weights", name))
    states = (
        [obj]
        if all(isinstance(v, np.ndarray) for v in obj.values())
        else [v for v in obj.values() if isinstance(v, dict)]
    )
    assert states
    for state in states:
        for key, value in state.items():
            assert isinstance(value, np.ndarray), key
            if value.dtype.kind == "f":
                assert np.isfinite(value).all(), key
        if name in PUBLISHED_PARAMS:
            assert _trainable(state) == PUBLISHED_PARAMS[name]
        bn = [k for k in state if k.endswith("running_var")]
        assert all((state[k] >= 0).all() for k in bn)
        nbt = [k for k in state if k.endswith("num_batches_tracked")]
        assert all(state[k].dtype == np.int64 for k in nbt)


def test_zip_and_legacy_files_hold_the_same_tensors():
    zipped = load_checkpoint(require_shared("weights", "pfld_random_init.pth.tar"))
    legacy = load_checkpoint(require_shared("weights", "pfld_random_init_legacy.pth.tar"))
    assert zipfile.is_zipfile(require_shared("weights", "pfld_random_init.pth.tar"))
    assert not zipfile.is_zipfile(require_shared("weights", "pfld_random_init_legacy.pth.tar"))
    for part in ("pfld_backbone", "auxiliarynet"):
        assert zipped[part].keys() == legacy[part].keys()
        for k in zipped[part]:
            np.testing.assert_array_equal(zipped[part][k], legacy[part][k], err_msg=k)
    assert zipped["epoch"] == legacy["epoch"]


def test_nested_and_prefixed_state_dicts():
    state = collections.OrderedDict(
        [("module.a.weight", np.ones(2)), ("module.b.bias", np.zeros(3))]
    )
    assert list(extract_state_dict({"epoch": 3, "state_dict": state})) == ["a.weight", "b.bias"]
    assert list(extract_state_dict(state)) == ["a.weight", "b.bias"]
    with pytest.raises(CheckpointError):
        extract_state_dict({"epoch": 3})


# --- hand-built checkpoints in both serialisations, and hostile ones -------------------------------------------


class _FakeStorageClass:
    """Pickles as a reference to torch.FloatStorage without torch being installed."""

    def __reduce__(self):
        raise AssertionError("not pickled directly")


def _global(module, name):
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def _hand_pickle(payload_ops: bytes) -> bytes:
    return pickle.PROTO + bytes([2]) + payload_ops + pickle.STOP


def _tensor_ops(key: str, size: tuple[int, ...], numel: int) -> bytes:
    """Pickle opcodes for _rebuild_tensor_v2(('storage', FloatStorage, key, 'cpu', numel), 0, size, stride, False, OrderedDict())."""
    stride = []
    acc = 1
    for s in reversed(size):
        stride.insert(0, acc)
        acc *= s
    pid = (
        pickle.MARK
        + pickle.BINUNICODE
        + struct.pack("<I", 7)
        + b"storage"
        + _global("torch", "FloatStorage")
        + pickle.BINUNICODE
        + struct.pack("<I", len(key))
        + key.encode()
        + pickle.BINUNICODE
        + struct.pack("<I", 3)
        + b"cpu"
        + pickle.BININT
        + struct.pack("<i", numel)
        + pickle.TUPLE
        + pickle.BINPERSID
    )

    def ints(xs):
        return (
            pickle.MARK + b"".join(pickle.BININT + struct.pack("<i", x) for x in xs) + pickle.TUPLE
        )

    return (
        _global("torch._utils", "_rebuild_tensor_v2")
        + pickle.MARK
        + pid
        + pickle.BININT
        + struct.pack("<i", 0)
        + ints(size)
        + ints(stride)
        + pickle.NEWFALSE
        + _global("collections", "OrderedDict")
        + pickle.EMPTY_TUPLE
        + pickle.REDUCE
        + pickle.TUPLE
        + pickle.REDUCE
    )


def _state_dict_ops(tensors: dict[str, tuple[str, tuple[int, ...], int]]) -> bytes:
    ops = _global("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE + pickle.MARK
    for name, (key, size, numel) in tensors.items():
        ops += (
            pickle.BINUNICODE
            + struct.pack("<I", len(name))
            + name.encode()
            + _tensor_ops(key, size, numel)
        )
    return ops + pickle.SETITEMS


def _write_zip(path, data_pkl: bytes, storages: dict[str, bytes]):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", data_pkl)
        z.writestr("archive/byteorder", "little")
        for key, raw in storages.items():
            z.writestr(f"archive/data/{key}", raw)
        z.writestr("archive/version", "3\n")


def _write_legacy(path, main_pkl: bytes, storages: dict[str, bytes]):
    buf = io.BytesIO()
    pickle.dump(0x1950A86A20F9469CFC6C, buf, protocol=2)
    pickle.dump(1001, buf, protocol=2)
    pickle.dump({"protocol_version": 1001, "little_endian": True}, buf, protocol=2)
    buf.write(main_pkl)
    pickle.dump(sorted(storages), buf, protocol=2)
    for key in sorted(storages):
        raw = storages[key]
        buf.write(struct.pack("<q", len(raw) // 4))
        buf.write(raw)
    path.write_bytes(buf.getvalue())


@pytest.mark.parametrize("fmt", ["zip", "legacy"])
def test_hand_built_checkpoint_round_trip(tmp_path, fmt):
    w = np.arange(6, dtype=np.float32)
    main = _hand_pickle(
        _state_dict_ops({"layer.weight": ("0", (2, 3), 6), "layer.t": ("0", (3, 2), 6)})
    )
    path = tmp_path / f"ck_{fmt}.pth"
    (_write_zip if fmt == "zip" else _write_legacy)(path, main, {"0": w.tobytes()})
    state = load_checkpoint(path)
    np.testing.assert_array_equal(state["layer.weight"], w.reshape(2, 3))
    np.testing.assert_array_equal(state["layer.t"], w.reshape(3, 2))


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("fmt", ["zip", "legacy"])
def test_hostile_pickle_is_refused_and_never_runs(tmp_path, fmt):
    marker = tmp_path / "pwned"
    payload = pickle.dumps({"state_dict": _Evil(marker)}, protocol=2)
    path = tmp_path / f"evil_{fmt}.pth"
    (_write_zip if fmt == "zip" else _write_legacy)(path, payload, {})
    with pytest.raises(UnsafeCheckpointError, match=r"refusing to load (posix|os|nt)\.system"):
        load_checkpoint(path)
    assert not marker.exists()


def test_pickled_module_object_is_refused_with_advice(tmp_path):
    payload = _hand_pickle(
        _global("models.retinaface", "RetinaFace") + pickle.EMPTY_TUPLE + pickle.NEWOBJ
    )
    path = tmp_path / "model.pth"
    _write_zip(path, payload, {})
    with pytest.raises(UnsafeCheckpointError, match="state_dict"):
        load_checkpoint(path)


def test_damaged_files_get_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere"):
        load_checkpoint(tmp_path / "nothere.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.pth"):
        load_checkpoint(junk)
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(
        require_shared("weights", "pfld_random_init_legacy.pth.tar").read_bytes()[:-1000]
    )
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(truncated)
