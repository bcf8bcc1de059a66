"""Losses: pure functions of predictions and targets, static-shaped and jit-able.

Modules: ``detection`` (anchor-head focal / smooth-L1 / facing losses of GAC and YOLOStereo3D),
``photometric`` (FSNet / monodepth2 self-supervised reconstruction: per-pixel minimum over sources,
auto-masking, out-of-view handling, edge-aware smoothness) and ``distill`` (FSNet's
self-distillation with predicted uncertainty).
"""

from jaxvision3d.losses import detection, distill, photometric
from jaxvision3d.losses.detection import (
    REG_TERM_NAMES,
    REG_WEIGHTS,
    detection_loss,
    facing_bce,
    modified_smooth_l1,
    sigmoid_focal_loss,
)

__all__ = [
    "detection",
    "distill",
    "photometric",
    "REG_TERM_NAMES",
    "REG_WEIGHTS",
    "detection_loss",
    "facing_bce",
    "modified_smooth_l1",
    "sigmoid_focal_loss",
]
