"""Property-based: every model, any input (NaN, +-inf, 1e30, 0, negative z) -> finite outputs,
invalid where the input is non-finite, finite gradients; all under jit with fixed shapes."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxvision3d.geometry import cameras as C

CAMERAS = {
    "pinhole": lambda: C.Pinhole(700.0, 710.0, 320.0, 240.0, 0.3),
    "kb": lambda: C.KannalaBrandt(600.0, 601.0, 640.0, 480.0, 0.05, -0.01, 0.002, -0.0005),
    "mei": lambda: C.MeiUnified(1336.0, 1335.8, 716.9, 705.8, 2.2134, 0.0168, 1.655, 4e-4, 4e-4),
}
N = 4  # fixed batch: one compilation per model

EXTREME = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 0.0, -1.0, 1e-30, -0.0]


def _values(lo, hi):
    return st.one_of(st.sampled_from(EXTREME), st.floats(lo, hi, width=32, allow_subnormal=False))


POINTS = hnp.arrays(np.float32, (N, 3), elements=_values(-50.0, 50.0))
PIXELS = hnp.arrays(np.float32, (N, 2), elements=_values(-2000.0, 3000.0))
DEPTHS = hnp.arrays(np.float32, (N,), elements=_values(-100.0, 100.0))


def _masked(out, valid):
    return jnp.sum(jnp.where(valid[..., None], out, 0.0))


@functools.cache
def _checker(name):
    def run(cam, points, pixels, depth):
        outs = {
            "project": cam.project(points),
            "unproject": cam.unproject(pixels),
            "back_z": cam.backproject(pixels, depth, depth_type="z"),
            "back_radial": cam.backproject(pixels, depth, depth_type="radial"),
        }

        def loss(c, p, q, d):
            return (
                _masked(*c.project(p))
                + _masked(*c.unproject(q))
                + _masked(*c.backproject(q, d, depth_type="z"))
                + _masked(*c.backproject(q, d, depth_type="radial"))
            )

        grads = jax.grad(loss, argnums=(0, 1, 2, 3))(cam, points, pixels, depth)
        return outs, grads

    return jax.jit(run)


def _all_finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


@pytest.mark.parametrize("name", list(CAMERAS))
@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(points=POINTS, pixels=PIXELS, depth=DEPTHS)
def test_any_input_gives_finite_outputs_and_gradients(name, points, pixels, depth):
    cam = CAMERAS[name]()
    outs, grads = _checker(name)(cam, points, pixels, depth)
    bad_points = ~np.all(np.isfinite(points), -1)
    bad_pixels = ~np.all(np.isfinite(pixels), -1)
    bad_depth = ~np.isfinite(depth)
    expect_invalid = {
        "project": bad_points,
        "unproject": bad_pixels,
        "back_z": bad_pixels | bad_depth,
        "back_radial": bad_pixels | bad_depth,
    }
    for key, (out, valid) in outs.items():
        assert _all_finite(out), (name, key, points, pixels, depth, out)
        valid = np.asarray(valid)
        assert not valid[expect_invalid[key]].any(), (name, key, points, pixels, depth, valid)
        # float32: 1e30 overflows the models' arithmetic and is invalid too.
        huge = np.any(np.abs(points if key == "project" else pixels) >= 1e30, -1)
        assert not valid[huge].any(), (name, key, points, pixels, valid)
    assert _all_finite(grads), (name, points, pixels, depth, grads)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_ordinary_inputs_stay_valid(name):
    """The guards do not reject ordinary points (sanity check of the property test)."""
    cam = CAMERAS[name]()
    points = jnp.array([[0.3, -0.2, 2.0], [1.0, 0.5, 3.0], [-2.0, 0.4, 1.0], [0.0, 0.0, 5.0]])
    pixels, _ = cam.project(points)
    outs, grads = _checker(name)(cam, points, pixels, jnp.full((N,), 2.0))
    for key, (_, valid) in outs.items():
        assert bool(jnp.all(valid)), (name, key)
    assert _all_finite(grads)
