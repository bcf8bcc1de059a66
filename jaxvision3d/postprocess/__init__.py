"""Post-processing of detector outputs: fixed-shape, jit-able.

Modules: ``nms`` (greedy 2D NMS with a fixed number of outputs: ``nms.nms``; top-k candidate
selection ``nms.select_topk``), ``hill_climb`` (GAC's yaw hill climbing against the 2D box:
``hill_climb.hill_climb``; the GAC inference tail ``gac_postprocess``: score filter, decode, NMS,
3D lifting, hill climbing). The functions named like their modules are reached through the
modules (``postprocess.nms.nms``) so that the package attributes stay the modules.
"""

from jaxvision3d.postprocess import hill_climb, nms
from jaxvision3d.postprocess.hill_climb import gac_postprocess, projected_rectangle
from jaxvision3d.postprocess.nms import select_topk

__all__ = ["gac_postprocess", "hill_climb", "nms", "projected_rectangle", "select_topk"]
