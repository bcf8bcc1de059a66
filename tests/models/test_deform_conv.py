"""DCNv2: a NumPy loop, a plain conv, finite differences and (when installed) torchvision."""

from __future__ import annotations

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxvision3d.errors import ShapeError
from jaxvision3d.models import deform_conv as D


def _loop_reference(x, offset, mask, kernel, bias, stride, padding, dilation):
    """Slow and obvious: one bilinear sample per (pixel, tap), zeros outside the image."""
    B, H, W, C = x.shape
    kh, kw, _, cout = kernel.shape
    Ho, Wo = offset.shape[1:3]
    out = np.zeros((B, Ho, Wo, cout))

    def pixel(b, y, xx):
        if 0 <= y < H and 0 <= xx < W:
            return x[b, y, xx]
        return np.zeros(C)

    for b in range(B):
        for i in range(Ho):
            for j in range(Wo):
                acc = np.array(bias, dtype=np.float64)
                for a in range(kh):
                    for c in range(kw):
                        k = a * kw + c
                        py = i * stride - padding + a * dilation + offset[b, i, j, 2 * k]
                        px = j * stride - padding + c * dilation + offset[b, i, j, 2 * k + 1]
                        y0, x0 = int(np.floor(py)), int(np.floor(px))
                        fy, fx = py - y0, px - x0
                        v = (
                            (1 - fy) * (1 - fx) * pixel(b, y0, x0)
                            + (1 - fy) * fx * pixel(b, y0, x0 + 1)
                            + fy * (1 - fx) * pixel(b, y0 + 1, x0)
                            + fy * fx * pixel(b, y0 + 1, x0 + 1)
                        )
                        acc = acc + mask[b, i, j, k] * v @ kernel[a, c]
                out[b, i, j] = acc
    return out


def _random_case(rng, B=2, H=5, W=6, C=3, cout=4, k=3, stride=1, padding=1, dilation=1):
    Ho = (H + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    Wo = (W + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    x = rng.normal(size=(B, H, W, C))
    offset = rng.uniform(-2.0, 2.0, size=(B, Ho, Wo, 2 * k * k))
    mask = rng.uniform(0.0, 1.0, size=(B, Ho, Wo, k * k))
    kernel = rng.normal(size=(k, k, C, cout))
    bias = rng.normal(size=(cout,))
    return x, offset, mask, kernel, bias


@pytest.mark.parametrize("stride,padding,dilation", [(1, 1, 1), (2, 0, 2)])
def test_matches_numpy_loop(stride, padding, dilation):
    rng = np.random.default_rng(0)
    case = _random_case(rng, H=7, W=6, stride=stride, padding=padding, dilation=dilation)
    got = D.deform_conv2d(
        *map(jnp.asarray, case), stride=stride, padding=padding, dilation=dilation
    )
    want = _loop_reference(*case, stride, padding, dilation)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4)


def test_zero_offsets_unit_mask_is_plain_conv():
    rng = np.random.default_rng(1)
    x, offset, mask, kernel, bias = _random_case(rng, H=6, W=7)
    got = D.deform_conv2d(
        jnp.asarray(x, jnp.float32),
        jnp.zeros(offset.shape, jnp.float32),
        jnp.ones(mask.shape, jnp.float32),
        jnp.asarray(kernel, jnp.float32),
        padding=1,
    )
    want = jax.lax.conv_general_dilated(
        jnp.asarray(x, jnp.float32),
        jnp.asarray(kernel, jnp.float32),
        (1, 1),
        ((1, 1), (1, 1)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(2)
    x, offset, mask, kernel, bias = _random_case(rng, B=1, H=4, W=4, C=2, cout=2)
    # Keep sampling positions away from integers, where bilinear weights have kinks.
    offset = np.round(offset) + rng.uniform(0.2, 0.8, size=offset.shape)
    with jax.enable_x64(True):
        args = tuple(jnp.asarray(a, jnp.float64) for a in (x, offset, mask, kernel))

        def f(x_, o_, m_, k_):
            return D.deform_conv2d(x_, o_, m_, k_, padding=1)

        check_grads(f, args, order=1, modes=["rev"], atol=1e-5, rtol=1e-5)


def test_module_starts_as_half_plain_conv_and_jits():
    x = jax.random.normal(jax.random.key(0), (1, 6, 8, 3))
    layer = D.DeformConv(5)
    variables = layer.init(jax.random.key(1), x)
    y = jax.jit(layer.apply)(variables, x)
    k = variables["params"]["kernel"]
    plain = jax.lax.conv_general_dilated(
        x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    np.testing.assert_allclose(np.asarray(y), 0.5 * np.asarray(plain), rtol=1e-5, atol=1e-5)
    assert variables["params"]["conv_offset"]["kernel"].shape == (3, 3, 3, 27)


def test_bad_offset_shape():
    x = jnp.zeros((1, 4, 4, 2))
    with pytest.raises(ShapeError, match="offset"):
        D.deform_conv2d(x, jnp.zeros((1, 4, 4, 9)), None, jnp.zeros((3, 3, 2, 1)), padding=1)


_HAVE_TORCHVISION = (
    importlib.util.find_spec("torch") is not None
    and importlib.util.find_spec("torchvision") is not None
)


@pytest.mark.skipif(not _HAVE_TORCHVISION, reason="torch / torchvision not installed")
def test_matches_torchvision():
    import torch
    from torchvision.ops import deform_conv2d as tv_deform_conv2d

    rng = np.random.default_rng(3)
    x, offset, mask, kernel, bias = _random_case(rng, H=9, W=11, C=4, cout=3)
    want = tv_deform_conv2d(
        torch.tensor(x).permute(0, 3, 1, 2),
        torch.tensor(offset).permute(0, 3, 1, 2),
        torch.tensor(kernel).permute(3, 2, 0, 1),
        torch.tensor(bias),
        padding=1,
        mask=torch.tensor(mask).permute(0, 3, 1, 2),
    )
    want = want.permute(0, 2, 3, 1).numpy()
    got = np.asarray(
        D.deform_conv2d(
            *(jnp.asarray(a, jnp.float32) for a in (x, offset, mask, kernel, bias)), padding=1
        )
    )
    print(f"max |jax - torchvision| = {np.abs(got - want).max():.3g}")
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
