"""KITTI-360 readers: the real fisheye frame in a KITTI-360 layout, synthetic pose files, errors.

The real data is ``../shared/data/kitti360_fisheye`` (one image_02 frame, its LiDAR depth and the
official image_02.yaml Mei values in ``kitti360_sample.json``). The yaml is written here from those
values in the official layout; poses are synthetic.
"""

from __future__ import annotations

import json
import math
import pathlib
import shutil

import cv2
import numpy as np
import pytest

from jaxvision3d.data import kitti360
from jaxvision3d.errors import CalibrationError, FileFormatError, LabelError
from jaxvision3d.geometry.cameras import MeiUnified, Pinhole

DRIVE = "2013_05_28_drive_0000_sync"
# Left fisheye looking left: camera x = vehicle forward, y = down, z = left (pose frame x fwd,
# y left, z up).
R_POSE_FISHEYE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# Perspective camera 0 looking forward: camera x = right, y = down, z = forward.
R_POSE_PERSP = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@pytest.fixture(scope="module")
def fisheye_dir(data_dir) -> pathlib.Path:
    path = data_dir / "kitti360_fisheye"
    if not (path / "kitti360_sample.json").is_file():
        pytest.skip(f"{path} not found")
    return path


def _official_yaml(cam_params: dict) -> str:
    """image_02.yaml in the official KITTI-360 layout (values as the json gives them)."""
    f = lambda k: f"{cam_params[k]:.16e}"
    return (
        "%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: image_02\nimage_width: 1400\n"
        f"image_height: 1400\nmirror_parameters:\n   xi: {f('xi')}\n"
        f"distortion_parameters:\n   k1: {f('k1')}\n   k2: {f('k2')}\n   p1: {f('p1')}\n"
        f"   p2: {f('p2')}\nprojection_parameters:\n   gamma1: {f('fx')}\n   gamma2: {f('fy')}\n"
        f"   u0: {f('cx')}\n   v0: {f('cy')}\n"
    )


def _row(T) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(T)[:3].reshape(-1))


def _rigid(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _write_cam_to_pose(calib: pathlib.Path):
    calib.mkdir(parents=True, exist_ok=True)
    lines = [
        f"image_00: {_row(_rigid(R_POSE_PERSP, [1.5, 0.3, -0.1]))}",
        f"image_01: {_row(_rigid(R_POSE_PERSP, [1.5, -0.3, -0.1]))}",
        f"image_02: {_row(_rigid(R_POSE_FISHEYE, [0.7, 0.9, 0.2]))}",
        f"image_03: {_row(_rigid(R_POSE_FISHEYE.T, [0.7, -0.9, 0.2]))}",
    ]
    (calib / "calib_cam_to_pose.txt").write_text("\n".join(lines) + "\n")


def _write_poses(path: pathlib.Path, frames, positions, yaw=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for k, (f, p) in enumerate(zip(frames, positions, strict=True)):
        a = 0.0 if yaw is None else yaw[k]
        R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        lines.append(f"{f} {_row(_rigid(R, p))}")
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def real_layout(fisheye_dir, tmp_path_factory):
    """A KITTI-360 folder holding the real frame as frames 0..2 of a drive (poses synthetic)."""
    root = tmp_path_factory.mktemp("kitti360")
    params = json.loads((fisheye_dir / "kitti360_sample.json").read_text())["cam_params"]
    calib = root / "calibration"
    calib.mkdir()
    (calib / "image_02.yaml").write_text(_official_yaml(params))
    _write_cam_to_pose(calib)
    img_dir = root / "data_2d_raw" / DRIVE / "image_02" / "data_rgb"
    img_dir.mkdir(parents=True)
    for f in range(3):
        (img_dir / f"{f:010d}.png").symlink_to(fisheye_dir / "kitti360_rgb.png")
    depth_dir = root / "depth" / DRIVE / "image_02"
    depth_dir.mkdir(parents=True)
    shutil.copy(fisheye_dir / "kitti360_depth.png", depth_dir / "0000000001.png")
    _write_poses(
        root / "data_poses" / DRIVE / "poses.txt", [0, 1, 2], [[0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]
    )
    return root, params, depth_dir


# --------------------------------------------------------------------------------- real frame
@pytest.mark.realdata
def test_fisheye_camera_equals_official_values(real_layout):
    root, params, _ = real_layout
    cam, size = kitti360.read_fisheye_calib(root / "calibration" / "image_02.yaml")
    assert isinstance(cam, MeiUnified) and size == (1400, 1400)
    names = {
        "fx": "fx",
        "fy": "fy",
        "cx": "cx",
        "cy": "cy",
        "xi": "xi",
        "k1": "k1",
        "k2": "k2",
        "p1": "p1",
        "p2": "p2",
    }
    for attr, key in names.items():
        assert float(getattr(cam, attr)) == pytest.approx(params[key], rel=1e-7), attr
    assert float(cam.xi) == pytest.approx(2.2134047507854890, rel=1e-7)
    # The writer reproduces a file the reader reads back to the same camera.
    out = root / "rewritten" / "image_02.yaml"
    kitti360.write_fisheye_yaml(out, cam, size)
    cam2, size2 = kitti360.read_fisheye_calib(out)
    assert size2 == size
    for attr in names:
        assert float(getattr(cam2, attr)) == float(getattr(cam, attr))


@pytest.mark.realdata
def test_real_drive_sample(real_layout):
    root, _, depth_dir = real_layout
    drive = kitti360.Kitti360Drive(root, DRIVE, depth_dir=depth_dir)
    assert drive.frames.tolist() == [1]
    s = drive[0]
    assert s["image"]["cur"].shape == (1400, 1400, 3) and s["image"]["cur"].dtype == np.uint8
    assert set(s["image"]) == {"cur", "prev", "next"}
    assert s["depth_type"] == "radial"
    depth = s["depth"]
    assert depth.dtype == np.float32 and depth.shape == (1400, 1400)
    valid = depth > 0
    assert 0.02 < valid.mean() < 0.03  # 2.6% valid (PROVENANCE)
    assert 79.0 < depth.max() < 80.0  # uint16 / 256 in metres, max 79.9 m
    raw = cv2.imread(str(depth_dir / "0000000001.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(depth, raw.astype(np.float32) / 256)
    # Driving 1 m forward moves the left-looking fisheye along its x axis.
    np.testing.assert_allclose(s["T_tgt_src"]["next"][:3, 3], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(s["T_tgt_src"]["next"][:3, :3], np.eye(3), atol=1e-12)


@pytest.fixture(scope="module")
def lidar_pixels(real_layout):
    root, _, depth_dir = real_layout
    drive = kitti360.Kitti360Drive(root, DRIVE, depth_dir=depth_dir, load_images=False)
    depth = drive[0]["depth"]
    v, u = np.nonzero(depth)
    return drive.camera, np.stack([u, v], -1).astype(np.float32), depth[v, u]


@pytest.mark.realdata
def test_lidar_depth_unprojects_and_reprojects(lidar_pixels):
    cam, uv, d = lidar_pixels
    points, valid = cam.backproject(uv, d, depth_type="radial")
    points, valid = np.asarray(points), np.asarray(valid)
    assert valid.mean() > 0.999
    np.testing.assert_allclose(np.linalg.norm(points[valid], axis=-1), d[valid], rtol=1e-5)
    back, ok = cam.project(points)
    back, ok = np.asarray(back), np.asarray(ok)
    assert ok[valid].all()
    err = np.linalg.norm(back[valid] - uv[valid], axis=-1)
    assert np.percentile(err, 99) < 1e-3 and err.max() < 5e-3  # float32 round trip, pixels
    # Points behind the image plane (z < 0) exist: this fisheye sees more than 180 degrees.
    assert (points[valid, 2] < 0).any()


def _ground_plane(points, rng, iters=300, tol=0.1):
    """RANSAC for a roughly horizontal plane (normal near camera y): (inlier share, n, d)."""
    best = (0.0, None, None)
    for _ in range(iters):
        s = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm
        if abs(n[1]) < 0.8:
            continue
        share = float((np.abs((points - s[0]) @ n) < tol).mean())
        if share > best[0]:
            best = (share, n * np.sign(n[1]), float(s[0] @ n * np.sign(n[1])))
    return best


@pytest.mark.realdata
def test_depth_is_radial_distance(lidar_pixels):
    """Read as radial distance the LiDAR road is a level plane ~1.5-2 m below the camera; read as
    z the same pixels scatter (points near 90 degrees off-axis fly out to hundreds of metres)."""
    cam, uv, d = lidar_pixels
    rays, valid = cam.unproject(uv)
    rays, valid = np.asarray(rays, np.float64), np.asarray(valid)
    keep = valid & (rays[:, 2] > 0.05)
    rays, d = rays[keep], d[keep].astype(np.float64)
    radial = rays * d[:, None]
    as_z = rays * (d / rays[:, 2])[:, None]
    assert np.linalg.norm(radial, axis=1).max() < 80.0 < np.linalg.norm(as_z, axis=1).max()
    share_r, n_r, h_r = _ground_plane(radial, np.random.default_rng(0))
    share_z, _, _ = _ground_plane(as_z, np.random.default_rng(0))
    assert share_r > 0.25 and share_r > 1.5 * share_z
    assert n_r[1] > 0.99  # level: normal along camera y (down)
    assert 1.4 < h_r < 2.2  # camera height above the road, metres


# ----------------------------------------------------------------------- synthetic layouts
def _perspective_layout(root: pathlib.Path, frames, positions, yaw=None, images=None):
    calib = root / "calibration"
    _write_cam_to_pose(calib)
    K = [[552.55, 0, 682.05], [0, 552.55, 238.77], [0, 0, 1]]
    a = 0.01
    R_rect = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -0.6 * 552.55
    lines = ["calib_time: 09-Jan-2012 14:00:15", "corner_dist: 9.950000e-02"]
    for k, P in ((0, P0), (1, P1)):
        lines += [
            f"S_rect_{k:02d}: 1.408000e+03 3.760000e+02",
            f"R_rect_{k:02d}: " + " ".join(f"{v:.12e}" for v in R_rect.reshape(-1)),
            f"P_rect_{k:02d}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)),
        ]
    (calib / "perspective.txt").write_text("\n".join(lines) + "\n")
    img_dir = root / "data_2d_raw" / DRIVE / "image_00" / "data_rect"
    img_dir.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", np.zeros((376, 1408, 3), np.uint8))
    for f in frames if images is None else images:
        (img_dir / f"{f:010d}.png").write_bytes(png.tobytes())
    _write_poses(root / "data_poses" / DRIVE / "poses.txt", frames, positions, yaw)
    return R_rect


def test_perspective_drive_sparse_poses_and_static_filter(tmp_path):
    # Frames 0..7 have images; poses skip frame 5 (as KITTI-360 does); 2 -> 3 stands still.
    frames = [0, 1, 2, 3, 4, 6, 7]
    x = [0.0, 0.5, 1.0, 1.01, 1.6, 2.8, 3.4]
    pos = [[v, 0.0, 0.0] for v in x]
    R_rect = _perspective_layout(tmp_path, frames, pos, images=range(8))
    drive = kitti360.Kitti360Drive(tmp_path, DRIVE, camera="image_00", load_images=False)
    assert isinstance(drive.camera, Pinhole) and drive.image_size == (376, 1408)
    assert drive.depth_type == "z"
    # 1: ok; 2, 3: static; 4: next (5) has no pose; 6: prev (5) has no pose; 0, 7: borders.
    assert drive.frames.tolist() == [1]
    everything = kitti360.Kitti360Drive(
        tmp_path, DRIVE, camera="image_00", filter_static=False, load_images=False
    )
    assert everything.frames.tolist() == [1, 2, 3]
    # Pose chain: T_world_cam = T_world_pose @ T_pose_cam @ inv(R_rect); forward = camera z.
    s = drive[0]
    T = s["T_tgt_src"]["next"]
    R4 = np.eye(4)
    R4[:3, :3] = R_rect
    # The rectified camera is rotated by R_rect about x: forward motion shows it.
    expected = R4 @ np.array([0, 0, 0.5, 1.0])
    np.testing.assert_allclose(T[:, 3], expected, atol=1e-9)
    # cam0_to_world written by the official formula agrees.
    _, T_world_pose = kitti360.read_poses(tmp_path / "data_poses" / DRIVE / "poses.txt")
    T_pose_cam0 = kitti360.read_cam_to_pose(tmp_path / "calibration" / "calib_cam_to_pose.txt")[
        "image_00"
    ]
    c2w = T_world_pose @ T_pose_cam0 @ np.linalg.inv(R4)
    lines = [
        f"{f} " + " ".join(f"{v:.15e}" for v in M.reshape(-1))
        for f, M in zip(frames, c2w, strict=True)
    ]
    (tmp_path / "data_poses" / DRIVE / "cam0_to_world.txt").write_text("\n".join(lines) + "\n")
    f2, T2 = kitti360.read_cam0_to_world(tmp_path / "data_poses" / DRIVE / "cam0_to_world.txt")
    assert f2.tolist() == frames
    np.testing.assert_allclose(T2, drive.T_world_cam, atol=1e-12)
    assert s["image"] == {}


def test_fisheye_turning_drive_relative_pose(tmp_path):
    """Turning left by 0.1 rad per frame on a 2 m circle, checked on a world landmark expressed
    directly in both fisheye frames."""
    calib = tmp_path / "calibration"
    calib.mkdir()
    cam = MeiUnified(1336.3, 1335.8, 716.9, 705.8, 2.2134, 0.0168, 1.65, 4.2e-4, 4.2e-4)
    kitti360.write_fisheye_yaml(calib / "image_02.yaml", cam, (1400, 1400))
    _write_cam_to_pose(calib)
    yaw = [0.0, 0.1, 0.2]
    pos = [
        [0, 0, 0],
        [2 * math.sin(0.1), 2 * (1 - math.cos(0.1)), 0],
        [2 * math.sin(0.2), 2 * (1 - math.cos(0.2)), 0],
    ]
    _write_poses(tmp_path / "data_poses" / DRIVE / "poses.txt", [10, 11, 12], pos, yaw)
    img_dir = tmp_path / "data_2d_raw" / DRIVE / "image_02" / "data_rgb"
    img_dir.mkdir(parents=True)
    ok, png = cv2.imencode(".png", np.zeros((1400, 1400, 3), np.uint8))
    for f in (10, 11, 12):
        (img_dir / f"{f:010d}.png").write_bytes(png.tobytes())
    drive = kitti360.Kitti360Drive(tmp_path, DRIVE, load_images=False)
    assert drive.frames.tolist() == [11]
    T = drive.relative_pose(11, 12)  # T_src_tgt: points of 11 into 12
    # A world landmark, expressed directly in both camera frames.
    L = np.array([5.0, 8.0, 1.0])

    def in_cam(k):
        a = yaw[k]
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        p_pose = Rz.T @ (L - np.asarray(pos[k]))
        return R_POSE_FISHEYE.T @ (p_pose - [0.7, 0.9, 0.2])

    np.testing.assert_allclose(T[:3, :3] @ in_cam(1) + T[:3, 3], in_cam(2), atol=1e-9)
    angle = math.acos((np.trace(T[:3, :3]) - 1) / 2)
    assert angle == pytest.approx(0.1, abs=1e-9)


def test_pose_file_parsing(tmp_path):
    T = _rigid(np.eye(3), [1, 2, 3])
    text = f"3 {_row(T)}\n\n7 " + " ".join(f"{v}" for v in T.reshape(-1)) + "\n"
    frames, poses = kitti360.parse_poses_text(text)
    assert frames.tolist() == [3, 7] and poses.shape == (2, 4, 4)
    np.testing.assert_allclose(poses, [T, T])
    p = tmp_path / "poses.txt"
    cases = {
        f"1 {_row(T)}\n2 1 2 3\n": ("12 or 16", 2),
        f"1 {_row(T)}\n1 {_row(T)}\n": ("must increase", 2),
        f"x {_row(T)}\n": ("non-negative integer", 1),
        f"-1 {_row(T)}\n": ("non-negative integer", 1),
        f"\n\n4 {_row(T).replace('2.0', 'nan', 1)}\n": ("not a finite number", 3),
        f"4 {_row(2 * T)}\n": ("not a rotation", 1),
        "4 " + " ".join(["1"] * 12 + ["0", "0", "1", "1"]) + "\n": ("last row", 1),
        "\n": ("empty", None),
    }
    for content, (message, line) in cases.items():
        p.write_text(content)
        with pytest.raises(LabelError, match=message) as e:
            kitti360.read_poses(p)
        assert e.value.path == str(p) and e.value.line == line, content


def test_calibration_errors(tmp_path):
    p = tmp_path / "calib_cam_to_pose.txt"
    p.write_text("image_00: " + " ".join(["1"] * 11) + "\n")
    with pytest.raises(CalibrationError, match="expected 12 values") as e:
        kitti360.read_cam_to_pose(p)
    assert e.value.line == 1 and e.value.path == str(p)
    p.write_text(f"image_00: {_row(np.eye(4))}\nimage_00 {_row(np.eye(4))}\n")
    with pytest.raises(CalibrationError, match="image_0x") as e:
        kitti360.read_cam_to_pose(p)
    assert e.value.line == 2
    v = tmp_path / "calib_cam_to_velo.txt"
    v.write_text(_row(np.eye(4)) + "\n")
    np.testing.assert_array_equal(kitti360.read_cam_to_velo(v), np.eye(4))
    v.write_text(_row(np.eye(4)) + " 5\n")
    with pytest.raises(CalibrationError, match="12 values") as e:
        kitti360.read_cam_to_velo(v)
    assert e.value.line == 1
    y = tmp_path / "image_02.yaml"
    y.write_text("%YAML:1.0\nmodel_type: KANNALA_BRANDT\n")
    with pytest.raises(CalibrationError, match="not MEI"):
        kitti360.read_fisheye_calib(y)
    # A missing layout piece names the missing file.
    with pytest.raises(CalibrationError, match="not found|cannot read") as e:
        kitti360.Kitti360Drive(tmp_path, DRIVE)
    assert "calib_cam_to_pose.txt" in str(e.value)


def test_depth_and_mask_io(tmp_path):
    depth = np.zeros((5, 7))
    depth[1, 2], depth[3, 4] = 12.34375, 79.8515625
    kitti360.write_depth_png(tmp_path / "d.png", depth)
    np.testing.assert_array_equal(kitti360.read_depth_png(tmp_path / "d.png"), depth)
    with pytest.raises(ValueError, match="uint16"):
        kitti360.write_depth_png(tmp_path / "e.png", np.full((2, 2), 300.0))
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((5, 7, 3), np.uint8))
    with pytest.raises(FileFormatError, match="uint16") as e:
        kitti360.read_depth_png(tmp_path / "rgb.png")
    assert e.value.path == str(tmp_path / "rgb.png")
    with pytest.raises(FileFormatError, match="not found"):
        kitti360.read_depth_png(tmp_path / "missing.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(FileFormatError, match="decode"):
        kitti360.read_depth_png(tmp_path / "junk.png")
    mask = np.zeros((5, 7), np.uint8)
    mask[1:4, 2:6] = 255
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    np.testing.assert_array_equal(kitti360.read_mask(tmp_path / "mask.png"), mask > 0)
    with pytest.raises(FileFormatError, match="expected 4x4"):
        kitti360.read_mask(tmp_path / "mask.png", image_size=(4, 4))


@pytest.mark.realdata
def test_drive_mask_and_image_size_check(real_layout, tmp_path):
    root, _, _ = real_layout
    mask = np.zeros((1400, 1400), np.uint8)
    cv2.circle(mask, (700, 700), 690, 255, -1)
    cv2.imwrite(str(tmp_path / "fisheye_mask.png"), mask)
    drive = kitti360.Kitti360Drive(
        root, DRIVE, mask_path=tmp_path / "fisheye_mask.png", load_images=False
    )
    assert drive[0]["mask"].shape == (1400, 1400) and drive[0]["mask"][700, 700]
    cv2.imwrite(str(tmp_path / "small.png"), mask[:100])
    with pytest.raises(FileFormatError, match="expected 1400x1400"):
        kitti360.Kitti360Drive(root, DRIVE, mask_path=tmp_path / "small.png")


def test_nan_rotation_is_not_a_rotation(tmp_path):
    # The parser rejects non-finite values first; the check itself must not let NaN through.
    p = tmp_path / "poses.txt"
    values = _rigid(np.eye(3), [1, 2, 3])[:3].reshape(-1)
    values[5] = np.nan
    with pytest.raises(LabelError, match="not a rotation") as e:
        kitti360._rigid(values, "frame 4", str(p), 1, LabelError)
    assert e.value.path == str(p) and e.value.line == 1
