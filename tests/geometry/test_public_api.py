"""The flat public API: every name in ``__all__`` resolves, to the submodule's own object."""

from __future__ import annotations

import importlib

import pytest

import jaxvision3d
from jaxvision3d import geometry


@pytest.mark.parametrize("name", geometry.__all__)
def test_every_exported_geometry_name_resolves(name):
    value = getattr(geometry, name)
    if name in geometry._EXPORTS:
        module = importlib.import_module(f"jaxvision3d.geometry.{geometry._EXPORTS[name]}")
        assert value is getattr(module, name)


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        geometry.nope  # noqa: B018


@pytest.mark.parametrize(
    "package",
    ["detection", "depth", "io", "models", "data", "eval", "train", "viz", "gac", "fsnet"],
)
def test_packages_import_and_are_documented(package):
    module = importlib.import_module(f"jaxvision3d.{package}")
    assert module.__doc__ and len(module.__doc__) > 80
    assert package in jaxvision3d.__doc__
    for name in getattr(module, "__all__", ()):
        assert hasattr(module, name), f"jaxvision3d.{package}.__all__ names missing {name!r}"
