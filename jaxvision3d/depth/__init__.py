"""Monocular depth: self-supervision, distillation and test-time post-optimisation (thesis ch. 5).

Modules: ``photometric`` (FSNet / monodepth2 self-supervised reconstruction: per-pixel minimum
over sources, auto-masking, out-of-view handling, edge-aware smoothness), ``distill`` (FSNet's
self-distillation with predicted uncertainty), ``slic3d`` (SLIC superpixels on Lab + position +
depth, and the 2D ablation) and ``post_opt`` (FSNet's fusion of sparse VO depth: per-segment
log-scale offsets from the KKT linear system, solved with ``jnp.linalg``). Pure functions,
static-shaped and jit-able.
"""

from jaxvision3d.depth import distill, photometric, post_opt, slic3d
from jaxvision3d.depth.post_opt import post_optimize

__all__ = ["distill", "photometric", "post_opt", "post_optimize", "slic3d"]
