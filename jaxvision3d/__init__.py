"""jaxvision3d: vision-only 3D perception for autonomous driving in JAX/Flax.

Sub-packages: ``geometry`` (cameras, poses, warping, epipolar geometry, 3D boxes, IoU, ground
priors), ``data`` (dataset readers, synthetic world, transforms, loaders), ``eval`` (KITTI object
protocol, depth metrics). See DESIGN.md in the project's shared folder for the architecture.
"""

from jaxvision3d import errors

__version__ = "0.1.0"
__all__ = ["errors", "__version__"]
