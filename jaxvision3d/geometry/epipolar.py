"""Epipolar geometry between a target and a source view, and the flow-based moving-object mask.

Conventions
-----------
* ``T_src_tgt`` maps points from the target camera frame into the source camera frame
  (``p_src = R p_tgt + t``), the pose ``warp.reproject`` uses. Build it from KITTI odometry rows
  with ``poses.relative_pose(T_world_src, T_world_tgt)``.
* Pixels are ``(u, v)`` with pixel centres at integers. Homogeneous pixels are ``(u, v, 1)``.
* ``E = [t]x R`` and ``F = K_src^-T [t]x R K_tgt^-1`` satisfy ``x_src^T F x_tgt = 0`` for every
  static point seen at ``x_tgt`` in the target and ``x_src`` in the source (Hartley & Zisserman,
  ch. 9, with the target as the first view). The epipolar line of ``x_tgt`` in the source image
  is ``l = F x_tgt``.
* Optical flow points from the target to the source: ``x_src = x_tgt + flow[v, u]``. OpenCV's
  ``calcOpticalFlowFarneback(prev=target, next=source)`` gives exactly this.

Moving-object mask (FSNet, thesis ch. 5)
----------------------------------------
A pixel whose flow endpoint lies farther than ``threshold`` pixels from its epipolar line cannot be
explained by the camera motion, so it belongs to an independently moving object. The thesis uses
10 px (our default); the reference code's precompute hook uses 5 px, pass ``threshold=5.0`` for it.
The reference code's ARFlow variant thresholds ``|distance| / |flow|`` instead (same default value,
5.0, in its hook); :func:`dynamic_mask_flow_normalized` implements it.

With zero translation (standing still or pure rotation) ``F`` is zero and the constraint says
nothing: every distance is 0 and nothing is masked. All divisions are guarded with the
double-``where`` pattern; nothing here returns NaN and gradients stay finite.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jaxvision3d.geometry import cameras as _cameras
from jaxvision3d.geometry import poses as _poses

__all__ = [
    "dynamic_mask",
    "dynamic_mask_flow_normalized",
    "epipolar_distance",
    "epipolar_distance_from_flow",
    "epipolar_lines",
    "essential_matrix",
    "fundamental_matrix",
    "skew",
]

_HIGHEST = jax.lax.Precision.HIGHEST
# A line (a, b, c) with a^2 + b^2 below this (pixels^-2 scale of F) is degenerate: distance 0.
_MIN_LINE_NORM2 = 1e-24
# Flow shorter than this (pixels) has no direction: the normalised ratio is defined as 0.
_MIN_FLOW = 1e-6


def skew(v: jax.Array) -> jax.Array:
    """Cross-product matrix: ``skew(v) @ w = cross(v, w)``.

    Args:
      v: ``(..., 3)``.

    Returns:
      ``(..., 3, 3)`` antisymmetric matrix ``[v]x``.
    """
    chex.assert_axis_dimension(v, -1, 3)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def essential_matrix(T_src_tgt: _poses.Pose) -> jax.Array:
    """Essential matrix ``E = [t]x R`` of ``T_src_tgt = (R, t)``.

    Satisfies ``n_src^T E n_tgt = 0`` for the normalised (``K^-1``) homogeneous coordinates of a
    static point in both views. Its scale is that of ``t`` (metres).

    Args:
      T_src_tgt: single pose (``SE3`` or ``(4, 4)``) mapping target-frame points into the source.

    Returns:
      ``(3, 3)``.
    """
    R, t = _poses.rotation_and_translation(T_src_tgt)
    chex.assert_shape(R, (3, 3))
    return jnp.matmul(skew(t), R, precision=_HIGHEST)


def fundamental_matrix(K_tgt: jax.Array, K_src: jax.Array, T_src_tgt: _poses.Pose) -> jax.Array:
    """Fundamental matrix ``F = K_src^-T [t]x R K_tgt^-1`` with ``x_src^T F x_tgt = 0``.

    The reference code's ``K^-T [t]x R K^-1`` is the special case ``K_tgt = K_src``. Not normalised:
    its scale follows ``t`` so that ``F = 0`` exactly when the camera does not translate.

    Args:
      K_tgt: ``(3, 3)`` target intrinsics (pixels).
      K_src: ``(3, 3)`` source intrinsics (pixels).
      T_src_tgt: pose mapping target-frame points into the source frame.

    Returns:
      ``(3, 3)``, acting on homogeneous target pixels ``(u, v, 1)`` from the right.
    """
    chex.assert_shape([K_tgt, K_src], (3, 3))
    E = essential_matrix(T_src_tgt)
    # K_src^-T E K_tgt^-1 = solve(K_src^T, E) @ inv(K_tgt) = solve(K_src^T, solve(K_tgt^T, E^T)^T).
    left = jnp.linalg.solve(K_src.T, E)
    return jnp.linalg.solve(K_tgt.T, left.T).T


def _homogeneous(pixels: jax.Array) -> jax.Array:
    return jnp.concatenate([pixels, jnp.ones_like(pixels[..., :1])], axis=-1)


def epipolar_lines(F: jax.Array, pixels_tgt: jax.Array) -> jax.Array:
    """Epipolar lines in the source image of target pixels: ``l = F (u, v, 1)``.

    Args:
      F: ``(3, 3)`` from :func:`fundamental_matrix`.
      pixels_tgt: ``(..., 2)`` target pixels ``(u, v)``.

    Returns:
      ``(..., 3)`` line coefficients ``(a, b, c)``: source pixels on the line satisfy
      ``a u + b v + c = 0``. Not normalised (see :func:`epipolar_distance`).
    """
    chex.assert_shape(F, (3, 3))
    chex.assert_axis_dimension(pixels_tgt, -1, 2)
    x = _homogeneous(pixels_tgt)
    return jnp.sum(F * x[..., None, :], axis=-1)


def epipolar_distance(F: jax.Array, pixels_tgt: jax.Array, pixels_src: jax.Array) -> jax.Array:
    """Signed distance (pixels) of ``pixels_src`` to the epipolar line of ``pixels_tgt``.

    ``d = (x_src^T F x_tgt) / sqrt(a^2 + b^2)`` with ``(a, b, c) = F x_tgt``. The sign says on which
    side of the line the point lies (for the given sign of ``F``). Degenerate lines (``F = 0``, zero
    translation) give ``d = 0``.

    Args:
      F: ``(3, 3)``.
      pixels_tgt: ``(..., 2)`` target pixels.
      pixels_src: ``(..., 2)`` corresponding source pixels (e.g. ``pixels_tgt + flow``).

    Returns:
      ``(...)`` signed distances in pixels.
    """
    chex.assert_axis_dimension(pixels_src, -1, 2)
    lines = epipolar_lines(F, pixels_tgt)
    numerator = jnp.sum(lines * _homogeneous(pixels_src), axis=-1)
    norm2 = jnp.sum(lines[..., :2] ** 2, axis=-1)
    degenerate = norm2 < _MIN_LINE_NORM2
    norm = jnp.sqrt(jnp.where(degenerate, 1.0, norm2))
    return jnp.where(degenerate, 0.0, numerator / norm)


def epipolar_distance_from_flow(
    flow: jax.Array, K_tgt: jax.Array, K_src: jax.Array, T_src_tgt: _poses.Pose
) -> jax.Array:
    """Per-pixel signed epipolar distance of a dense flow field.

    Args:
      flow: ``(H, W, 2)`` target-to-source flow in pixels, ``x_src = (u, v) + flow[v, u]``.
      K_tgt, K_src: ``(3, 3)`` intrinsics.
      T_src_tgt: pose mapping target-frame points into the source frame.

    Returns:
      ``(H, W)`` signed distances in pixels.
    """
    chex.assert_rank(flow, 3)
    chex.assert_axis_dimension(flow, -1, 2)
    H, W = flow.shape[:2]
    grid = _cameras.pixel_grid(H, W, dtype=flow.dtype)
    F = fundamental_matrix(K_tgt, K_src, T_src_tgt).astype(flow.dtype)
    return epipolar_distance(F, grid, grid + flow)


def dynamic_mask(
    flow: jax.Array,
    K_tgt: jax.Array,
    K_src: jax.Array,
    T_src_tgt: _poses.Pose,
    *,
    threshold: float = 10.0,
) -> jax.Array:
    """Moving-object mask: ``|epipolar distance of the flow endpoint| > threshold`` pixels.

    Args:
      flow: ``(H, W, 2)`` target-to-source optical flow (pixels).
      K_tgt, K_src: ``(3, 3)`` intrinsics of the target and source images.
      T_src_tgt: ground-truth (or VO) pose mapping target-frame points into the source frame.
      threshold: pixels. Thesis default 10; the reference code's hook uses 5.

    Returns:
      ``(H, W)`` bool, True where the pixel moves independently of the static scene.
    """
    return jnp.abs(epipolar_distance_from_flow(flow, K_tgt, K_src, T_src_tgt)) > threshold


def dynamic_mask_flow_normalized(
    flow: jax.Array,
    K_tgt: jax.Array,
    K_src: jax.Array,
    T_src_tgt: _poses.Pose,
    *,
    threshold: float = 5.0,
    min_flow: float = _MIN_FLOW,
) -> jax.Array:
    """The reference code's ARFlow variant: ``|epipolar distance| / |flow| > threshold``.

    The ratio is dimensionless: it compares the off-line component of the flow with its length, so a
    value above 1 needs the target pixel itself to lie off its own epipolar line (rotation). The
    default 5.0 is the reference hook's; it was never used in a shipped config, choose it per flow
    estimator. Pixels with ``|flow| <= min_flow`` get ratio 0 (not masked), where the reference code
    divides by zero.

    Args:
      flow: ``(H, W, 2)`` target-to-source optical flow (pixels).
      K_tgt, K_src: ``(3, 3)`` intrinsics.
      T_src_tgt: pose mapping target-frame points into the source frame.
      threshold: dimensionless ratio threshold.
      min_flow: pixels; shorter flow vectors are never masked.

    Returns:
      ``(H, W)`` bool.
    """
    distance = epipolar_distance_from_flow(flow, K_tgt, K_src, T_src_tgt)
    flow2 = jnp.sum(flow**2, axis=-1)
    small = flow2 <= min_flow**2
    flow_norm = jnp.sqrt(jnp.where(small, 1.0, flow2))
    ratio = jnp.where(small, 0.0, jnp.abs(distance) / flow_norm)
    return ratio > threshold
