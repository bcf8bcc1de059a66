"""The flat public API: every name in ``__all__`` resolves, to the submodule's own object."""

from __future__ import annotations

import importlib

import pytest

import jaxvision3d
from jaxvision3d import geometry


@pytest.mark.parametrize("name", geometry.__all__)
def test_every_exported_geometry_name_resolves(name):
    value = getattr(geometry, name)
    flat = geometry._flat_names()
    if name in flat:
        module = importlib.import_module(f"jaxvision3d.geometry.{flat[name]}")
        assert value is getattr(module, name)


def test_flat_api_covers_the_everyday_functions():
    for name in ("Pinhole", "MeiUnified", "project", "unproject", "backproject", "ssim"):
        assert name in geometry.__all__
    for name in ("warp_image", "photometric_error", "iou_3d", "bev_iou", "box_corners"):
        assert name in geometry.__all__


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        geometry.nope  # noqa: B018


@pytest.mark.parametrize(
    "package",
    [
        "detection",
        "depth",
        "io",
        "models",
        "data",
        "eval",
        "train",
        "viz",
        "gac",
        "fsnet",
        "depth_unet",
    ],
)
def test_packages_import_and_are_documented(package):
    module = importlib.import_module(f"jaxvision3d.{package}")
    assert module.__doc__ and len(module.__doc__) > 80
    assert package in jaxvision3d.__doc__
    for name in getattr(module, "__all__", ()):
        assert hasattr(module, name), f"jaxvision3d.{package}.__all__ names missing {name!r}"
