"""FSNet / monodepth2 self-supervised training objective: min-reprojection + smoothness.

With real poses (FSNet, thesis chapter 5) the warp uses the metric ``T_src_tgt`` of each source
frame, so the photometric loss is minimised by the metric depth: the scale is fixed by the poses
("full scale"); no pose network is involved.

Per scale ``s`` (depth at ``(H/2^s, W/2^s)``), per example:

1. The depth is upsampled bilinearly to the full image resolution (monodepth2's "full-scale"
   reprojection; ``jax.image.resize`` ``"linear"``, i.e. half-pixel centres,
   ``align_corners=False``) and every source image is warped into the target view with
   :func:`jaxvision3d.geometry.warp.warp_image` (any camera model, ``depth_type`` ``"z"`` or
   ``"radial"``; ``"border"`` padding as FSNet).
2. ``pe = 0.85 (1 - SSIM)/2 + 0.15 L1`` (:func:`jaxvision3d.geometry.warp.photometric_error`).
3. Out-of-view pixels (FSNet ``overlapped_mask=True``): where the warp is invalid (the target
   pixel's point falls outside the source image or cannot be projected) the error is replaced by
   ``overlap_penalty = 100`` *before* the minimum, so such a source loses the minimum to any
   source that sees the pixel (or to the identity error when auto-masking). The replaced value is
   a constant: it carries no gradient. ``overlap_penalty=None`` keeps the border-sampled error
   (monodepth2).
4. Identity auto-masking (monodepth2): the errors of the *un-warped* sources, plus optional
   ``N(0, 1)·1e-5`` tie-break noise (only when a ``key`` is given), join the candidates; the
   per-pixel minimum over identity and warped candidates is the loss map. Where an identity error
   wins (static camera, objects moving with the camera, textureless regions) the pixel's loss is
   the identity error, which does not depend on the depth: the pixel is removed from the gradient
   (its value still counts, as in the reference code). ``automask`` is the boolean "a warped
   source won".
5. External mask ``mask`` (FSNet's ``patched_mask``: ego-vehicle mask, or an epipolar dynamic
   mask): the loss map is multiplied by it and normalised by its sum over the batch,
   ``sum(map · mask) / sum(mask)``; mask-0 pixels are excluded. (The reference code *detaches*
   pixels of its motion mask instead and keeps them in the normalisation; excluding them gives
   the same gradient direction.) Without a mask it is the plain mean.
6. Edge-aware smoothness (monodepth2 ``get_smooth_loss``) of the mean-normalised disparity
   ``disp = 1/depth``, ``disp / (mean(disp) + 1e-7)``, at the scale's own resolution against the
   target image resized to it (``jax.image.resize`` linear, antialiased), weighted
   ``smoothness_weight / 2^s`` with ``smoothness_weight = 1e-5`` (FSNet; monodepth2: 1e-3).

``total = mean_s(photometric_s + smoothness_weight / 2^s · smoothness_s)``.

Batching: the public loss :func:`photometric_loss` takes explicit batch dimensions (images
``(B, H, W, 3)``, cameras as pytrees with ``(B,)`` leaves, poses ``(B, 4, 4)`` or batched
``SE3``) and ``jax.vmap``-s the per-example functions :func:`reprojection_error` and
:func:`min_reprojection`, which are public for use and testing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import jax
import jax.numpy as jnp

from jaxvision3d.errors import Jaxvision3dError, ShapeError
from jaxvision3d.geometry import cameras as _cameras
from jaxvision3d.geometry import poses as _poses
from jaxvision3d.geometry import warp as _warp

__all__ = [
    "edge_aware_smoothness",
    "min_reprojection",
    "photometric_loss",
    "reprojection_error",
    "scales_of",
    "upsample_depth",
]

DepthType = Literal["z", "radial"]


def scales_of(
    depths: Mapping[str | int, jax.Array] | Sequence[jax.Array],
) -> list[tuple[int, jax.Array]]:
    """``[(scale, depth), ...]`` sorted by scale from a dict with int / str-int keys or a list."""
    if isinstance(depths, Mapping):
        items = sorted(((int(k), v) for k, v in depths.items()), key=lambda kv: kv[0])
    else:
        items = list(enumerate(depths))
    if not items:
        raise Jaxvision3dError("no depth scales given")
    return items


def upsample_depth(depth: jax.Array, height: int, width: int) -> jax.Array:
    """Bilinear (half-pixel, ``align_corners=False``) resize of ``(..., h, w)`` depth to
    ``(..., height, width)``; returned unchanged when already that size."""
    if depth.shape[-2:] == (height, width):
        return depth
    return jax.image.resize(depth, (*depth.shape[:-2], height, width), "linear")


def reprojection_error(
    target: jax.Array,
    source: jax.Array,
    cam_tgt: _cameras.Camera,
    cam_src: _cameras.Camera,
    depth: jax.Array,
    T_src_tgt: _poses.Pose,
    *,
    depth_type: DepthType = "z",
    alpha: float = 0.85,
    overlap_penalty: float | None = 100.0,
) -> tuple[jax.Array, jax.Array]:
    """Photometric error of one source warped into the target view (one example).

    Args:
      target: ``(H, W, C)`` target image in [0, 1].
      source: ``(H_s, W_s, C)`` source image in [0, 1].
      cam_tgt, cam_src: cameras of the two images.
      depth: ``(H, W)`` target depth (metres; ``depth_type``), at the target's resolution.
      T_src_tgt: maps target-frame points into the source frame (metres).
      depth_type: ``"z"`` or ``"radial"``.
      alpha: SSIM weight (0.85).
      overlap_penalty: error given to out-of-view pixels (100), or None to keep them.

    Returns:
      ``error (H, W)`` and ``valid (H, W)`` bool (the warp lands inside the source image).
    """
    warped, valid = _warp.warp_image(
        source, cam_tgt, cam_src, depth, T_src_tgt, depth_type=depth_type, padding="border"
    )
    err = _warp.photometric_error(warped, target, alpha=alpha)
    if overlap_penalty is not None:
        err = jnp.where(valid, err, jnp.asarray(overlap_penalty, err.dtype))
    return err, valid


def min_reprojection(
    target: jax.Array,
    sources: Sequence[jax.Array],
    cam_tgt: _cameras.Camera,
    cams_src: Sequence[_cameras.Camera],
    depth: jax.Array,
    T_src_tgt: Sequence[_poses.Pose],
    *,
    depth_type: DepthType = "z",
    alpha: float = 0.85,
    overlap_penalty: float | None = 100.0,
    automask: bool = True,
    key: jax.Array | None = None,
    noise_std: float = 1e-5,
) -> tuple[jax.Array, jax.Array]:
    """Per-pixel minimum reprojection error over sources, with identity auto-masking (one example).

    Args:
      target, sources, cam_tgt, cams_src, depth, T_src_tgt, depth_type, alpha, overlap_penalty:
        as :func:`reprojection_error`, one entry per source in ``sources``, ``cams_src`` and
        ``T_src_tgt``. With ``automask`` the sources must have the target's size.
      automask: add the un-warped sources' errors as candidates (monodepth2 auto-masking).
      key: PRNG key for the identity tie-break noise; None adds no noise.
      noise_std: standard deviation of that noise (1e-5).

    Returns:
      ``loss (H, W)``: the per-pixel minimum; ``automask (H, W)`` bool: a warped source gave the
      minimum (all True without auto-masking).
    """
    if not (len(sources) == len(cams_src) == len(T_src_tgt)) or not sources:
        raise Jaxvision3dError("need one camera and one pose per source image, and >= 1 source")
    errs = [
        reprojection_error(
            target,
            src,
            cam_tgt,
            cam,
            depth,
            T,
            depth_type=depth_type,
            alpha=alpha,
            overlap_penalty=overlap_penalty,
        )[0]
        for src, cam, T in zip(sources, cams_src, T_src_tgt, strict=True)
    ]
    reproj = jnp.stack(errs, 0)
    reproj_min = jnp.min(reproj, axis=0)
    if not automask:
        return reproj_min, jnp.ones(reproj_min.shape, bool)
    for src in sources:
        if src.shape != target.shape:
            raise ShapeError(
                f"auto-masking needs sources of the target's shape {target.shape}, got {src.shape}"
            )
    ident = jnp.stack([_warp.photometric_error(src, target, alpha=alpha) for src in sources], 0)
    if key is not None:
        ident = ident + noise_std * jax.random.normal(key, ident.shape, ident.dtype)
    ident_min = jax.lax.stop_gradient(jnp.min(ident, axis=0))
    won = reproj_min < ident_min  # ties go to the identity (monodepth2's argmin picks it first)
    return jnp.where(won, reproj_min, ident_min), won


def edge_aware_smoothness(disp: jax.Array, image: jax.Array) -> jax.Array:
    """monodepth2's edge-aware smoothness of a mean-normalised disparity map (one example).

    ``mean |dx d*| exp(-mean_c |dx I|) + mean |dy d*| exp(-mean_c |dy I|)``,
    ``d* = disp / (mean(disp) + 1e-7)``.

    Args:
      disp: ``(h, w)`` disparity (1/metres, any positive scale).
      image: ``(h, w, C)`` image at the same resolution, in [0, 1].

    Returns:
      scalar.
    """
    if disp.shape != image.shape[:2]:
        raise ShapeError(f"disparity {disp.shape} and image {image.shape} sizes differ")
    d = disp / (jnp.mean(disp) + 1e-7)
    gdx = jnp.abs(d[:, :-1] - d[:, 1:])
    gdy = jnp.abs(d[:-1, :] - d[1:, :])
    gix = jnp.mean(jnp.abs(image[:, :-1] - image[:, 1:]), axis=-1)
    giy = jnp.mean(jnp.abs(image[:-1, :] - image[1:, :]), axis=-1)
    return jnp.mean(gdx * jnp.exp(-gix)) + jnp.mean(gdy * jnp.exp(-giy))


def _batch_camera(cam: _cameras.Camera, batch: int) -> _cameras.Camera:
    """Broadcast scalar camera leaves (e.g. the default ``skew=0.0``) to ``(batch,)``."""

    def leaf(a):
        a = jnp.asarray(a)
        if a.ndim == 0:
            return jnp.broadcast_to(a, (batch,))
        if a.shape[0] != batch:
            raise ShapeError(
                f"camera parameters must have a leading batch axis {batch}, got {a.shape}"
            )
        return a

    return jax.tree_util.tree_map(leaf, cam)


def photometric_loss(
    target: jax.Array,
    sources: Sequence[jax.Array],
    depths: Mapping[str | int, jax.Array] | Sequence[jax.Array],
    cam_tgt: _cameras.Camera,
    T_src_tgt: Sequence[_poses.Pose],
    *,
    cams_src: Sequence[_cameras.Camera] | None = None,
    depth_type: DepthType = "z",
    mask: jax.Array | None = None,
    alpha: float = 0.85,
    overlap_penalty: float | None = 100.0,
    automask: bool = True,
    key: jax.Array | None = None,
    noise_std: float = 1e-5,
    smoothness_weight: float = 1e-5,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """FSNet's self-supervised objective over all scales (batched; see the module docstring).

    Args:
      target: ``(B, H, W, C)`` target images in [0, 1] (photometric targets: /255, not
        ImageNet-normalised).
      sources: list of ``(B, H, W, C)`` source images (e.g. frames -1 and +1).
      depths: the network's target depths per scale, ``{"0": (B, H, W), "1": (B, H/2, W/2), ...}``
        (str or int keys) or a list indexed by scale; metres (``depth_type``).
      cam_tgt: target camera, a pytree with ``(B,)`` leaves (scalar leaves are broadcast), at
        the full resolution.
      T_src_tgt: per source, ``(B, 4, 4)`` (or batched ``SE3``) target -> source poses (metres).
      cams_src: per source, batched camera; None uses ``cam_tgt`` for every source (monocular).
      depth_type: ``"z"`` (pinhole) or ``"radial"`` (fisheye networks).
      mask: optional ``(B, H, W)`` weight (1 keep, 0 exclude), e.g. an ego-vehicle or an
        epipolar dynamic-object mask.
      alpha: SSIM weight of the photometric error (0.85).
      overlap_penalty: loss of out-of-view pixels before the minimum (100), None to disable.
      automask: identity auto-masking.
      key: PRNG key of the identity tie-break noise (None: no noise).
      noise_std: its standard deviation (1e-5).
      smoothness_weight: edge-aware smoothness weight at scale 0 (FSNet 1e-5, monodepth2 1e-3);
        scale ``s`` uses ``smoothness_weight / 2^s``.

    Returns:
      ``(total, terms)``; ``terms`` holds scalars ``"photometric"`` (mean over scales),
      ``"smoothness"`` (weighted, mean over scales), ``"photometric/<s>"`` and
      ``"smoothness/<s>"`` (unweighted) per scale, and ``"automask_fraction"`` (share of the
      mask's pixels where a warped source wins, at the finest scale).
    """
    if target.ndim != 4:
        raise ShapeError(f"target must be (B, H, W, C), got {target.shape}")
    B, H, W, _ = target.shape
    sources = list(sources)
    T_src_tgt = list(T_src_tgt)
    cam_tgt = _batch_camera(cam_tgt, B)
    cams_src = [cam_tgt] * len(sources) if cams_src is None else list(cams_src)
    cams_src = [_batch_camera(c, B) for c in cams_src]
    if not (len(sources) == len(cams_src) == len(T_src_tgt)) or not sources:
        raise Jaxvision3dError("need one camera and one pose per source image, and >= 1 source")
    for src in sources:
        if src.ndim != 4 or src.shape[0] != B:
            raise ShapeError(f"sources must be (B, H, W, C) with B={B}, got {src.shape}")
    if mask is None:
        weight = jnp.ones((B, H, W), target.dtype)
    else:
        if mask.shape != (B, H, W):
            raise ShapeError(f"mask must have shape {(B, H, W)}, got {mask.shape}")
        weight = jnp.asarray(mask, target.dtype)
    weight_sum = jnp.maximum(jnp.sum(weight), 1e-7)

    def per_example(tgt, srcs, ctgt, csrcs, d, Ts, k):
        return min_reprojection(
            tgt,
            srcs,
            ctgt,
            csrcs,
            d,
            Ts,
            depth_type=depth_type,
            alpha=alpha,
            overlap_penalty=overlap_penalty,
            automask=automask,
            key=k,
            noise_std=noise_std,
        )

    scales = scales_of(depths)
    terms: dict[str, jax.Array] = {}
    photo_total = smooth_total = 0.0
    for n, (s, depth) in enumerate(scales):
        if depth.ndim != 3 or depth.shape[0] != B:
            raise ShapeError(f"depth at scale {s} must be (B, h, w) with B={B}, got {depth.shape}")
        full = upsample_depth(depth, H, W)
        keys = None if key is None else jax.random.split(jax.random.fold_in(key, s), B)
        loss_map, won = jax.vmap(
            per_example, in_axes=(0, 0, 0, 0, 0, 0, None if keys is None else 0)
        )(target, sources, cam_tgt, cams_src, full, T_src_tgt, keys)
        photo = jnp.sum(loss_map * weight) / weight_sum
        h, w = depth.shape[1:]
        img_s = (
            target
            if (h, w) == (H, W)
            else jax.image.resize(target, (B, h, w, target.shape[-1]), "linear")
        )
        disp = 1.0 / jnp.maximum(depth, 1e-7)
        smooth = jnp.mean(jax.vmap(edge_aware_smoothness)(disp, img_s))
        terms[f"photometric/{s}"] = photo
        terms[f"smoothness/{s}"] = smooth
        photo_total = photo_total + photo
        smooth_total = smooth_total + smoothness_weight / 2**s * smooth
        if n == 0:
            terms["automask_fraction"] = jnp.sum(won * weight) / weight_sum
    k = len(scales)
    terms["photometric"] = photo_total / k
    terms["smoothness"] = smooth_total / k
    total = terms["photometric"] + terms["smoothness"]
    terms["total"] = total
    return total, terms
