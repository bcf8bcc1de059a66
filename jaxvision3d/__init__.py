"""jaxvision3d: vision-only 3D perception for autonomous driving in JAX/Flax.

A functional re-implementation of the thesis *Scalable Vision-Based 3D Object Detection and
Monocular Depth Estimation for Autonomous Driving* (Yuxuan Liu, HKUST, 2024).

Systems (one task module each, everything a run, a benchmark or a notebook needs to build,
train and run it):

* `jaxvision3d.gac`: the ground-aware monocular 3D detector (chapter 2);
* `jaxvision3d.depth_unet`: the GAC U-Net, supervised depth with ground-aware convolution
  (chapter 2);
* `jaxvision3d.fsnet`: self-supervised full-scale depth with real poses (chapter 5).

Shared building blocks:

* ``geometry``: cameras (pinhole, Kannala-Brandt, Mei), poses, warping, SSIM, epipolar geometry,
  3D boxes, IoU, ground priors; pure jnp, vmapped, differentiable; flat public API;
* ``detection``: anchor grid, priors, assignment, box coding, losses, NMS, hill climbing;
* ``depth``: photometric and distillation losses, 3D SLIC, the KKT post-optimiser;
* ``models``: Linen networks (ResNet, the GAC detector network, FSNet's depth network);
* ``data``: dataset readers (KITTI object / odometry / raw, KITTI-360, unified JSON), the
  synthetic world, calibration-consistent transforms, deterministic loaders;
* ``eval``: the official KITTI object protocol, depth metrics, the Cityscapes-3D score;
* ``train``: train state, optimizers, checkpoints, logging, data parallelism;
* ``io``: images, uint16 depth PNGs, atomic writes, cache keys;
* ``viz``: figures; ``errors``: the typed errors raised on bad input.

The layout and its rules are described in ``DESIGN.md`` at the repository root.
"""

from jaxvision3d import errors

__version__ = "0.1.0"
__all__ = ["errors", "__version__"]
