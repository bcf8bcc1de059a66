"""The GAC U-Net task module: typed errors on bad input, the ground prior, LiDAR projection."""

from __future__ import annotations

import ml_collections
import numpy as np
import pytest

from jaxvision3d import depth_unet, io
from jaxvision3d.data import kitti
from jaxvision3d.errors import CalibrationError, FileFormatError

P2_LINE = "P2: 100 0 32 0 0 100 8 0 0 0 1 0\n"


def _folder(tmp_path, *, calib=P2_LINE, depth_shape=(16, 64)):
    root = tmp_path / "training"
    for d in ("image_2", "calib", "depth_2"):
        (root / d).mkdir(parents=True)
    io.write_image(root / "image_2" / "000000.png", np.zeros((16, 64, 3), np.uint8))
    (root / "calib" / "000000.txt").write_text(calib)
    io.write_depth_png(root / "depth_2" / "000000.png", np.full(depth_shape, 10.0, np.float32))
    return root


def test_sample_and_bad_inputs(tmp_path):
    s = depth_unet.DepthDataset(_folder(tmp_path / "a"), ["000000"])[0]
    assert s["depth"].shape == (16, 64) and s["P2"][0, 0] == 100
    with pytest.raises(FileFormatError, match="depth_2/000000.png"):
        depth_unet.DepthDataset(_folder(tmp_path / "b", depth_shape=(8, 64)), ["000000"])[0]
    with pytest.raises(CalibrationError, match="000000.txt"):
        depth_unet.DepthDataset(
            _folder(tmp_path / "c", calib="P0: 1 0 0 0 0 1 0 0 0 0 1 0\n"), ["000000"]
        )


def test_ground_prior_map():
    P2 = np.array([[100.0, 0, 32, 0], [0, 100.0, 8, 0], [0, 0, 1, 0]])
    G, w = depth_unet.ground_prior_map(P2, 16, 4)
    np.testing.assert_allclose(G[:9, 0], np.log(75.0), rtol=1e-6)  # at and above the horizon
    np.testing.assert_allclose(G[10, 0], np.log(75.0), rtol=1e-6)  # 82.5 m: clipped
    np.testing.assert_allclose(G[12, 0], np.log(100 * 1.65 / 4), rtol=1e-6)
    assert w[8, 0] == 10 and w[9, 0] == 1000


def test_lidar_depth_map_nearest_point_wins():
    I34 = np.eye(3, 4)
    calib = kitti.KittiCalib(
        P0=I34,
        P1=I34,
        P2=np.array([[100.0, 0, 32, 0], [0, 100.0, 8, 0], [0, 0, 1, 0]]),
        P3=I34,
        R0_rect=np.eye(3),
        Tr_velo_to_cam=I34,
    )
    pts = np.array([[0, 0, 10, 1], [0, 0, 5, 1], [0.5, 0.0, 5, 1], [0, 0, -3, 1]], np.float32)
    d = depth_unet.lidar_depth_map(pts, calib, (16, 64))
    assert d[8, 32] == 5 and d[8, 42] == 5 and (d > 0).sum() == 2


def test_crop_keeps_camera(tmp_path):
    cfg = ml_collections.ConfigDict(
        {"data": {"input_size": (8, 32), "resize": False, "mirror": False}}
    )
    s = depth_unet.DepthDataset(_folder(tmp_path), ["000000"])[0]
    out = depth_unet.make_transforms(cfg, train=False)(s)
    assert out["image"].shape == (8, 32, 3) and out["depth"].shape == (8, 32)
    np.testing.assert_allclose(
        out["P2"][:2, 2], [32 - 32, 8 - 8]
    )  # right 32 columns, bottom 8 rows


def test_a_depth_png_of_another_scale_is_a_typed_error(tmp_path):
    import cv2

    from jaxvision3d.data.kitti_depth import check_depth_scale

    ok = np.full((4, 6), 12.5, np.float32)
    check_depth_scale(ok, tmp_path / "ok.png")
    check_depth_scale(np.zeros((4, 6), np.float32), tmp_path / "empty.png")  # no depth: fine
    # a map stored at another scale: 60000 counts read as x 256 is 234 m everywhere
    mm = np.full((4, 6), 60000, np.uint16)
    cv2.imwrite(str(tmp_path / "mm.png"), mm)
    with pytest.raises(FileFormatError, match="another scale") as e:
        check_depth_scale(io.read_depth_png(tmp_path / "mm.png"), tmp_path / "mm.png")
    assert e.value.path == str(tmp_path / "mm.png")
    # metres as integers read as x 256: 12 m -> 0.047 m
    with pytest.raises(FileFormatError, match="median depth 0.04"):
        check_depth_scale(np.full((4, 6), 12 / 256, np.float32), tmp_path / "m.png")
