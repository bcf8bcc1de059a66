"""KITTI 3D box conventions: corners, projection to the image, observation angle <-> yaw.

A 3D box is an array ``(..., 7) = [x, y, z, h, w, l, ry]`` in the rectified camera frame (x right,
y down, z forward; metres, radians):

* ``(x, y, z)`` is the centre of the box's **bottom face** (KITTI label convention); with y pointing
  down the box spans ``[y - h, y]`` vertically;
* ``h, w, l`` are height (along camera y), width and length; the length lies along the object's
  heading axis;
* ``ry`` is the yaw about the camera y axis. A point ``(x', y', z')`` of the object frame (x' along
  the length, z' along the width) maps to the camera frame by ``R_y(ry) @ p' + (x, y, z)`` with
  ``R_y = [[cos ry, 0, sin ry], [0, 1, 0], [-sin ry, 0, cos ry]]``; ``ry = 0`` points the heading
  along +x (right), ``ry = -pi/2`` along +z (away from the camera).

Pixel coordinates ``(u, v)`` have pixel centres at integers. All functions are cheap elementwise
maps that broadcast over leading ``...`` axes of the box, except where a docstring says a matrix
``P`` is a single ``(3, 4)`` camera (vmap over cameras).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxvision3d._checks import as_float as _as_float
from jaxvision3d._checks import check_P
from jaxvision3d.errors import CameraParameterError, ShapeError

__all__ = [
    "BOX_EDGES",
    "alpha_to_ry",
    "alpha_to_ry_from_u",
    "bev_corners",
    "box_center",
    "box_corners",
    "project_box",
    "project_points",
    "ry_to_alpha",
    "ry_to_alpha_from_u",
    "wrap_angle",
]

# Corner order of `box_corners` in the object frame (x' along the length, z' along the width):
# bottom face (y' = 0) first, then the top face (y' = -h) in the same order, so corner i + 4 sits
# above corner i.  (+l/2, +w/2), (-l/2, +w/2), (-l/2, -w/2), (+l/2, -w/2) run counter-clockwise in
# the (x, z) plane seen with x to the right and z up (from below the car, camera y pointing down).
_CORNER_SIGNS_L = np.array([1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 1.0])
_CORNER_SIGNS_W = np.array([1.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0])
_CORNER_TOP = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0])

#: The 12 edges of a box as corner index pairs into `box_corners`' output: bottom face, top face,
#: then the 4 vertical edges.
BOX_EDGES = np.array(
    [[0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3], [1, 2, 3, 0, 5, 6, 7, 4, 4, 5, 6, 7]], dtype=np.int32
).T  # (12, 2)

_HIGHEST = jax.lax.Precision.HIGHEST


def _check_box(box, name: str = "box") -> jax.Array:
    box = _as_float(box)
    if box.ndim < 1 or box.shape[-1] != 7:
        raise ShapeError(
            f"{name} must have shape (..., 7) = [x, y, z, h, w, l, ry], got {tuple(box.shape)}"
        )
    return box


def _check_positive(value, name: str) -> None:
    """Raises CameraParameterError for a concrete value not finite and > 0 (skips tracers)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):  # a tracer (TracerArrayConversionError is a TypeError)
        return
    if not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        raise CameraParameterError(f"{name} must be finite and > 0, got {value!r}")


def wrap_angle(angle) -> jax.Array:
    """Wraps angles to ``[-pi, pi)``. Elementwise, broadcasts.

    Args:
      angle: ``(...)`` radians.

    Returns:
      ``(...)`` radians in ``[-pi, pi)``; the gradient is 1 everywhere.
    """
    angle = _as_float(angle)
    two_pi = 2.0 * math.pi
    out = jnp.mod(angle + math.pi, two_pi) - math.pi
    # Rounding can land exactly on +pi (e.g. a tiny negative input); keep the half-open range.
    return jnp.where(out >= math.pi, out - two_pi, out)


def _safe_atan2(y, x) -> jax.Array:
    """atan2 with a finite gradient at the origin (returns 0 there)."""
    small = (y * y + x * x) < 1e-30
    return jnp.where(small, 0.0, jnp.arctan2(jnp.where(small, 0.0, y), jnp.where(small, 1.0, x)))


def ry_to_alpha(ry, x, z) -> jax.Array:
    """Yaw -> KITTI observation angle: ``alpha = ry - atan2(x, z)``, wrapped to ``[-pi, pi)``.

    Elementwise, broadcasts.

    Args:
      ry: ``(...)`` yaw about the camera y axis, radians.
      x: ``(...)`` object x in the camera frame, metres.
      z: ``(...)`` object z (depth), metres.

    Returns:
      ``(...)`` alpha in radians. At ``x = z = 0`` the ray angle is taken as 0 (finite gradient).
    """
    ry, x, z = _as_float(ry), _as_float(x), _as_float(z)
    return wrap_angle(ry - _safe_atan2(x, z))


def alpha_to_ry(alpha, x, z) -> jax.Array:
    """KITTI observation angle -> yaw: ``ry = alpha + atan2(x, z)``, wrapped to ``[-pi, pi)``.

    Elementwise, broadcasts. Inverse of `ry_to_alpha`.

    Args:
      alpha: ``(...)`` observation angle, radians.
      x: ``(...)`` object x in the camera frame, metres.
      z: ``(...)`` object z (depth), metres.

    Returns:
      ``(...)`` ry in radians.
    """
    alpha, x, z = _as_float(alpha), _as_float(x), _as_float(z)
    return wrap_angle(alpha + _safe_atan2(x, z))


def alpha_to_ry_from_u(alpha, u, *, fx, cx) -> jax.Array:
    """visualDet3D variant of `alpha_to_ry` from the projected centre column.

    ``ry = alpha + atan2(u - cx, fx)``, wrapped to ``[-pi, pi)``, with ``u`` the image column of
    the projected 3D box centre (visualDet3D's hill climbing and ``theta2alpha``-style code). It
    equals `alpha_to_ry` exactly when ``P[0, 3] == 0`` and ``z > 0``; with KITTI's P2 (``Tx != 0``)
    it differs by the parallax of the few-cm camera offset. Elementwise, broadcasts.

    Args:
      alpha: ``(...)`` observation angle, radians.
      u: ``(...)`` pixel column of the projected centre.
      fx: horizontal focal length, pixels (``P[0, 0]``), > 0.
      cx: principal point column, pixels (``P[0, 2]``).

    Returns:
      ``(...)`` ry in radians.
    """
    _check_positive(fx, "fx")
    alpha, u = _as_float(alpha), _as_float(u)
    return wrap_angle(alpha + jnp.arctan2(u - cx, fx))


def ry_to_alpha_from_u(ry, u, *, fx, cx) -> jax.Array:
    """visualDet3D variant of `ry_to_alpha`: ``alpha = ry - atan2(u - cx, fx)``, wrapped.

    Elementwise, broadcasts. See `alpha_to_ry_from_u`.

    Args:
      ry: ``(...)`` yaw, radians.
      u: ``(...)`` pixel column of the projected centre.
      fx: horizontal focal length, pixels, > 0.
      cx: principal point column, pixels.

    Returns:
      ``(...)`` alpha in radians.
    """
    _check_positive(fx, "fx")
    ry, u = _as_float(ry), _as_float(u)
    return wrap_angle(ry - jnp.arctan2(u - cx, fx))


def box_center(box) -> jax.Array:
    """Geometric centre of a box: the bottom centre moved up by ``h / 2`` (``y - h / 2``).

    Elementwise, broadcasts.

    Args:
      box: ``(..., 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]`` (camera frame, metres, radians).

    Returns:
      ``(..., 3)`` centre ``(x, y - h/2, z)`` in the camera frame, metres.
    """
    box = _check_box(box)
    return jnp.stack([box[..., 0], box[..., 1] - 0.5 * box[..., 3], box[..., 2]], axis=-1)


def box_corners(box) -> jax.Array:
    """The 8 corners of KITTI boxes in the camera frame.

    Corner order (object frame, ``x'`` along the length, ``z'`` along the width, ``y'`` down):
    ``0: (+l/2, 0, +w/2)``, ``1: (-l/2, 0, +w/2)``, ``2: (-l/2, 0, -w/2)``, ``3: (+l/2, 0, -w/2)``
    (bottom face, at the box's y), then ``4..7`` the same on the top face (``y' = -h``), so corner
    ``i + 4`` is above corner ``i``. Corners 0, 3, 7, 4 form the front face (heading +x'). The 12
    edges are `BOX_EDGES`. Elementwise, broadcasts.

    Args:
      box: ``(..., 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]``.

    Returns:
      ``(..., 8, 3)`` corners in the camera frame, metres.
    """
    box = _check_box(box)
    dtype = box.dtype
    x, y, z, h, w, l, ry = (box[..., i : i + 1] for i in range(7))
    ox = 0.5 * l * jnp.asarray(_CORNER_SIGNS_L, dtype)  # (..., 8)
    oz = 0.5 * w * jnp.asarray(_CORNER_SIGNS_W, dtype)
    oy = -h * jnp.asarray(_CORNER_TOP, dtype)
    c, s = jnp.cos(ry), jnp.sin(ry)
    cx = x + c * ox + s * oz
    cz = z - s * ox + c * oz
    cy = y + oy
    return jnp.stack([cx, cy, cz], axis=-1)


def bev_corners(box) -> jax.Array:
    """Bird's-eye-view corners ``(x, z)`` of KITTI boxes (the KITTI evaluator's rectangle).

    The rectangle with corners ``(+-l/2, +-w/2)`` rotated by ``R = [[cos ry, sin ry],
    [-sin ry, cos ry]]`` and shifted by ``(x, z)``; corner order as `box_corners` 0..3 (counter-
    clockwise in the (x, z) plane drawn with x right and z up). Elementwise, broadcasts.

    Args:
      box: ``(..., 7)`` KITTI boxes.

    Returns:
      ``(..., 4, 2)`` corners ``(x, z)``, metres.
    """
    corners = box_corners(box)
    return corners[..., :4, :][..., jnp.array([0, 2])]


def project_points(P, points) -> tuple[jax.Array, jax.Array]:
    """Projects camera-frame points with a 3x4 KITTI projection matrix.

    ``[u*w, v*w, w] = P @ [X, Y, Z, 1]``. One camera, points broadcast over ``...``.

    Args:
      P: ``(3, 4)`` projection matrix (e.g. KITTI ``P2``: rectified camera 0 frame -> image 2).
      points: ``(..., 3)`` points in the rectified camera frame, metres.

    Returns:
      ``(uv, z)``: ``uv`` ``(..., 2)`` pixels (centres at integers) and ``z`` ``(...)`` the
      homogeneous depth ``w = P[2] @ [X, 1]`` (equals Z up to KITTI's few-mm ``P[2, 3]``). A point
      is in front of the camera when ``z > 0``; where ``|z| < 1e-6`` the division uses ``1e-6``
      instead, so ``uv`` is always finite (and meaningless there: mask with ``z``).
    """
    P = check_P(P)
    points = _as_float(points)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise ShapeError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    hom = jnp.einsum("...j,ij->...i", points, P[:, :3], precision=_HIGHEST) + P[:, 3]
    return _dehomogenise(hom)


def _dehomogenise(hom) -> tuple[jax.Array, jax.Array]:
    w = hom[..., 2]
    eps = 1e-6
    ok = jnp.abs(w) >= eps
    w_safe = jnp.where(ok, w, eps)
    return hom[..., :2] / w_safe[..., None], w


def project_box(
    P,
    box,
    *,
    image_size: Sequence[float] | None = None,
    near: float = 0.1,
) -> tuple[jax.Array, jax.Array]:
    """2D rectangle of a projected 3D box, with the box clipped at a near plane.

    Each of the 12 box edges is clipped against the plane ``w >= near`` (``w`` the homogeneous
    depth of `project_points`, the camera z up to ``P[2, 3]``) before projecting, so boxes that
    are partly behind the camera give the rectangle of their visible part instead of wrapped-around
    garbage; the shapes are fixed (24 clipped edge endpoints). When all corners are in front this is
    exactly the min/max of the 8 projected corners (the KITTI / visualDet3D rectangle). One camera,
    boxes broadcast over ``...``.

    Args:
      P: ``(3, 4)`` projection matrix.
      box: ``(..., 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]`` in the rectified camera frame.
      image_size: optional ``(H, W)`` in pixels; the rectangle is then clipped to
        ``[0, W - 1] x [0, H - 1]`` (the range of KITTI's labelled 2D boxes). A box in front of the
        camera but outside the image then collapses to a zero-area rectangle on the border (still
        ``valid``).
      near: near-plane depth in metres, > 0.

    Returns:
      ``(box2d, valid)``: ``box2d`` ``(..., 4)`` = ``[x1, y1, x2, y2]`` pixels, all zeros where
      invalid; ``valid`` ``(...)`` bool, False when the whole box lies behind the near plane.
    """
    P = check_P(P)
    box = _check_box(box)
    _check_positive(near, "near")
    corners = box_corners(box)  # (..., 8, 3)
    hom = jnp.einsum("...j,ij->...i", corners, P[:, :3], precision=_HIGHEST) + P[:, 3]
    edges = jnp.asarray(BOX_EDGES)
    ha = hom[..., edges[:, 0], :]  # (..., 12, 3)
    hb = hom[..., edges[:, 1], :]
    wa, wb = ha[..., 2], hb[..., 2]
    in_a, in_b = wa >= near, wb >= near
    crossing = in_a != in_b
    denom = jnp.where(crossing, wb - wa, 1.0)
    t = jnp.where(crossing, (near - wa) / denom, 0.0)
    # Projection is linear in homogeneous coordinates: clipping there clips the 3D segment.
    hit = ha + t[..., None] * (hb - ha)
    pa = jnp.where(in_a[..., None], ha, hit)
    pb = jnp.where(in_b[..., None], hb, hit)
    pts = jnp.concatenate([pa, pb], axis=-2)  # (..., 24, 3)
    keep = jnp.concatenate([in_a | in_b, in_a | in_b], axis=-1)  # (..., 24)
    w = jnp.where(keep, jnp.maximum(pts[..., 2], 0.5 * near), 1.0)
    uv = pts[..., :2] / w[..., None]
    big = jnp.asarray(1e30, uv.dtype)
    u_in = jnp.where(keep, uv[..., 0], big)
    v_in = jnp.where(keep, uv[..., 1], big)
    u_in_neg = jnp.where(keep, uv[..., 0], -big)
    v_in_neg = jnp.where(keep, uv[..., 1], -big)
    x1, y1 = jnp.min(u_in, axis=-1), jnp.min(v_in, axis=-1)
    x2, y2 = jnp.max(u_in_neg, axis=-1), jnp.max(v_in_neg, axis=-1)
    if image_size is not None:
        if len(image_size) != 2:
            raise ShapeError(f"image_size must be (H, W), got {image_size!r}")
        height, width = image_size
        _check_positive(height, "image_size[0] (H)")
        _check_positive(width, "image_size[1] (W)")
        x1, x2 = jnp.clip(x1, 0.0, width - 1.0), jnp.clip(x2, 0.0, width - 1.0)
        y1, y2 = jnp.clip(y1, 0.0, height - 1.0), jnp.clip(y2, 0.0, height - 1.0)
    valid = jnp.any(keep, axis=-1)
    box2d = jnp.stack([x1, y1, x2, y2], axis=-1)
    box2d = jnp.where(valid[..., None], box2d, 0.0)
    return box2d, valid
