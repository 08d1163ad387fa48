"""Hostile and odd inputs for the converted-weights folder and the converter (issue 10: defects 1, 4-npz, 9, 10).

Every input is crafted here at run time in tmp_path: model names, params.npz archives, model.json records, killed
conversions. The RetinaFace parameters are random arrays of the model's own shapes (``jax.eval_shape``), so most tests
need no shared files; the converter tests that need a real checkpoint skip without ../shared.
"""

import io
import json
import os
import pickle
import shutil
import signal
import stat
import struct
import subprocess
import sys
import textwrap
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import require_shared

import jaxface.weights as W
from jaxface.models.retinaface import RetinaFaceConfig
from jaxface.weights import WeightsError, check_name, list_models, load_model, save_model

CONFIG = RetinaFaceConfig().to_dict()


@pytest.fixture(scope="module")
def shapes():
    return W.expected_param_shapes("retinaface", RetinaFaceConfig())


def make_params(shapes, scale=0.1, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    flat = {k: (scale * rng.standard_normal(s)).astype(np.float32) for k, s in shapes.items()}
    return W.unflatten_params(flat)


@pytest.fixture(scope="module")
def params(shapes):
    return make_params(shapes)


def save(folder, params, name="rf", tag="a"):
    return save_model(folder, name, "retinaface", params, CONFIG, {"tag": tag})


def hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def versions(folder: Path, name="rf") -> list[str]:
    return [n for n in hidden(folder) if n.startswith(f".{name}.v-")]


# ---- 1. names never leave the weights directory --------------------------------------------------------------------
BAD_NAMES = {
    "..": "parent",
    ".": "weights directory itself",
    "": "empty",
    "/tmp/abs": "path separator",
    "a/b": "path separator",
    "a\\b": "path separator",
    "a\0b": "NUL",
    ".hidden": "starts with '.'",
    "x" * 65: "65 characters",
    "visage_é": "non-ASCII",
    "模型": "non-ASCII",
    "-flag": "'-'",
    "a b": "' '",
    "a:b": "':'",
}


@pytest.mark.parametrize("name", list(BAD_NAMES), ids=[repr(n) for n in BAD_NAMES])
def test_bad_names_are_refused_everywhere(tmp_path, params, name):
    weights = tmp_path / "victim" / "weights"
    weights.mkdir(parents=True)
    (tmp_path / "victim" / "keep.txt").write_text("precious")
    save(weights, params, "retinaface")
    before = sorted(p.name for p in (tmp_path / "victim").rglob("*"))
    with pytest.raises(WeightsError) as err:
        check_name(name)
    assert repr(name) in str(err.value) and BAD_NAMES[name] in str(err.value)
    with pytest.raises(WeightsError, match="invalid model name"):
        save(weights, params, name)
    with pytest.raises(WeightsError, match="invalid model name"):
        load_model(weights, name)
    assert sorted(p.name for p in (tmp_path / "victim").rglob("*")) == before
    assert (tmp_path / "victim" / "keep.txt").read_text() == "precious"
    load_model(weights, "retinaface", "retinaface")


@pytest.mark.parametrize("name", ["..", ".", "/tmp", "a/b", ".x", ""])
def test_cli_name_that_escapes_exits_2_and_deletes_nothing(tmp_path, params, capsys, name):
    from weights_convert.__main__ import main

    victim = tmp_path / "victim"
    weights = victim / "weights"
    weights.mkdir(parents=True)
    (victim / "keep.txt").write_text("precious")
    save(weights, params, "retinaface")
    ckpt = tmp_path / "ck.pth"
    ckpt.write_bytes(b"not read: the name is checked first")
    before = sorted(str(p) for p in victim.rglob("*"))
    assert main(["retinaface", str(ckpt), str(weights), "--name", name]) == 2
    err = capsys.readouterr().err
    assert "--name" in err and "invalid model name" in err
    assert sorted(str(p) for p in victim.rglob("*")) == before


@pytest.mark.parametrize("name", ["retinaface", "a.b-c_1", "x" * 64, "7"])
def test_plain_names_are_accepted(name):
    assert check_name(name) == name


# ---- replacing a model: atomic, old kept until the new one is complete -------------------------------------------
class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs (cleanup included, since every file operation raises it too)."""


PATCHED_OS = ("replace", "rename", "symlink", "chmod", "fsync", "unlink", "rmdir")


def install_killer(monkeypatch, kill_at: int | None) -> list[str]:
    calls: list[str] = []

    def wrap(label, fn):
        def inner(*args, **kwargs):
            calls.append(label)
            if kill_at is not None and len(calls) >= kill_at:
                raise Killed(label)
            return fn(*args, **kwargs)

        return inner

    for op in PATCHED_OS:
        monkeypatch.setattr(os, op, wrap(op, getattr(os, op)))
    monkeypatch.setattr(shutil, "rmtree", wrap("rmtree", shutil.rmtree))
    monkeypatch.setattr(W, "_exchange", wrap("exchange", W._exchange))
    return calls


def make_legacy(folder: Path, params, tag: str) -> None:
    """A model folder as the previous converter wrote it: a plain 0700 directory."""
    save(folder, params, "rf", tag)
    real = folder / os.readlink(folder / "rf")
    (folder / "rf").unlink()
    os.rename(real, folder / "rf")


@pytest.mark.parametrize("layout", ["versioned", "legacy", "legacy-no-exchange"])
def test_kill_at_every_step_leaves_old_or_new_loadable(
    tmp_path, monkeypatch, params, shapes, layout
):
    new_params = make_params(shapes, seed=1)

    def setup(folder):
        if layout == "versioned":
            save(folder, params, "rf", "old")
        else:
            make_legacy(folder, params, "old")

    if layout == "legacy-no-exchange":
        monkeypatch.setattr(W, "_exchange", lambda a, b: False)
    probe = tmp_path / "probe"
    setup(probe)
    with monkeypatch.context() as m:
        calls = install_killer(m, None)
        save(probe, new_params, "rf", "new")
    assert len(calls) >= 5, calls
    for k in range(1, len(calls) + 1):
        folder = tmp_path / f"k{k}"
        setup(folder)
        with monkeypatch.context() as m:
            install_killer(m, k)
            with pytest.raises(Killed):
                save(folder, new_params, "rf", "new")
        # "after the kill": another process loads and lists
        loaded, meta = load_model(folder, "rf", "retinaface")
        assert meta["tag"] in ("old", "new"), (k, calls[k - 1])
        want = params if meta["tag"] == "old" else new_params
        key = "body/stage1/0/conv/kernel"
        np.testing.assert_array_equal(W.flatten_params(loaded)[key], W.flatten_params(want)[key])
        assert list_models(folder) == {"rf": "retinaface"}, (k, calls[k - 1])
        # the next conversion cleans what the killed one left and replaces the model
        save(folder, new_params, "rf", "again")
        assert load_model(folder, "rf")[1]["tag"] == "again"
        assert hidden(folder) == [".lock", *versions(folder)] and len(versions(folder)) == 1, (
            k,
            calls[k - 1],
            hidden(folder),
        )


def test_replacement_exceptions_clean_up_and_keep_the_old(tmp_path, monkeypatch, params, shapes):
    save(tmp_path, params, "rf", "old")

    def fail(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "symlink", fail)
    with pytest.raises(OSError, match="No space"):
        save(tmp_path, make_params(shapes, seed=2), "rf", "new")
    assert load_model(tmp_path, "rf")[1]["tag"] == "old"
    assert len(versions(tmp_path)) == 1


def child_env() -> dict:
    """The children import the same jaxface as this test process."""
    root = str(Path(W.__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}


CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    import jaxface.weights as W
    from jaxface.models.retinaface import RetinaFaceConfig

    shapes = W.expected_param_shapes("retinaface", RetinaFaceConfig())
    base = {k: np.full(s, 0.01, np.float32) for k, s in shapes.items()}
    i = int(sys.argv[2])
    while True:
        scale = float(i % 7 + 1)
        flat = {k: v * scale for k, v in base.items()}
        W.save_model(sys.argv[1], "rf", "retinaface", W.unflatten_params(flat),
                     RetinaFaceConfig().to_dict(), {"tag": i})
        print(i, flush=True)
        i += 1
    """
)


def test_sigkill_mid_conversion_leaves_a_loadable_model(tmp_path):
    folder = tmp_path / "weights"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    start = 0
    for round_, delay in enumerate((0.0, 0.05, 0.13, 0.31)):
        proc = subprocess.Popen(
            [sys.executable, str(script), str(folder), str(start)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=child_env(),
        )
        try:
            first = (
                proc.stdout.readline()
            )  # one full save done: now kill it somewhere in the next ones
            assert first.strip(), proc.stderr.read()
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        done = [int(first)] + [int(x) for x in proc.stdout.read().split()]
        loaded, meta = load_model(folder, "rf", "retinaface")
        assert meta["tag"] >= done[-1], (meta["tag"], done)
        scale = float(meta["tag"] % 7 + 1)
        v = W.flatten_params(loaded)["ClassHead_0/conv1x1/bias"]
        np.testing.assert_allclose(v, 0.01 * scale, rtol=1e-6)
        assert list_models(folder) == {"rf": "retinaface"}
        start = meta["tag"] + 100 * (round_ + 1)
    base = {
        k: np.full(s, 0.01, np.float32)
        for k, s in W.expected_param_shapes("retinaface", RetinaFaceConfig()).items()
    }
    save(folder, W.unflatten_params(base), "rf", "final")
    assert hidden(folder) == [".lock", *versions(folder)] and len(versions(folder)) == 1


CONCURRENT_CHILD = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    import jaxface.weights as W
    from jaxface.models.retinaface import RetinaFaceConfig

    folder, name, go = sys.argv[1], sys.argv[2], sys.argv[3]
    shapes = W.expected_param_shapes("retinaface", RetinaFaceConfig())
    params = W.unflatten_params({k: np.full(s, 0.01, np.float32) for k, s in shapes.items()})
    print("ready", flush=True)
    while not os.path.exists(go):
        time.sleep(0.005)
    end, i = time.monotonic() + 4.0, 0
    while time.monotonic() < end:
        W.save_model(folder, name, "retinaface", params, RetinaFaceConfig().to_dict(), {"tag": i})
        i += 1
    print(i - 1, flush=True)
    """
)


def test_concurrent_conversions_into_one_folder(tmp_path):
    """Two processes converting different models into one folder at the same time for 4 s: neither takes the
    other's unfinished version for a stale one (one lock per weights folder)."""
    folder = tmp_path / "weights"
    script = tmp_path / "child.py"
    script.write_text(CONCURRENT_CHILD)
    go = tmp_path / "go"
    procs = {
        name: subprocess.Popen(
            [sys.executable, str(script), str(folder), name, str(go)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=child_env(),
        )
        for name in ("one", "two")
    }
    for proc in procs.values():
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
    go.write_text("")
    last = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        last[name] = int(out.split()[-1])
        assert last[name] >= 3, (name, last[name])
    assert list_models(folder) == {"one": "retinaface", "two": "retinaface"}
    for name in ("one", "two"):
        assert load_model(folder, name)[1]["tag"] == last[name]
    assert hidden(folder) == sorted([".lock", *versions(folder, "one"), *versions(folder, "two")])
    assert len(hidden(folder)) == 3


def test_stale_temp_folders_are_ignored_then_cleaned(tmp_path, params):
    save(tmp_path, params, "rf", "one")
    real = tmp_path / os.readlink(tmp_path / "rf")
    # what killed runs leave: the older converter's mkdtemp folder, an unreferenced version, a temp link
    for stale in (".rf.ab12cd_3", ".other.v-zz99yy88", ".rf.v-deadbeef"):
        shutil.copytree(real, tmp_path / stale)
    os.symlink(".rf.v-deadbeef", tmp_path / ".rf.link-deadbeef")
    # a hidden folder that is not ours (holds something else): never touched
    (tmp_path / ".rf.keepme12").mkdir()
    (tmp_path / ".rf.keepme12" / "notes.txt").write_text("mine")
    assert list_models(tmp_path) == {"rf": "retinaface"}
    assert load_model(tmp_path, "rf")[1]["tag"] == "one"
    save(tmp_path, params, "other", "two")
    assert hidden(tmp_path) == sorted(
        [".lock", ".rf.keepme12", *versions(tmp_path, "rf"), *versions(tmp_path, "other")]
    )
    assert (tmp_path / ".rf.keepme12" / "notes.txt").read_text() == "mine"
    assert list_models(tmp_path) == {"other": "retinaface", "rf": "retinaface"}


def test_old_converter_killed_between_delete_and_rename_lists_nothing(tmp_path, params):
    save(tmp_path, params, "rf")
    real = tmp_path / os.readlink(tmp_path / "rf")
    (tmp_path / "rf").unlink()
    os.rename(
        real, tmp_path / ".rf.q1w2e3r4"
    )  # the old converter's hidden temp folder, target gone
    assert list_models(tmp_path) == {}
    with pytest.raises(WeightsError, match="no converted model 'rf'"):
        load_model(tmp_path, "rf")


def test_refuses_to_replace_what_is_not_a_model_folder(tmp_path, params):
    (tmp_path / "rf").mkdir()
    (tmp_path / "rf" / "thesis.tex").write_text("years of work")
    with pytest.raises(WeightsError, match="not a model folder"):
        save(tmp_path, params, "rf")
    assert (tmp_path / "rf" / "thesis.tex").read_text() == "years of work"
    (tmp_path / "file").write_text("x")
    with pytest.raises(WeightsError, match="not a model folder"):
        save(tmp_path, params, "file")
    assert (tmp_path / "file").read_text() == "x"
    assert versions(tmp_path) == [] and versions(tmp_path, "file") == []


# ---- 10. permissions follow the umask --------------------------------------------------------------------------
@pytest.mark.parametrize("umask,dir_mode,file_mode", [(0o022, 0o755, 0o644), (0o077, 0o700, 0o600)])
def test_model_folders_follow_the_umask(tmp_path, params, umask, dir_mode, file_mode):
    old = os.umask(umask)
    try:
        target = save(tmp_path / "w", params)
    finally:
        os.umask(old)
    real = target.resolve()
    assert stat.S_IMODE(real.stat().st_mode) == dir_mode
    assert stat.S_IMODE((tmp_path / "w").stat().st_mode) == dir_mode
    for f in ("params.npz", "model.json"):
        assert stat.S_IMODE((real / f).stat().st_mode) == file_mode


# ---- 9 and 4: params.npz --------------------------------------------------------------------------------------
@pytest.fixture
def model(tmp_path, params):
    """A saved model; returns the real params.npz path (inside the version folder) to be tampered with."""
    save(tmp_path, params)
    return (tmp_path / "rf").resolve() / "params.npz"


def npz_bytes(arrays: dict, compress=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compress) as zf:
        for key, a in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(a), allow_pickle=True)
            zf.writestr(f"{key}.npy", member.getvalue())
    return buf.getvalue()


def expect_load_error(model_npz: Path, *needles: str):
    folder = model_npz.parent.parent
    with pytest.raises(WeightsError) as err:
        load_model(folder, "rf", "retinaface")
    msg = str(err.value)
    assert str(folder / "rf" / "params.npz") in msg, msg
    for needle in needles:
        assert needle in msg, msg
    return msg


def flat_of(params) -> dict:
    return dict(W.flatten_params(params))


def test_empty_params(model):
    model.write_bytes(b"")
    expect_load_error(model, "empty file")


@pytest.mark.parametrize("fraction", [0.0001, 0.1, 0.5, 0.9, 0.999, -1])
def test_truncated_params(model, fraction):
    data = model.read_bytes()
    cut = len(data) - 1 if fraction == -1 else max(1, int(len(data) * fraction))
    model.write_bytes(data[:cut])
    expect_load_error(model, "truncated or corrupt")


def test_not_a_zip(model):
    model.write_bytes(os.urandom(4096))
    expect_load_error(model, "not a readable .npz")


@pytest.mark.parametrize("dtype", ["int32", "float64", "float16", "object", "complex64", "bool"])
def test_wrong_dtype(model, params, dtype):
    flat = flat_of(params)
    key = "fpn/output1/conv/kernel"
    a = flat[key]
    flat[key] = np.empty(a.shape, dtype=object) if dtype == "object" else a.astype(dtype)
    if dtype == "object":
        flat[key].fill(1.0)
    model.write_bytes(npz_bytes(flat))
    expect_load_error(model, key, "dtype", "expected float32")


def test_wrong_shape(model, params):
    flat = flat_of(params)
    key = "ClassHead_0/conv1x1/bias"
    flat[key] = np.zeros((5,), np.float32)
    model.write_bytes(npz_bytes(flat))
    expect_load_error(model, key, "shape (5,)", "expects (4,)")


def test_missing_and_extra_members(model, params):
    flat = flat_of(params)
    del flat["BboxHead_2/conv1x1/kernel"]
    flat["intruder/kernel"] = np.zeros((2,), np.float32)
    model.write_bytes(npz_bytes(flat))
    expect_load_error(model, "missing parameters BboxHead_2/conv1x1/kernel", "intruder/kernel.npy")


def test_huge_declared_shape_is_refused_before_reading(model, params):
    flat = flat_of(params)
    key = "ClassHead_0/conv1x1/bias"
    member = io.BytesIO()
    header = {"descr": "<f4", "fortran_order": False, "shape": (1 << 29, 4)}  # 8 GiB declared
    np.lib.format.write_array_header_1_0(member, header)
    member.write(b"\0" * 64)
    arrays = {k: v for k, v in flat.items() if k != key}
    raw = io.BytesIO(npz_bytes(arrays))
    with zipfile.ZipFile(raw, "a") as zf:
        zf.writestr(f"{key}.npy", member.getvalue())
    model.write_bytes(raw.getvalue())
    tracemalloc.start()
    try:
        expect_load_error(model, key, "shape (536870912, 4)", "expects (4,)")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, peak


def test_deflate_bomb_member_is_refused_without_inflating(model, params):
    """A small archive whose member inflates to 256 MiB: refused from the declared size, never decompressed."""
    flat = flat_of(params)
    key = "ClassHead_0/conv1x1/bias"
    raw = io.BytesIO(npz_bytes({k: v for k, v in flat.items() if k != key}))
    with zipfile.ZipFile(raw, "a", zipfile.ZIP_DEFLATED) as zf:
        info = zipfile.ZipInfo(f"{key}.npy")
        info.compress_type = zipfile.ZIP_DEFLATED
        with zf.open(info, "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(
                f, {"descr": "<f4", "fortran_order": False, "shape": (4,)}
            )
            zero = bytes(1 << 20)
            for _ in range(256):
                f.write(zero)
    data = raw.getvalue()
    assert len(data) < 4 << 20
    model.write_bytes(data)
    tracemalloc.start()
    try:
        expect_load_error(model, key, "declares", "refusing to read it")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, peak


def test_file_larger_than_the_model_can_take(model, params):
    flat = flat_of(params)
    flat["padding/kernel"] = np.zeros((3 << 20,), np.float32)  # 12 MiB on top of a 1.7 MB model
    model.write_bytes(npz_bytes(flat))
    expect_load_error(model, "bytes, more than the", "refusing to read it")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e30, -2e4])
def test_implausible_values_on_load(model, params, bad):
    flat = flat_of(params)
    key = "BboxHead_0/conv1x1/bias"
    flat[key] = flat[key].copy()
    flat[key][1] = bad
    model.write_bytes(npz_bytes(flat))
    msg = expect_load_error(model, key, "implausible parameter values")
    assert ("NaN or inf" in msg) == (not np.isfinite(bad))


def test_loaded_params_are_what_was_saved(tmp_path, params):
    save(tmp_path, params)
    loaded, meta = load_model(tmp_path, "rf", "retinaface")
    got, want = flat_of(loaded), flat_of(params)
    assert got.keys() == want.keys()
    for k in want:
        assert got[k].dtype == np.float32
        np.testing.assert_array_equal(got[k], want[k])
    assert meta["kind"] == "retinaface" and meta["name"] == "rf"


# ---- refusing to write bad params ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "change,needle",
    [
        (lambda f: f.__setitem__("fpn/merge1/conv/bias", np.full(64, np.nan)), "NaN or inf"),
        (lambda f: f.__setitem__("fpn/merge1/conv/bias", np.full(64, 1e30)), "plausible bound"),
        (lambda f: f.__setitem__("fpn/merge1/conv/bias", np.zeros(63)), "the model expects (64,)"),
        (lambda f: f.pop("fpn/merge1/conv/bias"), "missing parameter fpn/merge1/conv/bias"),
        (lambda f: f.__setitem__("extra/bias", np.zeros(3)), "unknown to the model: extra/bias"),
        (lambda f: f.__setitem__("fpn/merge1/conv/bias", np.array(["a"] * 64)), "not numbers"),
    ],
)
def test_save_refuses_bad_params_and_writes_nothing(tmp_path, params, change, needle):
    flat = flat_of(params)
    change(flat)
    with pytest.raises(WeightsError, match="model 'rf'") as err:
        save(tmp_path, W.unflatten_params(flat))
    assert needle in str(err.value)
    assert not tmp_path.exists() or list(tmp_path.iterdir()) == []


# ---- 9: model.json -------------------------------------------------------------------------------------------------
def _record(tmp_path):
    path = (tmp_path / "rf").resolve() / "model.json"
    return path, json.loads(path.read_text())


RECORD_CASES = {
    "not json": (b"{not json", "not a JSON model record"),
    "not utf-8": (b"\xff\xfe{}", "not a JSON model record"),
    "empty": (b"", "not a JSON model record"),
    "a list": ([1, 2], "must be a JSON object, got a list"),
    "a string": ("retinaface", "must be a JSON object, got a string"),
    "null": (None, "must be a JSON object, got null"),
    "deeply nested": (b"[" * 100000 + b"]" * 100000, "model record"),
    "no kind": ({"drop": "kind"}, "lacks 'kind'"),
    "no config": ({"drop": "config"}, "lacks 'config'"),
    "no format_version": ({"drop": "format_version"}, "lacks 'format_version'"),
    "future format": ({"format_version": 2}, "format_version 2 was written by a newer jaxface"),
    "string format": ({"format_version": "1"}, "format_version must be a positive integer"),
    "bool format": ({"format_version": True}, "format_version must be a positive integer"),
    "unknown kind": ({"kind": "yolo"}, "unknown model kind 'yolo'"),
    "kind not a string": ({"kind": ["retinaface"]}, "unknown model kind"),
    "config a list": ({"config": [1]}, "'config' must be an object, got a list"),
    "string channels": (
        {"config.stem_channels": "8"},
        "stem_channels: expected an integer, got a string",
    ),
    "fractional channels": ({"config.out_channels": 8.5}, "out_channels: expected an integer"),
    "bool slope": (
        {"config.leaky_slope": True},
        "leaky_slope: expected a finite number, got a boolean",
    ),
    "min_sizes scalar": ({"config.min_sizes": 16}, "min_sizes: expected a list"),
    "nested wrong": ({"config.stage1": [[16, "1"]]}, "stage1[0][1]: expected an integer"),
    "unknown field": ({"config.secret": 1}, "unknown field 'secret'"),
    "refused by the model": (
        {"config.num_anchors": 3},
        "does not describe a buildable retinaface model",
    ),
    "other channels": ({"config.out_channels": 32}, "shape"),
    "huge record": ({"padding": "x" * (2 << 20)}, "a model record is at most"),
}


@pytest.mark.parametrize("case", list(RECORD_CASES))
def test_malformed_model_json(tmp_path, params, case):
    save(tmp_path, params)
    path, record = _record(tmp_path)
    change, needle = RECORD_CASES[case]
    if isinstance(change, bytes):
        path.write_bytes(change)
    elif isinstance(change, dict):
        for key, value in change.items():
            if key == "drop":
                record.pop(value)
            elif key.startswith("config."):
                record["config"][key[len("config.") :]] = value
            else:
                record[key] = value
        path.write_text(json.dumps(record))
    else:
        path.write_text(json.dumps(change))
    with pytest.raises(WeightsError) as err:
        load_model(tmp_path, "rf")
    msg = str(err.value)
    assert needle in msg, msg
    assert str(tmp_path / "rf") in msg, msg
    assert list(list_models(tmp_path)) == [
        "rf"
    ]  # listed (as 'unreadable' where the record is broken)


def test_whole_numbers_are_fine_where_floats_are_expected(tmp_path, params):
    save(tmp_path, params)
    path, record = _record(tmp_path)
    record["config"]["leaky_slope"] = (
        0  # an int where the model has a float: JSON cannot tell them apart
    )
    record["config"]["mean_bgr"] = [104, 117, 123]
    path.write_text(json.dumps(record))
    assert load_model(tmp_path, "rf")[1]["config"]["leaky_slope"] == 0


def test_kind_mismatch_is_named(tmp_path, params):
    save(tmp_path, params)
    with pytest.raises(WeightsError, match="holds a 'retinaface' model, expected mobilefacenet"):
        load_model(tmp_path, "rf", "mobilefacenet")


# ---- the converter ---------------------------------------------------------------------------------------------
def _g(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def _s(text: str) -> bytes:
    raw = text.encode()
    return pickle.BINUNICODE + struct.pack("<I", len(raw)) + raw


def _i(v: int) -> bytes:
    return pickle.BININT + struct.pack("<i", v)


def _ints(xs) -> bytes:
    return pickle.MARK + b"".join(_i(int(x)) for x in xs) + pickle.TUPLE


def write_torch_zip(path: Path, state: dict) -> None:
    """A zip-format torch checkpoint of float32 tensors, written opcode by opcode (no torch here)."""
    ops = pickle.PROTO + b"\x02" + pickle.EMPTY_DICT + pickle.MARK
    storages = {}
    for n, (key, a) in enumerate(state.items()):
        a = np.ascontiguousarray(a, np.float32)
        sid = str(n)
        storages[sid] = a.tobytes()
        strides, acc = [], 1
        for d in reversed(a.shape):
            strides.insert(0, acc)
            acc *= d
        pid = (
            pickle.MARK
            + _s("storage")
            + _g("torch", "FloatStorage")
            + _s(sid)
            + _s("cpu")
            + _i(a.size)
            + pickle.TUPLE
            + pickle.BINPERSID
        )
        ops += _s(key) + _g("torch._utils", "_rebuild_tensor_v2") + pickle.MARK + pid + _i(0)
        ops += _ints(a.shape) + _ints(strides) + pickle.NEWFALSE
        ops += _g("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE
        ops += pickle.TUPLE + pickle.REDUCE
    ops += pickle.SETITEMS + pickle.STOP
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("ck/data.pkl", ops)
        zf.writestr("ck/byteorder", "little")
        for sid, raw in storages.items():
            zf.writestr(f"ck/data/{sid}", raw)
        zf.writestr("ck/version", "3\n")


@pytest.fixture(scope="module")
def retinaface_state():
    from weights_convert.torch_reader import extract_state_dict, load_checkpoint

    path = require_shared("weights", "retinaface_mnet025.pth")
    return {
        k: np.asarray(v, np.float32)
        for k, v in extract_state_dict(load_checkpoint(path)).items()
        if np.asarray(v).dtype.kind == "f"
    }


def test_all_reports_bad_files_and_converts_the_others(tmp_path, retinaface_state, capsys):
    from weights_convert.__main__ import convert_folder, main

    src = tmp_path / "ckpts"
    src.mkdir()
    write_torch_zip(src / "a_good.pth", retinaface_state)
    nan = dict(retinaface_state)
    nan["fpn.output1.1.running_var"] = nan["fpn.output1.1.running_var"].copy()
    nan["fpn.output1.1.running_var"][3] = np.nan
    write_torch_zip(src / "b_nan.pth", nan)
    huge = dict(retinaface_state, **{"BboxHead.0.conv1x1.bias": np.full(8, 1e30, np.float32)})
    write_torch_zip(src / "c_huge.pth", huge)
    (src / "d_truncated.pth").write_bytes((src / "a_good.pth").read_bytes()[:5000])
    write_torch_zip(src / "e_good_again.pth", retinaface_state)
    out = io.StringIO()
    weights = tmp_path / "weights"
    assert convert_folder(src, weights, out=out) == 1
    err = capsys.readouterr().err
    assert (
        f"{src / 'b_nan.pth'}" in err and "fpn.output1.1.running_var: 1 of 64 values are NaN" in err
    )
    assert f"{src / 'c_huge.pth'}" in err and "BboxHead_0/conv1x1/bias" in err and "1e+30" in err
    assert f"{src / 'd_truncated.pth'}" in err
    assert "Traceback" not in err
    # the two good files share the default name 'retinaface': the second gets its own folder, noted
    assert list_models(weights) == {"e_good_again": "retinaface", "retinaface": "retinaface"}
    assert "name 'retinaface' is taken by a_good.pth" in out.getvalue()
    assert load_model(weights, "retinaface")[1]["source_checkpoint"] == "a_good.pth"
    assert load_model(weights, "e_good_again")[1]["source_checkpoint"] == "e_good_again.pth"
    # one file: exit 1 with the file and the problem
    assert main(["retinaface", str(src / "c_huge.pth"), str(weights), "--name", "h"]) == 1
    err = capsys.readouterr().err
    assert str(src / "c_huge.pth") in err and "implausible" in err
    assert "h" not in list_models(weights)


def test_cli_unusable_arguments_exit_2(tmp_path, capsys):
    from weights_convert.__main__ import main

    (tmp_path / "file").write_text("x")
    ckpt = tmp_path / "ck.pth"
    ckpt.write_bytes(b"x")
    assert main(["retinaface", str(tmp_path / "missing.pth"), str(tmp_path / "w")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert main(["retinaface", str(ckpt), str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["all", str(tmp_path / "nowhere")]) == 2
    assert main(["all", str(tmp_path), str(tmp_path / "file")]) == 2
    assert (
        main(["retinaface", str(ckpt), str(tmp_path / "w")]) == 1
    )  # unreadable checkpoint: a failure
    assert str(ckpt) in capsys.readouterr().err


def test_name_from_file_and_pick_name():
    from weights_convert.__main__ import name_from_file, pick_name

    assert (
        name_from_file(Path("retinaface_mnet025_retrained_zip.pth"))
        == "retinaface_mnet025_retrained_zip"
    )
    assert name_from_file(Path(".hidden.pth")) == "hidden"
    assert name_from_file(Path("modèle ü.pth")) == "mod_le__"
    assert name_from_file(Path("___.pth")) == "model"
    for p in ("a.pth", ".x.pth", "é.pth", "-.pth", "x" * 300 + ".pth"):
        check_name(name_from_file(Path(p)))
    taken = {"rf": Path("a.pth"), "b": Path("x.pth")}
    assert pick_name("new", Path("b.pth"), taken) == "new"
    assert pick_name("rf", Path("b.pth"), taken) == "b-2"
    assert pick_name("rf", Path("c.pth"), taken) == "c"


def test_genuine_models_convert_and_load_with_normal_permissions(tmp_path):
    from weights_convert.__main__ import convert_folder

    source = require_shared("weights")
    out = io.StringIO()
    old = os.umask(0o022)
    try:
        code = convert_folder(source, tmp_path, out=out)
    finally:
        os.umask(old)
    assert code == 0, out.getvalue()
    models = list_models(tmp_path)
    assert {"retinaface", "mobilefacenet", "pfld"} <= set(models)
    for name, kind in models.items():
        params, meta = load_model(tmp_path, name, kind)
        peak = max(float(np.abs(v).max()) for v in W.flatten_params(params).values())
        assert peak < 100, (
            name,
            peak,
        )  # the bound 1e4 leaves > 100x margin over every genuine model
        assert stat.S_IMODE((tmp_path / name).resolve().stat().st_mode) == 0o755
