"""Tests of jaxvision3d.geometry.boxes3d: corners, angles, projection (OpenCV, real KITTI)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from jaxvision3d.errors import CameraParameterError, ShapeError
from jaxvision3d.geometry import boxes3d

# KITTI frame 000008 P2 (rectified camera 0 -> image 2).
P2 = np.array(
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ]
)
BOX = np.array([1.07, 1.55, 14.44, 1.47, 1.60, 3.66, -1.25])  # a Car of frame 000008


def test_corners_geometry():
    with jax.enable_x64(True):
        corners = np.asarray(boxes3d.box_corners(BOX))
    x, y, z, h, w, l, ry = BOX
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(ConvexHull(corners).volume, h * w * l, rtol=1e-9)
    np.testing.assert_allclose(corners[:4, 1], y)  # bottom face at y (y down)
    np.testing.assert_allclose(corners[4:, 1], y - h)  # top face h above
    np.testing.assert_allclose(corners.mean(axis=0), boxes3d.box_center(BOX), atol=1e-6)
    edge = lambda i, j: np.linalg.norm(corners[i] - corners[j])  # noqa: E731
    np.testing.assert_allclose([edge(0, 1), edge(1, 2), edge(0, 4)], [l, w, h], rtol=1e-9)
    for i, j in boxes3d.BOX_EDGES:  # all 12 edges are box edges
        assert min(abs(edge(i, j) - d) for d in (h, w, l)) < 1e-9
    # Heading: the front face (corners 0, 3) lies along (cos ry, 0, -sin ry) from the centre.
    front = corners[[0, 3]].mean(axis=0) - np.array([x, y, z])
    np.testing.assert_allclose(front, 0.5 * l * np.array([np.cos(ry), 0.0, -np.sin(ry)]), atol=1e-9)
    # BEV corners are the (x, z) of the bottom face.
    np.testing.assert_allclose(boxes3d.bev_corners(BOX), corners[:4][:, [0, 2]], atol=1e-5)


def test_corners_broadcast_and_shape_errors():
    boxes = np.tile(BOX, (2, 3, 1)).astype(np.float32)
    assert boxes3d.box_corners(boxes).shape == (2, 3, 8, 3)
    assert boxes3d.box_center(boxes).shape == (2, 3, 3)
    with pytest.raises(ShapeError, match="7"):
        boxes3d.box_corners(np.zeros((3, 6)))
    with pytest.raises(ShapeError, match="3, 4"):
        boxes3d.project_points(np.eye(3), np.zeros((5, 3)))
    with pytest.raises(CameraParameterError, match="near"):
        boxes3d.project_box(P2, BOX, near=0.0)


def test_alpha_ry_round_trip():
    rng = np.random.default_rng(0)
    ry = rng.uniform(-np.pi, np.pi, 200)
    x = rng.uniform(-30, 30, 200)
    z = rng.uniform(1, 70, 200)
    with jax.enable_x64(True):
        alpha = np.asarray(boxes3d.ry_to_alpha(ry, x, z))
        back = np.asarray(boxes3d.alpha_to_ry(alpha, x, z))
        assert np.all(alpha >= -np.pi) and np.all(alpha < np.pi)
        np.testing.assert_allclose(
            np.exp(1j * alpha), np.exp(1j * (ry - np.arctan2(x, z))), atol=1e-12
        )
        np.testing.assert_allclose(np.exp(1j * back), np.exp(1j * ry), atol=1e-12)
        np.testing.assert_allclose(back, ry, atol=1e-12)  # ry already in [-pi, pi)
        # A car straight ahead has alpha == ry; one at 45 degrees to the right, ry - pi/4.
        np.testing.assert_allclose(boxes3d.ry_to_alpha(0.3, 0.0, 10.0), 0.3)
        np.testing.assert_allclose(boxes3d.ry_to_alpha(0.3, 10.0, 10.0), 0.3 - np.pi / 4)
        # visualDet3D variant through the projected centre: identical for a camera without Tx.
        fx, cx = 721.5377, 609.5593
        u = fx * x / z + cx
        np.testing.assert_allclose(
            boxes3d.alpha_to_ry_from_u(alpha, u, fx=fx, cx=cx), ry, atol=1e-9
        )
        np.testing.assert_allclose(
            boxes3d.ry_to_alpha_from_u(ry, u, fx=fx, cx=cx), alpha, atol=1e-9
        )
    assert np.all(np.isfinite(jax.grad(lambda a: boxes3d.alpha_to_ry(a, 0.0, 0.0))(0.5)))
    assert np.isfinite(jax.grad(lambda x: boxes3d.ry_to_alpha(0.1, x, 0.0))(0.0))
    assert float(boxes3d.wrap_angle(jnp.float32(np.pi))) == pytest.approx(-np.pi)
    assert float(boxes3d.wrap_angle(jnp.float32(-1e-9))) < np.pi


def test_project_points_matches_opencv():
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-10, 10, 50), rng.uniform(-2, 3, 50), rng.uniform(2, 60, 50)], 1)
    K = P2[:, :3]
    t = np.linalg.solve(K, P2[:, 3])  # P2 = K [I | t]
    ref, _ = cv2.projectPoints(pts, np.zeros(3), t, K, None)
    with jax.enable_x64(True):
        uv, z = boxes3d.project_points(P2, pts)
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-8)
    np.testing.assert_allclose(z, pts[:, 2] + P2[2, 3], atol=1e-12)
    # The camera centre itself projects to something finite.
    uv0, _ = boxes3d.project_points(P2, np.array([0.0, 0.0, -P2[2, 3]]))
    assert np.all(np.isfinite(uv0))


def test_project_box_in_front_equals_corner_rectangle():
    with jax.enable_x64(True):
        box2d, valid = boxes3d.project_box(P2, BOX)
        uv = np.asarray(boxes3d.project_points(P2, boxes3d.box_corners(BOX))[0])
    assert bool(valid)
    np.testing.assert_allclose(box2d, [*uv.min(axis=0), *uv.max(axis=0)], atol=1e-9)


def _dense_visible_rectangle(P, box, near, image_size):
    """Brute force: sample the 12 edges densely, keep samples with w >= near, project, min/max."""
    corners = np.asarray(boxes3d.box_corners(box), np.float64)
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    pts = np.concatenate([corners[i] + t * (corners[j] - corners[i]) for i, j in boxes3d.BOX_EDGES])
    hom = pts @ P[:, :3].T + P[:, 3]
    hom = hom[hom[:, 2] >= near]
    uv = hom[:, :2] / hom[:, 2:]
    x1, y1 = uv.min(axis=0)
    x2, y2 = uv.max(axis=0)
    h, w = image_size
    return np.clip([x1, y1, x2, y2], 0, [w - 1, h - 1, w - 1, h - 1])


@pytest.mark.parametrize("z", [1.0, 0.0, -1.0])
def test_project_box_partly_behind_camera(z):
    # A car beside the camera, straddling the image plane.
    box = np.array([2.0, 1.6, z, 1.5, 1.7, 4.5, 0.6])  # spans about z +- 2 m
    with jax.enable_x64(True):
        box2d, valid = boxes3d.project_box(P2, box, image_size=(375, 1242), near=0.5)
        box2d = np.asarray(box2d)
    assert bool(valid) and np.all(np.isfinite(box2d))
    assert 0 <= box2d[0] <= box2d[2] <= 1241 and 0 <= box2d[1] <= box2d[3] <= 374
    ref = _dense_visible_rectangle(P2, box, 0.5, (375, 1242))
    np.testing.assert_allclose(box2d, ref, atol=1.0)
    # Naive corner projection would flip behind-camera corners to the wrong side.
    assert box2d[2] - box2d[0] > 10


def _project_jit(P, boxes, hw):
    return boxes3d.project_box(P, boxes, image_size=(hw[0], hw[1]))


project_jit = jax.jit(_project_jit)


def test_project_box_behind_and_gradients():
    behind = np.array([0.0, 1.6, -10.0, 1.5, 1.7, 4.5, 0.2], np.float32)
    batch = np.stack([BOX.astype(np.float32), behind, behind + [2, 0, 10.5, 0, 0, 0, 0]])
    hw = np.array([375.0, 1242.0], np.float32)
    box2d, valid = project_jit(P2, batch, hw)
    assert box2d.shape == (3, 4) and valid.tolist() == [True, False, True]
    assert np.all(np.asarray(box2d[1]) == 0)  # wholly behind: zeros, invalid
    eager_box2d, eager_valid = _project_jit(P2, batch, hw)  # eager == jit
    np.testing.assert_allclose(eager_box2d, box2d, atol=1e-3)
    assert eager_valid.tolist() == valid.tolist()
    g = jax.jit(jax.grad(lambda b: project_jit(P2, b, hw)[0].sum()))(batch)
    assert np.all(np.isfinite(g)) and np.abs(g[0]).sum() > 0


def _read_p2(path):
    for line in path.read_text().splitlines():
        if line.startswith("P2:"):
            return np.array(line.split()[1:], np.float64).reshape(3, 4)
    raise AssertionError(f"no P2 in {path}")


def _read_labels(path):
    boxes2d, boxes3d_ = [], []
    for line in path.read_text().splitlines():
        f = line.split()
        if not f or f[0] == "DontCare":
            continue
        vals = np.array(f[1:15], np.float64)
        boxes2d.append(vals[3:7])
        h, w, l, x, y, z, ry = vals[7:14]
        boxes3d_.append([x, y, z, h, w, l, ry])
    return np.array(boxes2d), np.array(boxes3d_)


@pytest.mark.realdata
def test_projected_3d_boxes_match_kitti_2d_labels(data_dir):
    root = data_dir / "kitti_object" / "training"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    from jaxvision3d.geometry.iou import iou_2d_pairs

    per_frame, all_ious = {}, []
    pad = 32  # one compiled shape for every frame
    for label_path in sorted((root / "label_2").glob("*.txt")):
        frame = label_path.stem
        P = _read_p2(root / "calib" / f"{frame}.txt")
        image = cv2.imread(str(root / "image_2" / f"{frame}.png"))
        assert image is not None, frame
        labelled, boxes = _read_labels(label_path)
        n = len(boxes)
        boxes = np.concatenate([boxes, np.tile(BOX, (pad - n, 1))])
        labelled = np.concatenate([labelled, np.tile([0.0, 0.0, 1.0, 1.0], (pad - n, 1))])
        with jax.enable_x64(True):
            projected, valid = project_jit(P, boxes, np.asarray(image.shape[:2], np.float64))
            ious = np.asarray(iou_2d_pairs(projected, labelled))[:n]
            assert np.all(np.asarray(valid))
        per_frame[frame] = float(ious.mean())
        all_ious.append(ious)
    mean_iou = float(np.concatenate(all_ious).mean())
    print(f"projected-3D vs labelled-2D IoU: mean {mean_iou:.3f}, per frame {per_frame}")
    assert len(per_frame) >= 4
    assert mean_iou >= 0.85
    assert min(per_frame.values()) >= 0.8
