"""Camera (de)serialisation and casting: dict / JSON round trips, typed errors, astype."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.errors import CalibrationError, CameraParameterError
from jaxvision3d.geometry import cameras

CAMERAS = [
    cameras.Pinhole(fx=721.5, fy=721.5, cx=609.6, cy=172.9),
    cameras.KannalaBrandt(
        fx=350.0, fy=352.0, cx=640.0, cy=480.0, k1=0.1, k2=0.01, k3=-5e-3, k4=1e-3
    ),
    cameras.MeiUnified(
        fx=1336.0, fy=1335.0, cx=716.9, cy=705.8, xi=2.21, k1=0.017, k2=1.39, p1=5e-4, p2=-3e-4
    ),
]


@pytest.mark.parametrize("cam", CAMERAS, ids=lambda c: type(c).__name__)
def test_dict_and_json_round_trip_project_identically(cam, tmp_path):
    d = cam.to_dict()
    assert d["model"] == type(cam).__name__
    json.dumps(d)  # JSON-able
    back = cameras.camera_from_dict(json.loads(json.dumps(d)))
    assert type(back) is type(cam)
    pts = np.array([[0.3, -0.2, 4.0], [-1.0, 0.5, 9.0]])
    with jax.enable_x64(True):
        a, va = cam.astype(jnp.float64).project(pts)
        b, vb = back.astype(jnp.float64).project(pts)
    np.testing.assert_array_equal(va, vb)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    path = cam.save_json(tmp_path / "cam.json")
    again = type(cam).load_json(path)
    assert again.to_dict() == back.to_dict()


def test_astype_casts_every_parameter():
    cam = CAMERAS[2].astype(jnp.float16)
    assert all(getattr(cam, f).dtype == jnp.float16 for f in cam._fields)
    with pytest.raises(CameraParameterError):
        CAMERAS[0].astype(jnp.int32)


def test_from_dict_errors_are_typed(tmp_path):
    with pytest.raises(CameraParameterError, match="unknown camera model"):
        cameras.camera_from_dict({"model": "Fisheye", "fx": 1.0})
    with pytest.raises(CameraParameterError, match="missing"):
        cameras.camera_from_dict({"model": "Pinhole", "fx": 1.0, "fy": 1.0, "cx": 0.0})
    with pytest.raises(CameraParameterError, match="unknown"):
        cameras.camera_from_dict({**CAMERAS[0].to_dict(), "k9": 1.0})
    with pytest.raises(CameraParameterError):  # out of range: negative focal length
        cameras.camera_from_dict({**CAMERAS[0].to_dict(), "fx": -5.0})
    with pytest.raises(CameraParameterError, match="got a MeiUnified"):
        cameras.Pinhole.from_dict(CAMERAS[2].to_dict())
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="bad.json"):
        cameras.Pinhole.load_json(bad)


def test_to_dict_under_jit_is_a_typed_error():
    def f(fx):
        return cameras.Pinhole(fx=fx, fy=fx, cx=1.0, cy=1.0).to_dict()

    with pytest.raises(CameraParameterError, match="concrete"):
        jax.jit(f)(1.0)
