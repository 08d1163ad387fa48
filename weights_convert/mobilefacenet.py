"""MobileFaceNet checkpoints of the three published layouts -> :class:`jaxface.models.mobilefacenet.MobileFaceNet`.

The layout is recognised from the state dict keys:

* ``foamliu`` (foamliu/MobileFaceNet): ``conv1.0`` / ``conv1.1`` (ConvBNReLU),
  ``dw_conv.{depthwise,pointwise,bn1,bn2}``, ``features.<i>.conv.{0.0,0.1,1.0,1.1,2,3}``, ``conv2.{0,1}``,
  ``gdconv.{depthwise,bn}``, ``conv3`` (with bias), ``bn``.
* ``xiaoccer`` (Xiaoccer/MobileFaceNet_Pytorch): ``conv1.{conv,bn,prelu}``, ``dw_conv1.*``, ``blocks.<i>.conv.<0-7>``
  (conv, BN, PReLU, dw conv, BN, PReLU, conv, BN), ``conv2.*``, ``linear7.{conv,bn}`` (7x6 GDC), ``linear1.{conv,bn}``.
* ``insightface`` (TreB1eN/InsightFace_Pytorch ``MobileFaceNet``): ``conv1``, ``conv2_dw``, ``conv_23``,
  ``conv_3.model.<i>``, ``conv_34``, ``conv_4.model.<i>``, ``conv_45``, ``conv_5.model.<i>`` (each ``conv``,
  ``conv_dw``, ``project``), ``conv_6_sep``, ``conv_6_dw``, ``linear`` (no bias) and ``bn`` (BatchNorm1d).

Every rule is one row of an explicit table (Flax path <- torch keys); BatchNorm (eps 1e-5) is folded into the preceding
convolution or linear layer. All missing keys, unused keys and shape mismatches are collected and raised as one
:class:`~weights_convert.common.ConversionError`.
"""

import dataclasses
from dataclasses import dataclass

import jax
import numpy as np

from jaxface.models.mobilefacenet import MobileFaceNetConfig
from weights_convert.common import ConversionError, StateDictReader, check_tree, fold_bn, to_float32
from weights_convert.torch_reader import CheckpointError, extract_state_dict

KIND = "mobilefacenet"

# Keys that identify each layout (any one is enough; the layout with most hits wins).
SIGNATURES = {
    "foamliu": (
        "gdconv.depthwise.weight",
        "dw_conv.pointwise.weight",
        "features.0.conv.0.0.weight",
        "conv3.weight",
    ),
    "xiaoccer": (
        "linear7.conv.weight",
        "dw_conv1.conv.weight",
        "blocks.0.conv.0.weight",
        "linear1.conv.weight",
    ),
    "insightface": (
        "conv_6_dw.conv.weight",
        "conv_23.conv.conv.weight",
        "conv_6_sep.conv.weight",
        "linear.weight",
    ),
}
# Published checkpoints whose input preprocessing differs from their layout's preset, by the sha256 of the file:
# the layout tells the architecture, not how the weights were trained. (note, config fields to override)
KNOWN_RELEASES = {
    "28295199db4ef2a2f3d8451bdbe7b4d859e75642af9fdae45fe81556ac41de95": (
        "InsightFace model-y1-test2 (MXNet release, in the TreB1eN layout): its graph subtracts 127.5 and "
        "multiplies by 1/128",
        {"std_bgr": (128.0, 128.0, 128.0)},
    ),
}
DEFAULT_NAMES = {
    "foamliu": "mobilefacenet",
    "xiaoccer": "mobilefacenet_xiaoccer",
    "insightface": "mobilefacenet512",
}


@dataclass(frozen=True)
class ConvRule:
    """Flax ``path/{kernel,bias}`` <- torch conv ``weight`` (OIHW) with BN ``bn`` folded in (optional conv bias)."""

    path: str
    weight: str
    bn: str
    out_channels: int
    conv_bias: str | None = None


@dataclass(frozen=True)
class PReLURule:
    """Flax ``path/alpha`` <- torch ``nn.PReLU(C).weight`` (C,)."""

    path: str
    weight: str
    channels: int


@dataclass(frozen=True)
class DenseRule:
    """Flax Dense ``path/{kernel (in, out), bias}`` <- torch linear (out, in) or 1x1 conv (out, in, 1, 1), BN folded."""

    path: str
    weight: str
    bn: str
    in_features: int
    out_features: int
    bias: str | None = None


def _state_dict(obj) -> dict[str, np.ndarray]:
    try:
        return extract_state_dict(obj)
    except CheckpointError as exc:
        raise ConversionError(f"not a MobileFaceNet checkpoint: {exc}") from exc


def detect_layout(state: dict) -> str | None:
    """'foamliu', 'xiaoccer', 'insightface', or None when no signature key is present."""
    hits = {layout: sum(k in state for k in keys) for layout, keys in SIGNATURES.items()}
    best = max(hits, key=hits.get)
    return best if hits[best] else None


def matches(obj) -> bool:
    try:
        state = extract_state_dict(obj)
    except CheckpointError:
        return False
    return detect_layout(state) is not None


def default_name(obj) -> str:
    return DEFAULT_NAMES[detect_layout(_state_dict(obj))]


def infer_config(state: dict, layout: str) -> MobileFaceNetConfig:
    """The preset of ``layout`` with the embedding size and input size read from the checkpoint where present."""
    override = {}
    last_key, gdc_key = {
        "foamliu": ("conv3.weight", "gdconv.depthwise.weight"),
        "xiaoccer": ("linear1.conv.weight", "linear7.conv.weight"),
        "insightface": ("linear.weight", "conv_6_dw.conv.weight"),
    }[layout]
    if last_key in state and np.ndim(state[last_key]) >= 2:
        override["embedding_size"] = int(np.shape(state[last_key])[0])
    if gdc_key in state and np.ndim(state[gdc_key]) == 4:
        kh, kw = np.shape(state[gdc_key])[2:]
        override["input_size"] = (16 * int(kh), 16 * int(kw))
    return MobileFaceNetConfig.preset(layout, **override)


def _block_torch_names(layout: str, cfg: MobileFaceNetConfig) -> list[str]:
    count = sum(n for _, _, n, _ in cfg.bottlenecks)
    if layout == "foamliu":
        return [f"features.{i}" for i in range(count)]
    if layout == "xiaoccer":
        return [f"blocks.{i}" for i in range(count)]
    # TreB1eN groups the paper's stages as Depth_Wise (the strided first block) + Residual(model.<i>) of the rest,
    # except the first stage, whose strided block is conv_23 and whose 4 others are conv_3.
    names = []
    stage_names = [
        ("conv_23", "conv_3"),
        ("conv_34", None),
        (None, "conv_4"),
        ("conv_45", None),
        (None, "conv_5"),
    ]
    for (_t, _c, n, _s), (first, rest) in zip(cfg.bottlenecks, stage_names, strict=False):
        if first is not None:
            names.append(first)
            names += [f"{rest}.model.{i}" for i in range(n - 1)] if rest else []
        else:
            names += [f"{rest}.model.{i}" for i in range(n)]
    return names


def build_table(layout: str, cfg: MobileFaceNetConfig) -> list:
    """The explicit list of conversion rules for ``layout`` and ``cfg``."""
    rules: list = []
    stem = cfg.stem_channels
    if layout == "foamliu":
        rules += [
            ConvRule("conv1/conv", "conv1.0.weight", "conv1.1", stem),
            ConvRule("conv2_dw/conv", "dw_conv.depthwise.weight", "dw_conv.bn1", stem),
            ConvRule("conv2_pw/conv", "dw_conv.pointwise.weight", "dw_conv.bn2", stem),
        ]
    else:
        first, dw = ("conv1", "dw_conv1") if layout == "xiaoccer" else ("conv1", "conv2_dw")
        rules += [
            ConvRule("conv1/conv", f"{first}.conv.weight", f"{first}.bn", stem),
            PReLURule("conv1/prelu", f"{first}.prelu.weight", stem),
            ConvRule("conv2_dw/conv", f"{dw}.conv.weight", f"{dw}.bn", stem),
            PReLURule("conv2_dw/prelu", f"{dw}.prelu.weight", stem),
        ]
    in_channels = stem
    torch_blocks = _block_torch_names(layout, cfg)
    index = 0
    for t, c, n, _ in cfg.bottlenecks:
        for _ in range(n):
            hidden = in_channels * t
            flax = f"bottleneck_{index}"
            tb = torch_blocks[index] if index < len(torch_blocks) else f"<block {index}>"
            if layout == "foamliu":
                rules += [
                    ConvRule(
                        f"{flax}/expand/conv", f"{tb}.conv.0.0.weight", f"{tb}.conv.0.1", hidden
                    ),
                    ConvRule(
                        f"{flax}/depthwise/conv", f"{tb}.conv.1.0.weight", f"{tb}.conv.1.1", hidden
                    ),
                    ConvRule(f"{flax}/project/conv", f"{tb}.conv.2.weight", f"{tb}.conv.3", c),
                ]
            elif layout == "xiaoccer":
                rules += [
                    ConvRule(f"{flax}/expand/conv", f"{tb}.conv.0.weight", f"{tb}.conv.1", hidden),
                    PReLURule(f"{flax}/expand/prelu", f"{tb}.conv.2.weight", hidden),
                    ConvRule(
                        f"{flax}/depthwise/conv", f"{tb}.conv.3.weight", f"{tb}.conv.4", hidden
                    ),
                    PReLURule(f"{flax}/depthwise/prelu", f"{tb}.conv.5.weight", hidden),
                    ConvRule(f"{flax}/project/conv", f"{tb}.conv.6.weight", f"{tb}.conv.7", c),
                ]
            else:
                rules += [
                    ConvRule(
                        f"{flax}/expand/conv", f"{tb}.conv.conv.weight", f"{tb}.conv.bn", hidden
                    ),
                    PReLURule(f"{flax}/expand/prelu", f"{tb}.conv.prelu.weight", hidden),
                    ConvRule(
                        f"{flax}/depthwise/conv",
                        f"{tb}.conv_dw.conv.weight",
                        f"{tb}.conv_dw.bn",
                        hidden,
                    ),
                    PReLURule(f"{flax}/depthwise/prelu", f"{tb}.conv_dw.prelu.weight", hidden),
                    ConvRule(
                        f"{flax}/project/conv", f"{tb}.project.conv.weight", f"{tb}.project.bn", c
                    ),
                ]
            in_channels = c
            index += 1
    last, emb = cfg.last_channels, cfg.embedding_size
    if layout == "foamliu":
        rules += [
            ConvRule("conv_6_sep/conv", "conv2.0.weight", "conv2.1", last),
            ConvRule("conv_6_dw", "gdconv.depthwise.weight", "gdconv.bn", last),
            DenseRule("linear", "conv3.weight", "bn", last, emb, bias="conv3.bias"),
        ]
    elif layout == "xiaoccer":
        rules += [
            ConvRule("conv_6_sep/conv", "conv2.conv.weight", "conv2.bn", last),
            PReLURule("conv_6_sep/prelu", "conv2.prelu.weight", last),
            ConvRule("conv_6_dw", "linear7.conv.weight", "linear7.bn", last),
            DenseRule("linear", "linear1.conv.weight", "linear1.bn", last, emb),
        ]
    else:
        rules += [
            ConvRule("conv_6_sep/conv", "conv_6_sep.conv.weight", "conv_6_sep.bn", last),
            PReLURule("conv_6_sep/prelu", "conv_6_sep.prelu.weight", last),
            ConvRule("conv_6_dw", "conv_6_dw.conv.weight", "conv_6_dw.bn", last),
            DenseRule("linear", "linear.weight", "bn", last, emb),
        ]
    return rules


def _set(tree: dict, path: str, leaf: str, value: np.ndarray) -> None:
    node = tree
    for part in path.split("/"):
        node = node.setdefault(part, {})
    node[leaf] = value


def _torch_shape(flax_shape: tuple, kind: str) -> tuple:
    """The torch shape that converts to ``flax_shape``: conv HWIO -> OIHW, dense (in, out) -> (out, in)."""
    if kind == "conv":
        kh, kw, i, o = flax_shape
        return (o, i, kh, kw)
    return tuple(reversed(flax_shape))


def apply_table(rules: list, reader: StateDictReader, expected: dict | None = None) -> dict:
    """Run every rule against the reader (which records missing keys and shape mismatches); the nested params.

    ``expected`` ('/'-joined Flax path -> shape, from ``eval_shape``) lets every wrong-shaped weight be reported
    together with the missing and unused keys, in torch's layout.
    """
    params: dict = {}
    expected = expected or {}

    def shape_ok(rule, value, kind) -> bool:
        want = expected.get(f"{rule.path}/kernel")
        if want is None or tuple(value.shape) == tuple(want):
            return True
        got = _torch_shape(tuple(value.shape), kind)
        reader.missing.append(
            f"{rule.weight} (shape {got}, expected {_torch_shape(tuple(want), kind)})"
        )
        return False

    for rule in rules:
        if isinstance(rule, ConvRule):
            kernel, bias = fold_bn(
                reader, rule.weight, rule.bn, rule.out_channels, conv_bias_key=rule.conv_bias
            )
            if kernel is not None and shape_ok(rule, kernel, "conv"):
                _set(params, rule.path, "kernel", kernel)
                _set(params, rule.path, "bias", bias)
        elif isinstance(rule, PReLURule):
            alpha = reader.get(rule.weight, (rule.channels,))
            if alpha is not None:
                _set(params, rule.path, "alpha", alpha)
        elif isinstance(rule, DenseRule):
            w = reader.get(rule.weight)
            b = reader.get(rule.bias, (rule.out_features,)) if rule.bias else None
            scale, shift = fold_bn(reader, None, rule.bn, rule.out_features)
            if w is None or scale is None or (rule.bias and b is None):
                continue
            if w.ndim == 4 and w.shape[2:] == (1, 1):
                w = w[:, :, 0, 0]
            if w.shape != (rule.out_features, rule.in_features):
                reader.missing.append(
                    f"{rule.weight} (shape {w.shape}, expected ({rule.out_features}, {rule.in_features}) "
                    "or the 1x1-conv form)"
                )
                continue
            bias = (b if b is not None else 0.0) * scale + shift
            if not shape_ok(rule, w.T, "dense"):
                continue
            _set(params, rule.path, "kernel", (w * scale[:, None]).T)
            _set(params, rule.path, "bias", np.asarray(bias))
        else:  # pragma: no cover - table construction bug
            raise TypeError(f"unknown rule {rule!r}")
    return params


def expected_shapes(cfg: MobileFaceNetConfig):
    """The parameter shapes of the Flax model for ``cfg`` (``jax.eval_shape``, no compute; cached per config and
    shared with the validation in ``jaxface.weights.save_model``)."""
    from weights_convert.common import model_shapes

    return model_shapes(KIND, cfg)


def check_finite(params: dict, cfg: MobileFaceNetConfig, source: str) -> None:
    """A forward pass on a fixed input (mid-grey crop) must give finite embeddings before anything is written."""
    import jax
    import jax.numpy as jnp

    from jaxface.models.mobilefacenet import MobileFaceNet, preprocess

    model = MobileFaceNet(cfg)
    forward = jax.jit(lambda p, crops: model.apply({"params": p}, preprocess(crops, cfg))[0])
    out = forward(
        jax.tree_util.tree_map(jnp.asarray, params),
        jnp.full((1, *cfg.input_size, 3), 128, jnp.uint8),
    )
    if not bool(jnp.all(jnp.isfinite(out))):
        raise ConversionError(
            f"{source}: the converted {cfg.name} gives non-finite embeddings on a grey crop"
        )


def convert(obj, source: str, *, verify_forward: bool = True):
    """Checkpoint object -> (params nested dict of float32 numpy, config dict, extra metadata dict).

    Raises:
        ConversionError: the checkpoint is not one of the three layouts, or keys are missing, unused or of the wrong
            shape (all listed in one message).
    """
    state = _state_dict(obj)
    layout = detect_layout(state)
    if layout is None:
        expected = "; ".join(f"{name}: {', '.join(keys)}" for name, keys in SIGNATURES.items())
        sample = ", ".join(sorted(state)[:8])
        raise ConversionError(
            f"{source} is not a MobileFaceNet checkpoint of a known layout: expected keys of one of ({expected}); "
            f"found {len(state)} keys such as {sample}"
        )
    cfg = infer_config(state, layout)
    reader = StateDictReader(state, source)
    shapes = expected_shapes(cfg)
    flat_shapes = {
        "/".join(str(getattr(k, "key", k)) for k in path): tuple(leaf.shape)
        for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]
    }
    params = apply_table(build_table(layout, cfg), reader, flat_shapes)
    check_tree(source, f"MobileFaceNet/{layout} ({cfg.name})", params, reader, shapes)
    params = to_float32(params)
    if verify_forward:
        check_finite(params, cfg, source)
    meta = {
        "layout": layout,
        "variant": cfg.variant,
        "embedding_size": cfg.embedding_size,
        "input_size": list(cfg.input_size),
    }
    return params, cfg.to_dict(), meta


def for_release(sha256: str, config: dict, meta: dict) -> tuple[dict, dict]:
    """The converted (config, meta) of a checkpoint file with this sha256: a known release's own preprocessing
    (``KNOWN_RELEASES``) replaces its layout's preset, and the metadata says so; other files are unchanged."""
    known = KNOWN_RELEASES.get(sha256)
    if known is None:
        return config, meta
    note, override = known
    config = MobileFaceNetConfig.from_dict(config)
    config = dataclasses.replace(config, **override).to_dict()
    return config, {**meta, "preprocessing": note}
