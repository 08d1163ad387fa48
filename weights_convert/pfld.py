"""polarisZhao/PFLD-pytorch checkpoints -> :class:`jaxface.models.pfld.PFLD`.

The checkpoint is ``{'epoch', 'pfld_backbone': PFLDInference state dict, 'auxiliarynet': AuxiliaryNet state dict}``
(zip or legacy format). Both state dicts are read as one, with their keys prefixed ``pfld_backbone.`` and
``auxiliarynet.``, so that a mismatch names the full path. Rules (BatchNorm eps 1e-5 folded into the conv before it):

* ``conv1`` + ``bn1``, ``conv2`` + ``bn2``: 3x3 convs;
* each inverted residual ``<name>.conv.{0,1}`` (1x1 + BN), ``.{3,4}`` (3x3 depthwise + BN), ``.{6,7}`` (1x1 + BN);
* ``conv7.{0,1}``: conv + BN; ``conv8``: 7x7 conv with bias (``bn8`` is defined upstream but never applied: its keys
  are consumed and dropped); ``fc``: Linear 176 -> 196;
* AuxiliaryNet ``conv{1..4}.{0,1}`` conv + BN, ``fc1``, ``fc2``.
"""

from dataclasses import dataclass

import numpy as np

from jaxface.models.pfld import PFLDConfig
from weights_convert.common import (
    ConversionError,
    StateDictReader,
    check_tree,
    conv_kernel,
    fold_bn,
    to_float32,
)
from weights_convert.torch_reader import is_tensor_dict, strip_prefix

KIND = "pfld"
PARTS = ("pfld_backbone", "auxiliarynet")
# Defined in PFLDInference.__init__ but not used in its forward(): consumed without effect.
UNUSED_UPSTREAM = tuple(
    f"pfld_backbone.bn8.{k}" for k in ("weight", "bias", "running_mean", "running_var")
)

BACKBONE_BLOCKS = (
    # (name, in, out, expand ratio)
    ("conv3_1", 64, 64, 2),
    ("block3_2", 64, 64, 2),
    ("block3_3", 64, 64, 2),
    ("block3_4", 64, 64, 2),
    ("block3_5", 64, 64, 2),
    ("conv4_1", 64, 128, 2),
    ("conv5_1", 128, 128, 4),
    ("block5_2", 128, 128, 4),
    ("block5_3", 128, 128, 4),
    ("block5_4", 128, 128, 4),
    ("block5_5", 128, 128, 4),
    ("block5_6", 128, 128, 4),
    ("conv6_1", 128, 16, 2),
)


@dataclass(frozen=True)
class ConvBN:
    path: str
    weight: str
    bn: str
    out_channels: int


@dataclass(frozen=True)
class ConvBias:
    path: str
    weight: str
    bias: str
    out_channels: int


@dataclass(frozen=True)
class Linear:
    path: str
    weight: str
    bias: str
    in_features: int
    out_features: int


def flat_state(obj) -> dict[str, np.ndarray] | None:
    """The two state dicts merged under ``pfld_backbone.`` / ``auxiliarynet.``; None when ``obj`` is not shaped so."""
    if not isinstance(obj, dict) or not all(p in obj and is_tensor_dict(obj[p]) for p in PARTS):
        return None
    state = {}
    for part in PARTS:
        for key, value in strip_prefix(obj[part]).items():
            state[f"{part}.{key}"] = value
    return state


def matches(obj) -> bool:
    state = flat_state(obj)
    return state is not None and "pfld_backbone.conv3_1.conv.0.weight" in state


def default_name(obj) -> str:
    return "pfld"


def build_table(cfg: PFLDConfig) -> list:
    w = cfg.width_factor
    b, a = "pfld_backbone", "auxiliarynet"
    rules: list = [
        ConvBN("conv1", f"{b}.conv1.weight", f"{b}.bn1", 64 * w),
        ConvBN("conv2", f"{b}.conv2.weight", f"{b}.bn2", 64 * w),
    ]
    for name, cin, cout, t in BACKBONE_BLOCKS:
        hidden = cin * w * t
        rules += [
            ConvBN(f"{name}/expand", f"{b}.{name}.conv.0.weight", f"{b}.{name}.conv.1", hidden),
            ConvBN(f"{name}/depthwise", f"{b}.{name}.conv.3.weight", f"{b}.{name}.conv.4", hidden),
            ConvBN(f"{name}/project", f"{b}.{name}.conv.6.weight", f"{b}.{name}.conv.7", cout * w),
        ]
    rules += [
        ConvBN("conv7", f"{b}.conv7.0.weight", f"{b}.conv7.1", 32 * w),
        ConvBias("conv8", f"{b}.conv8.weight", f"{b}.conv8.bias", 128 * w),
        Linear("fc", f"{b}.fc.weight", f"{b}.fc.bias", 176 * w, 2 * cfg.num_landmarks),
    ]
    for i, cout in enumerate((128, 128, 32, 128), start=1):
        rules.append(
            ConvBN(f"auxiliarynet/conv{i}", f"{a}.conv{i}.0.weight", f"{a}.conv{i}.1", cout)
        )
    rules += [
        Linear("auxiliarynet/fc1", f"{a}.fc1.weight", f"{a}.fc1.bias", 128, 32),
        Linear("auxiliarynet/fc2", f"{a}.fc2.weight", f"{a}.fc2.bias", 32, 3),
    ]
    return rules


def _set(tree: dict, path: str, leaf: str, value: np.ndarray) -> None:
    node = tree
    for part in path.split("/"):
        node = node.setdefault(part, {})
    node[leaf] = value


def apply_table(rules: list, reader: StateDictReader) -> dict:
    params: dict = {}
    for rule in rules:
        if isinstance(rule, ConvBN):
            kernel, bias = fold_bn(reader, rule.weight, rule.bn, rule.out_channels)
        elif isinstance(rule, ConvBias):
            w = reader.get(rule.weight)
            bias = reader.get(rule.bias, (rule.out_channels,))
            kernel = conv_kernel(w) if w is not None and w.ndim == 4 else None
            if w is not None and w.ndim != 4:
                reader.missing.append(
                    f"{rule.weight} (shape {w.shape}, expected a 4-d conv weight)"
                )
        elif isinstance(rule, Linear):
            w = reader.get(rule.weight, (rule.out_features, rule.in_features))
            bias = reader.get(rule.bias, (rule.out_features,))
            kernel = w.T if w is not None else None
        else:  # pragma: no cover - table construction bug
            raise TypeError(f"unknown rule {rule!r}")
        if kernel is not None and bias is not None:
            _set(params, rule.path, "kernel", kernel)
            _set(params, rule.path, "bias", bias)
    return params


def expected_shapes(cfg: PFLDConfig):
    import jax
    import jax.numpy as jnp

    from jaxface.models.pfld import PFLD

    dummy = jax.ShapeDtypeStruct((1, cfg.input_size, cfg.input_size, 3), jnp.float32)
    return jax.eval_shape(PFLD(cfg).init, jax.random.PRNGKey(0), dummy)["params"]


def check_finite(params: dict, cfg: PFLDConfig, source: str) -> None:
    """A forward pass on a mid-grey crop must give finite landmarks and angles before anything is written."""
    import jax
    import jax.numpy as jnp

    from jaxface.models.pfld import PFLD, preprocess

    model = PFLD(cfg)
    forward = jax.jit(lambda p, crops: model.apply({"params": p}, preprocess(crops, cfg))[0])
    out = forward(
        jax.tree_util.tree_map(jnp.asarray, params),
        jnp.full((1, cfg.input_size, cfg.input_size, 3), 128, jnp.uint8),
    )
    if not all(bool(jnp.all(jnp.isfinite(v))) for v in out):
        raise ConversionError(
            f"{source}: the converted PFLD gives non-finite outputs on a grey crop"
        )


def convert(obj, source: str, *, verify_forward: bool = True):
    """Checkpoint object -> (params, config dict, extra metadata). Raises ConversionError listing every mismatch."""
    state = flat_state(obj)
    if state is None:
        found = sorted(obj)[:10] if isinstance(obj, dict) else type(obj).__name__
        raise ConversionError(
            f"{source} is not a PFLD-pytorch checkpoint: expected a dict with state dicts under {list(PARTS)}, "
            f"found {found}"
        )
    first = state.get("pfld_backbone.fc.weight")
    num_landmarks = (
        int(np.shape(first)[0]) // 2 if first is not None and np.ndim(first) == 2 else 98
    )
    cfg = PFLDConfig.polariszhao(num_landmarks=num_landmarks)
    reader = StateDictReader(state, source)
    params = apply_table(build_table(cfg), reader)
    for key in UNUSED_UPSTREAM:
        if reader.has(key):
            reader.used.add(key)
    check_tree(source, "PFLD (PFLDInference + AuxiliaryNet)", params, reader, expected_shapes(cfg))
    params = to_float32(params)
    if verify_forward:
        check_finite(params, cfg, source)
    meta = {
        "num_landmarks": num_landmarks,
        "epoch": obj.get("epoch") if isinstance(obj.get("epoch"), int) else None,
    }
    return params, cfg.to_dict(), meta
