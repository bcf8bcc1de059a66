"""Differentiable geometry: pure jnp, written for one example and batched with ``jax.vmap``.

Conventions: camera frame x right, y down, z forward (KITTI); pixel coordinates ``(u, v)`` with
pixel centres at integers (never normalised [-1, 1] grids); frame-explicit names (``T_tgt_src``
maps points from the source frame into the target frame); metres, pixels and radians.

Modules: ``cameras`` (Pinhole, KannalaBrandt, MeiUnified; ``to_dict`` / ``from_dict`` / JSON,
``astype``), ``poses`` (SE(3) via jaxlie), ``warp`` (reprojection, bilinear sampling, SSIM,
photometric error), ``epipolar`` (fundamental matrices, dynamic-object masks), ``boxes3d`` (KITTI
boxes), ``iou`` (2D, BEV, 3D IoU), ``ground`` (GAC ground-plane priors).

The everyday functions are exported flat, in the dm_pix style::

    from jaxvision3d import geometry as g
    cam = g.Pinhole.from_P(P2)
    pixels, valid = g.project(cam, points_cam)
    loss = g.photometric_error(target, g.warp_image(source, ...))
    overlaps = g.iou_3d(boxes_a, boxes_b)

Module-specific or rarely used names stay in their modules (``g.poses.relative_pose``,
``g.epipolar.dynamic_mask``, ``g.ground.virtual_disparity``).
"""

from jaxvision3d.geometry import boxes3d, cameras, epipolar, ground, iou, poses, warp
from jaxvision3d.geometry.boxes3d import (
    BOX_EDGES,
    alpha_to_ry,
    bev_corners,
    box_center,
    box_corners,
    project_box,
    project_points,
    ry_to_alpha,
    wrap_angle,
)
from jaxvision3d.geometry.cameras import (
    Camera,
    KannalaBrandt,
    MeiUnified,
    Pinhole,
    backproject,
    camera_from_dict,
    in_image,
    kannala_brandt_from_mei,
    pixel_grid,
    project,
    read_kitti360_yaml,
    unproject,
)
from jaxvision3d.geometry.iou import bev_iou, iou_2d, iou_3d
from jaxvision3d.geometry.warp import (
    bilinear_sample,
    depth_to_points,
    photometric_error,
    reproject,
    ssim,
    warp_image,
)

__all__ = [
    # modules
    "boxes3d",
    "cameras",
    "epipolar",
    "ground",
    "iou",
    "poses",
    "warp",
    # cameras
    "Camera",
    "KannalaBrandt",
    "MeiUnified",
    "Pinhole",
    "backproject",
    "camera_from_dict",
    "in_image",
    "kannala_brandt_from_mei",
    "pixel_grid",
    "project",
    "read_kitti360_yaml",
    "unproject",
    # warping and photometric error
    "bilinear_sample",
    "depth_to_points",
    "photometric_error",
    "reproject",
    "ssim",
    "warp_image",
    # boxes and IoU
    "BOX_EDGES",
    "alpha_to_ry",
    "bev_corners",
    "box_center",
    "box_corners",
    "project_box",
    "project_points",
    "ry_to_alpha",
    "wrap_angle",
    "bev_iou",
    "iou_2d",
    "iou_3d",
]
