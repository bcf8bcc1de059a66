"""Post-processing: fixed-shape, jit-able.

Modules: ``nms`` (greedy 2D NMS with a fixed number of outputs: ``nms.nms``; top-k candidate
selection ``nms.select_topk``), ``hill_climb`` (GAC's yaw hill climbing against the 2D box:
``hill_climb.hill_climb``; the GAC inference tail ``gac_postprocess``: score filter, decode, NMS,
3D lifting, hill climbing), ``slic3d`` (SLIC superpixels on Lab + position + depth, and the 2D
ablation) and ``post_opt`` (FSNet's test-time fusion of sparse VO depth: per-segment log-scale
offsets from the KKT linear system, ``post_optimize``). The functions named like their modules are
reached through the modules (``postprocess.nms.nms``) so that the package attributes stay the
modules.
"""

from jaxvision3d.postprocess import hill_climb, nms, post_opt, slic3d
from jaxvision3d.postprocess.hill_climb import gac_postprocess, projected_rectangle
from jaxvision3d.postprocess.nms import select_topk
from jaxvision3d.postprocess.post_opt import post_optimize

__all__ = [
    "gac_postprocess",
    "hill_climb",
    "nms",
    "post_opt",
    "post_optimize",
    "projected_rectangle",
    "select_topk",
    "slic3d",
]
