"""RetinaFace with the MobileNet-0.25 backbone (biubug6/Pytorch_Retinaface ``cfg_mnet``) in Flax.

Module and parameter names mirror the upstream state-dict keys (``body/stage1/0/dw`` <- ``body.stage1.0.0``), with
BatchNorm folded into each convolution at conversion time. ``RetinaFace.__call__`` takes a float NHWC BGR image batch
that is already mean-subtracted and returns ``(heads, intermediates)``; decoding and NMS live in ``jaxface.ops``.

Border-exact canvases: given ``valid_hw`` (the real size of each frame in the top-left corner of its canvas), every
convolution wider than 1x1 sees zeros outside the frame's valid region of its input, which is the zero padding the
frame alone gets; so the heads in the valid region equal those of the frame alone (tests/ops/test_border_exact.py).
"""

from dataclasses import dataclass, field

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxface.models.layers import Conv, DepthwiseConv, leaky_relu
from jaxface.ops.conv import ConvImpl, conv_out_hw, zero_outside

_PAD1 = ((1, 1), (1, 1))


@dataclass(frozen=True)
class RetinaFaceConfig:
    """Architecture and prior-box settings (model keys only; post-processing thresholds live in DetectorConfig)."""

    # MobileNetV1 x0.25: (out_channels, stride) of each depthwise-separable block, per stage
    stem_channels: int = 8
    stage1: tuple[tuple[int, int], ...] = ((16, 1), (32, 2), (32, 1), (64, 2), (64, 1))
    stage2: tuple[tuple[int, int], ...] = (
        (128, 2),
        (128, 1),
        (128, 1),
        (128, 1),
        (128, 1),
        (128, 1),
    )
    stage3: tuple[tuple[int, int], ...] = ((256, 2), (256, 1))
    out_channels: int = 64  # FPN / SSH width ("out_channel" in cfg_mnet)
    # upstream uses LeakyReLU(0.1) in the backbone, and in FPN/SSH because out_channels <= 64
    leaky_slope: float = 0.1
    num_anchors: int = 2
    min_sizes: tuple[tuple[int, ...], ...] = ((16, 32), (64, 128), (256, 512))
    steps: tuple[int, ...] = (8, 16, 32)
    variances: tuple[float, float] = (0.1, 0.2)
    mean_bgr: tuple[float, float, float] = (104.0, 117.0, 123.0)

    def __post_init__(self):
        if len(self.min_sizes) != len(self.steps) or len(self.steps) != 3:
            raise ValueError(
                f"min_sizes and steps need one entry per FPN level (3), got {self.min_sizes}, {self.steps}"
            )
        if any(len(m) != self.num_anchors for m in self.min_sizes):
            raise ValueError(
                f"each level needs num_anchors={self.num_anchors} min sizes, got {self.min_sizes}"
            )

    @classmethod
    def mobilenet025(cls, **override) -> "RetinaFaceConfig":
        return cls(**override)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> "RetinaFaceConfig":
        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, (list, tuple)) else v

        return cls(**{k: tup(v) for k, v in d.items() if k in cls.__dataclass_fields__})


class ConvBNAct(nn.Module):
    """conv_bn / conv_bn1X1 / conv_bn_no_relu of upstream, BN folded: conv (+bias) then optional LeakyReLU."""

    features: int
    kernel_size: int = 3
    stride: int = 1
    slope: float | None = 0.1  # None: no activation (conv_bn_no_relu)
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x, valid_hw=None):
        pad = self.kernel_size // 2
        if valid_hw is not None and self.kernel_size > 1:
            x = zero_outside(x, valid_hw)
        x = Conv(
            self.features,
            (self.kernel_size, self.kernel_size),
            self.stride,
            pad,
            impl=self.impl,
            name="conv",
        )(x)
        return x if self.slope is None else leaky_relu(x, self.slope)


class ConvDW(nn.Module):
    """Depthwise-separable block (upstream conv_dw): dw 3x3 + BN + leaky, pw 1x1 + BN + leaky."""

    features: int
    stride: int
    slope: float
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x, valid_hw=None):
        if valid_hw is not None:
            x = zero_outside(x, valid_hw)
        x = leaky_relu(
            DepthwiseConv((3, 3), self.stride, 1, impl=self.impl, name="dw")(x), self.slope
        )
        return leaky_relu(
            Conv(self.features, (1, 1), 1, 0, impl=self.impl, name="pw")(x), self.slope
        )


class MobileNetV1(nn.Module):
    """Returns the three stage outputs and their valid sizes (N, 2) each (None without ``valid_hw``)."""

    config: RetinaFaceConfig
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x, valid_hw=None):
        c = self.config
        feats, hws = [], []
        for stage_name, blocks in (
            ("stage1", c.stage1),
            ("stage2", c.stage2),
            ("stage3", c.stage3),
        ):
            stage = Stage(
                blocks,
                c.stem_channels if stage_name == "stage1" else 0,
                c.leaky_slope,
                self.impl,
                name=stage_name,
            )
            x, valid_hw = stage(x, valid_hw)
            feats.append(x)
            hws.append(valid_hw)
        return feats, hws


class Stage(nn.Module):
    blocks: tuple[tuple[int, int], ...]
    stem_channels: int  # >0 only for stage1, whose entry 0 is the stem conv_bn(3, 8, stride 2)
    slope: float
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x, valid_hw=None):
        """-> (output, its valid size or None)."""
        offset = 0
        if self.stem_channels:
            x = ConvBNAct(self.stem_channels, 3, 2, self.slope, self.impl, name="0")(x, valid_hw)
            valid_hw = None if valid_hw is None else conv_out_hw(valid_hw, 3, 2, _PAD1)
            offset = 1
        for i, (features, stride) in enumerate(self.blocks):
            x = ConvDW(features, stride, self.slope, self.impl, name=str(i + offset))(x, valid_hw)
            valid_hw = None if valid_hw is None else conv_out_hw(valid_hw, 3, stride, _PAD1)
        return x, valid_hw


def upsample_nearest_to(x, size: tuple[int, int]):
    """torch ``F.interpolate(mode='nearest', size=size)``: source index floor(dst * in / out), float32 scale."""
    in_h, in_w = x.shape[1], x.shape[2]
    out_h, out_w = size
    rows = np.minimum(
        np.floor(np.arange(out_h, dtype=np.float32) * np.float32(in_h / out_h)).astype(np.int32),
        in_h - 1,
    )
    cols = np.minimum(
        np.floor(np.arange(out_w, dtype=np.float32) * np.float32(in_w / out_w)).astype(np.int32),
        in_w - 1,
    )
    return x[:, rows][:, :, cols]


class FPN(nn.Module):
    """Lateral 1x1s, nearest upsampling and 3x3 merges. On a canvas the upsampling reads only valid cells for valid
    cells: floor(d * ceil(n / 2) / n) = floor(d / 2) for every d < n, as for the frame alone."""

    out_channels: int
    slope: float
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, feats, hws=(None, None, None)):
        c, s, impl = self.out_channels, self.slope, self.impl
        out1 = ConvBNAct(c, 1, 1, s, impl, name="output1")(feats[0])
        out2 = ConvBNAct(c, 1, 1, s, impl, name="output2")(feats[1])
        out3 = ConvBNAct(c, 1, 1, s, impl, name="output3")(feats[2])
        out2 = out2 + upsample_nearest_to(out3, out2.shape[1:3])
        out2 = ConvBNAct(c, 3, 1, s, impl, name="merge2")(out2, hws[1])
        out1 = out1 + upsample_nearest_to(out2, out1.shape[1:3])
        out1 = ConvBNAct(c, 3, 1, s, impl, name="merge1")(out1, hws[0])
        return [out1, out2, out3]


class SSH(nn.Module):
    """Single-stage headless context module; output is a plain ReLU of the concatenated branches."""

    out_channels: int
    slope: float
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x, valid_hw=None):
        c, s, impl, hw = self.out_channels, self.slope, self.impl, valid_hw
        conv3 = ConvBNAct(c // 2, 3, 1, None, impl, name="conv3X3")(x, hw)
        c5_1 = ConvBNAct(c // 4, 3, 1, s, impl, name="conv5X5_1")(x, hw)
        conv5 = ConvBNAct(c // 4, 3, 1, None, impl, name="conv5X5_2")(c5_1, hw)
        c7_2 = ConvBNAct(c // 4, 3, 1, s, impl, name="conv7X7_2")(c5_1, hw)
        conv7 = ConvBNAct(c // 4, 3, 1, None, impl, name="conv7x7_3")(c7_2, hw)
        return jax.nn.relu(jnp.concatenate([conv3, conv5, conv7], axis=-1))


class Head(nn.Module):
    """One 1x1 conv head; (N, H, W, A*k) -> (N, H*W*A, k), the order of upstream's permute + view."""

    num_anchors: int
    per_anchor: int
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x):
        y = Conv(self.num_anchors * self.per_anchor, (1, 1), 1, 0, impl=self.impl, name="conv1x1")(
            x
        )
        return y.reshape(y.shape[0], -1, self.per_anchor)


class RetinaFace(nn.Module):
    """``impl`` picks how the convolutions are computed (ops.conv.ConvImpl; same params and results either way)."""

    config: RetinaFaceConfig = field(default_factory=RetinaFaceConfig)
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x, *, softmax: bool = True, valid_hw=None):
        """x: (N, H, W, 3) float32, BGR minus mean. Returns ({'loc', 'conf', 'landms'}, {'backbone', 'fpn', 'ssh'}).

        ``valid_hw`` (N, 2) int: each frame's real (height, width) in the top-left corner of its canvas; when given,
        the heads inside each frame's valid feature maps are those of the frame alone (the rest is garbage: keep
        only :func:`valid_prior_mask` priors). ``intermediates['valid_hw']`` then holds each level's valid size.
        """
        c, impl = self.config, self.impl
        feats, hws = MobileNetV1(c, impl, name="body")(x, valid_hw)
        fpn = FPN(c.out_channels, c.leaky_slope, impl, name="fpn")(feats, hws)
        ssh = [
            SSH(c.out_channels, c.leaky_slope, impl, name=f"ssh{i + 1}")(f, hw)
            for i, (f, hw) in enumerate(zip(fpn, hws))
        ]

        def heads(k, name):
            outs = [Head(c.num_anchors, k, impl, name=f"{name}_{i}")(f) for i, f in enumerate(ssh)]
            return jnp.concatenate(outs, axis=1)

        loc, conf, landms = heads(4, "BboxHead"), heads(2, "ClassHead"), heads(10, "LandmarkHead")
        if softmax:
            conf = jax.nn.softmax(conf, axis=-1)
        return {"loc": loc, "conf": conf, "landms": landms}, {
            "backbone": feats,
            "fpn": fpn,
            "ssh": ssh,
            "valid_hw": hws,
        }


def prior_boxes(config: RetinaFaceConfig, height: int, width: int) -> np.ndarray:
    """Anchor boxes (P, 4) as normalised (cx, cy, w, h), ordered (level, row, col, min_size) like the heads."""
    out = []
    for step, sizes in zip(config.steps, config.min_sizes):
        fh, fw = -(-height // step), -(-width // step)
        rows, cols = np.meshgrid(np.arange(fh), np.arange(fw), indexing="ij")
        cx = (cols + 0.5) * step / width
        cy = (rows + 0.5) * step / height
        for_level = []
        for m in sizes:
            for_level.append(
                np.stack(
                    [cx, cy, np.full_like(cx, m / width), np.full_like(cy, m / height)], axis=-1
                )
            )
        out.append(np.stack(for_level, axis=2).reshape(-1, 4))
    return np.concatenate(out, axis=0).astype(np.float32)


def level_sizes(config: RetinaFaceConfig, height: int, width: int) -> list[tuple[int, int]]:
    """Feature-map size (h, w) of each FPN level for an input of (height, width): ceil(size / step)."""
    return [(-(-height // step), -(-width // step)) for step in config.steps]


def valid_prior_mask(config: RetinaFaceConfig, canvas_hw: tuple[int, int], valid_hw):
    """(N, P) bool: the priors of a (H, W) canvas that lie in each frame's valid feature maps, for frames of real
    size ``valid_hw`` (N, 2) in the top-left corner; their order is :func:`prior_boxes`'."""
    masks = []
    vh = valid_hw[:, 0].astype(jnp.int32)
    vw = valid_hw[:, 1].astype(jnp.int32)
    for (fh, fw), step in zip(level_sizes(config, *canvas_hw), config.steps):
        rows = jnp.arange(fh, dtype=jnp.int32)[None, :, None]
        cols = jnp.arange(fw, dtype=jnp.int32)[None, None, :]
        ok = (rows < -(-vh // step)[:, None, None]) & (cols < -(-vw // step)[:, None, None])
        ok = jnp.broadcast_to(ok[..., None], (valid_hw.shape[0], fh, fw, config.num_anchors))
        masks.append(ok.reshape(valid_hw.shape[0], -1))
    return jnp.concatenate(masks, axis=1)
