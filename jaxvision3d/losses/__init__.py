"""Losses: pure functions of predictions and targets, static-shaped and jit-able.

Modules: ``detection`` (anchor-head focal / smooth-L1 / facing losses of GAC and YOLOStereo3D).
"""

from jaxvision3d.losses import detection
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
    "REG_TERM_NAMES",
    "REG_WEIGHTS",
    "detection_loss",
    "facing_bce",
    "modified_smooth_l1",
    "sigmoid_focal_loss",
]
