"""Non-finite and overflowing inputs and parameters: invalid, finite values, finite gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.errors import CameraParameterError
from jaxvision3d.geometry import cameras as C

NAN, INF = float("nan"), float("inf")

CAMERAS = {
    "pinhole": lambda: C.Pinhole(700.0, 710.0, 320.0, 240.0, 0.3),
    "kb": lambda: C.KannalaBrandt(600.0, 601.0, 640.0, 480.0, 0.05, -0.01, 0.002, -0.0005),
    "mei": lambda: C.MeiUnified(1336.0, 1335.8, 716.9, 705.8, 2.2134, 0.0168, 1.655, 4e-4, 4e-4),
}

# One good row first, then rows that must come out invalid (float32: 1e30 overflows).
POINTS = np.array(
    [
        [0.3, -0.2, 2.0],
        [NAN, 0.0, 1.0],
        [0.0, INF, 1.0],
        [0.0, 0.0, -INF],
        [INF, INF, INF],
        [1e30, 0.0, 1.0],
        [0.0, 1e30, 1e30],
    ],
    np.float32,
)
PIXELS = np.array(
    [[330.0, 250.0], [NAN, 250.0], [330.0, INF], [-INF, NAN], [1e30, 0.0], [3e38, -3e38]],
    np.float32,
)
DEPTHS = np.array([2.0, NAN, INF, -INF, 1e30, 3e38], np.float32)


def _finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


def _masked(out, valid):
    return jnp.sum(jnp.where(valid[..., None], out, 0.0))


def _ops(depth_type="z"):
    return {
        "project": lambda c, x: c.project(x),
        "unproject": lambda c, x: c.unproject(x),
        "backproject": lambda c, x: c.backproject(
            x, jnp.asarray(DEPTHS[: len(x)]), depth_type=depth_type
        ),
    }


@pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])
@pytest.mark.parametrize("name", list(CAMERAS))
def test_nonfinite_inputs_are_invalid_with_finite_values_and_gradients(name, use_jit):
    cam = CAMERAS[name]()
    cases = [
        ("project", POINTS, "z"),
        ("unproject", PIXELS, "z"),
        ("backproject", PIXELS, "z"),
        ("backproject", PIXELS, "radial"),
    ]
    for op_name, x, depth_type in cases:
        op = _ops(depth_type)[op_name]
        fn = jax.jit(op) if use_jit else op
        out, valid = fn(cam, jnp.asarray(x))
        assert _finite(out), (name, op_name, depth_type, out)
        valid = np.asarray(valid)
        assert valid[0], (name, op_name, depth_type)
        assert not valid[1:].any(), (name, op_name, depth_type, valid)

        def loss(c, q, op=op):
            o, v = op(c, q)
            return _masked(o, v)

        grad = jax.grad(loss, argnums=(0, 1))
        grad = jax.jit(grad) if use_jit else grad
        g_cam, g_x = grad(cam, jnp.asarray(x))
        assert _finite(g_cam) and _finite(g_x), (name, op_name, depth_type, g_cam, g_x)
        # The good row still has a gradient.
        assert float(jnp.abs(g_x[0]).sum()) > 0


def test_kb_huge_point_float32_is_invalid_not_the_principal_point():
    cam = CAMERAS["kb"]()
    p = jnp.array([1e30, 0.0, 1.0], jnp.float32)
    pixels, valid = cam.project(p)
    assert not bool(valid) and _finite(pixels)
    g = jax.grad(lambda q: _masked(*cam.project(q[None])))(p)
    assert _finite(g)
    # In float64 the same point is representable and projects correctly (near 90 degrees).
    with jax.enable_x64(True):
        cam64 = cam.astype(jnp.float64)
        pixels, valid = cam64.project(jnp.array([1e30, 0.0, 1.0]))
        ref, _ = cam64.project(jnp.array([1.0, 0.0, 1e-30]))
        assert bool(valid)
        np.testing.assert_allclose(pixels, ref, rtol=1e-12)


@pytest.mark.parametrize("bad", [NAN, INF, -INF, 1e30])
@pytest.mark.parametrize("name", list(CAMERAS))
def test_nonfinite_parameters_under_jit(name, bad):
    cam = CAMERAS[name]()
    leaves, treedef = jax.tree.flatten(cam)
    pts = jnp.asarray(POINTS[:1])
    pix = jnp.asarray(PIXELS[:1])
    for i in range(len(leaves)):
        params = [jnp.asarray(v) for v in leaves]
        params[i] = jnp.asarray(bad, jnp.float32)

        @jax.jit
        def run(params):
            c = jax.tree.unflatten(treedef, params)
            return c.project(pts), c.unproject(pix), c.backproject(pix, jnp.ones(1))

        @jax.jit
        @jax.grad
        def grad(params):
            c = jax.tree.unflatten(treedef, params)
            return (
                _masked(*c.project(pts))
                + _masked(*c.unproject(pix))
                + _masked(*c.backproject(pix, jnp.ones(1), depth_type="radial"))
            )

        outs = run(params)
        for out, valid in outs:
            assert _finite(out), (name, treedef, i, out)
            if not np.isfinite(bad) or cam._fields[i] in ("fx", "fy"):
                assert not bool(jnp.any(valid)), (name, i)
            # pixels * valid must be finite too (no NaN * False).
            assert _finite(out * valid[..., None])
        assert _finite(grad(params)), (name, i, bad)


# --------------------------------------------------------------------------- typed errors
def test_non_numeric_parameter_is_a_typed_error():
    with pytest.raises(CameraParameterError, match=r"MeiUnified\.fx.*'abc'"):
        C.MeiUnified(fx="abc", fy=1.0, cx=0.0, cy=0.0, xi=0.5)
    with pytest.raises(CameraParameterError, match=r"Pinhole\.cy.*None"):
        C.Pinhole(1.0, 1.0, 0.0, None)


def test_parameter_shapes_are_checked_under_jit():
    pts = jnp.ones((4, 3))

    @jax.jit
    def two_cameras(fx):
        return C.MeiUnified(fx, 1.0, 0.0, 0.0, 0.5).project(pts)

    with pytest.raises(CameraParameterError, match=r"MeiUnified\.fx.*\(2,\)"):
        two_cameras(jnp.ones(2))
    with pytest.raises(CameraParameterError, match=r"MeiUnified\.fx.*\(2,\)"):
        C.MeiUnified(jnp.ones(2), 1.0, 0.0, 0.0, 0.5).unproject(jnp.ones((4, 2)))

    @jax.jit
    def mismatched(fx, fy):
        return C.MeiUnified(fx, fy, 0.0, 0.0, 0.5).project(pts)

    with pytest.raises(CameraParameterError, match="incompatible shapes"):
        mismatched(jnp.ones(2), jnp.ones(3))
    # A batch of cameras against points that broadcast still works.
    pixels, valid = jax.jit(
        lambda fx: C.MeiUnified(fx, 1.0, 0.0, 0.0, 0.5).project(jnp.ones((3, 2, 3)))
    )(jnp.full((2,), 500.0))
    assert pixels.shape == (3, 2, 2) and bool(jnp.all(valid))
