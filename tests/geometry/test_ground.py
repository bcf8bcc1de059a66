"""Tests of jaxvision3d.geometry.ground against explicit pinhole / stereo constructions."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxvision3d.errors import CameraParameterError, Jaxvision3dError
from jaxvision3d.geometry import ground

FX = FY = 721.5377
CX, CY = 609.5593, 172.854
EL, B = 1.65, 0.54


def _pinhole(points, *, ty=0.0):
    """Projects (N, 3) camera points with P = [[fx, 0, cx, 0], [0, fy, cy, ty], [0, 0, 1, 0]]."""
    P = np.array([[FX, 0.0, CX, 0.0], [0.0, FY, CY, ty], [0.0, 0.0, 1.0, 0.0]])
    hom = np.c_[points, np.ones(len(points))] @ P.T
    return hom[:, :2] / hom[:, 2:]


@pytest.mark.parametrize("ty", [0.0, 0.3])
def test_virtual_disparity_is_stereo_disparity_of_ground(ty):
    z = np.linspace(3.0, 80.0, 40)
    ground_pts = np.stack([np.linspace(-5, 5, 40), np.full(40, EL), z], axis=1)
    v = _pinhole(ground_pts, ty=ty)[:, 1]
    # A stereo pair with baseline B: the right camera sees x - B, disparity = u_left - u_right.
    right = _pinhole(ground_pts - [B, 0.0, 0.0], ty=ty)
    disparity = _pinhole(ground_pts, ty=ty)[:, 0] - right[:, 0]
    np.testing.assert_allclose(disparity, FX * B / z, rtol=1e-12)
    with jax.enable_x64(True):
        d = np.asarray(ground.virtual_disparity(v, fy=FY, cy=CY, Ty=ty, baseline=B, elevation=EL))
        np.testing.assert_allclose(d, disparity, rtol=1e-9)
        # Above the horizon: no ground, zero disparity; explicit fx gives the same for fx == fy.
        assert np.all(np.asarray(ground.virtual_disparity(np.array([0.0, CY]), fy=FY, cy=CY)) == 0)
        d_fx = ground.virtual_disparity(v, fy=FY, cy=CY, Ty=ty, baseline=B, elevation=EL, fx=FX)
        np.testing.assert_allclose(d_fx, d, rtol=1e-12)


def test_ground_depth_inverts_projection():
    rows = np.arange(0, 375, dtype=np.float64)
    with jax.enable_x64(True):
        depth, valid = ground.ground_depth(rows, fy=FY, cy=CY, elevation=EL)
        depth, valid = np.asarray(depth), np.asarray(valid)
    assert np.array_equal(valid, rows > CY)
    assert np.all(depth[~valid] == 0) and np.all(depth[valid] > 0)
    pts = np.stack([np.zeros(valid.sum()), np.full(valid.sum(), EL), depth[valid]], axis=1)
    np.testing.assert_allclose(_pinhole(pts)[:, 1], rows[valid], atol=1e-9)
    # Finite gradients everywhere, including the horizon row and above it.
    g = jax.vmap(jax.grad(lambda v: ground.ground_depth(v, fy=FY, cy=CY)[0]))(
        np.array([0.0, CY, CY + 1e-9, 300.0], np.float32)
    )
    assert np.all(np.isfinite(g))


def test_gac_vertical_offset_reaches_ground_contact():
    h = 1.535
    z = np.array([5.0, 10.0, 30.0])
    centre = np.stack([np.zeros(3), np.full(3, EL - h / 2), z], axis=1)  # object on the road
    contact = centre + [0.0, h / 2, 0.0]
    v_centre, v_contact = _pinhole(centre)[:, 1], _pinhole(contact)[:, 1]
    with jax.enable_x64(True):
        off = ground.gac_vertical_offset(v_centre, cy=CY, object_height=h, elevation=EL)
    np.testing.assert_allclose(off, v_contact - v_centre, rtol=1e-9)
    assert float(ground.gac_vertical_offset(CY - 10.0, cy=CY)) == 0.0  # above the horizon
    with pytest.raises(Jaxvision3dError, match="elevation"):
        ground.gac_vertical_offset(200.0, cy=CY, object_height=4.0, elevation=1.65)


def test_backproject_anchor_and_reference_variant():
    u, v, z = np.array([900.0]), np.array([250.0]), np.array([20.0])
    with jax.enable_x64(True):
        x, y, zz = ground.backproject_anchor(u, v, z, fx=700.0, fy=FY, cx=CX, cy=CY)
        xr, _, _ = ground.backproject_anchor(
            u, v, z, fx=700.0, fy=FY, cx=CX, cy=CY, use_fy_for_x=True
        )
        x, y, zz, xr = (np.asarray(t) for t in (x, y, zz, xr))
    # Re-projecting with the same intrinsics (fx = 700) gives the anchor pixel back.
    np.testing.assert_allclose(700.0 * x / zz + CX, u)
    np.testing.assert_allclose(_pinhole(np.c_[x, y, zz])[:, 1], v)
    np.testing.assert_allclose(zz, z)
    np.testing.assert_allclose(x, (u - CX) * z / 700.0)
    np.testing.assert_allclose(xr, (u - CX) * z / FY)
    with pytest.raises(CameraParameterError, match="fx"):
        ground.backproject_anchor(u, v, z, fx=0.0, fy=FY, cx=CX, cy=CY)


def test_ground_anchor_filter():
    # An anchor on a car on the road 20 m ahead, one in the sky, one far to the side, one whose
    # prior depth puts it under the road.
    pts = np.array(
        [
            [1.0, EL - 0.75, 20.0],  # car centre: keep
            [0.0, -8.0, 30.0],  # sky
            [45.0, 1.0, 30.0],  # |X| > 40 m
            [0.0, 3.0, 20.0],  # below the road
        ]
    )
    uv = _pinhole(pts)
    keep = ground.ground_anchor_filter(uv[:, 0], uv[:, 1], pts[:, 2], fx=FX, fy=FY, cx=CX, cy=CY)
    assert np.asarray(keep).tolist() == [True, False, False, False]
    # Per-class priors on a trailing axis: keep if any class passes.
    z_cls = np.stack([pts[:, 2], np.full(4, 5.0)], axis=-1)
    keep_cls = ground.ground_anchor_filter(
        uv[:, :1], uv[:, 1:], z_cls, fx=FX, fy=FY, cx=CX, cy=CY
    ).any(axis=-1)
    assert np.asarray(keep_cls).tolist()[:2] == [True, False]
    with pytest.raises(Jaxvision3dError, match="y_range"):
        ground.ground_anchor_filter(0.0, 0.0, 1.0, fx=FX, fy=FY, cx=CX, cy=CY, y_range=(2.0, 1.0))
