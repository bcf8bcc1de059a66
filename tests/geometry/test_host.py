"""Tests of the NumPy geometry twins (jaxvision3d.geometry.host).

References: the JAX implementations (``geometry.boxes3d.box_corners`` / ``project_box``,
``geometry.poses.inverse`` and ``axis_angle_to_rotation_matrix``) in float64 on random inputs,
``np.linalg.inv`` for the rigid inverse, and closed forms for the orthonormality error.
"""

from __future__ import annotations

import subprocess
import sys

import jax
import numpy as np
import pytest

from jaxvision3d.geometry import boxes3d, host, iou, poses

TOL = 1e-9
P2 = np.array(  # KITTI frame 000008's P2 (a translation column, so w = z + P[2, 3])
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ]
)


def _boxes(rng: np.random.Generator, n: int, z=(-6.0, 40.0)) -> np.ndarray:
    """Random KITTI boxes ``(n, 7)``, some straddling the camera plane, some behind it."""
    return np.concatenate(
        [
            rng.uniform(-15, 15, (n, 1)),
            rng.uniform(-1, 3, (n, 1)),
            rng.uniform(*z, (n, 1)),
            rng.uniform(0.5, 4.0, (n, 3)),
            rng.uniform(-np.pi, np.pi, (n, 1)),
        ],
        axis=1,
    )


def _rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    axis_angle = rng.normal(size=(n, 3))
    with jax.enable_x64(True):
        return np.asarray(jax.vmap(poses.axis_angle_to_rotation_matrix)(axis_angle))


def test_edges_and_corners_match_boxes3d():
    np.testing.assert_array_equal(host.BOX_EDGES, boxes3d.BOX_EDGES)
    boxes = _boxes(np.random.default_rng(0), 64).reshape(4, 16, 7)
    with jax.enable_x64(True):
        ref = np.asarray(boxes3d.box_corners(boxes))
    got = host.box_corners(boxes)
    assert got.shape == (4, 16, 8, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)


def test_centred_corners_are_those_of_the_kitti_box():
    rng = np.random.default_rng(1)
    center = rng.uniform(-20, 20, (50, 3))
    half = rng.uniform(0.1, 3.0, (50, 3))
    yaw = rng.uniform(-np.pi, np.pi, 50)
    hx, hy, hz = half.T
    kitti = np.stack(
        [center[:, 0], center[:, 1] + hy, center[:, 2], 2 * hy, 2 * hz, 2 * hx, yaw], 1
    )
    with jax.enable_x64(True):
        ref = np.asarray(boxes3d.box_corners(kitti))
    np.testing.assert_allclose(host.centred_box_corners(center, half, yaw), ref, rtol=0, atol=TOL)


def test_clipped_rectangles_match_project_box():
    boxes = _boxes(np.random.default_rng(2), 400)
    hom = host.box_corners(boxes) @ P2[:, :3].T + P2[:, 3]
    rect, valid = host.clipped_box_rectangles(hom, 0.1)
    with jax.enable_x64(True):
        ref, ref_valid = (np.asarray(a) for a in boxes3d.project_box(P2, boxes))
    # The draw covers all three cases: wholly in front, straddling the near plane, behind it.
    w = hom[..., 2]
    assert (w >= 0.1).all(1).sum() > 50 and (w < 0.1).all(1).sum() > 10
    straddling = (w >= 0.1).any(1) & (w < 0.1).any(1)
    assert straddling.sum() > 10
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_allclose(rect, ref, rtol=1e-12, atol=TOL)
    assert not rect[~valid].any()
    # Clipping matters: the plain corner extent differs for the straddling boxes.
    plain = hom[..., :2] / hom[..., 2:]
    extent = np.concatenate([plain.min(1), plain.max(1)], 1)
    assert np.abs(extent[straddling] - rect[straddling]).max() > 1.0


def test_camera_frame_form_matches_project_box_with_K():
    rng = np.random.default_rng(3)
    boxes = _boxes(rng, 300, z=(-4.0, 25.0))
    K = P2[:, :3]
    P = np.concatenate([K, np.zeros((3, 1))], 1)  # w = z: the two clipping planes coincide
    rect, valid = host.clipped_box_rectangles(host.box_corners(boxes), 0.05, K=K)
    with jax.enable_x64(True):
        ref, ref_valid = (np.asarray(a) for a in boxes3d.project_box(P, boxes, near=0.05))
    assert 0 < valid.sum() < valid.size
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_allclose(rect, ref, rtol=1e-12, atol=TOL)


def test_rigid_inverse_matches_poses_and_linalg():
    rng = np.random.default_rng(4)
    T = np.tile(np.eye(4), (20, 1, 1))
    T[:, :3, :3] = _rotations(rng, 20)
    T[:, :3, 3] = rng.uniform(-50, 50, (20, 3))
    got = host.rigid_inverse(T)
    with jax.enable_x64(True):
        ref = np.asarray(jax.vmap(poses.inverse)(T))
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
    np.testing.assert_allclose(got, np.linalg.inv(T), rtol=0, atol=TOL)
    np.testing.assert_allclose(host.rigid_inverse(T[:, :3]), got, rtol=0, atol=0)  # (3, 4) rows
    np.testing.assert_allclose(got[3] @ T[3], np.eye(4), atol=TOL)
    with pytest.raises(ValueError):
        host.rigid_inverse(np.eye(3))


def _random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    xy = rng.uniform(0, 100, (n, 2))
    wh = rng.uniform(1, 40, (n, 2))
    return np.concatenate([xy, xy + wh], -1)


def test_iou_2d_pairs_matches_iou():
    rng = np.random.default_rng(6)
    a, b = _random_boxes(rng, 30), _random_boxes(rng, 20)
    b[:5] = a[:5] + rng.normal(0, 2, (5, 4))  # some large overlaps
    got = host.iou_2d_pairs(a[:, None], b[None])
    assert got.shape == (30, 20) and got.dtype == np.float64
    assert (got > 0.5).any() and (got == 0).any()
    with jax.enable_x64(True):
        ref, ref_pairs = np.asarray(iou.iou_2d(a, b)), np.asarray(iou.iou_2d_pairs(a[:20], b))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(host.iou_2d_pairs(a[:20], b), ref_pairs, rtol=0, atol=1e-12)
    # float32 stays float32; integer boxes become float64; a degenerate box has IoU 0.
    assert host.iou_2d_pairs(a.astype(np.float32), b[0].astype(np.float32)).dtype == np.float32
    assert host.iou_2d_pairs([0, 0, 2, 2], [1, 1, 3, 3]) == pytest.approx(1 / 7)
    assert host.iou_2d_pairs([0, 0, 2, 2], [2, 2, 1, 1]) == 0.0


def test_rotation_error_and_check():
    rng = np.random.default_rng(5)
    R = _rotations(rng, 10)
    ortho, det = host.rotation_error(R)
    assert ortho.shape == (10,) and ortho.max() < 1e-14
    np.testing.assert_allclose(det, 1.0, atol=1e-14)
    assert host.is_rotation(R).all()
    # A uniform scale (1 + e): R^T R = (1 + e)^2 I and det = (1 + e)^3.
    e = 2e-3
    ortho, det = host.rotation_error(R[0] * (1 + e))
    np.testing.assert_allclose(ortho, 2 * e + e * e, rtol=1e-9)
    np.testing.assert_allclose(det, (1 + e) ** 3, rtol=1e-12)
    assert not host.is_rotation(R[0] * (1 + e)) and host.is_rotation(R[0] * (1 + e), tol=1e-2)
    mirror = R[0] @ np.diag([1.0, 1.0, -1.0])  # orthonormal, det -1
    assert host.rotation_error(mirror)[0] < 1e-14 and not host.is_rotation(mirror)
    with np.errstate(invalid="ignore"):
        assert not host.is_rotation(np.full((3, 3), np.nan))


def test_host_module_does_not_import_jax():
    code = "import sys, jaxvision3d.geometry.host; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
