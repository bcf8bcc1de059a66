"""Tests of jaxvision3d.geometry.iou against shapely polygons and hand-computed cases."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from shapely.geometry import Polygon

from jaxvision3d.errors import Jaxvision3dError, ShapeError
from jaxvision3d.geometry import iou


def _footprint(box) -> Polygon:
    """KITTI evaluator rectangle: corners (+-l/2, +-w/2) rotated by [[c, s], [-s, c]], + (x, z)."""
    x, z, w, l, ry = (float(box[i]) for i in (0, 2, 4, 5, 6))
    c, s = np.cos(ry), np.sin(ry)
    pts = []
    for ol, ow in ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)):
        px, pz = ol * l, ow * w
        pts.append((x + c * px + s * pz, z - s * px + c * pz))
    return Polygon(pts)


def _shapely_ref(a, b):
    """(BEV intersection, BEV IoU, 3D IoU) per pair, in float64."""
    inter, bev, iou3d = [], [], []
    for p, q in zip(a, b, strict=True):
        fp, fq = _footprint(p), _footprint(q)
        area = fp.intersection(fq).area
        union = fp.area + fq.area - area
        hov = max(0.0, min(p[1], q[1]) - max(p[1] - p[3], q[1] - q[3]))
        vi = area * hov
        vu = fp.area * p[3] + fq.area * q[3] - vi
        inter.append(area)
        bev.append(area / union if union > 0 else 0.0)
        iou3d.append(vi / vu if vu > 0 else 0.0)
    return np.array(inter), np.array(bev), np.array(iou3d)


def _random_pairs(rng, n, *, z0=20.0):
    a = np.stack(
        [
            rng.uniform(-10, 10, n),
            rng.uniform(1.0, 2.0, n),
            rng.uniform(z0, z0 + 10, n),
            rng.uniform(0.5, 2.5, n),
            rng.uniform(0.3, 3.0, n),
            rng.uniform(0.3, 6.0, n),
            rng.uniform(-np.pi, np.pi, n),
        ],
        axis=1,
    )
    b = a.copy()
    b[:, :3] += rng.normal(0.0, [1.0, 0.4, 1.0], (n, 3))
    b[:, 3:6] = np.abs(b[:, 3:6] + rng.normal(0.0, 0.4, (n, 3))) + 0.05
    b[:, 6] += rng.normal(0.0, 1.0, n)
    # A few exact-orientation and exact-centre pairs (collinear edges are the fragile cases).
    b[: n // 10, 6] = a[: n // 10, 6] + rng.choice([0, np.pi / 2, np.pi, -np.pi / 2], n // 10)
    b[n // 10 : n // 5, [0, 2]] = a[n // 10 : n // 5, [0, 2]]
    return a, b


def test_matches_shapely_float64():
    rng = np.random.default_rng(0)
    a, b = _random_pairs(rng, 300)
    ref_inter, ref_bev, ref_3d = _shapely_ref(a, b)
    assert (ref_bev > 0).mean() > 0.6 and (ref_bev == 0).any()  # both regimes covered
    with jax.enable_x64(True):
        inter = np.asarray(iou.bev_intersection_pairs(a, b))
        bev = np.asarray(iou.bev_iou_pairs(a, b))
        iou3d = np.asarray(iou.iou_3d_pairs(a, b))
    assert inter.dtype == np.float64
    errs = [
        np.abs(inter - ref_inter).max(),
        np.abs(bev - ref_bev).max(),
        np.abs(iou3d - ref_3d).max(),
    ]
    print(f"max |err| vs shapely (float64): inter {errs[0]:.2e} bev {errs[1]:.2e} 3d {errs[2]:.2e}")
    assert max(errs) < 1e-9


@pytest.mark.parametrize("z0", [5.0, 60.0])
def test_matches_shapely_float32(z0):
    rng = np.random.default_rng(1)
    a, b = _random_pairs(rng, 300, z0=z0)
    a, b = a.astype(np.float32), b.astype(np.float32)
    _, ref_bev, ref_3d = _shapely_ref(a.astype(np.float64), b.astype(np.float64))
    bev = np.asarray(iou.bev_iou_pairs(a, b))
    iou3d = np.asarray(iou.iou_3d_pairs(a, b))
    assert bev.dtype == np.float32
    err = max(np.abs(bev - ref_bev).max(), np.abs(iou3d - ref_3d).max())
    print(f"max |IoU err| vs shapely (float32, z ~ {z0} m): {err:.2e}")
    assert err <= 1e-5


def _box(x=0.0, z=10.0, l=4.0, w=2.0, ry=0.0, y=1.5, h=1.5):
    return [x, y, z, h, w, l, ry]


SPECIAL = {
    "identical": (_box(), _box(), 1.0),
    "identical_rotated": (_box(ry=0.7), _box(ry=0.7), 1.0),
    "rotated_180": (_box(ry=0.3), _box(ry=0.3 + np.pi), 1.0),
    "square_rotated_90": (_box(l=2.0, w=2.0, ry=0.2), _box(l=2.0, w=2.0, ry=0.2 + np.pi / 2), 1.0),
    "rect_rotated_90": (_box(ry=0.2), _box(ry=0.2 + np.pi / 2), 4.0 / (8.0 + 8.0 - 4.0)),
    "touching_edge": (_box(x=0.0), _box(x=4.0), 0.0),
    "touching_corner": (_box(x=0.0, z=10.0), _box(x=4.0, z=12.0), 0.0),
    "nested": (_box(l=4.0, w=2.0), _box(x=0.5, l=1.0, w=1.0, ry=0.4), 1.0 / 8.0),
    "nested_shared_edge": (_box(l=4.0, w=2.0), _box(x=1.0, l=2.0, w=2.0), 0.5),
    "half_overlap": (_box(x=0.0), _box(x=2.0), 4.0 / 12.0),
    "disjoint": (_box(x=0.0), _box(x=10.0, ry=1.0), 0.0),
    "zero_length": (_box(), _box(l=0.0), 0.0),
    "both_zero": (_box(l=0.0, w=0.0), _box(l=0.0, w=0.0), 0.0),
    "zero_width_inside": (_box(), _box(w=0.0, l=1.0, ry=0.5), 0.0),
}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", sorted(SPECIAL))
def test_special_cases(name, dtype):
    a, b, expected = SPECIAL[name]
    a, b = np.asarray(a, dtype), np.asarray(b, dtype)
    tol = 1e-6 if dtype == np.float32 else 1e-12
    with jax.enable_x64(dtype == np.float64):
        for x, y in ((a, b), (b, a)):  # symmetric
            bev = iou.bev_iou_pairs(x, y)
            iou3d = iou.iou_3d_pairs(x, y)
            assert np.isfinite(bev) and np.isfinite(iou3d)
            np.testing.assert_allclose(bev, expected, atol=tol)
            np.testing.assert_allclose(iou3d, expected, atol=tol)  # same heights: 3D == BEV
    _, ref_bev, _ = _shapely_ref(a[None].astype(np.float64), b[None].astype(np.float64))
    np.testing.assert_allclose(ref_bev[0], expected, atol=1e-9)  # the expectation itself


def test_height_overlap_cases():
    # Same footprint; A spans y in [-1, 1], B in [0, 2] -> overlap 1 of heights 2 and 2.
    a = _box(y=1.0, h=2.0)
    b = _box(y=2.0, h=2.0)
    np.testing.assert_allclose(iou.iou_3d_pairs(a, b), 1.0 / 3.0, rtol=1e-6)
    np.testing.assert_allclose(iou.bev_iou_pairs(a, b), 1.0, rtol=1e-6)
    # Stacked without overlap (touching in y), and zero height.
    np.testing.assert_allclose(iou.iou_3d_pairs(_box(y=1.0, h=1.0), _box(y=0.0, h=1.0)), 0.0)
    np.testing.assert_allclose(iou.iou_3d_pairs(_box(h=0.0), _box(h=0.0)), 0.0)


def test_iou_2d_hand_cases():
    a = np.array(
        [
            [0, 0, 2, 2],
            [0, 0, 2, 2],
            [0, 0, 2, 2],
            [0, 0, 2, 2],
            [0, 0, 4, 4],
            [0, 0, 0, 3],
            [3, 3, 1, 1],
        ],
        np.float32,
    )
    b = np.array(
        [
            [1, 1, 3, 3],
            [0, 0, 2, 2],
            [2, 0, 4, 2],
            [5, 5, 6, 6],
            [1, 1, 2, 2],
            [0, 0, 0, 3],
            [0, 0, 4, 4],
        ],
        np.float32,
    )
    expected = [1 / 7, 1.0, 0.0, 0.0, 1 / 16, 0.0, 0.0]
    np.testing.assert_allclose(iou.iou_2d_pairs(a, b), expected, atol=1e-7)
    # KITTI DontCare criterion: overlap relative to the first box's area.
    np.testing.assert_allclose(iou.iou_2d_pairs(a[:1], b[:1], criterion=0), [0.25], atol=1e-7)
    np.testing.assert_allclose(iou.iou_2d_pairs(a[4:5], b[4:5], criterion=1), [1.0], atol=1e-7)
    # Integer (pixel) input is promoted to float.
    np.testing.assert_allclose(iou.iou_2d_pairs(a.astype(int), b.astype(int)), expected, atol=1e-7)


def test_all_pairs_match_pairs_and_broadcasting():
    rng = np.random.default_rng(2)
    a, b = _random_pairs(rng, 12)
    a, b = a[:5].astype(np.float32), b[:7].astype(np.float32)
    for full, pairs in ((iou.bev_iou, iou.bev_iou_pairs), (iou.iou_3d, iou.iou_3d_pairs)):
        nm = np.asarray(full(a, b))
        assert nm.shape == (5, 7)
        loop = np.array([[pairs(p, q) for q in b] for p in a])
        np.testing.assert_allclose(nm, loop, atol=1e-6)
        np.testing.assert_allclose(pairs(a[:, None], b[None, :]), nm, atol=1e-6)
    a2 = np.sort(rng.uniform(0, 100, (5, 2, 2)), axis=1).transpose(0, 2, 1).reshape(5, 4)
    b2 = np.sort(rng.uniform(0, 100, (7, 2, 2)), axis=1).transpose(0, 2, 1).reshape(7, 4)
    nm = np.asarray(iou.iou_2d(a2, b2))
    np.testing.assert_allclose(nm, iou.iou_2d_pairs(a2[:, None], b2[None]), atol=1e-6)
    assert nm.shape == (5, 7) and (nm > 0).any()


def test_jit_matches_eager():
    rng = np.random.default_rng(3)
    a, b = _random_pairs(rng, 20)
    a, b = a.astype(np.float32), b.astype(np.float32)
    fns = (iou.iou_3d_pairs, iou.iou_2d_pairs)
    args = ((a, b), (a[:, :4] + [0, 0, 5, 5], b[:, :4] + [0, 0, 5, 5]))
    jitted = [np.asarray(f(*x)) for f, x in zip(fns, args, strict=True)]
    with jax.disable_jit():
        eager = [np.asarray(f(*x)) for f, x in zip(fns, args, strict=True)]
    for j, e in zip(jitted, eager, strict=True):
        np.testing.assert_allclose(j, e, atol=1e-6)


def test_gradients_finite():
    names = [
        "identical",
        "square_rotated_90",
        "nested_shared_edge",
        "touching_edge",
        "touching_corner",
        "zero_length",
        "both_zero",
        "zero_width_inside",
    ]
    a = np.array([_box(x=0.3, ry=0.4)] + [SPECIAL[n][0] for n in names], np.float32)
    b = np.array(
        [_box(x=1.0, z=10.5, l=3.5, ry=1.1, y=1.3)] + [SPECIAL[n][1] for n in names], np.float32
    )
    for f in (iou.iou_3d_pairs, iou.bev_iou_pairs, iou.bev_intersection_pairs):
        # Pairs are independent, so one batched gradient gives every pair's own gradient.
        ga, gb = jax.grad(lambda p, q, f=f: f(p, q).sum(), argnums=(0, 1))(a, b)
        assert np.all(np.isfinite(ga)) and np.all(np.isfinite(gb)), (f.__name__, ga, gb)
        assert np.abs(ga[0]).sum() > 0 and np.abs(gb[0]).sum() > 0  # the generic pair
    ga = jax.grad(lambda p: iou.iou_2d_pairs(p, jnp.array([1.0, 1.0, 3.0, 3.0])))(
        jnp.array([0.0, 0.0, 2.0, 2.0])
    )
    assert np.all(np.isfinite(ga)) and np.abs(ga).sum() > 0


def test_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        a = jnp.asarray(_box(x=0.3, ry=0.4), jnp.float64)
        b = jnp.asarray(_box(x=1.0, z=10.5, l=3.5, ry=1.1, y=1.3), jnp.float64)
        check_grads(iou.iou_3d_pairs, (a, b), order=1, modes=("fwd", "rev"))


def test_shape_errors():
    with pytest.raises(ShapeError, match=r"\(\.\.\., 7\)"):
        iou.bev_iou_pairs(np.zeros((3, 6)), np.zeros((3, 7)))
    with pytest.raises(ShapeError, match="M, 7"):
        iou.iou_3d(np.zeros((3, 7)), np.zeros((2, 3, 7)))
    with pytest.raises(ShapeError, match="broadcast"):
        iou.iou_3d_pairs(np.zeros((3, 7)), np.zeros((2, 7)))
    with pytest.raises(ShapeError):
        iou.iou_2d(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(Jaxvision3dError, match="criterion"):
        iou.iou_2d_pairs(np.zeros(4), np.zeros(4), criterion=2)


def test_tangent_formulation_matches_values():
    # Gradients come from a second (stacked) formulation of the same area: it must agree.
    rng = np.random.default_rng(4)
    a, b = _random_pairs(rng, 200)
    with jax.enable_x64(True):
        a, b = jnp.asarray(a), jnp.asarray(b)
        np.testing.assert_allclose(iou._inter_stacked(a, b), iou._inter_unrolled(a, b), atol=1e-10)
