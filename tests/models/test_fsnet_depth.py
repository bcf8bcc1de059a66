"""FSNet depth network: shapes at 4 scales per head, bins, camera-aware scaling, softmax depth."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.errors import ShapeError
from jaxvision3d.models import fsnet_depth

B, H, W = 2, 32, 64


def _images(seed=0):
    return jax.random.normal(jax.random.key(seed), (B, H, W, 3))


def _init_apply(model, x, fx=None):
    variables = model.init(jax.random.key(1), x, fx, train=False)
    out = model.apply(variables, x, fx, train=False)
    return variables, out


def test_depth_bins_log_spaced_and_monotone():
    bins = np.asarray(fsnet_depth.depth_bins(num_bins=16, d_min=0.5, d_max=100.0))
    expected = np.exp(np.log(0.5) + np.arange(16) * (np.log(100.0) - np.log(0.5)) / 16)
    np.testing.assert_allclose(bins, expected, rtol=1e-6)
    assert np.all(np.diff(bins) > 0)
    assert bins[0] == pytest.approx(0.5) and bins[-1] < 100.0
    ratios = bins[1:] / bins[:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-5)  # geometric progression


@pytest.mark.parametrize("head", ["multichannel", "sigmoid", "exp"])
def test_shapes_at_four_scales_and_range(head):
    model = fsnet_depth.FSNetDepthTiny(head=head, uncertainty=True)
    variables, out = _init_apply(model, _images())
    assert set(variables) == {"params", "batch_stats"}
    assert sorted(out["depth"]) == ["0", "1", "2", "3"]
    for s in range(4):
        d = np.asarray(out["depth"][str(s)])
        sigma = np.asarray(out["uncertainty"][str(s)])
        assert d.shape == (B, H // 2**s, W // 2**s)
        assert sigma.shape == d.shape
        assert np.all(np.isfinite(d)) and np.all(d > 0)
        assert np.all((sigma > 0) & (sigma < 1))
        if head != "exp":
            assert np.all(d >= 0.5 * (1 - 1e-5)) and np.all(d <= 100.0 * (1 + 1e-5))
    if head != "multichannel":
        return
    # Training mode updates BatchNorm statistics and gives the same shapes.
    out_t, state = model.apply(variables, _images(), train=True, mutable=["batch_stats"])
    assert out_t["depth"]["3"].shape == (B, H // 8, W // 8)
    assert "batch_stats" in state


def test_softmax_depth_equals_sum_of_probabilities_times_bins():
    model = fsnet_depth.FSNetDepthTiny(return_logits=True, num_bins=8, d_min=1.0, d_max=50.0)
    _, out = _init_apply(model, _images(2))
    bins = np.exp(np.log(1.0) + np.arange(8) * (np.log(50.0) - np.log(1.0)) / 8)
    for s in ("0", "3"):
        logits = np.asarray(out["logits"][s], np.float64)
        assert logits.shape[-1] == 8 and logits.max() <= 10 and logits.min() >= -10
        p = np.exp(logits - logits.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        np.testing.assert_allclose(out["depth"][s], (p * bins).sum(-1), rtol=1e-5)


def test_multichannel_depth_clamps_logits():
    bins = fsnet_depth.depth_bins(num_bins=4, d_min=1.0, d_max=16.0)
    big = jnp.array([[100.0, -100.0, 0.0, 0.0]])
    clamped = jnp.array([[10.0, -10.0, 0.0, 0.0]])
    np.testing.assert_allclose(
        fsnet_depth.multichannel_depth(big, bins), fsnet_depth.multichannel_depth(clamped, bins)
    )


def test_sigmoid_head_formula():
    o = jnp.array([-30.0, 0.0, 30.0])
    d = np.asarray(fsnet_depth.sigmoid_depth(o, d_min=0.5, d_max=100.0))
    np.testing.assert_allclose(d[[0, 2]], [100.0, 0.5], rtol=1e-5)
    np.testing.assert_allclose(d[1], 1.0 / (0.01 + (2.0 - 0.01) * 0.5), rtol=1e-6)


def test_camera_aware_bins_scale_depth_by_fx_over_base_fx():
    model = fsnet_depth.FSNetDepthTiny(base_fx=500.0)
    x = _images(3)
    fx = jnp.array([500.0, 1000.0])
    variables, out = _init_apply(model, x, fx)
    plain = fsnet_depth.FSNetDepthTiny().apply(variables, x, train=False)
    for s in ("0", "2"):
        d, d0 = np.asarray(out["depth"][s]), np.asarray(plain["depth"][s])
        np.testing.assert_allclose(d[0], d0[0], rtol=1e-6)
        np.testing.assert_allclose(d[1], 2.0 * d0[1], rtol=1e-6)
        assert np.all(d[1] >= 0.5 * 2 * (1 - 1e-5)) and np.all(d[1] <= 200.0)
    with pytest.raises(ValueError, match="fx"):
        model.apply(variables, x, train=False)


def test_bad_input_size_raises():
    model = fsnet_depth.FSNetDepthTiny()
    with pytest.raises(ShapeError, match="divisible by 32"):
        model.init(jax.random.key(0), jnp.zeros((1, 48, 70, 3)), train=False)


def test_resnet18_and_34_variants_shapes_and_channels():
    x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    for ctor, first_block in (
        (fsnet_depth.FSNetDepthR18, "layer3_1"),
        (fsnet_depth.FSNetDepthR34, "layer3_5"),
    ):
        model = ctor()
        shapes = jax.eval_shape(lambda v, m=model: m.init(jax.random.key(0), v, train=False), x)
        enc = shapes["params"]["encoder"]
        assert first_block in enc
        dec = shapes["params"]["decoder"]
        # monodepth2 decoder widths: upconv_4_0 takes the 512-ch layer4, outputs 256.
        assert dec["upconv_4_0"]["Conv3x3_0"]["Conv_0"]["kernel"].shape == (3, 3, 512, 256)
        # upconv_1_1: 32 upsampled + 64 stem channels -> 32.
        assert dec["upconv_1_1"]["Conv3x3_0"]["Conv_0"]["kernel"].shape == (3, 3, 96, 32)
        assert dec["upconv_0_1"]["Conv3x3_0"]["Conv_0"]["kernel"].shape == (3, 3, 16, 16)
        assert dec["depthconv_0"]["Conv_0"]["kernel"].shape == (3, 3, 16, 16)
        out = jax.eval_shape(
            lambda v, m=model: m.apply(m.init(jax.random.key(0), v, train=False), v, train=False),
            x,
        )
        assert out["depth"]["0"].shape == (1, 64, 64)
        assert out["depth"]["3"].shape == (1, 8, 8)


@pytest.mark.parametrize("mode", ["edge", "reflect", "zeros"])
def test_conv3x3_padding_matches_explicit_numpy_padding(mode):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 5, 6, 2)).astype(np.float32)
    conv = fsnet_depth.Conv3x3(3, padding_mode=mode, use_bias=False)
    params = conv.init(jax.random.key(0), x)
    y = np.asarray(conv.apply(params, x))
    k = np.asarray(params["params"]["Conv_0"]["kernel"])
    xp = np.pad(x[0], ((1, 1), (1, 1), (0, 0)), mode={"zeros": "constant"}.get(mode, mode))
    ref = np.zeros((5, 6, 3), np.float64)
    for i in range(3):
        for j in range(3):
            ref += xp[i : i + 5, j : j + 6] @ k[i, j]
    np.testing.assert_allclose(y[0], ref, rtol=1e-4, atol=1e-5)
    assert math.isfinite(float(y.sum()))
