"""MobileFaceNet (Chen et al. 2018, "MobileFaceNets: Efficient CNNs for Accurate Real-Time Face Verification on Mobile
Devices") in Flax, with the three published PyTorch layouts as presets.

Network (paper Table 1, input 112x112; the 112x96 variant only changes the global kernel to 7x6):

    conv1       3x3 conv, stride 2, 64 ch, activation                    -> H/2
    conv2_dw    3x3 depthwise conv, 64 ch, activation                    (foamliu: followed by a 1x1 conv + act)
    bottleneck  inverted residuals (t, c, n, s): (2,64,5,2) (4,128,1,2) (2,128,6,1) (4,128,1,2) (2,128,2,1)
    conv_6_sep  1x1 conv to 512, activation                              -> H/16
    conv_6_dw   linear global depthwise conv (GDC), kernel = the whole H/16 x W/16 map, + BN
    linear      linear 1x1 conv / fully connected 512 -> D, + BN (folded)

BatchNorm is folded into the preceding convolution (or linear layer) at conversion time, so every layer carries a bias.
The model returns the raw embedding; :func:`l2_normalize` gives the unit vectors used for matching.

Variants (preprocessing from ``../shared/README.md``, exactly as the upstream code does it):

* ``foamliu`` (foamliu/MobileFaceNet): ReLU6 in every ConvBNReLU, a depthwise-separable stem (ReLU after each half),
  112x112, 128-d. Input RGB, /255, ImageNet mean/std.
* ``xiaoccer`` (Xiaoccer/MobileFaceNet_Pytorch): PReLU everywhere (the paper's choice), 112 high x 96 wide, 128-d.
  Input RGB, (x - 127.5) / 128.
* ``insightface`` (TreB1eN/InsightFace_Pytorch ``MobileFaceNet(512)``): PReLU, 112x112, 512-d.
  Input RGB, (x / 255 - 0.5) / 0.5.
"""

import dataclasses
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jaxface.models.layers import Conv, DepthwiseConv, PReLU
from jaxface.ops.conv import ConvImpl

# Paper Table 1 bottleneck setting: (expansion t, output channels c, repeats n, first stride s).
PAPER_BOTTLENECKS: tuple[tuple[int, int, int, int], ...] = (
    (2, 64, 5, 2),
    (4, 128, 1, 2),
    (2, 128, 6, 1),
    (4, 128, 1, 2),
    (2, 128, 2, 1),
)

ACTIVATIONS = ("relu", "relu6", "prelu")
VARIANTS = ("foamliu", "xiaoccer", "insightface")


@dataclass(frozen=True)
class MobileFaceNetConfig:
    """Architecture and preprocessing of one MobileFaceNet variant (hashable: usable as a jit static argument).

    Attributes:
        variant: which published layout the weights come from ('foamliu', 'xiaoccer', 'insightface').
        input_size: (height, width) of the aligned crop in pixels.
        embedding_size: D, the length of the embedding.
        activation: activation of every non-linear conv block: 'relu6' (foamliu) or 'prelu' (paper, xiaoccer,
            insightface).
        stem_pointwise: foamliu's stem is a depthwise-separable conv (depthwise 3x3 + BN + act, pointwise 1x1 + BN +
            act); the others use a depthwise 3x3 conv block only.
        stem_activation: activation inside foamliu's depthwise-separable stem ('relu': it uses ``nn.ReLU`` there).
        stem_channels: channels after conv1 (64).
        bottlenecks: (t, c, n, s) rows, as in the paper.
        last_channels: channels of conv_6_sep and of the GDC (512).
        mean_bgr, std_bgr: per-channel normalisation in 0-255 units, given in BGR order of the uint8 input:
            x_model = (x - mean) / std, then the channels are flipped to RGB when ``rgb_input``.
        rgb_input: the network was trained on RGB input (all three variants).
    """

    variant: str
    input_size: tuple[int, int] = (112, 112)
    embedding_size: int = 128
    activation: str = "prelu"
    stem_pointwise: bool = False
    stem_activation: str = "prelu"
    stem_channels: int = 64
    bottlenecks: tuple[tuple[int, int, int, int], ...] = PAPER_BOTTLENECKS
    last_channels: int = 512
    mean_bgr: tuple[float, float, float] = (127.5, 127.5, 127.5)
    std_bgr: tuple[float, float, float] = (128.0, 128.0, 128.0)
    rgb_input: bool = True

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.activation not in ACTIVATIONS or self.stem_activation not in ACTIVATIONS:
            raise ValueError(
                f"activation and stem_activation must be in {ACTIVATIONS}, got {self.activation!r}, "
                f"{self.stem_activation!r}"
            )
        h, w = self.input_size
        if h % 16 or w % 16 or h <= 0 or w <= 0:
            raise ValueError(
                f"input_size must be positive multiples of 16 (4 stride-2 stages), got {self.input_size}"
            )
        if self.embedding_size <= 0:
            raise ValueError(f"embedding_size must be positive, got {self.embedding_size}")
        if len(self.mean_bgr) != 3 or len(self.std_bgr) != 3 or min(self.std_bgr) <= 0:
            raise ValueError(
                f"mean_bgr/std_bgr must be 3 values (std > 0), got {self.mean_bgr}, {self.std_bgr}"
            )

    @property
    def gdc_kernel(self) -> tuple[int, int]:
        """The global depthwise kernel: the final feature map, (H/16, W/16)."""
        return (self.input_size[0] // 16, self.input_size[1] // 16)

    @property
    def name(self) -> str:
        return f"{self.variant}-{self.input_size[0]}x{self.input_size[1]}-{self.embedding_size}d"

    # ---- presets -------------------------------------------------------------------------------------------------
    @classmethod
    def foamliu(cls, **override) -> "MobileFaceNetConfig":
        """foamliu/MobileFaceNet: 112x112, 128-d, ReLU6; RGB /255 then ImageNet mean/std (0.485, 0.456, 0.406) /
        (0.229, 0.224, 0.225)."""
        mean_rgb, std_rgb = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
        base = dict(
            variant="foamliu",
            input_size=(112, 112),
            embedding_size=128,
            activation="relu6",
            stem_pointwise=True,
            stem_activation="relu",
            mean_bgr=tuple(255.0 * m for m in mean_rgb[::-1]),
            std_bgr=tuple(255.0 * s for s in std_rgb[::-1]),
        )
        return cls(**{**base, **override})

    @classmethod
    def xiaoccer(cls, **override) -> "MobileFaceNetConfig":
        """Xiaoccer/MobileFaceNet_Pytorch: 112 high x 96 wide, 128-d, PReLU; RGB (x - 127.5) / 128."""
        base = dict(
            variant="xiaoccer",
            input_size=(112, 96),
            embedding_size=128,
            activation="prelu",
            mean_bgr=(127.5, 127.5, 127.5),
            std_bgr=(128.0, 128.0, 128.0),
        )
        return cls(**{**base, **override})

    @classmethod
    def insightface(cls, **override) -> "MobileFaceNetConfig":
        """TreB1eN/InsightFace_Pytorch MobileFaceNet(512): 112x112, 512-d, PReLU; RGB (x / 255 - 0.5) / 0.5."""
        base = dict(
            variant="insightface",
            input_size=(112, 112),
            embedding_size=512,
            activation="prelu",
            mean_bgr=(127.5, 127.5, 127.5),
            std_bgr=(127.5, 127.5, 127.5),
        )
        return cls(**{**base, **override})

    @classmethod
    def preset(cls, variant: str, **override) -> "MobileFaceNetConfig":
        if variant not in VARIANTS:
            raise ValueError(f"unknown MobileFaceNet variant {variant!r}; known: {VARIANTS}")
        return getattr(cls, variant)(**override)

    # ---- (de)serialisation for model.json ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> "MobileFaceNetConfig":
        """Inverse of :meth:`to_dict` (lists from JSON become tuples); unknown keys are an error."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(record) - fields)
        if unknown:
            raise ValueError(
                f"unknown MobileFaceNetConfig fields {unknown}; expected a subset of {sorted(fields)}"
            )
        values = dict(record)
        for key in ("input_size", "mean_bgr", "std_bgr"):
            if key in values:
                values[key] = tuple(values[key])
        if "bottlenecks" in values:
            values["bottlenecks"] = tuple(
                tuple(int(v) for v in row) for row in values["bottlenecks"]
            )
        return cls(**values)


def _act(kind: str, x, name: str):
    if kind == "prelu":
        return PReLU(name=name)(x)
    if kind == "relu6":
        return jnp.clip(x, 0.0, 6.0)
    return jnp.maximum(x, 0.0)


class PointwiseConv(nn.Module):
    """1x1 convolution as a channel matmul (``einsum``), same params as :class:`Conv` (kernel (1, 1, in, out), bias).

    On XLA:CPU a 1x1 ``lax.conv`` ran at about half the speed of the equivalent matmul inside this network.
    """

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (1, 1, x.shape[-1], self.features), x.dtype
        )
        bias = self.param("bias", nn.initializers.zeros, (self.features,), x.dtype)
        return jnp.einsum("nhwc,cd->nhwd", x, kernel[0, 0]) + bias


class ConvBlock(nn.Module):
    """Conv (BN folded) followed by an optional activation; params ``conv/{kernel,bias}`` and ``prelu/alpha``.

    Mirrors Xiaoccer's ``ConvBlock`` / TreB1eN's ``Conv_block`` and ``Linear_block`` (``activation=None``) and foamliu's
    ``ConvBNReLU``.
    """

    features: int
    kernel_size: tuple[int, int] = (1, 1)
    stride: int = 1
    padding: int = 0
    depthwise: bool = False
    activation: str | None = "prelu"
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x):
        k, s, p, impl = self.kernel_size, self.stride, self.padding, self.impl
        if self.depthwise:
            x = DepthwiseConv(k, s, p, impl=impl, name="conv")(x)
        elif tuple(k) == (1, 1) and s == 1 and p == 0:
            x = PointwiseConv(self.features, name="conv")(x)
        else:
            x = Conv(self.features, k, s, p, impl=impl, name="conv")(x)
        if self.activation is not None:
            x = _act(self.activation, x, "prelu")
        return x


class Bottleneck(nn.Module):
    """Inverted residual: 1x1 expand + act, 3x3 depthwise (stride s) + act, 1x1 linear projection; identity shortcut
    when stride is 1 and the channel count is unchanged."""

    out_channels: int
    expansion: int
    stride: int
    activation: str
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x):
        in_channels = x.shape[-1]
        hidden = in_channels * self.expansion
        y = ConvBlock(hidden, (1, 1), activation=self.activation, name="expand")(x)
        y = ConvBlock(
            hidden,
            (3, 3),
            self.stride,
            1,
            depthwise=True,
            activation=self.activation,
            impl=self.impl,
            name="depthwise",
        )(y)
        y = ConvBlock(self.out_channels, (1, 1), activation=None, name="project")(y)
        if self.stride == 1 and in_channels == self.out_channels:
            y = x + y
        return y


class GlobalDepthwiseConv(nn.Module):
    """Linear GDC: a depthwise kernel covering the whole (h, w) map, written as an elementwise product and a spatial
    sum (the fast form on XLA:CPU, ``ENGINEERING.md`` section 1). Params ``kernel`` (h, w, 1, C), ``bias`` (C,).

    (N, h, w, C) -> (N, C).
    """

    kernel_size: tuple[int, int]

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        if tuple(x.shape[1:3]) != tuple(self.kernel_size):
            raise ValueError(
                f"GDC expects a {self.kernel_size} feature map (input {16 * self.kernel_size[0]}x"
                f"{16 * self.kernel_size[1]}), got {tuple(x.shape[1:3])}"
            )
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (*self.kernel_size, 1, c), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        # multiply + spatial sum: XLA:CPU ran this 5-7x faster than the equivalent einsum (a batched dot)
        return jnp.sum(x * kernel[:, :, 0, :], axis=(1, 2)) + bias


class MobileFaceNet(nn.Module):
    """MobileFaceNet backbone + embedding head.

    ``__call__(x) -> (embedding, intermediates)``: x is the preprocessed crop batch (N, H, W, 3) float32 in the
    variant's normalisation (see :func:`preprocess`); embedding (N, D) is the raw (not normalised) output of the
    upstream model; intermediates holds 'features' (N, H/16, W/16, 512) and 'gdc' (N, 512). ``impl`` picks how the
    convolutions are computed (ops.conv.ConvImpl; same params and results).
    """

    config: MobileFaceNetConfig
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x):
        cfg, impl = self.config, self.impl
        if tuple(x.shape[1:]) != (*cfg.input_size, 3):
            raise ValueError(
                f"MobileFaceNet {cfg.name} expects (N, {cfg.input_size[0]}, {cfg.input_size[1]}, 3) "
                f"input, got {tuple(x.shape)}"
            )
        x = ConvBlock(
            cfg.stem_channels, (3, 3), 2, 1, activation=cfg.activation, impl=impl, name="conv1"
        )(x)
        if cfg.stem_pointwise:
            x = ConvBlock(
                cfg.stem_channels,
                (3, 3),
                1,
                1,
                depthwise=True,
                activation=cfg.stem_activation,
                impl=impl,
                name="conv2_dw",
            )(x)
            x = ConvBlock(
                cfg.stem_channels, (1, 1), activation=cfg.stem_activation, name="conv2_pw"
            )(x)
        else:
            x = ConvBlock(
                cfg.stem_channels,
                (3, 3),
                1,
                1,
                depthwise=True,
                activation=cfg.activation,
                impl=impl,
                name="conv2_dw",
            )(x)
        index = 0
        for t, c, n, s in cfg.bottlenecks:
            for i in range(n):
                x = Bottleneck(
                    c, t, s if i == 0 else 1, cfg.activation, impl, name=f"bottleneck_{index}"
                )(x)
                index += 1
        features = ConvBlock(
            cfg.last_channels, (1, 1), activation=cfg.activation, name="conv_6_sep"
        )(x)
        gdc = GlobalDepthwiseConv(cfg.gdc_kernel, name="conv_6_dw")(features)
        embedding = nn.Dense(cfg.embedding_size, name="linear")(gdc)
        return embedding, {"features": features, "gdc": gdc}


def preprocess(crops_bgr, config: MobileFaceNetConfig):
    """uint8 (or float 0-255) BGR crops (N, H, W, 3) -> the variant's float32 network input (N, H, W, 3)."""
    x = jnp.asarray(crops_bgr).astype(jnp.float32)
    x = (x - jnp.asarray(config.mean_bgr, jnp.float32)) / jnp.asarray(config.std_bgr, jnp.float32)
    if config.rgb_input:
        x = x[..., ::-1]
    return x


def l2_normalize(x, axis: int = -1, eps: float = 1e-12):
    """x / max(||x||, eps) along ``axis`` (torch ``F.normalize`` semantics: a zero vector stays zero)."""
    norm = jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=True))
    return x / jnp.maximum(norm, eps)
