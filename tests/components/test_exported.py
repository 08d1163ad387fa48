"""Traced programs kept between processes (jaxface.exported): saved once, read back, same bits, safe fallbacks.

A "new process" is a new CachedJit of the same function: it holds nothing in memory, so it must find the file.
The folder is the active compilation cache folder, set here without turning the compilation cache on.
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxface import compile_cache, exported
from jaxface.exported import CachedJit, cached_jit


class Pair(NamedTuple):
    total: jax.Array
    scaled: jax.Array


class State(NamedTuple):
    count: jax.Array
    history: jax.Array


def step(state, x, bias, *, scale, mode):
    """A small jittable function with NamedTuples in and out and two static arguments."""
    y = jnp.tanh(x * scale + bias) if mode == "tanh" else jnp.sin(x * scale + bias)
    new = State(state.count + 1, jnp.roll(state.history, 1).at[0].set(y.sum()))
    return new, Pair(y.sum(axis=-1), y * 2.0)


def _args(n=6):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(3, n)), jnp.float32)
    state = State(jnp.int32(0), jnp.zeros((4,), jnp.float32))
    return state, x, jnp.float32(0.25)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "_active", tmp_path)
    return tmp_path


def _files(folder):
    return sorted((folder / "exported").glob("*.jaxexp"))


def _delta(before):
    now = exported.stats()
    return {k: now[k] - before[k] for k in now}


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert jax.tree.structure(a) == jax.tree.structure(b)


def test_second_instance_reads_the_saved_program_and_gives_the_same_bits(folder):
    reference = jax.jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    before = exported.stats()
    first = CachedJit(step, ("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    change = _delta(before)
    assert (change["exported"], change["written"], change["loaded"]) == (1, 1, 0)
    assert len(_files(folder)) == 1
    _same(first, reference)

    before = exported.stats()
    fresh = CachedJit(step, ("scale", "mode"))  # as a new process: nothing in memory
    second = fresh(*_args(), scale=1.5, mode="tanh")
    assert _delta(before)["loaded"] == 1 and _delta(before)["exported"] == 0
    _same(second, reference)
    assert isinstance(second[0], State) and isinstance(second[1], Pair)
    fresh(*_args(), scale=1.5, mode="tanh")  # the same key again: held in memory, no file read
    assert _delta(before)["loaded"] == 1
    assert fresh._cache_size() == 1


def test_static_arguments_and_shapes_each_get_their_own_program(folder):
    f = cached_jit(step, static_argnames=("scale", "mode"))
    f(*_args(), scale=1.5, mode="tanh")
    f(*_args(), scale=2.0, mode="tanh")
    f(*_args(), scale=1.5, mode="sin")
    f(*_args(8), scale=1.5, mode="tanh")
    assert len(_files(folder)) == 4
    out = f(*_args(8), scale=2.0, mode="sin")
    ref = jax.jit(step, static_argnames=("scale", "mode"))(*_args(8), scale=2.0, mode="sin")
    _same(out, ref)


def test_a_damaged_file_is_traced_again_and_replaced(folder):
    f = cached_jit(step, static_argnames=("scale", "mode"))
    f(*_args(), scale=1.5, mode="tanh")
    (path,) = _files(folder)
    good = path.read_bytes()  # what is written is intact, not always byte-identical between exports
    reference = jax.jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    for damage in (b"garbage", good[: len(good) // 2], good[:-1] + bytes([good[-1] ^ 1])):
        path.write_bytes(damage)
        before = exported.stats()
        out = CachedJit(step, ("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
        assert _delta(before)["damaged"] == 1 and _delta(before)["written"] == 1
        _same(out, reference)
        before = exported.stats()  # replaced by an intact file that the next process reads
        _same(CachedJit(step, ("scale", "mode"))(*_args(), scale=1.5, mode="tanh"), reference)
        assert _delta(before)["loaded"] == 1 and _delta(before)["damaged"] == 0


def test_a_changed_environment_or_code_traces_afresh(folder, monkeypatch):
    cached_jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    monkeypatch.setattr(exported, "_source_digest", lambda: "another version of the code")
    before = exported.stats()
    cached_jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    assert _delta(before)["exported"] == 1 and len(_files(folder)) == 2


def test_unwritable_folder_still_runs(tmp_path, monkeypatch):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    monkeypatch.setattr(compile_cache, "_active", blocked)
    before = exported.stats()
    out = cached_jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    assert _delta(before)["written"] == 0
    _same(out, jax.jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh"))


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Box:
    """A pytree node that is not a NamedTuple: not serialisable here, so the plain jit runs it."""

    value: jax.Array


def double(box):
    return Box(box.value * 2)


def test_pytrees_that_cannot_be_saved_fall_back_to_the_plain_jit(folder):
    before = exported.stats()
    out = cached_jit(double)(Box(jnp.arange(3.0)))
    np.testing.assert_array_equal(np.asarray(out.value), [0.0, 2.0, 4.0])
    assert _delta(before)["fallbacks"] == 1 and not _files(folder)


def test_nothing_is_saved_while_the_cache_is_off(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "_active", None)
    out = cached_jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    _same(out, jax.jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh"))
    assert not (tmp_path / "exported").exists()


def test_bound_static_arguments(folder):
    bound = cached_jit(step, static_argnames=("scale", "mode")).bind(scale=1.5, mode="tanh")
    reference = jax.jit(step, static_argnames=("scale", "mode"))(*_args(), scale=1.5, mode="tanh")
    _same(bound(*_args()), reference)
    assert bound._cache_size() == 1
