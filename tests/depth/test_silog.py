"""SILog, inverse-depth max-pool downsampling and edge-aware smoothness against NumPy by hand."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.depth import silog as S
from jaxvision3d.errors import ShapeError


def test_silog_hand_computed():
    gt = np.array([[[1.0, 2.0, 0.0], [50.0, 200.0, 0.05]]])  # 3 valid: 1, 2, 50
    log_pred = np.log(np.array([[[2.0, 2.0005, 9.0], [25.0, 1.0, 1.0]]]))
    # g = log 2, 0 (|log(2.0005/2)| < 1e-3: zeroed, still counted), log 0.5
    g = np.array([np.log(2.0), 0.0, np.log(0.5)])
    want = (g**2).sum() / 3 - 0.3 * (g.sum() / 3) ** 2
    got = S.silog_loss(jnp.asarray(log_pred), jnp.asarray(gt))
    np.testing.assert_allclose(float(got), want, rtol=1e-6)


def test_silog_no_valid_pixel_is_zero_and_shapes_checked():
    assert float(S.silog_loss(jnp.zeros((1, 2, 2)), jnp.zeros((1, 2, 2)))) == 0.0
    with pytest.raises(ShapeError):
        S.silog_loss(jnp.zeros((1, 2, 2)), jnp.zeros((1, 2, 3)))


def test_downsample_keeps_nearest_valid_depth():
    gt = np.array(
        [
            [
                [5.0, 0.0, 0.0, 0.0, 0.0],
                [3.0, 4.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 9.0, 0.05, 8.0],
                [0.0, 0.0, 7.0, 0.0, 0.0],
            ]
        ]
    )
    # 4 x 5 -> 2 x 2: rows [0, 2), [2, 4); columns [0, 3), [2, 5) (PyTorch adaptive windows)
    want = np.array([[[3.0, 0.0], [7.0, 7.0]]])
    got = S.downsample_depth(jnp.asarray(gt), (2, 2))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6)


def test_adaptive_avg_pool_windows():
    x = np.arange(20, dtype=np.float64).reshape(1, 4, 5, 1)
    got = np.asarray(S.adaptive_avg_pool(jnp.asarray(x), (2, 2)))[0, ..., 0]
    want = np.array(
        [
            [x[0, 0:2, 0:3, 0].mean(), x[0, 0:2, 2:5, 0].mean()],
            [x[0, 2:4, 0:3, 0].mean(), x[0, 2:4, 2:5, 0].mean()],
        ]
    )
    np.testing.assert_allclose(got, want)


def test_edge_aware_smoothness_hand_computed():
    out = np.array([[[0.0, 1.0], [2.0, 4.0]]])
    image = np.zeros((1, 2, 2, 3))
    image[0, :, 1] = 0.1  # an edge between the columns: |dI/dx| = 0.1
    # x: (|1 - 0| + |4 - 2|) / 2 * exp(-2); y: (|2 - 0| + |4 - 1|) / 2 * exp(0)
    want = 1.5 * np.exp(-2.0) + 2.5
    got = S.edge_aware_smoothness(jnp.asarray(out), jnp.asarray(image))
    np.testing.assert_allclose(float(got), want, rtol=1e-6)
