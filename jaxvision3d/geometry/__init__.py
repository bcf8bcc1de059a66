"""Differentiable geometry: pure jnp, written for one example and batched with ``jax.vmap``.

Conventions: camera frame x right, y down, z forward (KITTI); pixel coordinates ``(u, v)`` with
pixel centres at integers (never normalised [-1, 1] grids); frame-explicit names (``T_tgt_src``
maps points from the source frame into the target frame); metres, pixels and radians.

Modules: ``cameras`` (Pinhole, KannalaBrandt, MeiUnified), ``poses`` (SE(3) via jaxlie), ``warp``
(reprojection, bilinear sampling, SSIM, photometric error), ``epipolar`` (fundamental matrices,
dynamic-object masks), ``boxes3d`` (KITTI boxes), ``iou`` (2D, BEV, 3D IoU), ``ground`` (GAC
ground-plane priors).
"""

from jaxvision3d.geometry import boxes3d, cameras, epipolar, ground, iou, poses, warp
from jaxvision3d.geometry.cameras import (
    KannalaBrandt,
    MeiUnified,
    Pinhole,
    backproject,
    pixel_grid,
    project,
    unproject,
)

__all__ = [
    "boxes3d",
    "cameras",
    "epipolar",
    "ground",
    "iou",
    "poses",
    "warp",
    "Pinhole",
    "KannalaBrandt",
    "MeiUnified",
    "project",
    "unproject",
    "backproject",
    "pixel_grid",
]
