"""Differentiable geometry: pure jnp, written for one example and batched with ``jax.vmap``.

Conventions: camera frame x right, y down, z forward (KITTI); pixel coordinates ``(u, v)`` with
pixel centres at integers (never normalised [-1, 1] grids); frame-explicit names (``T_tgt_src``
maps points from the source frame into the target frame); metres, pixels and radians.

Modules: ``cameras`` (Pinhole, KannalaBrandt, MeiUnified), ``poses`` (SE(3) via jaxlie), ``warp``
(reprojection, bilinear sampling, SSIM, photometric error), ``epipolar`` (fundamental matrices,
dynamic-object masks), ``boxes3d`` (KITTI boxes), ``iou`` (2D, BEV, 3D IoU), ``ground`` (GAC
ground-plane priors), ``host`` (their NumPy twins for data pipelines).

The submodules are imported on first use (PEP 562), so that ``jaxvision3d.geometry.host`` can be
used by the host-side data code without importing JAX.
"""

import importlib

_SUBMODULES = ("boxes3d", "cameras", "epipolar", "ground", "host", "iou", "poses", "warp")
_FROM_CAMERAS = ("KannalaBrandt", "MeiUnified", "Pinhole", "backproject", "pixel_grid", "project")
_FROM_CAMERAS += ("unproject",)

__all__ = [
    "boxes3d",
    "cameras",
    "epipolar",
    "ground",
    "host",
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


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _FROM_CAMERAS:
        return getattr(importlib.import_module(f"{__name__}.cameras"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
