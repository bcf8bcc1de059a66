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

The public names of ``cameras``, ``warp``, ``boxes3d`` and ``iou`` are exported flat; those of
``poses``, ``epipolar`` and ``ground`` stay in their modules (``g.poses.relative_pose``,
``g.epipolar.dynamic_mask``, ``g.ground.virtual_disparity``). Submodules are imported on first
use (PEP 562), so that ``jaxvision3d.geometry.host`` serves host-side data code (the synthetic
writers' worker processes, for one) without importing JAX.
"""

import importlib

_SUBMODULES = ("boxes3d", "cameras", "epipolar", "ground", "host", "iou", "poses", "warp")
#: Submodules whose whole public API (their ``__all__``) is also exported flat.
_FLAT = ("cameras", "warp", "boxes3d", "iou")


def _flat_names() -> dict[str, str]:
    """``{name: submodule}`` of the flat API (imports the flat submodules)."""
    names: dict[str, str] = {}
    for sub in _FLAT:
        for name in importlib.import_module(f"{__name__}.{sub}").__all__:
            names.setdefault(name, sub)
    return names


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name == "__all__":
        value = [*_SUBMODULES, *_flat_names()]
    elif not name.startswith("_") and name in (flat := _flat_names()):
        value = getattr(importlib.import_module(f"{__name__}.{flat[name]}"), name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # cache: later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_SUBMODULES) | set(_flat_names()))
