"""Shared conversion rules: layout transposes, BatchNorm folding, and the one error that lists every mismatch."""

import hashlib
from pathlib import Path

import jax
import numpy as np

from jaxface.weights import (
    MAX_ABS_VALUE,
    expected_param_shapes,
    flatten_params,
    unflatten_params,
    value_problems,
)

BN_EPS = 1e-5  # torch nn.BatchNorm default


class ConversionError(ValueError):
    """A checkpoint does not fit the target architecture; the message lists every mismatch."""


class StateDictReader:
    """Hands out checkpoint tensors by name and remembers which ones were used, so leftovers can be reported."""

    def __init__(
        self,
        state: dict[str, np.ndarray],
        source: str,
        ignore_suffixes: tuple[str, ...] = ("num_batches_tracked",),
    ):
        self.state = state
        self.source = source
        self.used: set[str] = set()
        self.missing: list[str] = []
        self.ignore_suffixes = ignore_suffixes

    def get(self, key: str, shape: tuple[int, ...] | None = None) -> np.ndarray | None:
        if key not in self.state:
            self.missing.append(key)
            return None
        self.used.add(key)
        value = np.asarray(self.state[key], dtype=np.float64)
        if shape is not None and tuple(value.shape) != tuple(shape):
            self.missing.append(f"{key} (shape {tuple(value.shape)}, expected {tuple(shape)})")
            return None
        return value

    def has(self, key: str) -> bool:
        return key in self.state

    def leftovers(self) -> list[str]:
        return sorted(
            k for k in self.state if k not in self.used and not k.endswith(self.ignore_suffixes)
        )


def conv_kernel(w_oihw: np.ndarray) -> np.ndarray:
    """torch conv (O, I, kh, kw) -> HWIO; a depthwise (C, 1, kh, kw) becomes (kh, kw, 1, C)."""
    return np.transpose(w_oihw, (2, 3, 1, 0))


def fold_bn(
    reader: StateDictReader,
    conv_key: str | None,
    bn_prefix: str,
    out_channels: int,
    eps: float = BN_EPS,
    conv_bias_key: str | None = None,
):
    """Fold ``bn_prefix`` (weight, bias, running_mean, running_var) into the conv ``conv_key`` (OIHW).

    Returns (kernel HWIO, bias) as float64 numpy, or (None, None) when a key was missing (recorded in the reader).
    With ``conv_key`` None only the BN affine is returned, as (scale, shift).
    """
    gamma = reader.get(f"{bn_prefix}.weight", (out_channels,))
    beta = reader.get(f"{bn_prefix}.bias", (out_channels,))
    mean = reader.get(f"{bn_prefix}.running_mean", (out_channels,))
    var = reader.get(f"{bn_prefix}.running_var", (out_channels,))
    w = reader.get(conv_key) if conv_key else None
    b = reader.get(conv_bias_key, (out_channels,)) if conv_bias_key else None
    if any(v is None for v in (gamma, beta, mean, var)) or (conv_key and w is None):
        return None, None
    scale = gamma / np.sqrt(var + eps)
    shift = beta - mean * scale
    if b is not None:
        shift = shift + b * scale
    if conv_key is None:
        return scale, shift
    if w.shape[0] != out_channels:
        reader.missing.append(f"{conv_key} (out channels {w.shape[0]}, expected {out_channels})")
        return None, None
    return conv_kernel(w * scale[:, None, None, None]), shift


def check_tree(
    source: str, arch: str, params: dict, reader: StateDictReader, expected_shapes: dict
) -> None:
    """Raise one ConversionError listing missing keys, unused keys and shape mismatches against ``eval_shape``."""
    problems = [f"  - missing or wrong in checkpoint: {m}" for m in reader.missing]
    problems += [f"  + unused checkpoint key: {k}" for k in reader.leftovers()]
    got = {k: v.shape for k, v in flatten_params(params).items()} if not reader.missing else {}
    want = {
        "/".join(str(getattr(k, "key", k)) for k in path): tuple(leaf.shape)
        for path, leaf in jax.tree_util.tree_flatten_with_path(expected_shapes)[0]
    }
    if got:
        for k in sorted(set(want) - set(got)):
            problems.append(f"  - model parameter not filled: {k} {want[k]}")
        for k in sorted(set(got) - set(want)):
            problems.append(f"  + produced parameter unknown to the model: {k} {got[k]}")
        for k in sorted(set(got) & set(want)):
            if tuple(got[k]) != tuple(want[k]):
                problems.append(
                    f"  ! shape of {k}: converted {tuple(got[k])}, model expects {want[k]}"
                )
    if problems:
        raise ConversionError(
            f"{source} does not match the {arch} architecture ({len(problems)} problem(s)):\n"
            + "\n".join(problems)
        )


def model_shapes(kind: str, cfg) -> dict:
    """The Flax parameter tree of ``kind`` built from ``cfg`` as ShapeDtypeStructs, from the same cached
    ``eval_shape`` that ``jaxface.weights.save_model`` validates against (traced once per config)."""
    flat = expected_param_shapes(kind, cfg)
    return unflatten_params({k: jax.ShapeDtypeStruct(s, np.float32) for k, s in flat.items()})


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def to_float32(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), tree)


def _arrays(obj, prefix: str = "", depth: int = 0):
    """(dotted key, array) of every float array in a checkpoint object (dicts, lists, tuples; depth-limited)."""
    if depth > 8:
        return
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc":
            yield prefix or "<root>", obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _arrays(v, f"{prefix}.{k}" if prefix else str(k), depth + 1)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _arrays(v, f"{prefix}.{i}" if prefix else str(i), depth + 1)


def check_checkpoint_values(obj, source: str) -> None:
    """Raise one ConversionError naming every checkpoint tensor that holds NaN or inf (before any conversion)."""
    bad = []
    for key, a in _arrays(obj):
        finite = np.isfinite(a)
        if not finite.all():
            bad.append(f"  ! {key}: {int((~finite).sum())} of {a.size} values are NaN or inf")
    if bad:
        raise ConversionError(
            f"{source} holds non-finite values in {len(bad)} tensor(s):\n" + "\n".join(bad[:20])
        )


def check_converted_values(params: dict, source: str, arch: str) -> None:
    """Converted (BatchNorm-folded) values must be finite and within ``jaxface.weights.MAX_ABS_VALUE`` (1e4; the
    genuine models stay below 64): anything beyond is a corrupt or hostile checkpoint, refused before writing."""
    problems = value_problems(flatten_params(params))
    if problems:
        raise ConversionError(
            f"{source}: the converted {arch} has implausible values (bound |value| <= {MAX_ABS_VALUE:g}) in "
            f"{len(problems)} parameter(s):\n" + "\n".join(f"  ! {p}" for p in problems[:20])
        )
