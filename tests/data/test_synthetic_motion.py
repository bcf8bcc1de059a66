"""Tests of the synthetic world's motion across the road and of the fisheye ego-vehicle mask.

References, none of them the generator's own bookkeeping:

* road coordinates of the written boxes by :meth:`Road.sd` (the lookup grid, not the generator's
  ``(s, d)``), and the heading of the boxes' finite-difference velocity;
* the rendered depth and instance ids, back-projected into the objects' boxes at the frame time;
* the true flow of every pixel from depth and the object poses at two times, and its distance to
  the epipolar line of the ego motion in plain NumPy (``x_src^T F x_tgt / |l|``, Hartley &
  Zisserman ch. 9), as in ``test_flow_masks.py``;
* the fisheye's image circle from ``CameraRig.rays`` (``MeiUnified.unproject``), the mask files
  read by ``kitti360.read_mask`` and ``cv2``, and an independent render of each frame.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jaxvision3d.data import kitti360, kitti_odometry
from jaxvision3d.data import synthetic as S
from jaxvision3d.data.synthetic import __main__ as cli
from jaxvision3d.data.synthetic.scene import rot_y
from jaxvision3d.errors import CameraParameterError

TINY = S.camera_preset("kitti", height=64, width=224)
FISH = S.camera_preset("kitti360_fisheye", height=64, width=64)
SEED = 6  # a two-lane road: lane changes and a crossing in view
FRAMES, FPS = 6, 10.0


@pytest.fixture(scope="module")
def scenes():
    kw = dict(seed=SEED, rig=TINY, num_frames=FRAMES, fps=FPS)
    return S.sequence_scene(0, **kw), S.sequence_scene(0, crossing=True, **kw)


def _road_d(scene, t: float) -> np.ndarray:
    """``d`` of the boxes' bottom centres at ``t`` from the road's lookup grid."""
    loc = scene.object_boxes(t)[:, :3]
    return scene.road.sd(loc[:, 0], loc[:, 2])[1].astype(np.float64)


def _misalignment(scene, idx, t: float) -> np.ndarray:
    """Angle from the boxes' yaw to the direction of their velocity (central differences)."""
    a, b = scene.object_boxes(t - 1e-3)[idx], scene.object_boxes(t + 1e-3)[idx]
    heading = np.arctan2(-(b[:, 2] - a[:, 2]), b[:, 0] - a[:, 0])  # KITTI ry of the motion
    return np.angle(np.exp(1j * (heading - scene.object_boxes(t)[idx, 6])))


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _epipolar_distance(scene, view_t, view_s, K):
    """Distances (px) of the true correspondences ``view_t -> view_s`` to their epipolar lines."""
    H, W = view_t.depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    xt = np.stack([u, v, np.ones_like(u)], -1)
    T_w_t = view_t.T_world_cam
    Xw = (xt @ np.linalg.inv(K).T * view_t.depth[..., None]) @ T_w_t[:3, :3].T + T_w_t[:3, 3]
    loc_t, ry_t = scene.object_poses(view_t.time)
    loc_s, ry_s = scene.object_poses(view_s.time)
    for o in np.unique(view_t.instance[view_t.instance >= 0]):
        m = view_t.instance == o  # object frame at t -> world at the source time
        Xw[m] = ((Xw[m] - loc_t[o]) @ rot_y(ry_t[o])) @ rot_y(ry_s[o]).T + loc_s[o]
    T_s_t = np.linalg.inv(view_s.T_world_cam) @ T_w_t
    T_s_w = np.linalg.inv(view_s.T_world_cam)
    Xs = Xw @ T_s_w[:3, :3].T + T_s_w[:3, 3]
    xs = Xs @ K.T
    xs = xs / np.where(np.abs(xs[..., 2:]) < 1e-9, 1e-9, xs[..., 2:])
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ _skew(T_s_t[:3, 3]) @ T_s_t[:3, :3] @ Kinv
    lines = xt @ F.T
    d = np.abs(np.sum(xs * lines, -1)) / np.linalg.norm(lines[..., :2], axis=-1)
    return d, (view_t.depth > 0) & (Xs[..., 2] > 0.1)


# =====================================================================================
# Motion across the road
# =====================================================================================
def test_crossing_users_move_across_and_boxes_follow(scenes):
    base, sc = scenes
    assert base.lateral is None and sc.lateral is not None
    lateral = sc.lateral.offset != 0
    cars = np.isin(sc.class_names(), ["Car", "Van"])
    crossers = lateral & (sc.obj_v == 0)  # pedestrians / cyclists crossing the road
    changers = lateral & cars & (sc.obj_v != 0)  # lane changes
    assert crossers.sum() >= 1 and changers.sum() >= 1
    assert set(sc.class_names()[crossers]) <= {"Pedestrian", "Cyclist"}
    assert np.array_equal(sc.is_moving, (sc.obj_v != 0) | lateral)
    # Lane changes by one lane width, crossings from kerb to kerb.
    np.testing.assert_allclose(np.abs(sc.lateral.offset[changers]), sc.road.lane_width)
    assert np.all(np.abs(sc.lateral.offset[crossers]) > 2 * sc.road.half_width)

    t0, t1 = 0.0, (FRAMES - 1) / FPS
    dd = _road_d(sc, t1) - _road_d(sc, t0)
    moved = np.abs(dd) > 0.05
    assert moved[crossers].any() and moved[changers].any()
    assert not moved[~lateral].any()
    # The boxes move as the scene's own (s, d) say (the lookup grid is exact to millimetres).
    sd1 = sc.object_sd(t1)[1] - sc.object_sd(t0)[1]
    np.testing.assert_allclose(dd, sd1, atol=0.01)
    # Lateral speed of the crossing users within 0.9-2.7 m/s at some frame (accelerating phases
    # are slower).
    speeds = [np.abs(_road_d(sc, t + 0.1) - _road_d(sc, t))[crossers] / 0.1 for t in (0, 0.2, 0.4)]
    assert 0.9 < np.max(speeds) < 2.7
    # Heading of the lane-changing cars = direction of their velocity (finite differences), up
    # to the generator's yaw noise (that of the same car without crossing, driving along).
    n = base.num_objects
    idx = np.flatnonzero(changers[:n])
    for t in (0.0, 0.25, 0.5):
        turn = np.abs(sc.object_boxes(t)[idx, 6] - base.object_boxes(t)[idx, 6])
        assert turn.max() > 0.02  # they do turn
        np.testing.assert_allclose(
            _misalignment(sc, idx, t), _misalignment(base, idx, t), atol=0.003
        )
    # The crossing users face across the road (KITTI ry vs the road's direction).
    rel = sc.object_boxes(0.0)[crossers, 6] - sc.road.ry(sc.object_sd(0.0)[0][crossers])
    np.testing.assert_allclose(np.abs(np.sin(rel)), 1.0, atol=0.02)

    # Without crossing nobody moves across; the scene is that of crossing=True without them.
    dd0 = _road_d(base, t1) - _road_d(base, t0)
    assert np.abs(dd0).max() < 0.01
    assert sc.num_objects == n + crossers.sum()  # nobody left out in this short sequence
    keep = ~lateral[:n]
    for t in (0.0, t1):
        np.testing.assert_array_equal(sc.object_boxes(t)[:n][keep], base.object_boxes(t)[keep])


# Seed 6: a lane change 13 m ahead (measured 10.7 px median, 15.8 px max off its lines over
# 0.5 s at 224 px width); seed 7: a cyclist crossing 26 m ahead (5.4 px median, 6.3 px max).
@pytest.mark.parametrize(
    ("seed", "classes"), [(SEED, ("Car", "Van")), (7, ("Pedestrian", "Cyclist"))]
)
def test_crossing_pixels_leave_the_epipolar_lines_and_lie_in_their_boxes(seed, classes):
    sc = S.sequence_scene(0, seed=seed, rig=TINY, num_frames=FRAMES, fps=FPS, crossing=True)
    K = TINY.P(2)[:, :3]
    t1 = (FRAMES - 1) / FPS
    v0 = S.render_view(sc, TINY, time=0.0)
    v1 = S.render_view(sc, TINY, time=t1)
    inst = v0.instance
    lateral = sc.lateral.offset != 0
    on_lateral = (inst >= 0) & lateral[np.maximum(inst, 0)]
    on_moving = (inst >= 0) & sc.is_moving[np.maximum(inst, 0)]
    d, valid = _epipolar_distance(sc, v0, v1, K)
    # Reference: static pixels lie on their epipolar lines.
    assert np.abs(d[valid & ~on_moving]).max() < 0.05
    off = valid & on_lateral & (d > 3.0)
    assert off.sum() >= 15, off.sum()
    assert set(sc.class_names()[np.unique(inst[off])]) & set(classes)
    # The rendered pixels of the moving users lie in their boxes at both times.
    for view in (v0, v1):
        boxes = sc.object_boxes(view.time)
        H, W = view.depth.shape
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
        T = view.T_world_cam
        Xw = (rays * view.depth[..., None]) @ T[:3, :3].T + T[:3, 3]
        for o in np.unique(view.instance[view.instance >= 0]):
            if not lateral[o]:
                continue
            x, y, z, h, w, l, ry = boxes[o]
            local = (Xw[view.instance == o] - [x, y, z]) @ rot_y(ry)
            tol = 2e-6 * np.abs(Xw[view.instance == o]).max() + 1e-4
            assert np.all(np.abs(local[:, 0]) <= l / 2 + tol)
            assert np.all((local[:, 1] >= -h - tol) & (local[:, 1] <= tol))
            assert np.all(np.abs(local[:, 2]) <= w / 2 + tol)


def test_crossing_is_deterministic_per_seed(scenes):
    _, sc = scenes
    again = S.sequence_scene(0, seed=SEED, rig=TINY, num_frames=FRAMES, fps=FPS, crossing=True)
    for t in (0.0, 0.37):
        np.testing.assert_array_equal(sc.object_boxes(t), again.object_boxes(t))
        np.testing.assert_array_equal(sc.primitives(t).colour, again.primitives(t).colour)
    for name in ("start", "length", "ease", "offset", "steer"):
        np.testing.assert_array_equal(getattr(sc.lateral, name), getattr(again.lateral, name))
    other = S.sequence_scene(0, seed=SEED + 1, rig=TINY, num_frames=FRAMES, crossing=True)
    assert not np.array_equal(other.lateral.offset[:5], sc.lateral.offset[:5]) or (
        other.num_objects != sc.num_objects
    )


def test_writer_and_cli_pass_crossing_through(tmp_path):
    out = tmp_path / "seq"
    S.write_sequence_dataset(out, num_frames=3, seed=SEED, rig=TINY, vo_points=0, crossing=True)
    root = out / "sequences" / "00"
    sc = S.sequence_scene(0, seed=SEED, rig=TINY, num_frames=3, crossing=True)
    plain = S.sequence_scene(0, seed=SEED, rig=TINY, num_frames=3)
    T = kitti_odometry.read_poses(out / "poses" / "00.txt")
    np.testing.assert_allclose(T, plain.ego_pose(np.arange(3) / FPS), atol=1e-8)  # same ego
    view = S.render_view(sc, TINY, time=0.2)
    image = kitti_odometry.read_image(root / "image_2" / "000002.png")
    np.testing.assert_array_equal(image, view.image)
    depth = S.read_depth_png(root / "depth_2" / "000002.png")
    ok = view.depth < 255
    np.testing.assert_allclose(depth[ok], view.depth[ok], atol=1 / 512 + 1e-6)
    # Pinhole rigs: no ego mask, no calibration folder.
    assert not (out / "calibration").exists()
    with pytest.raises(CameraParameterError):
        S.ego_mask(TINY)
    # The CLI flag.
    args = cli.build_parser().parse_args(["sequence", "--out", "x", "--num-frames", "2"])
    assert not args.crossing and not args.no_ego_mask
    small = S.camera_preset("kitti", height=32, width=96)
    cli_out = tmp_path / "cli"
    argv = ["sequence", "--out", str(cli_out), "--num-frames", "2", "--seed", str(SEED)]
    argv += ["--height", "32", "--width", "96", "--vo-points", "0", "--crossing"]
    assert cli.main(argv) == 0
    sc_small = S.sequence_scene(0, seed=SEED, rig=small, num_frames=2, crossing=True)
    image = kitti_odometry.read_image(cli_out / "sequences" / "00" / "image_3" / "000001.png")
    np.testing.assert_array_equal(image, S.render_view(sc_small, small, time=0.1, camera=3).image)


# =====================================================================================
# Fisheye ego-vehicle mask
# =====================================================================================
def test_fisheye_ego_vehicle_mask(tmp_path):
    S.write_sequence_dataset(tmp_path, num_frames=3, seed=1, rig=FISH, vo_points=20)
    H, W = FISH.height, FISH.width
    valid = FISH.rays()[3]
    scene = S.sequence_scene(0, seed=1, rig=FISH, num_frames=3)
    root = tmp_path / "sequences" / "00"
    painted = {}
    for camera in (2, 3):
        path = tmp_path / "calibration" / f"ego_mask_image_{camera:02d}.png"
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint8 and raw.shape == (H, W) and set(np.unique(raw)) == {0, 255}
        usable = kitti360.read_mask(path, image_size=(H, W))
        np.testing.assert_array_equal(usable, raw > 0)
        np.testing.assert_array_equal(raw, S.ego_mask(FISH, camera))
        body = valid & ~usable
        np.testing.assert_array_equal(body, S.ego_vehicle_region(FISH, camera))
        assert not usable[~valid].any()  # outside the image circle
        assert not usable[H - 1, W // 2] and not usable[0, 0] and not usable[H - 1, 0]
        assert usable[H // 2, W // 2] and usable[: H // 2].sum() == valid[: H // 2].sum()
        # 10-15 % of the image height at the centre, only at the bottom.
        rows = np.flatnonzero(body[:, W // 2])
        assert 0.1 * H <= rows.size <= 0.15 * H and rows.max() == H - 1
        assert np.all(np.diff(rows) == 1)
        folder = "image_2" if camera == 2 else "image_3"
        images = []
        for i in range(3):
            image = kitti_odometry.read_image(root / folder / f"{i:06d}.png")
            view = S.render_view(scene, FISH, time=i / FPS, camera=camera)
            # Everywhere else the render itself; the body dark and the same in every frame.
            np.testing.assert_array_equal(image[usable | ~valid], view.image[usable | ~valid])
            images.append(image[body])
            if camera == 2:
                for folder_d in ("depth_2", "distance_2", "vo_depth_2"):
                    depth = S.read_depth_png(root / folder_d / f"{i:06d}.png")
                    assert not depth[body].any()
                depth = S.read_depth_png(root / "depth_2" / f"{i:06d}.png")
                ok = usable & (view.depth < 255)
                np.testing.assert_allclose(depth[ok], view.depth[ok], atol=1 / 512 + 1e-6)
                assert (view.distance[body] > 0).all()  # the ground the body hides
        for other in images[1:]:
            np.testing.assert_array_equal(other, images[0])
        luma = images[0].astype(np.float64).mean(-1)
        assert luma.mean() < 80 and luma.max() > luma.mean() + 10  # dark, with a highlight
        painted[camera] = body
    # The body sits towards the car's centreline: right in the left image, left in the right.
    cols = {c: np.nonzero(b)[1].mean() for c, b in painted.items()}
    assert cols[2] > (W - 1) / 2 > cols[3]

    # ego_mask=False: neither body nor mask files.
    plain = tmp_path / "plain"
    S.write_sequence_dataset(plain, num_frames=1, seed=1, rig=FISH, vo_points=0, ego_mask=False)
    assert not list((plain / "calibration").glob("ego_mask_*"))
    image = kitti_odometry.read_image(plain / "sequences" / "00" / "image_2" / "000000.png")
    one = S.sequence_scene(0, seed=1, rig=FISH, num_frames=1)
    np.testing.assert_array_equal(image, S.render_view(one, FISH).image)


def test_paint_ego_vehicle_view_fields():
    scene = S.sequence_scene(0, seed=1, rig=FISH, num_frames=2)
    view = S.render_view(scene, FISH, camera=3)
    out = S.paint_ego_vehicle(view, FISH, 3)
    body = S.ego_vehicle_region(FISH, 3)
    assert body.any()
    for name in ("depth", "distance", "reflectance"):
        assert getattr(out, name).dtype == getattr(view, name).dtype
        assert not getattr(out, name)[body].any()
        np.testing.assert_array_equal(getattr(out, name)[~body], getattr(view, name)[~body])
    assert (out.instance[body] == -1).all() and (out.surface[body] == 0).all()
    assert out.image.dtype == np.uint8 and out.time == view.time
    np.testing.assert_array_equal(out.image[~body], view.image[~body])
    with pytest.raises(CameraParameterError):
        S.paint_ego_vehicle(
            S.render_view(S.sequence_scene(0, seed=1, rig=TINY, num_frames=2), TINY), TINY
        )
