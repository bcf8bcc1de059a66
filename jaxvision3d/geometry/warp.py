"""View synthesis for self-supervised depth: back-projection, reprojection, bilinear sampling, SSIM.

Conventions
-----------
* One example at a time; batch with ``jax.vmap`` (cameras are pytrees and map like arrays).
* Images are ``(H, W, C)`` float, depth maps ``(H, W)`` in metres.
* Pixel coordinates ``(u, v)``: ``u`` is the column, ``v`` the row, pixel centres at integers;
  the image covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. There are no normalised [-1, 1] grids,
  so there is no ``align_corners`` question: sampling at integer ``(u, v)`` returns the pixel
  exactly (the behaviour of ``grid_sample(align_corners=True)``, which FSNet uses).
* ``T_src_tgt`` maps points from the target camera frame into the source camera frame. To warp the
  source image into the target view, target pixels are back-projected with the target depth, moved
  into the source frame and projected by the source camera; the source image is sampled there.
  From KITTI odometry poses: ``T_src_tgt = poses.relative_pose(T_world_src, T_world_tgt)``.

Photometric error (FSNet / monodepth2 convention)
-------------------------------------------------
``pe = alpha * clip((1 - SSIM) / 2, 0, 1) + (1 - alpha) * |pred - target|``, both averaged over
channels, ``alpha = 0.85``. SSIM uses a 3x3 box window over a 1-pixel reflect padding (numpy's /
torch's ``"reflect"``: the edge pixel is not repeated), ``C1 = 0.01^2``, ``C2 = 0.03^2`` (images in
[0, 1]) and population (biased) variances. On interior pixels this equals
``skimage.metrics.structural_similarity(win_size=3, use_sample_covariance=False, data_range=1,
full=True)``; on the 1-pixel border skimage pads with scipy's ``"reflect"`` (numpy ``"symmetric"``)
and differs.
"""

from __future__ import annotations

from typing import Literal

import chex
import jax
import jax.numpy as jnp

from jaxvision3d.geometry import cameras as _cameras
from jaxvision3d.geometry import poses as _poses

__all__ = [
    "bilinear_sample",
    "depth_to_points",
    "photometric_error",
    "reproject",
    "ssim",
    "warp_image",
]

Padding = Literal["border", "zeros"]
DepthType = Literal["z", "radial"]


def depth_to_points(
    cam: _cameras.Camera, depth: jax.Array, *, depth_type: DepthType = "z"
) -> tuple[jax.Array, jax.Array]:
    """Back-projects every pixel of a depth map into the camera frame.

    Args:
      cam: any camera model of :mod:`jaxvision3d.geometry.cameras` (one camera, not a batch).
      depth: ``(H, W)`` metres; the z coordinate (``depth_type="z"``) or the distance from the
        optical centre (``"radial"``, what fisheye networks predict).
      depth_type: ``"z"`` or ``"radial"``.

    Returns:
      ``points_cam (H, W, 3)`` in metres and ``valid (H, W)`` bool: the camera can back-project the
      pixel and ``depth > 0``.
    """
    chex.assert_rank(depth, 2)
    H, W = depth.shape
    grid = _cameras.pixel_grid(H, W, dtype=depth.dtype)
    points, valid = _cameras.backproject(cam, grid, depth, depth_type=depth_type)
    return points, valid & (depth > 0)


def reproject(
    cam_tgt: _cameras.Camera,
    cam_src: _cameras.Camera,
    depth_tgt: jax.Array,
    T_src_tgt: _poses.Pose,
    *,
    depth_type: DepthType = "z",
) -> tuple[jax.Array, jax.Array]:
    """Where each target pixel lands in the source image.

    Args:
      cam_tgt: target camera (any model).
      cam_src: source camera (any model; may differ from the target, e.g. a stereo partner).
      depth_tgt: ``(H, W)`` target depth in metres (see ``depth_type``).
      T_src_tgt: ``SE3`` or ``(4, 4)``, maps target-frame points into the source frame.
      depth_type: ``"z"`` or ``"radial"``.

    Returns:
      ``pixels_src (H, W, 2)`` ``(u, v)`` in the source image (finite everywhere) and
      ``valid (H, W)``: the target pixel has positive depth, back-projects, and its 3D point lies
      where the source camera can project it (in front of a pinhole, inside a fisheye's field of
      view). Whether it falls inside the source image is left to the sampler's ``in_bounds``.
    """
    points_tgt, valid_tgt = depth_to_points(cam_tgt, depth_tgt, depth_type=depth_type)
    points_src = _poses.transform_points(T_src_tgt, points_tgt)
    pixels_src, valid_src = _cameras.project(cam_src, points_src)
    return pixels_src, valid_tgt & valid_src


def bilinear_sample(
    image: jax.Array, pixels: jax.Array, *, padding: Padding = "border"
) -> tuple[jax.Array, jax.Array]:
    """Samples an image bilinearly at pixel coordinates (centres at integers).

    Differentiable with respect to the image and the coordinates (the coordinate gradient is the
    one-sided bilinear slope at exact integers; it is zero where ``"border"`` padding clamps).
    Non-finite coordinates are treated as far outside the image.

    Args:
      image: ``(H, W, C)`` floating point.
      pixels: ``(..., 2)`` ``(u, v)`` coordinates.
      padding: ``"border"`` repeats the edge pixels (``grid_sample(padding_mode="border")``,
        ``cv2.BORDER_REPLICATE``, ``map_coordinates(mode="nearest")``); ``"zeros"`` treats pixels
        outside the image as 0 (``grid_sample``'s default; a half-outside sample is faded).

    Returns:
      ``values (..., C)`` with the image's dtype, and ``in_bounds (...)`` bool:
      ``-0.5 <= u <= W - 0.5`` and ``-0.5 <= v <= H - 0.5`` (the image's footprint, as
      ``cameras.in_image``).
    """
    chex.assert_rank(image, 3)
    chex.assert_axis_dimension(pixels, -1, 2)
    if padding not in ("border", "zeros"):
        raise ValueError(f"padding must be 'border' or 'zeros', got {padding!r}")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise TypeError(f"image must be floating point, got {image.dtype}")
    H, W, _ = image.shape
    pixels = pixels.astype(image.dtype)
    finite = jnp.all(jnp.isfinite(pixels), axis=-1)
    # Clipping to one pixel beyond the padding band changes no value (border: constant beyond the
    # edge; zeros: all four taps are outside) and keeps the integer casts in range.
    u = jnp.clip(jnp.where(finite, pixels[..., 0], -2.0), -2.0, W + 1.0)
    v = jnp.clip(jnp.where(finite, pixels[..., 1], -2.0), -2.0, H + 1.0)
    in_bounds = finite & (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)

    u0f, v0f = jnp.floor(u), jnp.floor(v)
    du, dv = u - u0f, v - v0f
    u0, v0 = u0f.astype(jnp.int32), v0f.astype(jnp.int32)

    def tap(ui, vi, weight):
        inside = (ui >= 0) & (ui <= W - 1) & (vi >= 0) & (vi <= H - 1)
        value = image[jnp.clip(vi, 0, H - 1), jnp.clip(ui, 0, W - 1)]
        if padding == "zeros":
            weight = jnp.where(inside, weight, 0.0)
        return weight[..., None] * value

    values = (
        tap(u0, v0, (1.0 - du) * (1.0 - dv))
        + tap(u0 + 1, v0, du * (1.0 - dv))
        + tap(u0, v0 + 1, (1.0 - du) * dv)
        + tap(u0 + 1, v0 + 1, du * dv)
    )
    return values.astype(image.dtype), in_bounds


def warp_image(
    image_src: jax.Array,
    cam_tgt: _cameras.Camera,
    cam_src: _cameras.Camera,
    depth_tgt: jax.Array,
    T_src_tgt: _poses.Pose,
    *,
    depth_type: DepthType = "z",
    padding: Padding = "border",
) -> tuple[jax.Array, jax.Array]:
    """Synthesises the target view from the source image, the target depth and the pose.

    Args:
      image_src: ``(H_src, W_src, C)`` source image.
      cam_tgt, cam_src: cameras of the target and source images.
      depth_tgt: ``(H, W)`` target depth in metres.
      T_src_tgt: maps target-frame points into the source frame.
      depth_type: ``"z"`` or ``"radial"``.
      padding: ``"border"`` (FSNet's choice for images) or ``"zeros"``.

    Returns:
      ``warped (H, W, C)`` and ``valid (H, W)`` bool: :func:`reproject`'s validity and the sample
      falls inside the source image (FSNet's ``overlapped_mask``).
    """
    chex.assert_rank(image_src, 3)
    pixels_src, valid = reproject(cam_tgt, cam_src, depth_tgt, T_src_tgt, depth_type=depth_type)
    warped, in_bounds = bilinear_sample(image_src, pixels_src, padding=padding)
    return warped, valid & in_bounds


def _box3x3(x: jax.Array) -> jax.Array:
    """Mean over a 3x3 window with 1-pixel reflect padding: ``(H, W, C) -> (H, W, C)``."""
    H, W = x.shape[:2]
    padded = jnp.pad(x, ((1, 1), (1, 1), (0, 0)), mode="reflect")
    total = sum(padded[i : i + H, j : j + W] for i in range(3) for j in range(3))
    return total / 9.0


def ssim(x: jax.Array, y: jax.Array, *, c1: float = 0.01**2, c2: float = 0.03**2) -> jax.Array:
    """Per-pixel, per-channel SSIM map (monodepth2 / FSNet convention, see the module docstring).

    ``SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x^2 + s_y^2 + C2))`` with
    means and population (co)variances over a 3x3 box window, reflect padding. The denominator is at
    least ``C1 C2 > 0`` up to rounding of the variances, so no guard is needed.

    Args:
      x, y: ``(H, W, C)`` images in [0, 1] (``H, W >= 2`` for the reflect padding).
      c1, c2: stabilisers, ``(0.01 L)^2`` and ``(0.03 L)^2`` for dynamic range ``L = 1``.

    Returns:
      ``(H, W, C)`` SSIM in [-1, 1].
    """
    chex.assert_rank([x, y], 3)
    chex.assert_equal_shape([x, y])
    C = x.shape[-1]
    stats = _box3x3(jnp.concatenate([x, y, x * x, y * y, x * y], axis=-1))
    mu_x, mu_y, xx, yy, xy = (stats[..., i * C : (i + 1) * C] for i in range(5))
    var_x = xx - mu_x**2
    var_y = yy - mu_y**2
    cov_xy = xy - mu_x * mu_y
    numerator = (2.0 * mu_x * mu_y + c1) * (2.0 * cov_xy + c2)
    denominator = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    return numerator / denominator


def photometric_error(pred: jax.Array, target: jax.Array, *, alpha: float = 0.85) -> jax.Array:
    """Per-pixel photometric reprojection error (FSNet / monodepth2).

    ``alpha * mean_c clip((1 - SSIM) / 2, 0, 1) + (1 - alpha) * mean_c |pred - target|``.

    Args:
      pred: ``(H, W, C)`` synthesised image in [0, 1] (e.g. :func:`warp_image`'s output).
      target: ``(H, W, C)`` target image in [0, 1].
      alpha: weight of the SSIM term (0.85).

    Returns:
      ``(H, W)`` errors, not masked: combine with ``valid`` from :func:`warp_image` in the loss.
    """
    chex.assert_rank([pred, target], 3)
    chex.assert_equal_shape([pred, target])
    ssim_term = jnp.clip((1.0 - ssim(pred, target)) / 2.0, 0.0, 1.0)
    l1 = jnp.abs(pred - target)
    return alpha * jnp.mean(ssim_term, axis=-1) + (1.0 - alpha) * jnp.mean(l1, axis=-1)
