"""Modulated deformable convolution (DCNv2, Zhu et al., CVPR 2019) in pure JAX.

The GAC U-Net depth decoder (thesis chapter 2) ends each ``DoubleConv`` with a 3x3 DCNv2 layer.
For every output pixel ``p`` and kernel tap ``k`` (at grid offset ``p_k``) the input is sampled
bilinearly at ``p * stride - padding + p_k * dilation + Δp_k`` and scaled by a modulation scalar
``m_k``::

    y(p) = b + Σ_k W_k · m_k(p) · x(p * s - pad + d p_k + Δp_k(p))

Implementation: the ``K = kh * kw`` samples of every output pixel are gathered (four corner
gathers with bilinear weights, zero outside the image), multiplied by the mask and contracted
with the kernel in one matmul (im2col). Everything is vectorised (no Python loop over pixels or
taps in the traced graph), jit-able and differentiable in ``x``, the offsets, the mask and the
kernel (the bilinear weights carry the offset gradient; ``floor`` has none, so at exactly
integer positions the gradient is the one-sided one, as in the CUDA kernels).

Conventions (checked against ``torchvision.ops.deform_conv2d`` in
``tests/models/test_deform_conv.py``):

* images NHWC; ``kernel`` of shape ``(kh, kw, C_in, C_out)`` (Flax layout; torchvision's
  ``(C_out, C_in, kh, kw)`` is ``kernel.transpose(3, 2, 0, 1)``);
* pixel coordinates with pixel centres at integers (row ``y``, column ``x``);
* ``offset (B, H_out, W_out, 2 K)``: taps in row-major order ``k = i * kw + j``, and for each tap
  the pair ``(Δy, Δx)`` interleaved: channel ``2k`` is the row offset, ``2k + 1`` the column
  offset, in input pixels (torchvision's layout, channels last);
* ``mask (B, H_out, W_out, K)``, used as given (DCNv2 feeds it through a sigmoid first);
* bilinear sampling with zeros outside ``[0, H - 1] x [0, W - 1]``: corners that fall outside
  contribute nothing, so a position within one pixel of the border is partly sampled
  (torchvision / mmcv behave the same).

One offset group and one weight group (what the reference's ``ModulatedDeformConvPack`` uses).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import linen as nn

from jaxvision3d.errors import ShapeError

__all__ = ["DeformConv", "deform_conv2d", "deform_sample"]


def _pair(v: int | Sequence[int]) -> tuple[int, int]:
    return (int(v), int(v)) if isinstance(v, int) else (int(v[0]), int(v[1]))


def _output_size(size: int, k: int, s: int, p: int, d: int) -> int:
    return (size + 2 * p - d * (k - 1) - 1) // s + 1


def deform_sample(
    x: jax.Array,
    offset: jax.Array,
    *,
    kernel_size: tuple[int, int],
    stride: int | Sequence[int] = 1,
    padding: int | Sequence[int] = 0,
    dilation: int | Sequence[int] = 1,
) -> jax.Array:
    """The bilinear samples of every tap: ``(B, H_out, W_out, K, C)`` (no mask, no kernel).

    Args and conventions as :func:`deform_conv2d`.
    """
    B, H, W, C = x.shape
    kh, kw = kernel_size
    sh, sw = _pair(stride)
    ph, pw = _pair(padding)
    dh, dw = _pair(dilation)
    K = kh * kw
    Ho, Wo = offset.shape[1], offset.shape[2]
    dtype = x.dtype
    # Base sampling positions (H_out, W_out, K): output grid plus the kernel taps.
    oy = jnp.arange(Ho, dtype=dtype) * sh - ph
    ox = jnp.arange(Wo, dtype=dtype) * sw - pw
    ty = jnp.repeat(jnp.arange(kh, dtype=dtype) * dh, kw)  # tap k = i * kw + j
    tx = jnp.tile(jnp.arange(kw, dtype=dtype) * dw, kh)
    off = offset.reshape(B, Ho, Wo, K, 2).astype(dtype)
    py = oy[None, :, None, None] + ty[None, None, None, :] + off[..., 0]
    px = ox[None, None, :, None] + tx[None, None, None, :] + off[..., 1]

    y0 = jnp.floor(py)
    x0 = jnp.floor(px)
    wy1 = py - y0
    wx1 = px - x0
    flat = x.reshape(B, H * W, C)

    def corner(yi, xi, w):
        inside = (yi >= 0) & (yi <= H - 1) & (xi >= 0) & (xi <= W - 1)
        idx = jnp.clip(yi, 0, H - 1).astype(jnp.int32) * W + jnp.clip(xi, 0, W - 1).astype(
            jnp.int32
        )
        vals = jax.vmap(lambda f, i: f[i.reshape(-1)])(flat, idx)  # (B, Ho*Wo*K, C)
        vals = vals.reshape(B, Ho, Wo, K, C)
        return vals * jnp.where(inside, w, 0.0)[..., None]

    return (
        corner(y0, x0, (1 - wy1) * (1 - wx1))
        + corner(y0, x0 + 1, (1 - wy1) * wx1)
        + corner(y0 + 1, x0, wy1 * (1 - wx1))
        + corner(y0 + 1, x0 + 1, wy1 * wx1)
    )


def deform_conv2d(
    x: jax.Array,
    offset: jax.Array,
    mask: jax.Array | None,
    kernel: jax.Array,
    bias: jax.Array | None = None,
    *,
    stride: int | Sequence[int] = 1,
    padding: int | Sequence[int] = 0,
    dilation: int | Sequence[int] = 1,
) -> jax.Array:
    """Modulated deformable 2D convolution (torchvision ``deform_conv2d`` semantics, NHWC).

    Args:
      x: ``(B, H, W, C_in)`` input.
      offset: ``(B, H_out, W_out, 2 K)`` sampling offsets in input pixels, ``(Δy, Δx)`` per tap
        (see the module docstring).
      mask: ``(B, H_out, W_out, K)`` modulation, or ``None`` (all ones: DCNv1).
      kernel: ``(kh, kw, C_in, C_out)``.
      bias: ``(C_out,)`` or ``None``.
      stride, padding, dilation: ints or ``(row, column)`` pairs, as for a plain convolution.

    Returns:
      ``(B, H_out, W_out, C_out)``.

    Raises:
      ShapeError: inconsistent shapes.
    """
    if x.ndim != 4 or kernel.ndim != 4:
        raise ShapeError(f"deform_conv2d: x {x.shape} and kernel {kernel.shape} must be 4-D")
    B, H, W, C = x.shape
    kh, kw, cin, cout = kernel.shape
    if cin != C:
        raise ShapeError(f"deform_conv2d: kernel expects {cin} input channels, x has {C}")
    K = kh * kw
    sh, sw = _pair(stride)
    ph, pw = _pair(padding)
    dh, dw = _pair(dilation)
    Ho, Wo = _output_size(H, kh, sh, ph, dh), _output_size(W, kw, sw, pw, dw)
    if offset.shape != (B, Ho, Wo, 2 * K):
        raise ShapeError(f"deform_conv2d: offset must be {(B, Ho, Wo, 2 * K)}, got {offset.shape}")
    if mask is not None and mask.shape != (B, Ho, Wo, K):
        raise ShapeError(f"deform_conv2d: mask must be {(B, Ho, Wo, K)}, got {mask.shape}")
    cols = deform_sample(
        x, offset, kernel_size=(kh, kw), stride=stride, padding=padding, dilation=dilation
    )
    if mask is not None:
        cols = cols * mask.astype(cols.dtype)[..., None]
    out = cols.reshape(B, Ho, Wo, K * C) @ kernel.reshape(K * C, cout).astype(cols.dtype)
    if bias is not None:
        out = out + bias.astype(out.dtype)
    return out


class DeformConv(nn.Module):
    """DCNv2 layer (mmcv's ``ModulatedDeformConvPack``): offsets and mask from a conv of ``x``.

    A conv with the same kernel / stride / padding / dilation predicts ``3 K`` channels, zero-
    initialised (weights and bias): the first ``2 K`` are the offsets in torchvision's layout, the
    last ``K`` the mask logits, passed through a sigmoid. At initialisation the layer is therefore
    a plain convolution scaled by ``sigmoid(0) = 0.5``.

    Attributes:
      features: output channels.
      kernel_size, strides, padding, dilation: as ``nn.Conv`` (integer padding per side).
      use_bias: bias of the main convolution.
      kernel_init: initialiser of the main kernel ``(kh, kw, C_in, C_out)``.
    """

    features: int
    kernel_size: tuple[int, int] = (3, 3)
    strides: int = 1
    padding: int = 1
    dilation: int = 1
    use_bias: bool = True
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kh, kw = self.kernel_size
        K = kh * kw
        p = _pair(self.padding)
        om = nn.Conv(
            3 * K,
            (kh, kw),
            strides=self.strides,
            padding=((p[0], p[0]), (p[1], p[1])),
            kernel_dilation=self.dilation,
            kernel_init=nn.initializers.zeros,
            bias_init=nn.initializers.zeros,
            dtype=self.dtype,
            name="conv_offset",
        )(x)
        offset, mask = om[..., : 2 * K], jax.nn.sigmoid(om[..., 2 * K :])
        kernel = self.param("kernel", self.kernel_init, (kh, kw, x.shape[-1], self.features))
        bias = (
            self.param("bias", nn.initializers.zeros, (self.features,)) if self.use_bias else None
        )
        return deform_conv2d(
            x.astype(self.dtype),
            offset,
            mask,
            kernel.astype(self.dtype),
            None if bias is None else bias.astype(self.dtype),
            stride=self.strides,
            padding=self.padding,
            dilation=self.dilation,
        )
