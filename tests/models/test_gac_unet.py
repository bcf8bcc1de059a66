"""GAC U-Net: output shapes, the ablation variants, finite gradients, align-corners upsampling."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.errors import ShapeError
from jaxvision3d.models import gac_unet

P2 = jnp.array([[[60.0, 0, 31.5, 0], [0, 60.0, 20.0, 0], [0, 0, 1, 0]]])


def _image(h=64, w=64):
    return jax.random.normal(jax.random.key(0), (1, h, w, 3))


def test_upsample_align_corners_maps_corners_and_interpolates():
    x = jnp.arange(6.0).reshape(1, 2, 3, 1)
    y = np.asarray(gac_unet.upsample_align_corners(x, (3, 5)))[0, ..., 0]
    np.testing.assert_allclose(y[[0, 0, -1, -1], [0, -1, 0, -1]], [0, 2, 3, 5])
    np.testing.assert_allclose(y[1], [1.5, 2.0, 2.5, 3.0, 3.5])


@pytest.mark.parametrize("neck,deformable", [("gac", True), ("plain", True), ("gac", False)])
def test_variants_build_with_shapes(neck, deformable):
    model = gac_unet.GACUNetTiny(neck=neck, deformable=deformable)
    image = _image(64, 96)
    variables = jax.jit(functools.partial(model.init, train=False))(jax.random.key(1), image, P2)
    out = jax.jit(functools.partial(model.apply, train=False))(variables, image, P2)
    assert out["scale_1"].shape == (1, 64, 96)
    assert out["scale_4"].shape == (1, 16, 24)
    assert out["scale_8"].shape == (1, 8, 12)
    assert ("gac_offset_8" in out) == (neck == "gac")
    up1 = variables["params"]["up1"]
    assert ("gac" in up1) == (neck == "gac")
    assert ("conv_offset" in up1["conv2"]) == deformable


def test_gradients_finite():
    model = gac_unet.GACUNetTiny()
    image = _image()
    variables = model.init(jax.random.key(2), image, P2, train=False)

    def loss(params):
        out, _ = model.apply(
            {"params": params, "batch_stats": variables["batch_stats"]},
            image,
            P2,
            train=True,
            mutable=["batch_stats"],
        )
        return sum(jnp.mean((o - 1.0) ** 2) for k, o in out.items() if k.startswith("scale"))

    grads = jax.jit(jax.grad(loss))(variables["params"])
    leaves = jax.tree.leaves(grads)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert float(jnp.abs(grads["out_scale_1"]["kernel"]).sum()) > 0


def test_size_not_multiple_of_32():
    with pytest.raises(ShapeError, match="32"):
        gac_unet.GACUNetTiny().init(jax.random.key(0), _image(48, 64), P2, train=False)
