"""GAC block and the mono 3D detector: shapes, identity at init, offsets, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.geometry import ground
from jaxvision3d.models import gac_detector
from jaxvision3d.models import ground_aware as gac

P2_KITTI = np.array(
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ],
    np.float32,
)


def _P2_feature(stride=16):
    return gac.feature_map_P(jnp.asarray(P2_KITTI), stride)


def test_gac_is_identity_plus_relu_at_init():
    x = jax.random.normal(jax.random.key(0), (2, 6, 10, 8))
    P2 = jnp.stack([_P2_feature()] * 2)
    block = gac.GroundAwareConv()
    variables = block.init(jax.random.key(1), x, P2)
    out, aux = block.apply(variables, x, P2)
    np.testing.assert_allclose(out, jax.nn.relu(x), atol=1e-6)
    assert aux["offset"].shape == (2, 6, 10)


def test_gac_offset_is_the_ground_geometry_plus_a_bounded_residual():
    """Below the horizon, the offset points down by the centre-to-ground distance of the notes."""
    x = jax.random.normal(jax.random.key(0), (1, 18, 8, 4))
    P2 = _P2_feature()[None]
    block = gac.GroundAwareConv()
    variables = block.init(jax.random.key(1), x, P2)
    _, aux = block.apply(variables, x, P2)
    v = jnp.arange(18.0)
    geometric = ground.gac_vertical_offset(v, cy=P2[0, 1, 2])
    residual = aux["offset"][0] - geometric[:, None]
    assert float(jnp.max(jnp.abs(residual))) <= 0.1 * 18 / 2 + 1e-5
    # A centre row below the horizon samples further down, at the object's ground contact.
    assert float(geometric[15]) > float(geometric[12]) > 0
    assert float(geometric[5]) == 0.0  # above the horizon (cy / 16 = 10.8)


def test_gac_samples_features_from_below():
    """With alpha = 1 and the merge conv picking one channel, the output row v reads row v+off."""
    H, W = 18, 4
    rows = jnp.broadcast_to(jnp.arange(H, dtype=jnp.float32)[None, :, None, None], (1, H, W, 1))
    P2 = _P2_feature()[None]
    block = gac.GroundAwareConv()
    variables = block.init(jax.random.key(1), rows, P2)
    params = jax.tree.map(jnp.zeros_like, variables["params"])
    params["alpha"] = jnp.array(1.0)
    kernel = jnp.zeros_like(params["merge"]["kernel"]).at[0, 0, 1, 0].set(1.0)  # channel 1 = x
    params["merge"]["kernel"] = kernel
    out, aux = block.apply({"params": params}, rows, P2)
    expected = rows[..., 0] + jnp.clip(rows[..., 0] + aux["offset"], 0, H - 1)
    np.testing.assert_allclose(out[..., 0], expected, atol=1e-4)


@pytest.mark.parametrize("neck", ["gac", "plain", "disparity"])
def test_detector_shapes_and_zero_init(neck):
    model = gac_detector.gac_detector_tiny(num_classes=2, num_anchors=4, neck=neck)
    image = jax.random.normal(jax.random.key(0), (2, 64, 96, 3))
    P2 = jnp.stack([jnp.asarray(P2_KITTI) * jnp.array([[0.1], [0.1], [1.0]])] * 2)
    variables = model.init(
        {"params": jax.random.key(1), "dropout": jax.random.key(2)}, image, P2, train=False
    )
    out = model.apply(variables, image, P2, train=False)
    n = (64 // 16) * (96 // 16) * 4
    assert out["cls_logits"].shape == (2, n, 2)
    assert out["facing_logits"].shape == (2, n)
    assert out["reg"].shape == (2, n, 12)
    for k in ("cls_logits", "facing_logits", "reg"):
        assert float(jnp.max(jnp.abs(out[k]))) == 0.0  # zero-initialised output layers
    out, updates = model.apply(
        variables,
        image,
        P2,
        train=True,
        rngs={"dropout": jax.random.key(3)},
        mutable=["batch_stats"],
    )
    assert "batch_stats" in updates


def test_detector_gradients_are_finite():
    model = gac_detector.gac_detector_tiny()
    image = jax.random.normal(jax.random.key(0), (1, 32, 48, 3))
    P2 = (jnp.asarray(P2_KITTI) * jnp.array([[0.05], [0.05], [1.0]]))[None]
    variables = model.init(jax.random.key(1), image, P2, train=False)

    def loss(params):
        out, _ = model.apply(
            {**variables, "params": params},
            image,
            P2,
            train=True,
            rngs={"dropout": jax.random.key(2)},
            mutable=["batch_stats"],
        )
        return jnp.sum(out["reg"] ** 2) + jnp.sum(jax.nn.sigmoid(out["cls_logits"]))

    grads = jax.grad(loss)(variables["params"])
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    # The zero-initialised output layers get gradient (training can start).
    assert float(jnp.sum(jnp.abs(grads["cls_out"]["kernel"]))) > 0
