"""Flax Linen models. Outputs are dicts with string keys; BatchNorm state lives in ``batch_stats``.

Modules: ``resnet`` (ResNet-18/34/50/101 backbones with named multi-scale features, frozen BN,
dilation, torchvision ImageNet weight import), ``ground_aware`` (the Ground-Aware Convolution and
its ablation variants), ``gac_detector`` (`GACDetector`, the GAC monocular 3D detector network),
``fsnet_depth`` (`FSNetDepth`, FSNet's depth network: ResNet encoder, U-Net decoder, multichannel /
sigmoid / exp depth heads, camera-aware bins, uncertainty). One file per network; the assembly of
a system (targets, losses, decoding) lives in its task module (`jaxvision3d.gac`,
`jaxvision3d.fsnet`).
"""

from jaxvision3d.models import fsnet_depth, gac_detector, ground_aware, resnet
from jaxvision3d.models.fsnet_depth import FSNetDepth
from jaxvision3d.models.gac_detector import GACDetector

__all__ = ["fsnet_depth", "gac_detector", "ground_aware", "resnet", "FSNetDepth", "GACDetector"]
