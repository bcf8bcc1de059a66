"""Ground-plane priors of the GAC detector: virtual disparity, GAC offsets, anchor filtering.

Thesis chapter 2; the reference is visualDet3D's ``LookGround`` and its ground anchor filter.
The road is modelled as the plane ``y = elevation`` of the camera frame (x right, y down, z forward;
KITTI's camera is about 1.65 m above the road). With a pinhole camera ``v = fy y / z + cy`` (plus
``Ty / z`` for a projection matrix whose ``P[1, 3] = Ty``), a ground pixel on image row ``v > cy``
therefore has depth ``z = (fy elevation + Ty) / (v - cy)``; rows at or above the horizon ``v = cy``
see no ground.

All functions are cheap elementwise maps that broadcast over ``...`` (rows ``v`` or anchor centres);
camera parameters are scalars or arrays broadcastable with them. Pixel coordinates have pixel
centres at integers; metres and pixels throughout. Feature-map callers (the reference runs
LookGround on the stride-16 map with ``P2`` rows 0-1 divided by 16) pass ``v``, ``fy`` and ``cy`` in
feature-map pixels: the offsets below are then in feature-map pixels too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxvision3d._checks import as_float as _as_float
from jaxvision3d.errors import CameraParameterError, Jaxvision3dError

__all__ = [
    "backproject_anchor",
    "gac_vertical_offset",
    "ground_anchor_filter",
    "ground_depth",
    "virtual_disparity",
]

_HORIZON_EPS = 1e-6  # rows within this many pixels of the horizon count as "no ground"


def _concrete(value):
    """The value as a float64 NumPy array, or None when it is traced."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):  # a tracer (TracerArrayConversionError is a TypeError)
        return None


def _check_positive(value, name: str) -> None:
    arr = _concrete(value)
    if arr is not None and (not np.all(np.isfinite(arr)) or not np.all(arr > 0)):
        raise CameraParameterError(f"{name} must be finite and > 0, got {value!r}")


def _check_finite(value, name: str) -> None:
    arr = _concrete(value)
    if arr is not None and not np.all(np.isfinite(arr)):
        raise CameraParameterError(f"{name} must be finite, got {value!r}")


def virtual_disparity(
    v,
    *,
    fy,
    cy,
    Ty=0.0,
    baseline: float = 0.54,
    elevation: float = 1.65,
    fx=None,
) -> jax.Array:
    """Virtual stereo disparity of the ground seen on image row ``v`` (GAC's depth prior).

    ``d(v) = relu(f B (v - cy) / (|fy elevation + Ty| + 1e-10))``: the disparity ``f B / z`` that
    a stereo rig of baseline ``B`` would measure for the ground point ``z = (fy elevation + Ty) /
    (v - cy)`` seen on row ``v``; 0 at and above the horizon. The reference (visualDet3D
    ``LookGround``) uses ``f = fy``, which is exact for square pixels (KITTI: ``fx = fy``); pass
    ``fx`` to use the horizontal focal length a real rectified rig would measure disparity with.
    Elementwise, broadcasts.

    Args:
      v: ``(...)`` image rows, pixels.
      fy: vertical focal length, pixels (``P[1, 1]``), > 0.
      cy: principal point row, pixels (``P[1, 2]``).
      Ty: ``P[1, 3]``, pixels x metres (0 for KITTI's P2 up to a few mm).
      baseline: virtual stereo baseline ``B``, metres (KITTI: 0.54).
      elevation: camera height above the ground plane, metres (KITTI: 1.65), > 0.
      fx: focal length used in the numerator; ``None`` means ``fy`` (the reference).

    Returns:
      ``(...)`` disparity in pixels, >= 0.
    """
    _check_positive(fy, "fy")
    _check_finite(cy, "cy")
    _check_finite(Ty, "Ty")
    _check_positive(baseline, "baseline")
    _check_positive(elevation, "elevation")
    f = fy if fx is None else fx
    if fx is not None:
        _check_positive(fx, "fx")
    v = _as_float(v)
    return jax.nn.relu(f * baseline * (v - cy) / (jnp.abs(fy * elevation + Ty) + 1e-10))


def ground_depth(
    v,
    *,
    fy,
    cy,
    Ty=0.0,
    elevation: float = 1.65,
    invalid_depth: float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """Depth of the ground plane ``y = elevation`` seen on image row ``v``.

    ``z = (fy elevation + Ty) / (v - cy)`` below the horizon (``v - cy > 1e-6``). Rows at or above
    the horizon see no ground (the depth would be infinite or negative): they are masked out and
    filled with ``invalid_depth``. Inverse of projecting the ground point ``(x, elevation, z)``.
    Elementwise, broadcasts; gradients stay finite (double-``where``).

    Args:
      v: ``(...)`` image rows, pixels.
      fy: vertical focal length, pixels, > 0.
      cy: principal point row, pixels.
      Ty: ``P[1, 3]``, pixels x metres.
      elevation: camera height above the ground, metres, > 0.
      invalid_depth: value returned where ``valid`` is False, metres.

    Returns:
      ``(depth, valid)``: ``(...)`` z in metres and ``(...)`` bool, True below the horizon.
    """
    _check_positive(fy, "fy")
    _check_finite(cy, "cy")
    _check_finite(Ty, "Ty")
    _check_positive(elevation, "elevation")
    v = _as_float(v)
    dv = v - cy
    numerator = fy * elevation + Ty
    valid = (dv > _HORIZON_EPS) & (numerator > 0)
    depth = jnp.where(valid, numerator / jnp.where(valid, dv, 1.0), invalid_depth)
    return depth, valid


def gac_vertical_offset(
    v,
    *,
    cy,
    object_height: float = 1.535,
    elevation: float = 1.65,
) -> jax.Array:
    """Pixel offset from an object-centre row to its ground-contact row (GAC ``LookGround``).

    An object of height ``h`` standing on the ground has its centre at ``y = elevation - h / 2``;
    seen on row ``v`` it is at depth ``z = fy (elevation - h/2) / (v - cy)`` and touches the ground
    ``fy (h / 2) / z`` rows lower, i.e. ``relu(h (v - cy) / (2 (elevation - h / 2)))`` pixels
    (independent of ``fy``; 0 at and above the horizon). Elementwise, broadcasts.

    The reference samples with ``grid_sample`` in normalised coordinates and divides this offset by
    ``H / 2`` (``H`` the feature-map height) before adding the learned offset. That is this value
    in normalised units only up to the ``align_corners=True`` factor (``2 / (H - 1)`` per pixel);
    pixel-coordinate samplers use the value returned here directly.

    Args:
      v: ``(...)`` rows of the object centre, pixels.
      cy: principal point row, pixels.
      object_height: prior object height ``h``, metres (reference: 1.535, the KITTI Car mean).
      elevation: camera height above the ground, metres; must exceed ``object_height / 2``.

    Returns:
      ``(...)`` downward offset in pixels, >= 0.
    """
    _check_finite(cy, "cy")
    _check_positive(object_height, "object_height")
    _check_positive(elevation, "elevation")
    denominator = 2.0 * (elevation - 0.5 * object_height)
    den = _concrete(denominator)
    if den is not None and not np.all(den > 0):
        raise Jaxvision3dError(
            f"elevation ({elevation!r}) must exceed object_height / 2 ({object_height!r} / 2)"
        )
    v = _as_float(v)
    return jax.nn.relu(object_height * (v - cy) / denominator)


def backproject_anchor(
    u,
    v,
    z,
    *,
    fx,
    fy,
    cx,
    cy,
    use_fy_for_x: bool = False,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Camera-frame position of an anchor centre ``(u, v)`` at a prior depth ``z``.

    ``X = (u - cx) z / fx``, ``Y = (v - cy) z / fy``, ``Z = z`` (pinhole, ignoring the few-cm
    translation column of KITTI's P2, as the reference does). The reference (visualDet3D
    ``anchors.py``) divides X by ``fy`` as well; ``use_fy_for_x=True`` reproduces that (identical
    for square pixels, as on KITTI). Elementwise, broadcasts.

    Args:
      u: ``(...)`` anchor centre columns, pixels.
      v: ``(...)`` anchor centre rows, pixels.
      z: ``(...)`` prior depths, metres.
      fx: horizontal focal length, pixels, > 0.
      fy: vertical focal length, pixels, > 0.
      cx: principal point column, pixels.
      cy: principal point row, pixels.
      use_fy_for_x: divide X by ``fy`` (reference quirk) instead of ``fx``.

    Returns:
      ``(X, Y, Z)``, each ``(...)`` metres in the camera frame.
    """
    _check_positive(fx, "fx")
    _check_positive(fy, "fy")
    _check_finite(cx, "cx")
    _check_finite(cy, "cy")
    u, v, z = _as_float(u), _as_float(v), _as_float(z)
    fx_used = fy if use_fy_for_x else fx
    x = (u - cx) * z / fx_used
    y = (v - cy) * z / fy
    return x, y, jnp.broadcast_to(z, jnp.broadcast_shapes(x.shape, y.shape, z.shape))


def ground_anchor_filter(
    u,
    v,
    z,
    *,
    fx,
    fy,
    cx,
    cy,
    y_range: tuple[float, float] = (-0.5, 1.8),
    x_max: float = 40.0,
    use_fy_for_x: bool = False,
) -> jax.Array:
    """Keeps anchors whose centre, back-projected at its prior depth, lies near the road.

    ``keep = (y_min < Y < y_max) & (|X| < x_max)`` with ``(X, Y)`` from `backproject_anchor`
    (camera frame, y down: ``Y`` is the height of the centre below the camera, so the default
    ``(-0.5, 1.8)`` m spans from just above the camera to just below the road at 1.65 m). Anchors
    in the sky (rows far above the horizon at a positive depth) and far to the side are dropped.
    For per-class priors give ``z`` a class axis and reduce the mask with ``.any`` over it (the
    reference keeps an anchor if any class passes). Disabled prior bins (reference mean depth -100)
    are not special-cased here: callers mask ``z <= 0`` themselves. Elementwise, broadcasts.

    Args:
      u: ``(...)`` anchor centre columns, pixels.
      v: ``(...)`` anchor centre rows, pixels.
      z: ``(...)`` prior mean depths, metres.
      fx: horizontal focal length, pixels, > 0.
      fy: vertical focal length, pixels, > 0.
      cx: principal point column, pixels.
      cy: principal point row, pixels.
      y_range: open interval ``(y_min, y_max)`` of allowed centre heights Y, metres.
      x_max: allowed ``|X|``, metres.
      use_fy_for_x: divide X by ``fy`` like the reference (see `backproject_anchor`).

    Returns:
      ``(...)`` bool mask, True for anchors to keep.
    """
    if len(y_range) != 2:
        raise Jaxvision3dError(f"y_range must be (y_min, y_max), got {y_range!r}")
    y_min, y_max = y_range
    lo, hi = _concrete(y_min), _concrete(y_max)
    if lo is not None and hi is not None and not np.all(lo < hi):
        raise Jaxvision3dError(f"y_range must have y_min < y_max, got {y_range!r}")
    _check_positive(x_max, "x_max")
    x, y, _ = backproject_anchor(u, v, z, fx=fx, fy=fy, cx=cx, cy=cy, use_fy_for_x=use_fy_for_x)
    return (y > y_min) & (y < y_max) & (jnp.abs(x) < x_max)
