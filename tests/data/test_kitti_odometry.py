"""Tests of the KITTI odometry reader on the real sequence-02 sample and on corrupted copies."""

from __future__ import annotations

import pathlib
import shutil

import cv2
import numpy as np
import pytest

from jaxvision3d.data import kitti_odometry as ko
from jaxvision3d.errors import CalibrationError, FileFormatError, LabelError

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def root(data_dir) -> pathlib.Path:
    path = data_dir / "kitti_odometry"
    if not path.is_dir():
        pytest.skip(f"no KITTI odometry sample at {path}")
    return path


def _copy(root: pathlib.Path, tmp_path: pathlib.Path) -> pathlib.Path:
    """A writable copy of the sample: text files copied, image folders symlinked."""
    out = tmp_path / "kitti_odometry"
    seq = out / "sequences" / "02"
    seq.mkdir(parents=True)
    (out / "poses").mkdir()
    for name in ("calib.txt", "times.txt"):
        shutil.copy(root / "sequences" / "02" / name, seq / name)
    for cam in ("image_2", "image_3"):
        (seq / cam).symlink_to(root / "sequences" / "02" / cam, target_is_directory=True)
    shutil.copy(root / "poses" / "02.txt", out / "poses" / "02.txt")
    return out


def _replace_line(path: pathlib.Path, line_no: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line_no - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_reads_the_sample(root):
    seq = ko.KittiOdometrySequence(root, 2, filter_static=False)
    # Targets need both neighbours: frames 1..3 of the 5.
    assert len(seq) == 3
    np.testing.assert_array_equal(seq.frames, [1, 2, 3])
    sample = seq[0]
    assert sample["frame"] == 1
    assert sorted(sample["image"]) == ["cur", "next", "prev"]
    for img in sample["image"].values():
        assert img.shape == (376, 1241, 3) and img.dtype == np.uint8
    # RGB order: OpenCV reads BGR.
    bgr = cv2.imread(str(root / "sequences" / "02" / "image_2" / "000001.png"))
    np.testing.assert_array_equal(sample["image"]["cur"], bgr[..., ::-1])
    bgr_next = cv2.imread(str(root / "sequences" / "02" / "image_2" / "000002.png"))
    np.testing.assert_array_equal(sample["image"]["next"], bgr_next[..., ::-1])
    assert sample["time"] == pytest.approx(0.1036117)
    np.testing.assert_allclose(
        sample["K"], [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]]
    )
    assert sample["P"][0, 3] == pytest.approx(45.38225)
    calib = ko.read_calib(root / "sequences" / "02" / "calib.txt")
    assert sorted(calib) == ["P0", "P1", "P2", "P3"]
    # PROVENANCE: grey baseline 0.537 m (P1).
    assert -calib["P1"][0, 3] / calib["P1"][0, 0] == pytest.approx(0.537, abs=1e-3)
    np.testing.assert_allclose(
        ko.read_times(root / "sequences" / "02" / "times.txt")[:2], [0.0, 0.1036117]
    )


def test_relative_poses_match_the_known_motion(root):
    rows = np.loadtxt(root / "poses" / "02.txt")  # independent of the reader
    T_w = np.tile(np.eye(4), (5, 1, 1))
    T_w[:, :3] = rows.reshape(5, 3, 4)
    np.testing.assert_allclose(ko.read_poses(root / "poses" / "02.txt"), T_w)

    seq = ko.KittiOdometrySequence(root, "02", filter_static=False, load_images=False)
    assert seq[0]["image"] == {}
    for i, t in enumerate(seq.frames):
        sample = seq[i]
        for name, s in (("prev", t - 1), ("next", t + 1)):
            T_src_tgt = sample["T_src_tgt"][name]
            np.testing.assert_allclose(T_src_tgt @ sample["T_tgt_src"][name], np.eye(4), atol=1e-12)
            # cam0 relative pose from the raw rows; cam2 only shifts it by the 6 cm rig offset.
            T_c0 = np.linalg.inv(T_w[s]) @ T_w[t]
            np.testing.assert_allclose(T_src_tgt[:3, :3], T_c0[:3, :3], atol=1e-12)
            np.testing.assert_allclose(T_src_tgt[:3, 3], T_c0[:3, 3], atol=5e-4)
            # PROVENANCE: about 1.52 m forward per frame; the next frame sits ahead (z > 0).
            forward = sample["T_tgt_src"][name][2, 3]
            assert abs(forward) == pytest.approx(1.52, abs=0.02)
            assert np.sign(forward) == (1 if name == "next" else -1)
    # Frame 0 -> 1: 1.53 m (PROVENANCE), from the reader's poses in the cam2 frame.
    assert seq.relative_pose(1, 0)[2, 3] == pytest.approx(1.529, abs=2e-3)


def test_stereo_source_and_rig_offsets(root):
    seq = ko.KittiOdometrySequence(root, 2, stereo=True, filter_static=False)
    sample = seq[1]
    assert sample["image"]["stereo"].shape == (376, 1241, 3)
    T_tgt_src = sample["T_tgt_src"]["stereo"]
    np.testing.assert_allclose(T_tgt_src[:3, :3], np.eye(3))
    # cam3 sits about 0.53 m to the right of cam2 (x right).
    assert T_tgt_src[0, 3] == pytest.approx(0.533, abs=2e-3)
    # Projecting a point with P3 equals K3 applied to the point moved by the stereo pose.
    calib = seq.calib
    X_c0 = np.array([1.0, 0.5, 12.0, 1.0])
    X_c2 = seq.T_cam_cam0 @ X_c0
    x = calib["P3"][:, :3] @ (sample["T_src_tgt"]["stereo"] @ X_c2)[:3]
    x_ref = calib["P3"] @ X_c0
    np.testing.assert_allclose(x[:2] / x[2], x_ref[:2] / x_ref[2], atol=1e-9)
    right = ko.KittiOdometrySequence(
        root, 2, camera="image_3", filter_static=False, load_images=False
    )
    np.testing.assert_allclose(right.K, calib["P3"][:, :3])


def test_static_frames_are_filtered(root, tmp_path):
    out = _copy(root, tmp_path)
    poses_path = out / "poses" / "02.txt"
    lines = poses_path.read_text().splitlines()
    lines[3] = lines[2]  # frame 3 = frame 2: the car stands still between them
    poses_path.write_text("\n".join(lines) + "\n")
    kept = ko.KittiOdometrySequence(out, 2, load_images=False)
    np.testing.assert_array_equal(kept.frames, [1])  # 2 has a static next, 3 a static prev
    everything = ko.KittiOdometrySequence(out, 2, filter_static=False, load_images=False)
    np.testing.assert_array_equal(everything.frames, [1, 2, 3])
    only_next = ko.KittiOdometrySequence(out, 2, frame_offsets=(1,), load_images=False)
    np.testing.assert_array_equal(only_next.frames, [0, 1, 3])
    # The threshold: 0.03 m by default; a huge threshold drops every frame.
    assert len(ko.KittiOdometrySequence(out, 2, static_threshold=10.0, load_images=False)) == 0
    static = ko.static_frames(np.asarray(everything.T_world_cam), (-1, 1))
    np.testing.assert_array_equal(static, [False, False, True, True, False])


@pytest.mark.parametrize(
    ("line_no", "text", "match"),
    [
        (3, "1 0 0 0 0 1 0 0 0 0 1", "expected 12 values"),
        (4, "1 0 0 0 0 1 0 0 0 0 1 x", "non-numeric"),
        (2, "1 0 0 0 0 1 0 0 0 0 1 nan", "non-finite"),
        (5, "2 0 0 0 0 1 0 0 0 0 1 0", "not a rotation"),
        (3, "", "expected 12 values"),
    ],
)
def test_malformed_poses_name_file_and_line(root, tmp_path, line_no, text, match):
    out = _copy(root, tmp_path)
    path = out / "poses" / "02.txt"
    _replace_line(path, line_no, text)
    with pytest.raises(LabelError, match=match) as info:
        ko.KittiOdometrySequence(out, 2)
    assert info.value.path == str(path)
    assert info.value.line == line_no
    assert f"{path}:{line_no}" in str(info.value)
    assert isinstance(info.value, FileFormatError)


@pytest.mark.parametrize(
    ("line_no", "text", "match"),
    [
        (3, "P2: 1 2 3", "expected 12 values"),
        (1, "P0 7.1e2 0 6e2 0 0 7.1e2 1.8e2 0 0 0 1 0", "KEY: values"),
        (2, "P1: 7.1e2 0 6e2 -3e2 0 7.1e2 1.8e2 0 0 0 1 zero", "non-numeric"),
        (4, "P3: -7.1e2 0 6e2 -3e2 0 7.1e2 1.8e2 0 0 0 1 0", "focal lengths"),
        (4, "P3: 7.1e2 0 6e2 -3e2 0 7.1e2 1.8e2 0 0 0 2 0", "third row"),
        (4, "P2: 7.1e2 0 6e2 -3e2 0 7.1e2 1.8e2 0 0 0 1 0", "duplicate"),
    ],
)
def test_malformed_calib_names_file_and_line(root, tmp_path, line_no, text, match):
    out = _copy(root, tmp_path)
    path = out / "sequences" / "02" / "calib.txt"
    _replace_line(path, line_no, text)
    with pytest.raises(CalibrationError, match=match) as info:
        ko.KittiOdometrySequence(out, 2)
    assert info.value.path == str(path)
    assert info.value.line == line_no
    assert f"{path}:{line_no}" in str(info.value)


def test_other_layout_errors(root, tmp_path):
    out = _copy(root, tmp_path)
    seq_dir = out / "sequences" / "02"
    calib = seq_dir / "calib.txt"
    calib.write_text("\n".join(calib.read_text().splitlines()[:3]) + "\n")
    with pytest.raises(CalibrationError, match="missing projection matrices") as info:
        ko.KittiOdometrySequence(out, 2)
    assert info.value.path == str(calib) and info.value.line is None

    out = _copy(root, tmp_path / "b")
    times = out / "sequences" / "02" / "times.txt"
    _replace_line(times, 3, "0.05")
    with pytest.raises(FileFormatError, match="backwards") as info:
        ko.KittiOdometrySequence(out, 2)
    assert info.value.line == 3
    _replace_line(times, 3, "0.2 0.3")
    with pytest.raises(FileFormatError, match="expected 1 value"):
        ko.KittiOdometrySequence(out, 2)

    out = _copy(root, tmp_path / "c")
    poses_path = out / "poses" / "02.txt"
    poses_path.write_text("\n".join(poses_path.read_text().splitlines()[:4]) + "\n")
    with pytest.raises(LabelError, match="4 poses but 5 images"):
        ko.KittiOdometrySequence(out, 2)
    poses_path.unlink()
    with pytest.raises(LabelError, match="not found"):
        ko.KittiOdometrySequence(out, 2)
    poses_path.write_text("")
    with pytest.raises(LabelError, match="empty"):
        ko.KittiOdometrySequence(out, 2)

    with pytest.raises(FileFormatError, match="image folder not found"):
        ko.KittiOdometrySequence(root, 2, camera="image_0")
    with pytest.raises(ValueError, match="camera"):
        ko.KittiOdometrySequence(root, 2, camera="image_9")
    with pytest.raises(ValueError, match="non-zero"):
        ko.KittiOdometrySequence(root, 2, frame_offsets=(0, 1))
    with pytest.raises(FileFormatError, match="image not found"):
        ko.read_image(tmp_path / "missing.png")
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(FileFormatError, match="cannot decode"):
        ko.read_image(tmp_path / "broken.png")
    seq = ko.KittiOdometrySequence(root, 2, load_images=False)
    with pytest.raises(IndexError):
        seq[len(seq)]


def test_frame_names():
    assert [ko.frame_name(o) for o in (-1, 1, 2, -3)] == ["prev", "next", "+2", "-3"]
    with pytest.raises(ValueError):
        ko.frame_name(0)


def test_nan_rotation_is_not_a_rotation(tmp_path):
    # The parser rejects non-finite values first; the check itself must not let NaN through.
    path = tmp_path / "poses" / "02.txt"
    R = np.eye(3)
    R[1, 2] = np.nan
    with pytest.raises(LabelError, match="not a rotation") as info:
        ko._check_pose_rotation(R, path, 4)
    assert info.value.path == str(path) and info.value.line == 4
