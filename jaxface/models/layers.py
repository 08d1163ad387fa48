"""Flax building blocks with explicit, torch-matching padding. BatchNorm is folded into the convolutions at conversion
time, so every convolution carries a bias."""

import flax.linen as nn
import jax.numpy as jnp

from jaxface.ops.conv import ConvImpl, conv2d_with, depthwise_conv2d


def _pad(p: int | tuple[int, int]):
    ph, pw = (p, p) if isinstance(p, int) else p
    return ((ph, ph), (pw, pw))


class Conv(nn.Module):
    """Dense convolution: NHWC, kernel (kh, kw, in, out), symmetric padding as in torch's ``padding=p``; computed
    as ``impl`` says (1x1 as a channel matmul, RGB stems as shifted multiply-adds on CPU: ops.conv.ConvImpl)."""

    features: int
    kernel_size: tuple[int, int] = (3, 3)
    stride: int | tuple[int, int] = 1
    padding: int | tuple[int, int] = 0
    use_bias: bool = True
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x):
        kernel = self.param(
            "kernel",
            nn.initializers.lecun_normal(),
            (*self.kernel_size, x.shape[-1], self.features),
            x.dtype,
        )
        bias = (
            self.param("bias", nn.initializers.zeros, (self.features,), x.dtype)
            if self.use_bias
            else None
        )
        return conv2d_with(
            self.impl, x, kernel, bias, stride=self.stride, padding=_pad(self.padding)
        )


class DepthwiseConv(nn.Module):
    """Depthwise convolution, kernel (kh, kw, 1, C); the CPU-fast shift-and-add form on CPU (see ops.conv)."""

    kernel_size: tuple[int, int] = (3, 3)
    stride: int | tuple[int, int] = 1
    padding: int | tuple[int, int] = 1
    use_bias: bool = True
    impl: ConvImpl = ConvImpl()

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (*self.kernel_size, 1, c), x.dtype
        )
        bias = self.param("bias", nn.initializers.zeros, (c,), x.dtype) if self.use_bias else None
        return depthwise_conv2d(
            x,
            kernel,
            bias,
            stride=self.stride,
            padding=_pad(self.padding),
            impl=self.impl.depthwise,
        )


class PReLU(nn.Module):
    """Per-channel PReLU (torch ``nn.PReLU(C)``); parameter ``alpha`` (C,)."""

    @nn.compact
    def __call__(self, x):
        alpha = self.param("alpha", nn.initializers.constant(0.25), (x.shape[-1],), x.dtype)
        return jnp.where(x >= 0, x, alpha * x)


def leaky_relu(x, slope: float):
    return jnp.where(x >= 0, x, slope * x)
