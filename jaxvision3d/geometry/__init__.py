"""Differentiable geometry: pure jnp, written for one example and batched with ``jax.vmap``.

Conventions: camera frame x right, y down, z forward (KITTI); pixel coordinates ``(u, v)`` with
pixel centres at integers (never normalised [-1, 1] grids); frame-explicit names (``T_tgt_src``
maps points from the source frame into the target frame); metres, pixels and radians.

Modules: ``cameras`` (Pinhole, KannalaBrandt, MeiUnified; ``to_dict`` / ``from_dict`` / JSON,
``astype``), ``poses`` (SE(3) via jaxlie), ``warp`` (reprojection, bilinear sampling, SSIM,
photometric error), ``epipolar`` (fundamental matrices, dynamic-object masks), ``boxes3d`` (KITTI
boxes), ``iou`` (2D, BEV, 3D IoU), ``ground`` (GAC ground-plane priors), ``host`` (NumPy twins of
the box geometry for the data pipelines, tested against the jnp versions).

The everyday functions are exported flat, in the dm_pix style::

    from jaxvision3d import geometry as g
    cam = g.Pinhole.from_P(P2)
    pixels, valid = g.project(cam, points_cam)
    overlaps = g.iou_3d(boxes_a, boxes_b)

Module-specific or rarely used names stay in their modules (``g.poses.relative_pose``,
``g.epipolar.dynamic_mask``, ``g.ground.virtual_disparity``). Submodules are imported on first
use (PEP 562), so that ``jaxvision3d.geometry.host`` serves host-side data code (the synthetic
writers' worker processes, for one) without importing JAX.
"""

import importlib

_SUBMODULES = ("boxes3d", "cameras", "epipolar", "ground", "host", "iou", "poses", "warp")

#: Flat names and the submodule each comes from.
_EXPORTS = {
    **dict.fromkeys(
        (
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
        ),
        "cameras",
    ),
    **dict.fromkeys(
        (
            "bilinear_sample",
            "depth_to_points",
            "photometric_error",
            "reproject",
            "ssim",
            "warp_image",
        ),
        "warp",
    ),
    **dict.fromkeys(
        (
            "BOX_EDGES",
            "alpha_to_ry",
            "bev_corners",
            "box_center",
            "box_corners",
            "project_box",
            "project_points",
            "ry_to_alpha",
            "wrap_angle",
        ),
        "boxes3d",
    ),
    **dict.fromkeys(("bev_iou", "iou_2d", "iou_3d"), "iou"),
}

__all__ = [*_SUBMODULES, *_EXPORTS]


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value  # cache: later lookups skip __getattr__
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
