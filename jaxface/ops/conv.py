"""Convolutions with the backend-appropriate implementation behind one small op.

On XLA:CPU a depthwise convolution through ``feature_group_count`` is 6-8x slower than the same computation written as
kh*kw shifted multiply-adds (``../shared/docs/ENGINEERING.md`` section 1), so on CPU :func:`depthwise_conv2d` uses the
shift-and-add form; on GPU/TPU it uses the library's grouped convolution. ``JAXFACE_DEPTHWISE=shift|grouped`` overrides
the choice (read at trace time).
"""

import os
from dataclasses import dataclass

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


@dataclass(frozen=True)
class ConvImpl:
    """How a network's convolutions are computed: a static choice, part of the compiled function's cache key.

    Attributes:
        depthwise: 'shift' | 'grouped' | None (None: :func:`depthwise_impl`, i.e. shift on CPU, grouped elsewhere).
        pointwise: 1x1 stride-1 convolutions as 'einsum' (one dot_general over the channel axis) or 'conv'
            (``lax.conv``).
        narrow: dense convolutions with at most ``NARROW_CHANNELS`` input channels (the RGB stems) as 'shift'
            (kh*kw*C_in broadcast multiply-adds, one fused loop) or 'conv'; None: shift on CPU, conv elsewhere.

    ``ConvImpl()`` is the default everywhere; ``ConvImpl.legacy()`` is the formulation before the speed work
    (docs/speed.md), kept selectable for the benchmark comparison.
    """

    depthwise: str | None = None
    pointwise: str = "einsum"
    narrow: str | None = None

    def __post_init__(self):
        if self.depthwise not in (None, "shift", "grouped"):
            raise ValueError(
                f"depthwise must be None, 'shift' or 'grouped', got {self.depthwise!r}"
            )
        if self.pointwise not in ("einsum", "conv"):
            raise ValueError(f"pointwise must be 'einsum' or 'conv', got {self.pointwise!r}")
        if self.narrow not in (None, "shift", "conv"):
            raise ValueError(f"narrow must be None, 'shift' or 'conv', got {self.narrow!r}")

    @classmethod
    def legacy(cls) -> "ConvImpl":
        return cls(depthwise=None, pointwise="conv", narrow="conv")


# dense convolutions with this many input channels or fewer count as "narrow" (ConvImpl.narrow)
NARROW_CHANNELS = 4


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


def _pairwise_sum(terms):
    # pairwise summation: a shallower rounding tree than a running sum (closer to a library convolution)
    while len(terms) > 1:
        terms = [
            terms[k] + terms[k + 1] if k + 1 < len(terms) else terms[k]
            for k in range(0, len(terms), 2)
        ]
    return terms[0]


def pointwise_conv2d(x, kernel, bias=None):
    """1x1 stride-1 convolution as one matmul over the channel axis; kernel (1, 1, in, out)."""
    y = jnp.einsum("nhwc,cd->nhwd", x, kernel[0, 0])
    return y if bias is None else y + bias


def conv2d_shift(x, kernel, bias=None, *, stride=1, padding: Padding = ((0, 0), (0, 0))):
    """Dense conv as kh*kw*C_in strided slices, each one input channel broadcast against its (C_out,) taps.

    For narrow inputs (an RGB stem: C_in = 3) this is one fused elementwise loop over the output, which XLA:CPU ran
    about 2x faster than its ``lax.conv`` with a 3-wide minor axis (docs/speed.md).
    """
    kh, kw, cin, _ = kernel.shape
    sh, sw = _pair(stride)
    xp = jnp.pad(x, ((0, 0), padding[0], padding[1], (0, 0)))
    n, hp, wp, _ = xp.shape
    ho = (hp - kh) // sh + 1
    wo = (wp - kw) // sw + 1
    terms = []
    for i in range(kh):
        for j in range(kw):
            patch = lax.slice(
                xp,
                (0, i, j, 0),
                (n, i + sh * (ho - 1) + 1, j + sw * (wo - 1) + 1, cin),
                (1, sh, sw, 1),
            )
            terms.extend(patch[..., q : q + 1] * kernel[i, j, q] for q in range(cin))
    y = _pairwise_sum(terms)
    return y if bias is None else y + bias


def conv2d_with(
    impl: ConvImpl, x, kernel, bias=None, *, stride=1, padding: Padding = ((0, 0), (0, 0))
):
    """Dense 2-D convolution computed the way ``impl`` says (see :class:`ConvImpl`)."""
    kh, kw, cin, _ = kernel.shape
    pointwise = (
        (kh, kw) == (1, 1) and _pair(stride) == (1, 1) and tuple(padding) == ((0, 0), (0, 0))
    )
    if pointwise and impl.pointwise == "einsum":
        return pointwise_conv2d(x, kernel, bias)
    narrow = impl.narrow or ("shift" if jax.default_backend() == "cpu" else "conv")
    if not pointwise and cin <= NARROW_CHANNELS and narrow == "shift":
        return conv2d_shift(x, kernel, bias, stride=stride, padding=padding)
    return conv2d(x, kernel, bias, stride=stride, padding=padding)


def zero_outside(x, valid_hw):
    """Zero the activations of (N, H, W, C) outside each item's top-left valid region (N, 2) = (h, w).

    This is the zero padding a frame alone would see at its right and bottom edges: applied to the input of every
    convolution wider than 1x1, a frame on a larger canvas computes exactly what it computes alone.
    """
    n, h, w, _ = x.shape
    rows = lax.broadcasted_iota(jnp.int32, (n, h, w, 1), 1)
    cols = lax.broadcasted_iota(jnp.int32, (n, h, w, 1), 2)
    vh = valid_hw[:, 0].astype(jnp.int32)[:, None, None, None]
    vw = valid_hw[:, 1].astype(jnp.int32)[:, None, None, None]
    return jnp.where((rows < vh) & (cols < vw), x, jnp.zeros((), x.dtype))


def conv_out_hw(valid_hw, kernel_size, stride, padding: Padding):
    """Valid output size (N, 2) of a convolution applied to valid inputs of size ``valid_hw`` (N, 2)."""
    (kh, kw), (sh, sw) = _pair(kernel_size), _pair(stride)
    h = (valid_hw[:, 0] + sum(padding[0]) - kh) // sh + 1
    w = (valid_hw[:, 1] + sum(padding[1]) - kw) // sw + 1
    return jnp.stack([h, w], axis=1)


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
    return _pairwise_sum(terms)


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
