"""Tests of the shared posed-sequence base (index building, relative poses, sample assembly)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxvision3d.data import kitti360, kitti_odometry, kitti_raw, sequence
from jaxvision3d.data.sequence import PosedSequence
from jaxvision3d.errors import FileFormatError


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    T[:3, 3] = [x, 0.0, 2.0 * x]
    return T


class _Toy(PosedSequence):
    """An in-memory sequence: frame f has pose _pose(x[f]) and an image filled with f."""

    sample_fields = ("K", "name")

    def __init__(
        self,
        x,
        *,
        frame_offsets=(-1, 1),
        filter_static=True,
        static_threshold=0.03,
        stereo=False,
        load_images=True,
        shapes=None,
    ):
        self.frame_offsets = sequence.check_frame_offsets(frame_offsets)
        self.T_world_cam = np.stack([_pose(v, 0.1 * i) for i, v in enumerate(x)])
        self.K = np.diag([500.0, 500.0, 1.0])
        self.name = "toy"
        self.times = 0.1 * np.arange(len(x))
        self.image_paths = [f"toy/{i:03d}.png" for i in range(len(x))]
        self.stereo = stereo
        self.load_images = load_images
        self.shapes = shapes or {}
        self.T_partner_cam = np.eye(4)
        self.T_partner_cam[0, 3] = -0.5
        self._index_frames(
            range(len(x)), filter_static=filter_static, static_threshold=static_threshold
        )

    def load_image(self, frame):
        return np.full(self.shapes.get(frame, (2, 3, 3)), frame, np.uint8)

    def load_stereo_image(self, frame):
        return np.full((2, 3, 3), 100 + frame, np.uint8)


class _Sparse(_Toy):
    """Frames numbered 10, 11, 12, 14, 15 (13 has no pose), poses stored in that order."""

    FRAMES = (10, 11, 12, 14, 15)

    def __init__(self, x, **kw):
        self._row = {f: i for i, f in enumerate(self.FRAMES)}
        self.frame_offsets = sequence.check_frame_offsets(kw.pop("frame_offsets", (-1, 1)))
        self.T_world_cam = np.stack([_pose(v) for v in x])
        self.K = np.eye(3)
        self.name = "sparse"
        self.image_paths = {f: f"{f}.png" for f in self.FRAMES}
        self.shapes = {}
        self._index_frames(self.FRAMES, **kw)

    def pose(self, frame):
        return self.T_world_cam[self._row[frame]]


def test_index_needs_every_source_and_drops_static_targets():
    x = [0.0, 1.0, 2.0, 2.0, 3.0, 4.0, 4.01, 5.0]
    assert _Toy(x, filter_static=False).frames.tolist() == [1, 2, 3, 4, 5, 6]
    # 2 -> 3 and 5 -> 6 stand still (1 cm, 0 cm of x; z moves twice x).
    assert _Toy(x).frames.tolist() == [1, 4]
    assert _Toy(x, frame_offsets=(1,)).frames.tolist() == [0, 1, 3, 4, 6]
    assert _Toy(x, frame_offsets=(-2, 1)).frames.tolist() == [3, 4, 6]
    assert _Toy(x, frame_offsets=()).frames.tolist() == list(range(8))
    assert len(_Toy(x, static_threshold=100.0)) == 0
    seq = _Toy(x)
    assert seq.frames.dtype == np.int64
    # Dense readers: the same as dropping static_frames() among the frames with all sources.
    static = sequence.static_frames(seq.T_world_cam, (-1, 1))
    inside = np.arange(1, 7)
    assert seq.frames.tolist() == inside[~static[inside]].tolist()


def test_index_on_sparse_frame_numbers():
    x = [0.0, 1.0, 2.0, 3.0, 3.001]
    assert _Sparse(x, filter_static=False, static_threshold=0.03).frames.tolist() == [11]
    assert _Sparse(
        x, frame_offsets=(1,), filter_static=True, static_threshold=0.03
    ).frames.tolist() == [10, 11]
    assert _Sparse(
        x, frame_offsets=(2,), filter_static=False, static_threshold=0.03
    ).frames.tolist() == [10, 12]


def test_sample_layout_and_poses():
    x = [0.0, 1.0, 2.5, 4.0, 6.0]
    seq = _Toy(x, frame_offsets=(-1, 2), stereo=True)
    assert seq.frames.tolist() == [1, 2]
    s = seq[1]
    assert list(s) == [
        "frame",
        "time",
        "K",
        "name",
        "T_world_cam",
        "T_src_tgt",
        "T_tgt_src",
        "image",
    ]
    assert s["frame"] == 2 and s["time"] == pytest.approx(0.2) and s["name"] == "toy"
    assert s["K"] is not seq.K and np.array_equal(s["K"], seq.K)
    assert s["T_world_cam"] is not seq.T_world_cam[2]
    np.testing.assert_array_equal(s["T_world_cam"], seq.T_world_cam[2])
    assert list(s["T_src_tgt"]) == ["prev", "+2", "stereo"]
    assert sorted(s["image"]) == ["+2", "cur", "prev", "stereo"]
    assert s["image"]["+2"][0, 0, 0] == 4 and s["image"]["stereo"][0, 0, 0] == 102
    for name, src in (("prev", 1), ("+2", 4)):
        expected = np.linalg.inv(seq.T_world_cam[src]) @ seq.T_world_cam[2]
        np.testing.assert_allclose(s["T_src_tgt"][name], expected, atol=1e-12)
        np.testing.assert_allclose(s["T_src_tgt"][name], seq.relative_pose(2, src), atol=0)
        np.testing.assert_allclose(
            s["T_src_tgt"][name] @ s["T_tgt_src"][name], np.eye(4), atol=1e-12
        )
    np.testing.assert_array_equal(s["T_src_tgt"]["stereo"], seq.T_partner_cam)
    assert s["T_src_tgt"]["stereo"] is not seq.T_partner_cam
    assert s["T_tgt_src"]["stereo"][0, 3] == 0.5
    # Negative indices count from the end; out of range raises.
    assert seq[-1]["frame"] == 2
    with pytest.raises(IndexError, match="out of range for 2 frames"):
        seq[2]
    with pytest.raises(IndexError):
        seq[-3]


def test_geometry_only_and_image_shape_check():
    x = [0.0, 1.0, 2.0, 3.0]
    assert _Toy(x, load_images=False)[0]["image"] == {}
    seq = _Toy(x, shapes={3: (2, 4, 3)})
    seq[0]  # frames 0..2 agree
    with pytest.raises(FileFormatError, match="images of frame 2 differ in size") as e:
        seq[1]
    assert e.value.path == "toy/002.png"
    seq.check_image_shapes = False
    assert seq[1]["image"]["next"].shape == (2, 4, 3)


def test_extras_hook():
    class WithExtras(_Toy):
        def _add_extras(self, sample, frame):
            sample["extra"] = frame * 10

    s = WithExtras([0.0, 1.0, 2.0])[0]
    assert list(s)[-2:] == ["image", "extra"] and s["extra"] == 10


def test_inverse_hooks_and_helpers():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 3))
    R = np.stack([_pose(0.0, v)[:3, :3] for v in a[:, 0]])
    T = sequence.homogeneous(R, a)
    assert T.shape == (5, 4, 4)
    np.testing.assert_array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (5, 1)))
    np.testing.assert_allclose(sequence.rigid_inverse(T), np.linalg.inv(T), atol=1e-12)
    np.testing.assert_array_equal(sequence.inverse(T), np.linalg.inv(T))
    # The KITTI odometry reader keeps the general inverse, the others the rigid one.
    assert kitti_odometry.KittiOdometrySequence._invert is sequence.inverse
    assert kitti_raw.KittiRawDrive._invert is sequence.rigid_inverse
    assert kitti360.Kitti360Drive._invert is sequence.rigid_inverse
    assert sequence.check_frame_offsets([-1, 2.0]) == (-1, 2)
    for bad in ((0, 1), (1, 1)):
        with pytest.raises(ValueError, match="distinct and non-zero"):
            sequence.check_frame_offsets(bad)
    assert [sequence.frame_name(o) for o in (-1, 1, 3, -2)] == ["prev", "next", "+3", "-2"]
    with pytest.raises(ValueError):
        sequence.frame_name(0)


def test_readers_share_one_implementation():
    for reader in (
        kitti_odometry.KittiOdometrySequence,
        kitti_raw.KittiRawDrive,
        kitti360.Kitti360Drive,
    ):
        assert issubclass(reader, PosedSequence)
        assert "__getitem__" not in vars(reader) and "__len__" not in vars(reader)
    for module in (kitti_odometry, kitti_raw):
        assert module.frame_name is sequence.frame_name
        assert module.read_image is sequence.read_image
        assert module.static_frames is sequence.static_frames
    assert kitti360.read_image is sequence.read_image
