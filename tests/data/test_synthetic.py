"""Tests of the procedural driving world (jaxvision3d.data.synthetic).

The references are independent of the renderer: the analytic ground depth, the scene's own boxes
(every rendered point must lie on one), ``geometry.boxes3d.project_box`` for the labels,
``geometry.cameras.Pinhole.scaled`` for the presets, stereo and temporal re-projection with the
written calibration and poses (``geometry.warp``), and the project's KITTI readers for the files.
"""

from __future__ import annotations

import pathlib

import cv2
import numpy as np
import pytest

from jaxvision3d.data import kitti, kitti_odometry
from jaxvision3d.data import synthetic as S
from jaxvision3d.data.synthetic import __main__ as cli
from jaxvision3d.data.synthetic.labels import boxes_in_camera
from jaxvision3d.data.synthetic.noise import NoiseTexture
from jaxvision3d.errors import CameraParameterError, FileFormatError, Jaxvision3dError

SEED = 3
RIG = S.camera_preset("kitti", height=96, width=320)
TINY = S.camera_preset("kitti", height=64, width=192)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ix = np.maximum(0, np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]))
    iy = np.maximum(0, np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]))
    inter = ix * iy
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    return inter / (area(a) + area(b) - inter)


@pytest.fixture(scope="module")
def frames() -> list[S.ObjectFrame]:
    return [S.render_object_frame(i, seed=SEED, rig=RIG) for i in range(8)]


@pytest.fixture(scope="module")
def object_dir(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("object")
    S.write_object_dataset(out, num_frames=3, seed=SEED, rig=TINY)
    return out


SEQ_FRAMES = 4


@pytest.fixture(scope="module")
def sequence_dir(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("sequence")
    S.write_sequence_dataset(out, num_frames=SEQ_FRAMES, seed=SEED, rig=RIG, vo_points=200)
    return out


# =====================================================================================
# Cameras
# =====================================================================================
def test_presets_scale_like_pinhole_scaled():
    from jaxvision3d.geometry import cameras

    base = S.PRESETS["kitti"]
    rig = S.camera_preset("kitti", height=192, width=640)
    ref = cameras.Pinhole(base.fx, base.fy, base.cx, base.cy).scaled(640 / 1242, 192 / 375)
    np.testing.assert_allclose(
        [rig.fx, rig.fy, rig.cx, rig.cy],
        [float(ref.fx), float(ref.fy), float(ref.cx), float(ref.cy)],
        rtol=1e-6,
    )
    np.testing.assert_allclose(rig.P(2)[:, :3], np.asarray(rig.camera().K), rtol=1e-6)
    # P3 = K [I | (-B, 0, 0)] (KITTI's sign): the right camera sits B to the right.
    assert rig.P(3)[0, 3] == pytest.approx(-rig.fx * 0.54)
    np.testing.assert_allclose(kitti_odometry.rig_extrinsic_from_P(rig.P(3))[:3, 3], [-0.54, 0, 0])
    assert (rig.P(0) == rig.P(2)).all() and (rig.P(1) == rig.P(3)).all()
    # One side given: the aspect ratio is kept.
    r = S.camera_preset("nuscenes_front", height=450)
    assert (r.height, r.width) == (450, 800) and r.mount_height == 1.51
    assert S.camera_preset("wide").mount_height == 1.5


def test_bad_inputs_raise_typed_errors(tmp_path):
    with pytest.raises(CameraParameterError, match="unknown camera preset"):
        S.camera_preset("pinhole_xyz")
    with pytest.raises(CameraParameterError):
        S.camera_preset("kitti", height=1)
    with pytest.raises(CameraParameterError):
        S.CameraRig("x", 10, 10, -1.0, 1.0, 0.0, 0.0)
    for kwargs in (
        {"num_frames": 0},
        {"num_frames": -2},
        {"num_frames": 2, "workers": 0},
        {"num_frames": 1, "val_fraction": 1.5},
    ):
        with pytest.raises(Jaxvision3dError):
            S.write_object_dataset(tmp_path, rig=TINY, **kwargs)
    for kwargs in (
        {"num_frames": 1, "vo_points": -1},
        {"num_frames": 1, "num_sequences": 0},
        {"num_frames": 1, "vo_noise": -0.1},
        {"num_frames": 1, "fps": 0.0},
    ):
        with pytest.raises(Jaxvision3dError):
            S.write_sequence_dataset(tmp_path, rig=TINY, **kwargs)
    scene = S.object_scene(0, seed=0, rig=TINY)
    with pytest.raises(Jaxvision3dError, match="camera"):
        S.render_view(scene, TINY, camera=5)
    tilted = np.eye(4)
    tilted[:3, :3] = cv2.Rodrigues(np.array([0.1, 0.0, 0.0]))[0]
    with pytest.raises(Jaxvision3dError, match="level"):
        S.render_view(scene, TINY, T_world_cam=tilted)
    with pytest.raises(Jaxvision3dError, match="mounted"):
        S.render_view(scene, S.camera_preset("wide", height=32, width=64))
    with pytest.raises(Jaxvision3dError, match="class"):
        S.object_parts("Truck", (1, 1, 1), np.random.default_rng(0))
    with pytest.raises(FileFormatError):
        S.read_depth_png(tmp_path / "missing.png")


# =====================================================================================
# Rendering: determinism and exact geometry
# =====================================================================================
def test_deterministic_per_seed(frames):
    again = S.render_object_frame(2, seed=SEED, rig=RIG)
    np.testing.assert_array_equal(again.left.image, frames[2].left.image)
    np.testing.assert_array_equal(again.right.depth, frames[2].right.depth)
    assert S.format_label_lines(again.labels) == S.format_label_lines(frames[2].labels)
    other = S.render_object_frame(2, seed=SEED + 1, rig=RIG)
    assert not np.array_equal(other.left.image, frames[2].left.image)
    assert not np.array_equal(frames[1].left.image, frames[2].left.image)


def test_ground_depth_is_analytic(frames):
    for f in frames[:4]:
        v, u = np.nonzero(f.left.surface == 1)
        assert v.size > 0.2 * RIG.height * RIG.width
        expected = f.scene.mount_height * RIG.fy / (v - RIG.cy)
        np.testing.assert_allclose(f.left.depth[v, u], expected, rtol=2e-6)
        # The sky is above the horizon only, and has depth 0.
        sky = f.left.surface == 0
        assert np.all(np.nonzero(sky)[0] <= RIG.cy) and np.all(f.left.depth[sky] == 0)


def _camera_boxes(scene, view):
    """Every primitive of the scene in the view's camera frame: centre, half, yaw, owner."""
    prims = scene.primitives(view.time)
    R, p = view.T_world_cam[:3, :3], view.T_world_cam[:3, 3]
    theta = np.arctan2(R[0, 2], R[0, 0])
    return (prims.center - p) @ R, prims.half, prims.yaw - theta, prims.owner


def _surface_distance(points, center, half, yaw):
    """``(N, P)`` distance of points to the surfaces of oriented boxes."""
    d = points[:, None, :] - center[None]
    c, s = np.cos(yaw)[None], np.sin(yaw)[None]
    local = np.stack([c * d[..., 0] - s * d[..., 2], d[..., 1], s * d[..., 0] + c * d[..., 2]], -1)
    q = np.abs(local) - half[None]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return np.abs(outside + inside)


@pytest.mark.parametrize("camera", [2, 3])
def test_box_pixels_lie_on_box_surfaces(frames, camera):
    rng = np.random.default_rng(0)
    for f in frames[:3]:
        view = f.left if camera == 2 else f.right
        v, u = np.nonzero(view.surface >= 2)
        pick = rng.choice(v.size, min(v.size, 2500), replace=False)
        v, u = v[pick], u[pick]
        z = view.depth[v, u].astype(np.float64)
        pts = np.stack([(u - RIG.cx) / RIG.fx * z, (v - RIG.cy) / RIG.fy * z, z], -1)
        center, half, yaw, owner = _camera_boxes(f.scene, view)
        radius = np.linalg.norm(half, axis=1)
        near = (np.linalg.norm(center, axis=1) < 450) & (center[:, 2] + radius > 0)
        dist = _surface_distance(pts, center[near], half[near], yaw[near])
        best = np.argmin(dist, axis=1)
        assert np.all(dist[np.arange(len(pts)), best] <= 2e-6 * z + 1e-5)
        # ... and on a part of the object the instance mask names.
        inst = view.instance[v, u]
        obj = inst >= 0
        assert obj.sum() > 50
        assert np.mean(owner[near][best[obj]] == inst[obj]) > 0.999


def test_visibility_bookkeeping(frames):
    for f in frames[:4]:
        view = f.left
        counts = np.bincount(view.instance[view.instance >= 0], minlength=f.scene.num_objects)
        np.testing.assert_array_equal(counts, view.visible_pixels)
        assert np.all(view.amodal_pixels >= view.visible_pixels)
        seen = np.flatnonzero(view.visible_pixels)
        for o in seen[:10]:
            vv, uu = np.nonzero(view.instance == o)
            np.testing.assert_array_equal(
                view.visible_box[o],
                np.clip(
                    [uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5],
                    0,
                    [RIG.width - 1, RIG.height - 1] * 2,
                ),
            )


# =====================================================================================
# Labels
# =====================================================================================
def _label_boxes(labels, keep):
    return np.concatenate(
        [labels["location"], labels["dimensions"][:, [0, 1, 2]], labels["rotation_y"][:, None]], 1
    )[keep]


def test_labels_agree_with_projected_boxes(frames):
    from jaxvision3d.data.synthetic import render as R
    from jaxvision3d.geometry import boxes3d

    boxes, bboxes, part_iou = [], [], []
    for f in frames:
        L = f.labels
        keep = (L["name"] != "DontCare") & (L["occluded"] == 0) & (L["truncated"] < 0.05)
        keep &= (L["bbox"][:, 3] - L["bbox"][:, 1]) >= 20
        boxes.append(_label_boxes(L, keep))
        bboxes.append(L["bbox"][keep])
        center, half, yaw, owner = _camera_boxes(f.scene, f.left)
        for o, bb in zip(L["object_index"][keep], L["bbox"][keep], strict=True):
            m = owner == o
            rect, _ = R.box_rectangles(R._corners(center[m], half[m], yaw[m]), RIG.K, near=0.1)
            r = np.array([rect[:, 0].min(), rect[:, 1].min(), rect[:, 2].max(), rect[:, 3].max()])
            part_iou.append(_iou(r[None], bb[None])[0])
    proj, ok = boxes3d.project_box(
        RIG.P(2), np.concatenate(boxes), image_size=(RIG.height, RIG.width)
    )
    assert np.all(np.asarray(ok))
    box_iou = _iou(np.asarray(proj, np.float64), np.concatenate(bboxes))
    assert len(box_iou) >= 10
    # The visible-pixel box is the silhouette's rectangle up to the pixel grid ...
    assert min(part_iou) >= 0.9, sorted(part_iou)[:5]
    # ... and the projected 3D box is a little larger (cabins and riders are not boxes).
    assert np.median(box_iou) >= 0.85 and min(box_iou) >= 0.6, sorted(box_iou)[:5]


def test_label_fields(frames):
    from jaxvision3d.geometry import boxes3d

    occ, trunc, far, alphas = [], [], [], []
    for f in frames:
        L = f.labels
        real = L["name"] != "DontCare"
        assert set(L["name"][real]) <= set(S.CLASSES)
        np.testing.assert_allclose(L["location"][real, 1], f.scene.mount_height)
        alphas.append(
            np.stack([L["rotation_y"], L["location"][:, 0], L["location"][:, 2], L["alpha"]], -1)[
                real
            ]
        )
        for name, dims in zip(L["name"][real], L["dimensions"][real], strict=True):
            lo, hi = np.array(S.CLASS_DIMS[name][2]), np.array(S.CLASS_DIMS[name][3])
            assert np.all(dims >= lo - 1e-9) and np.all(dims <= hi + 1e-9)
        # 3D boxes are the scene's boxes in the camera frame.
        ref = boxes_in_camera(
            f.scene.object_boxes(0.0)[L["object_index"][real]], f.left.T_world_cam
        )
        np.testing.assert_allclose(_label_boxes(L, real), ref)
        dc = ~real
        assert np.all(L["occluded"][dc] == -1) and np.all(L["location"][dc] == -1000)
        assert np.all((L["bbox"][:, 0] >= 0) & (L["bbox"][:, 2] <= RIG.width - 1))
        occ += list(L["occluded"][real])
        trunc += list(L["truncated"][real])
        far += list(L["location"][real, 2])
    alphas = np.concatenate(alphas)
    ref = np.asarray(boxes3d.ry_to_alpha(alphas[:, 0], alphas[:, 1], alphas[:, 2]))
    d = np.mod(ref - alphas[:, 3] + np.pi, 2 * np.pi) - np.pi
    assert np.all(np.abs(d) < 1e-5)
    occ, trunc, far = np.array(occ), np.array(trunc), np.array(far)
    # Occluded, truncated and far objects all occur, as in KITTI.
    assert {0, 1, 2} <= set(occ.tolist())
    assert np.all((trunc >= 0) & (trunc <= 1)) and np.any(trunc > 0.2)
    assert far.max() > 40 and far.min() < 15


def test_truncation_and_occlusion_definitions(frames):
    from jaxvision3d.geometry import boxes3d

    f = frames[0]
    L = f.labels
    real = np.flatnonzero(L["name"] != "DontCare")
    boxes = _label_boxes(L, real)
    full, _ = boxes3d.project_box(RIG.P(2), boxes)
    clip, _ = boxes3d.project_box(RIG.P(2), boxes, image_size=(RIG.height, RIG.width))
    full, clip = np.asarray(full, np.float64), np.asarray(clip, np.float64)
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    in_front = boxes[:, 2] - 0.5 * np.hypot(boxes[:, 4], boxes[:, 5]) > 0.2
    np.testing.assert_allclose(
        L["truncated"][real][in_front], (1 - area(clip) / area(full))[in_front], atol=1e-4
    )
    frac = L["visible_fraction"][real]
    levels = np.digitize(frac, [0.1, 0.5, 0.9])  # 0: < 0.1 ... 3: >= 0.9
    np.testing.assert_array_equal(L["occluded"][real], 3 - levels)


# =====================================================================================
# Stereo
# =====================================================================================
def test_stereo_pair_is_consistent(frames):
    errors, baseline = [], []
    for f in frames[:4]:
        z = f.left.depth.astype(np.float64)
        v, u = np.mgrid[0 : RIG.height, 0 : RIG.width]
        disp = np.where(z > 0, RIG.fx * RIG.baseline / np.where(z > 0, z, 1.0), 0.0)
        ur = (u - disp).astype(np.float32)
        vr = v.astype(np.float32)
        warped = cv2.remap(f.right.image, ur, vr, cv2.INTER_LINEAR).astype(np.float64)
        zr = cv2.remap(f.right.depth, ur, vr, cv2.INTER_NEAREST)
        # Right-view depth agrees where the point is not occluded in the right image.
        ok = (z > 0) & (ur >= 0) & (ur <= RIG.width - 1) & (np.abs(zr - z) < 0.01 * z)
        assert ok.mean() > 0.4
        err = np.abs(warped - f.left.image)[ok].mean()
        errors.append(err)
        baseline.append(np.abs(f.right.image.astype(np.float64) - f.left.image)[ok].mean())
        # The labels' boxes project into the right image shifted by fx B / z (P3).
        L = f.labels
        real = L["name"] != "DontCare"
        pts = L["location"][real]
        hom2 = pts @ RIG.P(2)[:, :3].T + RIG.P(2)[:, 3]
        hom3 = pts @ RIG.P(3)[:, :3].T + RIG.P(3)[:, 3]
        np.testing.assert_allclose(
            hom3[:, 0] / hom3[:, 2], hom2[:, 0] / hom2[:, 2] - RIG.fx * RIG.baseline / pts[:, 2]
        )
    assert np.mean(errors) < 4.0, errors  # grey levels
    assert np.mean(errors) < 0.3 * np.mean(baseline), (errors, baseline)


# =====================================================================================
# Files: object layout
# =====================================================================================
def test_object_files_parse_with_kitti_readers(object_dir):
    root = object_dir / "training"
    for sub in ("image_2", "image_3", "label_2", "calib", "depth_2", "velodyne"):
        assert len(list((root / sub).iterdir())) == 3, sub
    train = kitti.read_split_file(object_dir / "ImageSets" / "train.txt")
    val = kitti.read_split_file(object_dir / "ImageSets" / "val.txt")
    assert sorted(train + val) == ["000000", "000001", "000002"]
    assert kitti.read_split_file(object_dir / "ImageSets" / "trainval.txt") == sorted(train + val)
    for i in range(3):
        name = f"{i:06d}"
        frame = S.render_object_frame(i, seed=SEED, rig=TINY)
        calib = kitti.read_calib_file(root / "calib" / f"{name}.txt")
        for k in range(4):
            np.testing.assert_allclose(calib.P(k), TINY.P(k), rtol=1e-11)
        np.testing.assert_array_equal(calib.R0_rect, np.eye(3))
        np.testing.assert_allclose(calib.Tr_velo_to_cam, S.TR_VELO_TO_CAM)
        np.testing.assert_allclose(calib.Tr_imu_to_velo, S.TR_IMU_TO_VELO)
        objs = kitti.read_label_file(root / "label_2" / f"{name}.txt")
        L = frame.labels
        assert list(objs.name) == list(L["name"])
        np.testing.assert_allclose(objs.location, L["location"], atol=0.0051)
        np.testing.assert_allclose(objs.bbox, L["bbox"], atol=0.0051)
        np.testing.assert_array_equal(objs.occluded, L["occluded"])
        image = kitti_odometry.read_image(root / "image_2" / f"{name}.png")
        np.testing.assert_array_equal(image, frame.left.image)
        np.testing.assert_array_equal(
            kitti_odometry.read_image(root / "image_3" / f"{name}.png"), frame.right.image
        )
        depth = S.read_depth_png(root / "depth_2" / f"{name}.png")
        ok = (frame.left.depth > 0) & (frame.left.depth < 255)
        np.testing.assert_allclose(depth[ok], frame.left.depth[ok], atol=1 / 512 + 1e-6)
        assert np.all(depth[frame.left.depth == 0] == 0)
        # LiDAR points: back through Tr_velo_to_cam and P2 onto their pixels and depths.
        pts = kitti.read_velodyne(root / "velodyne" / f"{name}.bin")
        assert pts.shape[0] > 100
        cam = pts[:, :3].astype(np.float64) @ calib.T_rect_velo[:3, :3].T + calib.T_rect_velo[:3, 3]
        hom = cam @ calib.P2[:, :3].T + calib.P2[:, 3]
        uv = hom[:, :2] / hom[:, 2:]
        np.testing.assert_allclose(uv, np.round(uv), atol=1e-3)
        u, v = np.round(uv).astype(int).T
        np.testing.assert_allclose(cam[:, 2], frame.left.depth[v, u], rtol=1e-5)
        assert len(np.unique(v)) <= 64
        assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))


def test_cli_writes_layout_and_is_deterministic(tmp_path):
    args = ["--num-frames", "2", "--seed", "5", "--height", "48", "--width", "160"]
    assert cli.main(["object", "--out", str(tmp_path / "a"), *args]) == 0
    assert cli.main(["object", "--out", str(tmp_path / "b"), *args, "--workers", "2"]) == 0
    files = sorted(
        p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file()
    )
    expected = {
        f"training/{d}/00000{i}.{e}"
        for i in range(2)
        for d, e in (
            ("image_2", "png"),
            ("image_3", "png"),
            ("label_2", "txt"),
            ("calib", "txt"),
            ("depth_2", "png"),
            ("velodyne", "bin"),
        )
    }
    expected |= {f"ImageSets/{s}.txt" for s in ("train", "val", "trainval")}
    expected |= {"manifest.json"}  # the completion manifest (parameters without --workers)
    assert {str(p) for p in files} == expected
    for p in files:  # identical with two worker processes
        assert (tmp_path / "a" / p).read_bytes() == (tmp_path / "b" / p).read_bytes(), p
    image = cv2.imread(str(tmp_path / "a" / "training" / "image_2" / "000000.png"))
    assert image.shape == (48, 160, 3)
    assert (
        cli.main(
            [
                "sequence",
                "--out",
                str(tmp_path / "s"),
                "--num-frames",
                "2",
                "--height",
                "32",
                "--width",
                "96",
                "--camera",
                "wide",
            ]
        )
        == 0
    )
    assert (tmp_path / "s" / "poses" / "00.txt").is_file()
    for bad in (
        ["object", "--out", "x", "--num-frames", "0"],
        ["cubes", "--out", "x", "--num-frames", "1"],
        ["object", "--out", "x", "--num-frames", "1", "--camera", "fisheye9"],
        ["object", "--out", "x", "--num-frames", "1", "--height", "-4"],
        ["sequence", "--out", "x", "--num-frames", "1", "--vo-noise", "-1"],
        ["object", "--num-frames", "1"],
        ["object", "--out", "x", "--num-frames", "1", "--camera", "kitti360_fisheye"],
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main(bad)
        assert exc.value.code == 2


# =====================================================================================
# Files: odometry layout
# =====================================================================================
def test_sequence_files_parse_with_odometry_reader(sequence_dir):
    seq = kitti_odometry.KittiOdometrySequence(sequence_dir, 0, stereo=True, filter_static=False)
    assert len(seq) == SEQ_FRAMES - 2  # targets with both neighbours
    np.testing.assert_allclose(seq.T_world_cam0[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(seq.P, RIG.P(2), rtol=1e-11)
    times = kitti_odometry.read_times(sequence_dir / "sequences" / "00" / "times.txt")
    np.testing.assert_allclose(times, np.arange(SEQ_FRAMES) / 10.0)
    T = seq.T_world_cam0
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * 10.0
    assert np.all((step > 3.0) & (step < 15.0))  # m/s
    np.testing.assert_allclose(T[:, 1, :], np.tile([0, 1, 0, 0], (SEQ_FRAMES, 1)), atol=1e-9)
    sample = seq[0]
    assert sample["image"]["cur"].shape == (RIG.height, RIG.width, 3)
    np.testing.assert_allclose(sample["T_src_tgt"]["stereo"][:3, 3], [-RIG.baseline, 0, 0])
    assert sample["T_tgt_src"]["next"][2, 3] > 0.3  # driving forward


def test_sequence_poses_agree_with_depth(sequence_dir):
    import jax.numpy as jnp

    from jaxvision3d.geometry import warp

    root = sequence_dir / "sequences" / "00"
    T = kitti_odometry.read_poses(sequence_dir / "poses" / "00.txt")
    scene = S.sequence_scene(0, seed=SEED, rig=RIG, num_frames=SEQ_FRAMES)
    cam = RIG.camera()
    errs, base = [], []
    for t in range(SEQ_FRAMES - 1):
        tgt = kitti_odometry.read_image(root / "image_2" / f"{t:06d}.png").astype(np.float32) / 255
        src = (
            kitti_odometry.read_image(root / "image_2" / f"{t + 1:06d}.png").astype(np.float32)
            / 255
        )
        depth = S.read_depth_png(root / "depth_2" / f"{t:06d}.png")
        view = S.render_view(scene, RIG, time=t / 10.0)
        np.testing.assert_array_equal((view.image.astype(np.float32) / 255), tgt)
        moving = np.isin(view.instance, np.flatnonzero(scene.obj_v != 0))
        moving = cv2.dilate(moving.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        T_src_tgt = np.linalg.inv(T[t + 1]) @ T[t]
        warped, valid = warp.warp_image(
            jnp.asarray(src), cam, cam, jnp.asarray(depth), jnp.asarray(T_src_tgt, jnp.float32)
        )
        err = np.abs(np.asarray(warped) - tgt).mean(-1)
        ident = np.abs(src - tgt).mean(-1)
        # Static surfaces away from depth edges (where bilinear sampling mixes two surfaces).
        lo, hi = cv2.erode(depth, np.ones((3, 3))), cv2.dilate(depth, np.ones((3, 3)))
        mask = np.asarray(valid) & (lo > 0) & (hi < 1.05 * lo) & ~moving
        assert mask.mean() > 0.25
        errs.append((err[mask].mean(), np.median(err[mask])))
        base.append((ident[mask].mean(), np.median(ident[mask])))
    errs, base = np.array(errs), np.array(base)
    # Re-projection with the written poses and depth explains the motion (errors in [0, 1]).
    assert np.all(errs[:, 0] < 0.012) and np.all(errs[:, 0] < 0.35 * base[:, 0]), (errs, base)
    assert np.all(errs[:, 1] < 0.005) and np.all(errs[:, 1] < 0.4 * base[:, 1]), (errs, base)


def test_vo_depth_is_sparse_and_noisy(sequence_dir):
    root = sequence_dir / "sequences" / "00"
    for t in range(SEQ_FRAMES):
        vo = S.read_depth_png(root / "vo_depth_2" / f"{t:06d}.png")
        gt = S.read_depth_png(root / "depth_2" / f"{t:06d}.png")
        ok = vo > 0
        assert 20 <= ok.sum() <= 200
        assert np.all(gt[ok] > 0) and np.all(gt[ok] < 80.01)
        ratio = np.log(vo[ok] / gt[ok])
        assert 0.02 < ratio.std() < 0.08 and np.abs(ratio).max() < 6 * 0.05 + 0.01
    # Without noise the sparse depths are the dense ones.
    view = S.render_view(S.sequence_scene(0, seed=SEED, rig=RIG, num_frames=2), RIG)
    exact = S.vo_depth(view, num_points=100, noise=0.0, rng=np.random.default_rng(0))
    ok = exact > 0
    assert ok.sum() > 20
    np.testing.assert_array_equal(exact[ok], view.depth[ok])


# =====================================================================================
# Textures
# =====================================================================================
def test_noise_texture_is_periodic_and_antialiased():
    tex = NoiseTexture(np.random.default_rng(0), size=64)
    u = np.linspace(0, 200, 2001, dtype=np.float32)
    v = np.full_like(u, 7.3)
    a = tex.sample(u, v, 0.5)
    np.testing.assert_allclose(tex.sample(u + 64, v - 128, 0.5), a, atol=1e-3)
    assert 0.6 < a.std() < 1.4
    assert np.abs(np.diff(a)).max() < 0.5  # continuous across the tile border
    # Large footprints average the noise away (mip-mapping), instead of aliasing.
    assert tex.sample(u, v, 40.0).std() < 0.35 * a.std()


# =====================================================================================
# Fisheye (Mei unified model)
# =====================================================================================
def test_fisheye_sequence_geometry(tmp_path):
    import jax
    import jax.numpy as jnp

    from jaxvision3d.geometry import cameras

    rig = S.camera_preset("kitti360_fisheye", height=64, width=64)
    with pytest.raises(CameraParameterError):
        S.render_object_frame(0, rig=rig)
    S.write_sequence_dataset(tmp_path, num_frames=2, seed=1, rig=rig, vo_points=20)
    cam, size = cameras.read_kitti360_yaml(tmp_path / "calibration" / "image_02.yaml")
    assert size == (64, 64)
    np.testing.assert_allclose(
        [float(cam.fx), float(cam.xi), float(cam.k2), float(cam.cy)],
        [rig.fx, rig.xi, rig.k2, rig.cy],
        rtol=1e-6,
    )
    distance = S.read_depth_png(tmp_path / "sequences" / "00" / "distance_2" / "000000.png")
    scene = S.sequence_scene(0, seed=1, rig=rig, num_frames=2)
    view = S.render_view(scene, rig)
    # The ego car's body (painted at the image bottom) has no distance: compare elsewhere.
    body = S.ego_vehicle_region(rig)
    ok = (view.distance < 255) & ~body
    np.testing.assert_allclose(distance[ok], view.distance[ok], atol=1 / 512 + 1e-6)
    assert body.any() and not distance[body].any()
    with jax.enable_x64(True):
        mei = rig.camera()
        grid = cameras.pixel_grid(64, 64, dtype=jnp.float64)
        rays, valid = mei.unproject(grid)
        rays, valid = np.asarray(rays), np.asarray(valid)
        hit = view.surface > 0
        assert np.all(valid[hit]) and np.all(view.image[~valid] == 0)
        pts = rays * view.distance[..., None].astype(np.float64)
        # Ground points are on the ground and project back onto their pixels.
        g = view.surface == 1
        np.testing.assert_allclose(pts[g][:, 1], rig.mount_height, rtol=1e-6)
        back, ok = mei.project(jnp.asarray(pts[g]))
        assert np.all(np.asarray(ok))
        np.testing.assert_allclose(np.asarray(back), np.asarray(grid)[g], atol=1e-3)
    # Box pixels lie on box surfaces; z-depth = distance * ray z.
    b = view.surface >= 2
    center, half, yaw, _ = _camera_boxes(scene, view)
    dist = _surface_distance(pts[b], center, half, yaw).min(1)
    assert b.sum() > 50 and np.all(dist <= 2e-6 * view.distance[b] + 1e-5)
    np.testing.assert_allclose(view.depth[hit], np.maximum(pts[hit][:, 2], 0), rtol=1e-5, atol=1e-5)
