"""2D, rotated bird's-eye-view and 3D IoU of KITTI boxes; vectorised, fixed-shape, jit-able.

Boxes:

* 2D boxes ``(..., 4) = [x1, y1, x2, y2]`` in pixels, area ``(x2 - x1) * (y2 - y1)`` (KITTI
  convention: no ``+1``); a box with ``x2 < x1`` or ``y2 < y1`` has zero area.
* 3D boxes ``(..., 7) = [x, y, z, h, w, l, ry]`` as in `jaxvision3d.geometry.boxes3d` (camera
  frame, y down, ``(x, y, z)`` the bottom centre). The BEV footprint is the rectangle in the
  ``(x, z)`` plane with corners ``(+-l/2, +-w/2)`` rotated by ``R = [[cos ry, sin ry],
  [-sin ry, cos ry]]`` and shifted by ``(x, z)`` (the KITTI evaluator's rectangle). The vertical
  overlap is ``max(0, min(y_a, y_b) - max(y_a - h_a, y_b - h_b))``. Negative sizes count as 0.

Intersection of two rotated rectangles (fixed size, no sorting, no data-dependent shapes): in the
frame of box ``b`` (centred on it and axis aligned, which also limits float32 cancellation for boxes
far from the camera) ``b`` is ``[-L, L] x [-W, W]`` and the nearest-point map onto it is a
coordinate-wise clamp. Clamping the boundary of ``a`` onto ``b`` leaves the winding number of every
point inside ``b`` unchanged and makes it zero outside, so the shoelace area of the clamped boundary
is ``area(a & b)``: this is Sutherland-Hodgman clipping of ``a`` by ``b``'s four half-planes in
closed form, with the clipped-away parts collapsed onto ``b``'s edges, where they add no area. The
clamped image of one edge of ``a`` is a polyline that bends only where the edge crosses
``x = +-L`` or ``z = +-W``, i.e. at most 4 parameter values, found in sorted order with a
3-comparator merge. So each pair costs 4 edges x 5 vertices and one 20-vertex shoelace, unrolled so
that XLA fuses it into one vectorised loop over pairs. Rounding is continuous (touching, nested,
identical and parallel boxes need no special case) and the result is clamped to
``[0, min(area_a, area_b)]``.

Every function here is ``jax.jit``-compiled, accepts NumPy or JAX arrays (float64 kept when x64 is
enabled, integers promoted to float32) and nests inside other jitted code. ``*_pairs`` functions
are elementwise over broadcast leading ``...`` axes; the others take ``(N, k)`` and ``(M, k)`` and
return ``(N, M)``. Degenerate boxes (zero area or volume) give IoU 0, never NaN, and gradients stay
finite (guarded divisions). Values come from the unrolled form; tangents (forward and reverse mode,
through a ``jax.custom_jvp``) from an equivalent form on trailing axes whose derivative XLA compiles
about 10x faster. Measured against shapely: about 1e-15 (float64) and 3e-7 (float32, boxes 60 m
away) absolute IoU error.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxvision3d.errors import Jaxvision3dError, ShapeError

__all__ = [
    "bev_intersection_pairs",
    "bev_iou",
    "bev_iou_pairs",
    "iou_2d",
    "iou_2d_pairs",
    "iou_3d",
    "iou_3d_pairs",
]

# Corner signs of the BEV rectangle, counter-clockwise in (x, z) drawn with x right and z up
# (same order as boxes3d.box_corners 0..3); the shoelace area of the clamped boundary is then >= 0.
_SIGN_L = (1.0, -1.0, -1.0, 1.0)
_SIGN_W = (1.0, 1.0, -1.0, -1.0)
_PARALLEL_EPS = 1e-12  # |edge component| below this: no crossing with that slab (metres)
_TINY = 1e-12  # unions (m^2, m^3, px^2) at or below this give IoU 0


def _as_float_pair(a, b) -> tuple[jax.Array, jax.Array]:
    a, b = jnp.asarray(a), jnp.asarray(b)
    dtype = jnp.result_type(a.dtype, b.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.float32
    return a.astype(dtype), b.astype(dtype)


def _check(a, b, k: int, *, matrix: bool, what: str) -> tuple[jax.Array, jax.Array]:
    a, b = _as_float_pair(a, b)
    for name, x in (("a", a), ("b", b)):
        if matrix and x.ndim != 2:
            raise ShapeError(
                f"{name} must be a ({'N' if name == 'a' else 'M'}, {k}) array of "
                f"{what}, got shape {tuple(x.shape)}"
            )
        if x.ndim < 1 or x.shape[-1] != k:
            raise ShapeError(f"{name} must have shape (..., {k}) ({what}), got {tuple(x.shape)}")
    if not matrix:
        try:
            np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
        except ValueError:
            raise ShapeError(
                f"a and b leading shapes do not broadcast: {tuple(a.shape)} vs {tuple(b.shape)}"
            ) from None
    return a, b


def _safe_ratio(num, den) -> jax.Array:
    ok = den > _TINY
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


# ----------------------------------------------------------------------------------------------- 2D


def _intersection_2d(a, b) -> tuple[jax.Array, jax.Array, jax.Array]:
    iw = jnp.maximum(jnp.minimum(a[..., 2], b[..., 2]) - jnp.maximum(a[..., 0], b[..., 0]), 0.0)
    ih = jnp.maximum(jnp.minimum(a[..., 3], b[..., 3]) - jnp.maximum(a[..., 1], b[..., 1]), 0.0)
    area_a = jnp.maximum(a[..., 2] - a[..., 0], 0.0) * jnp.maximum(a[..., 3] - a[..., 1], 0.0)
    area_b = jnp.maximum(b[..., 2] - b[..., 0], 0.0) * jnp.maximum(b[..., 3] - b[..., 1], 0.0)
    return iw * ih, area_a, area_b


def _overlap_2d(a, b, criterion: int) -> jax.Array:
    inter, area_a, area_b = _intersection_2d(a, b)
    if criterion == -1:
        den = area_a + area_b - inter
    elif criterion == 0:
        den = area_a
    elif criterion == 1:
        den = area_b
    else:
        raise Jaxvision3dError(
            f"criterion must be -1 (union), 0 (area of a) or 1 (area of b), got {criterion!r}"
        )
    return jnp.clip(_safe_ratio(inter, den), 0.0, 1.0)


@functools.partial(jax.jit, static_argnames=("criterion",))
def iou_2d_pairs(a, b, *, criterion: int = -1) -> jax.Array:
    """IoU of corresponding axis-aligned 2D boxes (KITTI: no ``+1``). Elementwise, broadcasts.

    Args:
      a: ``(..., 4)`` boxes ``[x1, y1, x2, y2]``, pixels.
      b: ``(..., 4)`` boxes, leading axes broadcastable with ``a``'s.
      criterion: denominator as in the KITTI devkit's ``boxoverlap``: ``-1`` the union (IoU),
        ``0`` the area of ``a`` (e.g. a detection against a DontCare region), ``1`` that of ``b``.

    Returns:
      ``(...)`` overlap in ``[0, 1]``; 0 where the denominator is zero.
    """
    a, b = _check(a, b, 4, matrix=False, what="[x1, y1, x2, y2] boxes")
    return _overlap_2d(a, b, criterion)


@functools.partial(jax.jit, static_argnames=("criterion",))
def iou_2d(a, b, *, criterion: int = -1) -> jax.Array:
    """All-pairs IoU of 2D boxes (KITTI: no ``+1``).

    Args:
      a: ``(N, 4)`` boxes ``[x1, y1, x2, y2]``, pixels.
      b: ``(M, 4)`` boxes.
      criterion: see `iou_2d_pairs`.

    Returns:
      ``(N, M)`` overlaps in ``[0, 1]``.
    """
    a, b = _check(a, b, 4, matrix=True, what="[x1, y1, x2, y2] boxes")
    return _overlap_2d(a[:, None, :], b[None, :, :], criterion)


# ------------------------------------------------------------------------------------ BEV and 3D


def _slab_breaks(p0, d, half) -> tuple[jax.Array, jax.Array]:
    """Sorted parameters in [0, 1] where p0 + t d crosses -half and +half (0 when parallel)."""
    parallel = jnp.abs(d) < _PARALLEL_EPS
    d_safe = jnp.where(parallel, 1.0, d)
    t1 = jnp.where(parallel, 0.0, jnp.clip((-half - p0) / d_safe, 0.0, 1.0))
    t2 = jnp.where(parallel, 0.0, jnp.clip((half - p0) / d_safe, 0.0, 1.0))
    return jnp.minimum(t1, t2), jnp.maximum(t1, t2)


def _a_corners_in_b(a, b):
    """Corners of a's footprint in b's frame (lists of 4 arrays) and b's half extents."""
    half_la = 0.5 * jnp.maximum(a[..., 5], 0.0)
    half_wa = 0.5 * jnp.maximum(a[..., 4], 0.0)
    half_lb = 0.5 * jnp.maximum(b[..., 5], 0.0)
    half_wb = 0.5 * jnp.maximum(b[..., 4], 0.0)
    # Centre of a in b's frame: R(ry_b)^T (c_a - c_b); a's corners there: + R(ry_a - ry_b) offset.
    dx = a[..., 0] - b[..., 0]
    dz = a[..., 2] - b[..., 2]
    cb, sb = jnp.cos(b[..., 6]), jnp.sin(b[..., 6])
    px = cb * dx - sb * dz
    pz = sb * dx + cb * dz
    theta = a[..., 6] - b[..., 6]
    ct, st = jnp.cos(theta), jnp.sin(theta)
    # a's half-length and half-width axes in b's frame (columns of R(theta), scaled).
    lx, lz = ct * half_la, -st * half_la
    wx, wz = st * half_wa, ct * half_wa
    corners_x = [px + sl * lx + sw * wx for sl, sw in zip(_SIGN_L, _SIGN_W, strict=True)]
    corners_z = [pz + sl * lz + sw * wz for sl, sw in zip(_SIGN_L, _SIGN_W, strict=True)]
    return corners_x, corners_z, half_lb, half_wb


def _edge_breaks(x0, z0, ex, ez, half_lb, half_wb):
    """The 4 sorted parameters where edge p0 + t e (t in [0, 1]) crosses b's slab boundaries."""
    lo_x, hi_x = _slab_breaks(x0, ex, half_lb)
    lo_z, hi_z = _slab_breaks(z0, ez, half_wb)
    # Merge two sorted pairs into 4 sorted breakpoints.
    mid1, mid2 = jnp.maximum(lo_x, lo_z), jnp.minimum(hi_x, hi_z)
    return (
        jnp.minimum(lo_x, lo_z),
        jnp.minimum(mid1, mid2),
        jnp.maximum(mid1, mid2),
        jnp.maximum(hi_x, hi_z),
    )


def _inter_unrolled(a, b) -> jax.Array:
    """Intersection area, corners and vertices unrolled in Python (fixed counts, not boxes).

    Every intermediate is an array of the pair shape, so XLA fuses the whole function into one
    vectorised loop over pairs: about 20x faster on a CPU than `_inter_stacked`. Its reverse-mode
    derivative, however, takes XLA's CPU backend 10-30 s to compile, hence `_bev_intersection`.
    """
    corners_x, corners_z, half_lb, half_wb = _a_corners_in_b(a, b)
    # Clamped boundary of a: per edge its start corner and its 4 sorted slab crossings; the
    # vertex after edge k's last crossing is edge k+1's corner, closing a 20-vertex polygon.
    verts = []
    for k in range(4):
        x0, z0 = corners_x[k], corners_z[k]
        ex, ez = corners_x[(k + 1) % 4] - x0, corners_z[(k + 1) % 4] - z0
        verts.append((x0, z0))
        for t in _edge_breaks(x0, z0, ex, ez, half_lb, half_wb):
            verts.append((x0 + t * ex, z0 + t * ez))
    verts = [(jnp.clip(x, -half_lb, half_lb), jnp.clip(z, -half_wb, half_wb)) for x, z in verts]
    twice_area = 0.0
    for i in range(len(verts)):
        (x1, z1), (x2, z2) = verts[i], verts[(i + 1) % len(verts)]
        twice_area = twice_area + (x1 * z2 - x2 * z1)
    return 0.5 * twice_area


def _inter_stacked(a, b) -> jax.Array:
    """Same area as `_inter_unrolled`, with corners and vertices on trailing axes (4, 5).

    Slower to run but its derivative compiles in about a second; used for tangents only.
    """
    corners_x, corners_z, half_lb, half_wb = _a_corners_in_b(a, b)
    cx, cz = jnp.stack(corners_x, axis=-1), jnp.stack(corners_z, axis=-1)  # (..., 4)
    ex, ez = jnp.roll(cx, -1, axis=-1) - cx, jnp.roll(cz, -1, axis=-1) - cz
    hl, hw = half_lb[..., None], half_wb[..., None]
    breaks = _edge_breaks(cx, cz, ex, ez, hl, hw)
    ts = jnp.stack((jnp.zeros_like(breaks[0]),) + breaks, axis=-1)  # (..., 4, 5)
    hl, hw = hl[..., None], hw[..., None]
    qx = jnp.clip(cx[..., None] + ts * ex[..., None], -hl, hl)
    qz = jnp.clip(cz[..., None] + ts * ez[..., None], -hw, hw)
    qx = qx.reshape(qx.shape[:-2] + (20,))
    qz = qz.reshape(qz.shape[:-2] + (20,))
    cross = qx * jnp.roll(qz, -1, axis=-1) - jnp.roll(qx, -1, axis=-1) * qz
    return 0.5 * jnp.sum(cross, axis=-1)


@jax.custom_jvp
def _bev_intersection(a, b) -> jax.Array:
    """Unclipped intersection area: fast `_inter_unrolled` values, `_inter_stacked` tangents."""
    return _inter_unrolled(a, b)


@_bev_intersection.defjvp
def _bev_intersection_jvp(primals, tangents):
    _, tangent_out = jax.jvp(_inter_stacked, primals, tangents)
    return _bev_intersection(*primals), tangent_out


def _bev_parts(a, b) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(intersection area, area a, area b) of BEV rectangles; elementwise over ``...``."""
    area_a = jnp.maximum(a[..., 5], 0.0) * jnp.maximum(a[..., 4], 0.0)
    area_b = jnp.maximum(b[..., 5], 0.0) * jnp.maximum(b[..., 4], 0.0)
    inter = jnp.clip(_bev_intersection(a, b), 0.0, jnp.minimum(area_a, area_b))
    return inter, area_a, area_b


def _height_overlap(a, b) -> jax.Array:
    top_a = a[..., 1] - jnp.maximum(a[..., 3], 0.0)
    top_b = b[..., 1] - jnp.maximum(b[..., 3], 0.0)
    top = jnp.maximum(top_a, top_b)
    return jnp.maximum(jnp.minimum(a[..., 1], b[..., 1]) - top, 0.0)


def _bev_iou(a, b) -> jax.Array:
    inter, area_a, area_b = _bev_parts(a, b)
    return jnp.clip(_safe_ratio(inter, area_a + area_b - inter), 0.0, 1.0)


def _iou_3d(a, b) -> jax.Array:
    inter, area_a, area_b = _bev_parts(a, b)
    inter = inter * _height_overlap(a, b)
    vol_a = area_a * jnp.maximum(a[..., 3], 0.0)
    vol_b = area_b * jnp.maximum(b[..., 3], 0.0)
    inter = jnp.minimum(inter, jnp.minimum(vol_a, vol_b))
    return jnp.clip(_safe_ratio(inter, vol_a + vol_b - inter), 0.0, 1.0)


_BOX3D = "[x, y, z, h, w, l, ry] boxes"


@jax.jit
def bev_intersection_pairs(a, b) -> jax.Array:
    """Area of the intersection of corresponding BEV rectangles. Elementwise, broadcasts.

    Args:
      a: ``(..., 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]`` (camera frame, metres, radians).
      b: ``(..., 7)`` boxes, leading axes broadcastable with ``a``'s.

    Returns:
      ``(...)`` intersection area of the ``(x, z)`` footprints, m^2, in ``[0, min(l_a w_a,
      l_b w_b)]``.
    """
    a, b = _check(a, b, 7, matrix=False, what=_BOX3D)
    return _bev_parts(a, b)[0]


@jax.jit
def bev_iou_pairs(a, b) -> jax.Array:
    """Rotated bird's-eye-view IoU of corresponding boxes. Elementwise, broadcasts.

    Args:
      a: ``(..., 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]``.
      b: ``(..., 7)`` boxes, leading axes broadcastable with ``a``'s.

    Returns:
      ``(...)`` IoU of the ``(x, z)`` footprints in ``[0, 1]``; 0 where both are degenerate.
    """
    a, b = _check(a, b, 7, matrix=False, what=_BOX3D)
    return _bev_iou(a, b)


@jax.jit
def bev_iou(a, b) -> jax.Array:
    """All-pairs rotated bird's-eye-view IoU.

    Args:
      a: ``(N, 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]``.
      b: ``(M, 7)`` boxes.

    Returns:
      ``(N, M)`` BEV IoU in ``[0, 1]``.
    """
    a, b = _check(a, b, 7, matrix=True, what=_BOX3D)
    return _bev_iou(a[:, None, :], b[None, :, :])


@jax.jit
def iou_3d_pairs(a, b) -> jax.Array:
    """3D IoU of corresponding KITTI boxes (rotated footprint x vertical overlap). Broadcasts.

    Args:
      a: ``(..., 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]``, ``(x, y, z)`` the bottom centre
        (y down: the box spans ``[y - h, y]``).
      b: ``(..., 7)`` boxes, leading axes broadcastable with ``a``'s.

    Returns:
      ``(...)`` 3D IoU in ``[0, 1]``; 0 where both volumes are zero.
    """
    a, b = _check(a, b, 7, matrix=False, what=_BOX3D)
    return _iou_3d(a, b)


@jax.jit
def iou_3d(a, b) -> jax.Array:
    """All-pairs 3D IoU of KITTI boxes.

    Args:
      a: ``(N, 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]``.
      b: ``(M, 7)`` boxes.

    Returns:
      ``(N, M)`` 3D IoU in ``[0, 1]``.
    """
    a, b = _check(a, b, 7, matrix=True, what=_BOX3D)
    return _iou_3d(a[:, None, :], b[None, :, :])
