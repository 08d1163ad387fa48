"""Convolutions with the backend-appropriate implementation behind one small op.

On XLA:CPU a depthwise convolution through ``feature_group_count`` is 6-8x slower than the same computation written as
kh*kw shifted multiply-adds (``../shared/docs/ENGINEERING.md`` section 1), so on CPU :func:`depthwise_conv2d` uses the
shift-and-add form; on GPU/TPU it uses the library's grouped convolution. ``JAXFACE_DEPTHWISE=shift|grouped`` overrides
the choice (read at trace time).
"""

import os

import jax
import jax.numpy as jnp
from jax import lax

Padding = tuple[tuple[int, int], tuple[int, int]]


def _pair(v: int | tuple[int, int]) -> tuple[int, int]:
    return (v, v) if isinstance(v, int) else tuple(v)


def depthwise_impl() -> str:
    """'shift' or 'grouped': the depthwise implementation used for the current default backend."""
    forced = os.environ.get("JAXFACE_DEPTHWISE", "").strip().lower()
    if forced in ("shift", "grouped"):
        return forced
    return "shift" if jax.default_backend() == "cpu" else "grouped"


def conv2d(x, kernel, bias=None, *, stride=1, padding: Padding = ((0, 0), (0, 0)), groups: int = 1):
    """Dense (or grouped) 2-D convolution, NHWC input, HWIO kernel, explicit torch-style padding."""
    y = lax.conv_general_dilated(
        x,
        kernel,
        window_strides=_pair(stride),
        padding=padding,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=groups,
    )
    if bias is not None:
        y = y + bias
    return y


def depthwise_conv2d_shift(x, kernel, *, stride=1, padding: Padding = ((1, 1), (1, 1))):
    """Depthwise conv as kh*kw strided slices times per-channel taps, summed (pure elementwise work).

    Args:
        x: (N, H, W, C).
        kernel: (kh, kw, 1, C), the HWIO layout of a depthwise kernel.
    """
    kh, kw = kernel.shape[0], kernel.shape[1]
    sh, sw = _pair(stride)
    xp = jnp.pad(x, ((0, 0), padding[0], padding[1], (0, 0)))
    hp, wp = xp.shape[1], xp.shape[2]
    ho = (hp - kh) // sh + 1
    wo = (wp - kw) // sw + 1
    taps = kernel[:, :, 0, :]
    terms = []
    for i in range(kh):
        for j in range(kw):
            patch = lax.slice(
                xp,
                (0, i, j, 0),
                (xp.shape[0], i + sh * (ho - 1) + 1, j + sw * (wo - 1) + 1, xp.shape[3]),
                (1, sh, sw, 1),
            )
            terms.append(patch * taps[i, j])
    # pairwise summation: a shallower rounding tree than a running sum (closer to a library convolution)
    while len(terms) > 1:
        terms = [
            terms[k] + terms[k + 1] if k + 1 < len(terms) else terms[k]
            for k in range(0, len(terms), 2)
        ]
    return terms[0]


def depthwise_conv2d(
    x, kernel, bias=None, *, stride=1, padding: Padding = ((1, 1), (1, 1)), impl: str | None = None
):
    """Depthwise 2-D convolution (one filter per channel), NHWC input, (kh, kw, 1, C) kernel.

    ``impl`` is 'shift' (CPU default) or 'grouped' (``feature_group_count``, the GPU default).
    """
    impl = impl or depthwise_impl()
    if x.shape[-1] != kernel.shape[-1] or kernel.shape[2] != 1:
        raise ValueError(
            f"depthwise kernel must be (kh, kw, 1, C={x.shape[-1]}), got {kernel.shape}"
        )
    if impl == "shift":
        y = depthwise_conv2d_shift(x, kernel, stride=stride, padding=padding)
    elif impl == "grouped":
        y = conv2d(x, kernel, stride=stride, padding=padding, groups=x.shape[-1])
    else:
        raise ValueError(f"impl must be 'shift' or 'grouped', got {impl!r}")
    if bias is not None:
        y = y + bias
    return y
