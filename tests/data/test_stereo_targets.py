"""OpenCV disparity targets: fixed point, sign, reduction, PNG cache, Middlebury and KITTI accuracy.

The accuracy bounds are ~30 % above the values measured by ``benchmarks/stereo_targets.py``
(recorded in ``benchmarks/results/stereo_targets.json``): motorcycle BM 1.53 px EPE / 7.6 % bad-3
/ 55 % dense, SGBM 0.96 / 4.8 % / 71 %; aloe BM 1.22 / 1.8 % / 61 %, SGBM 1.34 / 2.6 % / 75 %.
"""

from __future__ import annotations

import pathlib

import cv2
import numpy as np
import pytest

from jaxvision3d.data import stereo_targets as S
from jaxvision3d.data import transforms as T
from jaxvision3d.data.loader import read_image
from jaxvision3d.errors import FileFormatError, ShapeError

# name -> (files, {method: (max EPE px, max bad-3 fraction, min density)})
MIDDLEBURY = {
    "motorcycle": (
        (
            "middlebury2014_motorcycle",
            "motorcycle_left.png",
            "motorcycle_right.png",
            "motorcycle_disp.npz",
        ),
        {"bm": (2.0, 0.10, 0.45), "sgbm": (1.25, 0.065, 0.62)},
    ),
    "aloe": (
        ("middlebury2006_aloe", "aloeL.jpg", "aloeR.jpg", "aloeGT.png"),
        {"bm": (1.6, 0.03, 0.52), "sgbm": (1.75, 0.04, 0.66)},
    ),
}


@pytest.fixture(scope="module")
def stereo_gt(data_dir) -> pathlib.Path:
    path = data_dir / "stereo_gt"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path


def _textured_pair(shift: int, H: int = 80, W: int = 240, seed: int = 0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.integers(0, 256, (H, W + shift), dtype=np.uint8), (3, 3), 0)
    # A scene point at base column x is seen at u_l = x and u_r = x - shift: d = u_l - u_r > 0.
    left = base[:, :W]
    right = base[:, shift:]
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


@pytest.mark.parametrize("method", ["bm", "sgbm"])
def test_constant_shift_is_recovered_with_the_right_sign(method):
    left, right = _textured_pair(20)
    d = S.compute_disparity(left, right, method=method, num_disparities=32, block_size=9)
    inner = d[10:-10, 60:-10]
    valid = inner > 0
    assert valid.mean() > 0.9
    np.testing.assert_allclose(np.median(inner[valid]), 20.0, atol=0.1)
    assert np.all(d >= 0) and d.dtype == np.float32
    assert np.all(d[:, :32] == 0) or method == "sgbm"  # BM leaves the search margin unknown


def test_bm_matches_opencv_fixed_point_output():
    left, right = _textured_pair(13, seed=1)
    raw = cv2.StereoBM_create(numDisparities=192, blockSize=25).compute(left, right)
    ours = S.compute_disparity(left, right)  # the reference's BM(192, 25)
    np.testing.assert_array_equal(ours, np.where(raw < 0, 0, raw).astype(np.float32) / 16)
    assert (raw < 0).any()  # invalid pixels were there to be handled
    # RGB float input gives the same as the grey uint8 image it converts to.
    rgb = np.repeat(left[..., None], 3, axis=2).astype(np.float32)
    rgb_r = np.repeat(right[..., None], 3, axis=2).astype(np.float32)
    np.testing.assert_array_equal(S.compute_disparity(rgb, rgb_r), ours)


def test_max_reduce():
    d = np.arange(6 * 10, dtype=np.float32).reshape(6, 10)
    r = S.max_reduce(d, 4)
    assert r.shape == (2, 3)
    np.testing.assert_array_equal(r, [[33, 37, 39], [53, 57, 59]])
    assert S.max_reduce(np.zeros((288, 1280)), 4).shape == (72, 320)
    left, right = _textured_pair(20, H=64, W=128)
    t = S.disparity_target(left, right, num_disparities=32, block_size=9)
    assert t.shape == (16, 32) and np.nanmax(t) < 25  # full-resolution pixel units


def test_png_round_trip_and_errors(tmp_path):
    d = np.random.default_rng(0).integers(0, 192 * 16, (7, 9)).astype(np.float32) / 16
    S.write_disparity_png(tmp_path / "d.png", d)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(S.read_disparity_png(tmp_path / "d.png"), d)
    with pytest.raises(ShapeError, match="4096"):
        S.write_disparity_png(tmp_path / "e.png", np.full((2, 2), 5000.0))
    with pytest.raises(FileFormatError, match="not found"):
        S.read_disparity_png(tmp_path / "missing.png")
    cv2.imwrite(str(tmp_path / "u8.png"), np.zeros((3, 3), np.uint8))
    with pytest.raises(FileFormatError, match="uint16"):
        S.read_disparity_png(tmp_path / "u8.png")
    with pytest.raises(ValueError, match="multiple of 16"):
        S.compute_disparity(d, d, num_disparities=100)
    with pytest.raises(ValueError, match="odd"):
        S.compute_disparity(d, d, block_size=4)
    with pytest.raises(ShapeError, match="differ"):
        S.compute_disparity(d, d[:5])


@pytest.mark.parametrize("fmt", ["png", "npz"])
def test_cache_hits_misses_and_corruption(tmp_path, monkeypatch, fmt):
    left, right = _textured_pair(20, H=64, W=128)
    cache = S.DisparityCache(tmp_path, num_disparities=32, block_size=9, fmt=fmt)
    first = cache.get(left, right, key="image_2/000001.png|crop100")
    path = cache.path("image_2/000001.png|crop100", left.shape)
    assert path.is_file() and first.shape == (16, 32)
    monkeypatch.setattr(S.DisparityCache, "compute", lambda *a: pytest.fail("cache miss"))
    np.testing.assert_array_equal(cache.get(left, right, key="image_2/000001.png|crop100"), first)
    monkeypatch.undo()
    other = S.DisparityCache(tmp_path, num_disparities=32, block_size=11, fmt=fmt)
    assert other.path("image_2/000001.png|crop100", left.shape) != path
    assert cache.path("image_2/000002.png|crop100", left.shape) != path
    path.write_bytes(b"garbage")
    with pytest.raises(FileFormatError):
        cache.get(left, right, key="image_2/000001.png|crop100")
    sample = {"image": left, "image_right": right, "image_path": "a.png"}
    out = S.StereoDisparity(cache=cache, tag="t")(sample)
    np.testing.assert_array_equal(out["disparity"], first)


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(MIDDLEBURY))
def test_middlebury_accuracy(stereo_gt, name):
    (folder, lf, rf, gf), bounds = MIDDLEBURY[name]
    left, right = read_image(stereo_gt / folder / lf), read_image(stereo_gt / folder / rf)
    gt, valid = S.read_gt_disparity(stereo_gt / folder / gf)
    assert 0.9 < valid.mean() < 0.99  # inf (motorcycle) / 0 (aloe) marked invalid
    for method, (max_epe, max_bad, min_density) in bounds.items():
        m = S.disparity_metrics(S.compute_disparity(left, right, method=method), gt, gt_valid=valid)
        assert m["epe"] < max_epe, (method, m)
        assert m["bad"] < max_bad, (method, m)
        assert m["density"] > min_density, (method, m)
    # Swapped views (the wrong sign convention) match nothing.
    bad = S.compute_disparity(right, left)
    m_bad = S.disparity_metrics(bad, gt, gt_valid=valid)
    assert m_bad["density"] < 0.2 or m_bad["epe"] > 5


@pytest.mark.realdata
def test_targets_on_a_preprocessed_kitti_pair_match_lidar(data_dir):
    """YOLOStereo3D's setting: BM on the CropTop + Resize(288 x 1280) pair vs LiDAR disparity."""
    from jaxvision3d.data import kitti

    d = data_dir / "kitti_stereo_pair"
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    calib = kitti.read_calib_file(d / "calib.txt")
    sample = {
        "image": read_image(d / "left.png"),
        "image_right": read_image(d / "right.png"),
        "P2": calib.P2,
        "P3": calib.P3,
    }
    out = T.Compose(
        [T.CropTop(top=100), T.Resize(height=288, width=1280), S.StereoDisparity(reduce=1)]
    )(sample)
    pts = kitti.read_velodyne(d / "lidar.bin")[:, :3]
    rect = (calib.T_rect_velo @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    rect = rect[rect[:, 2] > 3.0]
    uv2 = rect @ out["P2"][:, :3].T + out["P2"][:, 3]
    uv3 = rect @ out["P3"][:, :3].T + out["P3"][:, 3]
    u, v = uv2[:, 0] / uv2[:, 2], uv2[:, 1] / uv2[:, 2]
    lidar_disp = u - uv3[:, 0] / uv3[:, 2]
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    ok = (ui >= 0) & (ui < 1280) & (vi >= 0) & (vi < 288)
    est = out["disparity"][vi[ok], ui[ok]]
    known = est > 0
    assert known.mean() > 0.25
    err = np.abs(est[known] - lidar_disp[ok][known])
    assert np.median(err) < 1.0  # measured 0.67 px
    assert (err > 3).mean() < 0.2  # measured 11 %
    q = S.StereoDisparity()(out)["disparity"]
    assert q.shape == (72, 320)
