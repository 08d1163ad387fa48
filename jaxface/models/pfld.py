"""PFLD (Guo et al. 2019, "PFLD: A Practical Facial Landmark Detector") in Flax, in the polarisZhao/PFLD-pytorch layout.

``PFLDInference`` (98 WFLW landmarks from a 112x112 BGR crop scaled to [0, 1]):

    conv1, conv2        3x3 conv + BN + ReLU, 64 ch (stride 2, 1)              -> 56x56
    conv3_1, block3_2-5 inverted residuals 64 -> 64, t=2 (first stride 2)      -> 28x28  = ``features`` (aux. input)
    conv4_1             inverted residual 64 -> 128, t=2, stride 2              -> 14x14
    conv5_1, block5_2-6 inverted residuals 128 -> 128, t=4
    conv6_1             inverted residual 128 -> 16, t=2                         -> 14x14 (s1: mean over 14x14)
    conv7               3x3 conv + BN + ReLU 16 -> 32, stride 2                  -> 7x7   (s2: mean over 7x7)
    conv8               7x7 conv 32 -> 128 (bias) + ReLU                         -> 1x1   (s3)
    fc                  Linear(16 + 32 + 128 = 176 -> 196) on [s1, s2, s3]

The upstream module also defines ``bn8`` but its forward pass never applies it (conv8 goes straight into the ReLU); the
converter consumes those keys without using them, and the golden fixture confirms that behaviour.

``AuxiliaryNet`` (pose from ``features``): four 3x3/3x3/3x3/7x7 conv + BN + ReLU layers (128, 128, 32, 128 ch; strides
2, 1, 2, 1; padding 1), a 3x3 max pool, then Linear 128 -> 32 and Linear 32 -> 3 with no activation between them. The
three outputs are (pitch, yaw, roll), in the unit of the training targets: PFLD-pytorch computes them in degrees with
``cv2.decomposeProjectionMatrix`` (a trained checkpoint is needed for them to mean anything).
"""

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from jaxface.models.layers import Conv, DepthwiseConv


@dataclass(frozen=True)
class PFLDConfig:
    """PFLD architecture and preprocessing (hashable: usable as a jit static argument).

    Attributes:
        num_landmarks: 98 (WFLW) in the published layout.
        input_size: square crop side in pixels (112).
        crop_scale: the square crop side is ``crop_scale * max(box width, box height)`` around the box centre, as the
            upstream camera demo does (1.1).
        pixel_divisor: input = BGR crop / pixel_divisor (255: ``ToTensor`` on a cv2 image, no mean subtraction).
        width_factor: channel multiplier of the backbone (1 in the published model).
    """

    num_landmarks: int = 98
    input_size: int = 112
    crop_scale: float = 1.1
    pixel_divisor: float = 255.0
    width_factor: int = 1

    def __post_init__(self):
        if self.input_size != 112:
            raise ValueError(
                f"PFLD's pooling and 7x7 conv8 fix the input to 112x112, got input_size={self.input_size}"
            )
        if min(self.num_landmarks, self.crop_scale, self.width_factor, self.pixel_divisor) <= 0:
            raise ValueError(
                f"num_landmarks, crop_scale, width_factor and pixel_divisor must be positive, got "
                f"{self.num_landmarks}, {self.crop_scale}, {self.width_factor}, {self.pixel_divisor}"
            )

    @classmethod
    def polariszhao(cls, **override) -> "PFLDConfig":
        """polarisZhao/PFLD-pytorch ``PFLDInference`` + ``AuxiliaryNet``: 98 landmarks, 112x112."""
        return cls(**override)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> "PFLDConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(record) - fields)
        if unknown:
            raise ValueError(
                f"unknown PFLDConfig fields {unknown}; expected a subset of {sorted(fields)}"
            )
        return cls(**record)


class PFLDOutput(NamedTuple):
    """landmarks (N, 2 * num_landmarks) as x0, y0, x1, y1, ... in [0, 1] of the crop; angles (N, 3) pitch, yaw, roll."""

    landmarks: Any
    angles: Any


class InvertedResidual(nn.Module):
    """polarisZhao ``InvertedResidual``: 1x1 conv + BN + ReLU, 3x3 depthwise + BN + ReLU, 1x1 conv + BN; the shortcut is
    an explicit flag (``use_res_connect``), not derived from the shapes. Params ``expand``, ``depthwise``,
    ``project``."""

    out_channels: int
    stride: int
    use_res_connect: bool
    expand_ratio: int

    @nn.compact
    def __call__(self, x):
        hidden = x.shape[-1] * self.expand_ratio
        y = jnp.maximum(Conv(hidden, (1, 1), name="expand")(x), 0.0)
        y = jnp.maximum(DepthwiseConv((3, 3), self.stride, 1, name="depthwise")(y), 0.0)
        y = Conv(self.out_channels, (1, 1), name="project")(y)
        return x + y if self.use_res_connect else y


def _conv_bn_relu(features: int, kernel: int, stride: int, name: str):
    """polarisZhao ``conv_bn(inp, oup, kernel, stride, padding=1)`` with BN folded."""
    conv = Conv(features, (kernel, kernel), stride, 1, name=name)
    return lambda x: jnp.maximum(conv(x), 0.0)


class AuxiliaryNet(nn.Module):
    """(N, 28, 28, 64) backbone features -> (N, 3) angles. Params ``conv1``-``conv4``, ``fc1``, ``fc2``."""

    @nn.compact
    def __call__(self, features):
        x = _conv_bn_relu(128, 3, 2, "conv1")(features)  # 14x14
        x = _conv_bn_relu(128, 3, 1, "conv2")(x)
        x = _conv_bn_relu(32, 3, 2, "conv3")(x)  # 7x7
        x = _conv_bn_relu(128, 7, 1, "conv4")(x)  # 7 + 2 - 7 + 1 = 3
        x = jnp.max(x, axis=(1, 2))  # MaxPool2d(3) over the 3x3 map
        x = nn.Dense(32, name="fc1")(x)
        return nn.Dense(3, name="fc2")(x)


class PFLD(nn.Module):
    """PFLDInference + AuxiliaryNet.

    ``__call__(x) -> (PFLDOutput, intermediates)``: x is (N, 112, 112, 3) float32, the BGR crop divided by
    ``config.pixel_divisor``
    (see :func:`preprocess`); intermediates holds 'features' (N, 28, 28, 64), the AuxiliaryNet input (the upstream
    ``out1``).
    """

    config: PFLDConfig = PFLDConfig()

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        size = cfg.input_size
        if tuple(x.shape[1:]) != (size, size, 3):
            raise ValueError(f"PFLD expects (N, {size}, {size}, 3) input, got {tuple(x.shape)}")
        w = cfg.width_factor
        x = jnp.maximum(Conv(64 * w, (3, 3), 2, 1, name="conv1")(x), 0.0)  # 56x56
        x = jnp.maximum(Conv(64 * w, (3, 3), 1, 1, name="conv2")(x), 0.0)
        x = InvertedResidual(64 * w, 2, False, 2, name="conv3_1")(x)  # 28x28
        for i in range(2, 6):
            x = InvertedResidual(64 * w, 1, True, 2, name=f"block3_{i}")(x)
        features = x
        x = InvertedResidual(128 * w, 2, False, 2, name="conv4_1")(features)  # 14x14
        x = InvertedResidual(128 * w, 1, False, 4, name="conv5_1")(x)
        for i in range(2, 7):
            x = InvertedResidual(128 * w, 1, True, 4, name=f"block5_{i}")(x)
        x = InvertedResidual(16 * w, 1, False, 2, name="conv6_1")(x)  # 14x14
        s1 = jnp.mean(x, axis=(1, 2))  # AvgPool2d(14)
        x = _conv_bn_relu(32 * w, 3, 2, "conv7")(x)  # 7x7
        s2 = jnp.mean(x, axis=(1, 2))  # AvgPool2d(7)
        s3 = jnp.maximum(Conv(128 * w, (7, 7), 1, 0, name="conv8")(x), 0.0)[
            :, 0, 0, :
        ]  # bn8 unused upstream
        landmarks = nn.Dense(2 * cfg.num_landmarks, name="fc")(
            jnp.concatenate([s1, s2, s3], axis=-1)
        )
        angles = AuxiliaryNet(name="auxiliarynet")(features)
        return PFLDOutput(landmarks, angles), {"features": features}


def preprocess(crops_bgr, config: PFLDConfig):
    """uint8 (or float 0-255) BGR crops (N, 112, 112, 3) -> float32 network input (BGR kept, / ``pixel_divisor``)."""
    return jnp.asarray(crops_bgr).astype(jnp.float32) / jnp.float32(config.pixel_divisor)
