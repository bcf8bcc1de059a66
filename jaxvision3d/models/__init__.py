"""Flax Linen models. Outputs are dicts with string keys; BatchNorm state lives in ``batch_stats``.

Modules: ``resnet`` (ResNet-18/34/50/101 backbones with named multi-scale features, frozen BN,
dilation, torchvision ImageNet weight import), ``gac`` (Ground-Aware Convolution and its ablation
variants), ``mono3d`` (the GAC monocular 3D detector), ``fsnet`` (FSNet's depth network: ResNet
encoder, U-Net decoder, multichannel / sigmoid / exp depth heads, camera-aware bins, uncertainty).
"""

from jaxvision3d.models import fsnet, gac, mono3d, resnet
from jaxvision3d.models.resnet import (
    ResNet,
    ResNet18,
    ResNet34,
    ResNet50,
    ResNet101,
    ResNetTiny,
    ResNetTinyBottleneck,
)

__all__ = [
    "fsnet",
    "gac",
    "mono3d",
    "resnet",
    "ResNet",
    "ResNet18",
    "ResNet34",
    "ResNet50",
    "ResNet101",
    "ResNetTiny",
    "ResNetTinyBottleneck",
]
