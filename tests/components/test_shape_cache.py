"""The expected parameter shapes a weights load checks against are kept in the compilation cache folder between
processes (tracing a model's init costs about a second per network per command), and a damaged file there is
ignored, never trusted."""

import json

import pytest

from jaxface import compile_cache, weights
from jaxface.models.mobilefacenet import MobileFaceNetConfig


@pytest.fixture
def active_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "_active", tmp_path / "cache")
    weights._expected_shapes_cached.cache_clear()
    yield tmp_path / "cache"
    weights._expected_shapes_cached.cache_clear()


def test_shapes_are_written_once_and_read_back_without_tracing(active_cache, monkeypatch):
    cfg = MobileFaceNetConfig(variant="foamliu")
    traced = weights.expected_param_shapes("mobilefacenet", cfg)
    files = list((active_cache / "param_shapes").glob("mobilefacenet-*.json"))
    assert len(files) == 1
    weights._expected_shapes_cached.cache_clear()

    def no_trace(*a):
        raise AssertionError("traced although the cache holds the shapes")

    monkeypatch.setattr(weights, "_trace_expected_shapes", no_trace)
    assert weights.expected_param_shapes("mobilefacenet", cfg) == traced
    # another config is another file (and needs the trace)
    other = MobileFaceNetConfig(variant="foamliu", embedding_size=256)
    with pytest.raises(AssertionError, match="traced"):
        weights.expected_param_shapes("mobilefacenet", other)


@pytest.mark.parametrize(
    "content",
    ["", "not json", "[]", '[["a", [1, -2]]]', '[["a", [true]]]', '{"a": [1]}', '[["a"]]'],
)
def test_a_damaged_shapes_file_is_ignored_and_rewritten(active_cache, content):
    cfg = MobileFaceNetConfig(variant="foamliu")
    good = weights.expected_param_shapes("mobilefacenet", cfg)
    path = next((active_cache / "param_shapes").glob("mobilefacenet-*.json"))
    path.write_text(content)
    weights._expected_shapes_cached.cache_clear()
    assert weights.expected_param_shapes("mobilefacenet", cfg) == good
    assert json.loads(path.read_text()) == [[k, list(v)] for k, v in good.items()]


def test_no_active_cache_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "_active", None)
    weights._expected_shapes_cached.cache_clear()
    assert (
        weights._shapes_cache_file("mobilefacenet", MobileFaceNetConfig(variant="foamliu")) is None
    )
    assert weights.expected_param_shapes("mobilefacenet", MobileFaceNetConfig(variant="foamliu"))
    weights._expected_shapes_cached.cache_clear()


def test_another_flax_or_jax_version_is_another_shapes_file(active_cache, monkeypatch):
    """Parameter names and shapes come from flax's module system as well as the model code: a cache folder kept
    across an upgrade must not hand the old version's shapes to the new one."""
    import flax
    import jax

    cfg = MobileFaceNetConfig(variant="foamliu")
    installed = weights._shapes_cache_file("mobilefacenet", cfg)
    for package in (flax, jax):
        with monkeypatch.context() as patch:
            patch.setattr(package, "__version__", "0.0.0-other")
            assert weights._shapes_cache_file("mobilefacenet", cfg) != installed, package.__name__
    assert weights._shapes_cache_file("mobilefacenet", cfg) == installed
