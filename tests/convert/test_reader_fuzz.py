"""Property-based fuzzing of the torch-free reader.

Properties, over random sizes, strides, offsets, element counts, truncations and byte damage in both formats:

* a view is accepted exactly when every element it addresses lies inside its storage and it has no more
  elements than the storage, and then its values are those at the addresses the strides give (so nothing
  outside the file's bytes is ever read);
* any damaged file gives a result or a CheckpointError naming the file, never another exception or a crash;
* reading one file never holds more than ``memory_bound(file size)`` bytes at its peak (traced by tracemalloc,
  which sees numpy's buffers too), and a corpus of damaged files read in a fresh process grows its peak RSS by
  less than ``RSS_BOUND_MIB``.
"""

import math
import random
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reader_craft import pid, pkl, state, tensor, write
from test_reader_hostile import run_child

from weights_convert.torch_reader import SLACK, CheckpointError, load_checkpoint

FAST = settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
LONG = settings(
    max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
RSS_BOUND_MIB = 48


def memory_bound(file_size: int) -> int:
    """What the reader may hold at its peak for one file: the file's bytes, the zip entries read from it and the
    tensors made from it (each at most 2 x size + SLACK), and the pickle machine's objects (under 100 bytes per
    pickle byte)."""
    return 5 * file_size + 2 * SLACK + 100 * file_size + 2**20


sizes = st.one_of(
    st.integers(0, 5), st.integers(-3, 40), st.sampled_from([2**31 - 1, 2**31, 2**40])
)
strides = st.one_of(
    st.integers(-7, 7), st.sampled_from([-(2**40), 2**40, 2**48, 2**48 + 1, -(2**63), 2**63])
)
offsets = st.one_of(
    st.integers(-2, 30), st.sampled_from([-(2**40), 2**40, 2**63 - 1, 2**63, 2**64])
)


@st.composite
def views(draw):
    ndim = draw(st.integers(0, 4))
    size = tuple(draw(st.lists(sizes, min_size=ndim, max_size=ndim)))
    stride = tuple(draw(st.lists(strides, min_size=ndim, max_size=ndim)))
    return draw(st.integers(0, 24)), size, stride, draw(offsets)


def oracle(numel: int, size, stride, offset):
    """The tensor the reader must return, or None where it must refuse: written from the rules, not the code."""
    if not 0 <= offset < 2**63:
        return None
    if any(not 0 <= n <= 2**31 - 1 for n in size) or any(abs(s) > 2**48 for s in stride):
        return None
    count = math.prod(size)
    if math.prod(max(n, 1) for n in size) > 2**40:
        return None
    if count == 0:
        return np.zeros(size, np.float32)
    if count > numel:
        return None
    grids = np.meshgrid(*[np.arange(n) for n in size], indexing="ij") if size else []
    addresses = offset + sum(
        (g.astype(object) * s for g, s in zip(grids, stride)), np.zeros(size, object)
    )
    addresses = np.asarray(addresses, dtype=object)
    if addresses.min() < 0 or addresses.max() >= numel:
        return None
    storage = np.arange(numel, dtype=np.float32) + 0.5
    return storage[addresses.astype(np.int64)]


def _file(tmp_dir, fmt, numel, size, stride, offset):
    body = tensor(storage=pid("0", numel), size=size, stride=stride, offset=offset)
    raw = {"0": (np.arange(numel, dtype=np.float32) + 0.5).tobytes()}
    return write(fmt, tmp_dir / f"fuzz.{fmt}", pkl(state({"w": body})), raw)


def _load_traced(path):
    tracemalloc.start()
    try:
        try:
            result = load_checkpoint(path)
        except CheckpointError as exc:
            assert str(path) in str(exc)
            result = exc
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= memory_bound(path.stat().st_size), (peak, path.stat().st_size)
    return result


def _check_view(tmp_path, fmt, view):
    numel, size, stride, offset = view
    path = _file(tmp_path, fmt, numel, size, stride, offset)
    expected = oracle(numel, size, stride, offset)
    result = _load_traced(path)
    if expected is None:
        assert isinstance(result, CheckpointError), (view, result)
    else:
        assert not isinstance(result, CheckpointError), (view, result)
        np.testing.assert_array_equal(result["w"], expected)
        assert result["w"].shape == tuple(size)


@FAST
@given(view=views(), fmt=st.sampled_from(["zip", "legacy"]))
def test_views_are_read_exactly_when_inside_their_storage(tmp_path, fmt, view):
    _check_view(tmp_path, fmt, view)


@pytest.mark.slow
@LONG
@given(view=views(), fmt=st.sampled_from(["zip", "legacy"]))
def test_views_are_read_exactly_when_inside_their_storage_long(tmp_path, fmt, view):
    _check_view(tmp_path, fmt, view)


def _damage(blob: bytes, rng: random.Random) -> bytes:
    blob = bytearray(blob)
    for _ in range(rng.randint(1, 4)):
        action = rng.random()
        at = rng.randrange(len(blob) + 1)
        if action < 0.3:
            blob = blob[:at]
        elif action < 0.6 and blob:
            blob[min(at, len(blob) - 1)] = rng.randrange(256)
        elif action < 0.8:
            blob[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 9)))
        elif blob:  # overwrite 8 bytes with a large little-endian count, the usual length field
            value = rng.choice([2**31 - 1, 2**32 - 1, 2**40, 2**62, 2**63 - 1])
            blob[at : at + 8] = value.to_bytes(8, "little")
    return bytes(blob)


def _check_damaged(tmp_path, fmt, view, seed):
    path = _file(tmp_path, fmt, *view)
    path.write_bytes(_damage(path.read_bytes(), random.Random(seed)))
    _load_traced(path)  # a result or a CheckpointError naming the file; anything else fails here


@FAST
@given(view=views(), fmt=st.sampled_from(["zip", "legacy"]), seed=st.integers(0, 2**32))
def test_damaged_files_give_results_or_checkpoint_errors(tmp_path, fmt, view, seed):
    _check_damaged(tmp_path, fmt, view, seed)


@pytest.mark.slow
@LONG
@given(view=views(), fmt=st.sampled_from(["zip", "legacy"]), seed=st.integers(0, 2**32))
def test_damaged_files_give_results_or_checkpoint_errors_long(tmp_path, fmt, view, seed):
    _check_damaged(tmp_path, fmt, view, seed)


def _corpus(tmp_path, count: int) -> list:
    rng = random.Random(1234)
    paths = []
    for k in range(count):
        fmt = rng.choice(["zip", "legacy"])
        ndim = rng.randint(0, 3)
        size = tuple(rng.choice([0, 1, 2, 3, 2**20, 2**31 - 1]) for _ in range(ndim))
        stride = tuple(rng.choice([0, 1, -1, 3, 2**40, -(2**40)]) for _ in range(ndim))
        offset = rng.choice([0, 1, 5, 2**40])
        numel = rng.choice([0, 1, 6, 2**16])
        sub = tmp_path / str(k)
        sub.mkdir()
        path = _file(sub, fmt, numel, size, stride, offset)
        if rng.random() < 0.7:
            path.write_bytes(_damage(path.read_bytes(), rng))
        paths.append(path)
    return paths


def test_a_damaged_corpus_never_crashes_or_balloons_a_fresh_process(tmp_path):
    report = run_child(_corpus(tmp_path, 200))
    assert {outcome for _, outcome, _ in report["results"]} <= {"read", "CheckpointError"}
    assert report["rss_growth_kib"] < RSS_BOUND_MIB * 1024, report["rss_growth_kib"]


def test_the_oracle_agrees_with_hand_cases():
    assert oracle(6, (2, 3), (3, 1), 0).tolist() == [[0.5, 1.5, 2.5], [3.5, 4.5, 5.5]]
    assert oracle(6, (3,), (-1,), 5).tolist() == [5.5, 4.5, 3.5]
    assert oracle(6, (3,), (-1,), 1) is None
    assert oracle(6, (7,), (0,), 0) is None
    assert oracle(6, (0, 2**31 - 1), (1, 1), 2**40).shape == (0, 2**31 - 1)
    assert oracle(1, (), (), 0).tolist() == 0.5
    assert oracle(0, (0, 2**31 - 1, 2**31 - 1), (0, 0, 0), 0) is None  # found by the long fuzz run
