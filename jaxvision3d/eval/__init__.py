"""Evaluation with the official protocols.

Modules: ``kitti_object`` (the KITTI object benchmark: 2D / AOS / BEV / 3D, easy / moderate /
hard, AP11 and AP40, with the official C++ code's quirks; CLI ``python -m
jaxvision3d.eval.kitti_object``), ``depth`` (KITTI depth devkit and monodepth2 / Eigen metrics,
Garg crop, median scaling; CLI ``python -m jaxvision3d.eval.depth``) and ``cityscapes3d`` (the
Cityscapes-3D detection score: AP, BEV centre distance, yaw, pitch-roll and size similarities, DS).
"""
