"""Tests of jaxvision3d.geometry.poses against jaxlie, hand-written matrices and KITTI poses."""

from __future__ import annotations

import chex
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from jaxvision3d.geometry import cameras, poses, warp

_settings = settings(max_examples=25, deadline=None)
_vec3 = hnp.arrays(np.float64, (3,), elements=st.floats(-2.5, 2.5, width=64))
_tiny3 = hnp.arrays(np.float64, (3,), elements=st.floats(-1e-5, 1e-5, width=64))


def _random_pose(rng: np.random.Generator, *, angle: float = 0.3, trans: float = 2.0) -> np.ndarray:
    R = np.asarray(jaxlie.SO3.exp(jnp.asarray(rng.uniform(-angle, angle, 3))).as_matrix())
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.uniform(-trans, trans, 3)
    return T


def test_axis_angle_hand_matrices():
    Rz = np.asarray(poses.axis_angle_to_rotation_matrix(jnp.array([0.0, 0.0, np.pi / 2])))
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    Rx = np.asarray(poses.axis_angle_to_rotation_matrix(jnp.array([np.pi, 0.0, 0.0])))
    np.testing.assert_allclose(Rx, np.diag([1.0, -1.0, -1.0]), atol=1e-6)
    T = np.asarray(poses.axis_angle_translation_to_matrix(jnp.zeros(3), jnp.array([1.0, 2, 3])))
    np.testing.assert_allclose(T, [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])


@_settings
@given(aa=st.one_of(_vec3, _tiny3), t=_vec3)
def test_axis_angle_matches_jaxlie(aa, t):
    with jax.enable_x64(True):
        ours = poses.axis_angle_translation_to_matrix(jnp.asarray(aa), jnp.asarray(t))
        ref = jaxlie.SE3.from_rotation_and_translation(
            jaxlie.SO3.exp(jnp.asarray(aa)), jnp.asarray(t)
        ).as_matrix()
        np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_axis_angle_batched_and_vmapped():
    rng = np.random.default_rng(0)
    aa, t = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    batched = poses.axis_angle_translation_to_matrix(jnp.asarray(aa), jnp.asarray(t))
    mapped = jax.vmap(poses.axis_angle_translation_to_matrix)(jnp.asarray(aa), jnp.asarray(t))
    chex.assert_shape(batched, (4, 4, 4))
    np.testing.assert_allclose(batched, mapped, atol=1e-6)


def test_grads_finite_at_zero():
    with jax.enable_x64(True):
        g = jax.jacrev(poses.axis_angle_to_rotation_matrix)(jnp.zeros(3))
        assert np.all(np.isfinite(g))
        # d R / d w at 0 is the generator [e_i]x.
        np.testing.assert_allclose(g[:, :, 2], [[0, -1, 0], [1, 0, 0], [0, 0, 0]], atol=1e-12)
        rodrigues = jax.jit(poses.axis_angle_to_rotation_matrix)
        for aa in (np.zeros(3), np.array([1e-7, -2e-7, 0.0]), np.array([0.3, -0.2, 0.5])):
            check_grads(rodrigues, (jnp.asarray(aa),), order=1, modes=("fwd", "rev"))
        # jaxlie's exp (the SE3 path of this module) is finite at zero as well.
        g_lie = jax.jacrev(lambda x: jaxlie.SE3.exp(x).as_matrix())(jnp.zeros(6))
        assert np.all(np.isfinite(g_lie))


@_settings
@given(aa=_vec3, t=_vec3)
def test_kitti_row_and_matrix_round_trips(aa, t):
    with jax.enable_x64(True):
        T = poses.axis_angle_translation_to_matrix(jnp.asarray(aa), jnp.asarray(t))
        row = poses.to_kitti_row(T)
        chex.assert_shape(row, (12,))
        np.testing.assert_allclose(row, np.asarray(T)[:3].reshape(-1))
        np.testing.assert_allclose(poses.from_kitti_row(row), T)
        se3 = poses.from_matrix(T)
        np.testing.assert_allclose(poses.as_matrix(se3), T, atol=1e-12)
        np.testing.assert_allclose(poses.from_matrix(T[:3]).as_matrix(), T, atol=1e-12)


@_settings
@given(aa_a=_vec3, t_a=_vec3, aa_b=_vec3, t_b=_vec3, p=_vec3)
def test_relative_pose_maps_b_into_a(aa_a, t_a, aa_b, t_b, p):
    with jax.enable_x64(True):
        T_w_a = poses.axis_angle_translation_to_matrix(jnp.asarray(aa_a), jnp.asarray(t_a))
        T_w_b = poses.axis_angle_translation_to_matrix(jnp.asarray(aa_b), jnp.asarray(t_b))
        T_a_b = poses.relative_pose(T_w_a, T_w_b)
        np.testing.assert_allclose(T_a_b, np.linalg.inv(T_w_a) @ np.asarray(T_w_b), atol=1e-10)
        # A point p in b, seen from the world and from a, is the same point.
        p_world = poses.transform_points(T_w_b, jnp.asarray(p))
        p_a = poses.transform_points(T_a_b, jnp.asarray(p))
        np.testing.assert_allclose(poses.transform_points(T_w_a, p_a), p_world, atol=1e-10)
        # The SE3 path agrees with the matrix path.
        se3 = poses.relative_pose(poses.from_matrix(T_w_a), poses.from_matrix(T_w_b))
        assert isinstance(se3, jaxlie.SE3)
        np.testing.assert_allclose(se3.as_matrix(), T_a_b, atol=1e-10)
        np.testing.assert_allclose(poses.inverse(poses.inverse(T_a_b)), T_a_b, atol=1e-12)


def test_compose_rejects_mixed_kinds():
    with pytest.raises(TypeError):
        poses.compose(jaxlie.SE3.identity(), jnp.eye(4))


def test_transform_points_batched():
    rng = np.random.default_rng(1)
    T = _random_pose(rng).astype(np.float32)
    pts = rng.normal(size=(5, 7, 3)).astype(np.float32)
    out = poses.transform_points(jnp.asarray(T), jnp.asarray(pts))
    np.testing.assert_allclose(out, pts @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    out_se3 = poses.transform_points(poses.from_matrix(T), jnp.asarray(pts))
    np.testing.assert_allclose(out_se3, out, atol=1e-5)


@_settings
@given(aa=_vec3, t=_vec3)
def test_mirror_twice_is_identity_and_a_rotation(aa, t):
    with jax.enable_x64(True):
        T = poses.axis_angle_translation_to_matrix(jnp.asarray(aa), jnp.asarray(t))
        M = poses.mirror_pose(T)
        np.testing.assert_allclose(poses.mirror_pose(M), T, atol=1e-14)
        # M T M with M = diag(-1, 1, 1, 1), computed by hand.
        D = np.diag([-1.0, 1.0, 1.0, 1.0])
        np.testing.assert_allclose(M, D @ np.asarray(T) @ D, atol=1e-14)
        R = np.asarray(M)[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-10)
        assert np.linalg.det(R) > 0
        # The SE3 (quaternion) path agrees.
        M_se3 = poses.mirror_pose(poses.from_matrix(T))
        np.testing.assert_allclose(M_se3.as_matrix(), M, atol=1e-10)
        np.testing.assert_allclose(poses.mirror_pose(M_se3).as_matrix(), np.asarray(T), atol=1e-10)


def test_mirror_pose_flips_yaw_and_lateral_motion():
    yaw = poses.axis_angle_translation_to_matrix(jnp.array([0.0, 0.1, 0.0]), jnp.array([1.0, 2, 3]))
    M = np.asarray(poses.mirror_pose(yaw))
    expected = np.asarray(
        poses.axis_angle_translation_to_matrix(jnp.array([0.0, -0.1, 0.0]), jnp.array([-1.0, 2, 3]))
    )
    np.testing.assert_allclose(M, expected, atol=1e-6)
    pitch = poses.axis_angle_translation_to_matrix(jnp.array([0.1, 0.0, 0.0]), jnp.zeros(3))
    np.testing.assert_allclose(poses.mirror_pose(pitch), pitch, atol=1e-7)


def _scene(H=24, W=40):
    """A smooth, slanted depth map and a smooth texture for the mirror tests."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = 6.0 + 0.08 * u + 0.15 * v + 0.6 * np.sin(u / 5.0) * np.cos(v / 4.0)
    image = np.stack(
        [0.5 + 0.4 * np.sin(u / 3.0 + c) * np.cos(v / 2.5 - c) for c in range(3)], axis=-1
    )
    return depth.astype(np.float32), image.astype(np.float32)


def test_mirror_pose_consistent_with_mirrored_images():
    H, W = 24, 40
    depth, image_src = _scene(H, W)
    cam = cameras.Pinhole(fx=30.0, fy=31.0, cx=18.3, cy=11.6)
    # Mirroring the image maps column u to W - 1 - u, so the principal point moves the same way.
    cam_m = cameras.Pinhole(fx=30.0, fy=31.0, cx=W - 1 - 18.3, cy=11.6)
    T = poses.axis_angle_translation_to_matrix(
        jnp.array([0.02, 0.05, -0.03]), jnp.array([0.3, -0.1, 0.8])
    )

    pix, valid = warp.reproject(cam, cam, jnp.asarray(depth), T)
    pix_m, valid_m = warp.reproject(cam_m, cam_m, jnp.asarray(depth[:, ::-1]), poses.mirror_pose(T))
    # Pixel flow: the mirrored scene's flow, mirrored back, is the original flow.
    np.testing.assert_array_equal(np.asarray(valid_m)[:, ::-1], valid)
    pix_m_back = np.asarray(pix_m)[:, ::-1]
    np.testing.assert_allclose(W - 1 - pix_m_back[..., 0], pix[..., 0], atol=2e-4)
    np.testing.assert_allclose(pix_m_back[..., 1], pix[..., 1], atol=2e-4)

    # Images: warping the mirrored source with the mirrored pose gives the mirrored warp.
    warped, ok = warp.warp_image(jnp.asarray(image_src), cam, cam, jnp.asarray(depth), T)
    warped_m, ok_m = warp.warp_image(
        jnp.asarray(image_src[:, ::-1]),
        cam_m,
        cam_m,
        jnp.asarray(depth[:, ::-1]),
        poses.mirror_pose(T),
    )
    both = np.asarray(ok) & np.asarray(ok_m)[:, ::-1]
    assert both.mean() > 0.5
    np.testing.assert_allclose(
        np.asarray(warped_m)[:, ::-1][both], np.asarray(warped)[both], atol=1e-4
    )

    # Without mirroring the pose the flows disagree: the test can fail.
    pix_wrong, _ = warp.reproject(cam_m, cam_m, jnp.asarray(depth[:, ::-1]), T)
    err = np.abs(W - 1 - np.asarray(pix_wrong)[:, ::-1][..., 0] - np.asarray(pix)[..., 0])
    assert np.median(err) > 1.0


def test_rig_extrinsic_from_P():
    rng = np.random.default_rng(3)
    K = np.array([[700.0, 0, 600.0], [0, 710.0, 180.0], [0, 0, 1]])
    t = rng.normal(size=3)
    P = K @ np.hstack([np.eye(3), t[:, None]])
    T = np.asarray(poses.rig_extrinsic_from_P(jnp.asarray(P, jnp.float32)))
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    np.testing.assert_allclose(T[:3, 3], t, rtol=1e-5, atol=1e-5)
    # The lead's cameras module recovers the same translation.
    np.testing.assert_allclose(T[:3, 3], cameras.translation_from_P(P), rtol=1e-5, atol=1e-5)


def _read_kitti(data_dir):
    """Test-side reader (numpy only) of the real KITTI odometry sample."""
    root = data_dir / "kitti_odometry"
    rows = np.loadtxt(root / "poses" / "02.txt")
    T_world_cam0 = np.tile(np.eye(4), (len(rows), 1, 1))
    T_world_cam0[:, :3] = rows.reshape(-1, 3, 4)
    P = {}
    for line in (root / "sequences" / "02" / "calib.txt").read_text().splitlines():
        key, values = line.split(":")
        P[key] = np.array(values.split(), dtype=np.float64).reshape(3, 4)
    return T_world_cam0, P


@pytest.mark.realdata
def test_relative_poses_of_kitti_sequence_02(data_dir):
    T_world_cam0, P = _read_kitti(data_dir)
    with jax.enable_x64(True):
        T_world = jnp.asarray(T_world_cam0)
        T_0_1 = np.asarray(poses.relative_pose(T_world[0], T_world[1]))
        T_0_3 = np.asarray(poses.relative_pose(T_world[0], T_world[3]))
        # PROVENANCE: 1.53 m and 4.57 m of forward motion (z) from frame 0 to frames 1 and 3.
        assert T_0_1[2, 3] == pytest.approx(1.53, abs=0.01)
        assert T_0_3[2, 3] == pytest.approx(4.57, abs=0.01)
        assert abs(T_0_1[0, 3]) < 0.05 and abs(T_0_1[1, 3]) < 0.05
        angle = np.linalg.norm(np.asarray(jaxlie.SO3.from_matrix(T_0_1[:3, :3]).log()))
        assert angle < np.deg2rad(1.0)
        # Warping frame 1 into frame 0 needs T_src_tgt = T_1_0, whose z translation is negative.
        T_1_0 = np.asarray(poses.relative_pose(T_world[1], T_world[0]))
        assert T_1_0[2, 3] == pytest.approx(-1.53, abs=0.01)
        # Batched over all consecutive pairs.
        steps = np.asarray(poses.relative_pose(T_world[:-1], T_world[1:]))
        np.testing.assert_allclose(steps[:, 2, 3], [1.529, 1.523, 1.514, 1.513], atol=2e-3)

        # Moving to cam2: T_c2a_c2b = T_c2_c0 T_c0a_c0b T_c0_c2, checked on a point.
        T_c2_c0 = poses.rig_extrinsic_from_P(jnp.asarray(P["P2"]))
        T_c2_01 = np.asarray(poses.relative_pose_in_rig_camera(jnp.asarray(T_0_1), T_c2_c0))
        p_c2_1 = np.array([1.0, -0.5, 8.0])
        p_c0_1 = np.linalg.solve(np.asarray(T_c2_c0), np.append(p_c2_1, 1.0))
        p_c2_0 = np.asarray(T_c2_c0) @ T_0_1 @ p_c0_1
        np.testing.assert_allclose(T_c2_01[:3, :3] @ p_c2_1 + T_c2_01[:3, 3], p_c2_0[:3], atol=1e-9)
        np.testing.assert_allclose(
            poses.world_pose_in_rig_camera(T_world[1], T_c2_c0),
            T_world_cam0[1] @ np.linalg.inv(np.asarray(T_c2_c0)),
            atol=1e-12,
        )
        # The colour stereo pair: points of cam0 projected by P3 equal K (T_c3_c2 p_c2).
        T_c3_c0 = poses.rig_extrinsic_from_P(jnp.asarray(P["P3"]))
        T_c3_c2 = np.asarray(poses.compose(T_c3_c0, poses.inverse(T_c2_c0)))
        assert T_c3_c2[0, 3] == pytest.approx(-0.533, abs=2e-3)  # cam3 sits 0.53 m to the right
        X0 = np.array([2.0, 1.0, 15.0, 1.0])
        x_P3 = P["P3"] @ X0
        x_rig = P["P3"][:, :3] @ (T_c3_c2 @ np.asarray(T_c2_c0) @ X0)[:3]
        np.testing.assert_allclose(x_rig[:2] / x_rig[2], x_P3[:2] / x_P3[2], atol=1e-9)


def test_jit_and_vmap_of_relative_pose():
    rng = np.random.default_rng(4)
    Ta = jnp.asarray(np.stack([_random_pose(rng) for _ in range(3)]), jnp.float32)
    Tb = jnp.asarray(np.stack([_random_pose(rng) for _ in range(3)]), jnp.float32)
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(a, b):
        return jax.vmap(poses.relative_pose)(a, b)

    out = f(Ta, Tb)
    f(Tb, Ta)
    np.testing.assert_allclose(out, poses.relative_pose(Ta, Tb), atol=1e-5)
    se3 = jax.vmap(lambda a, b: poses.relative_pose(poses.from_matrix(a), poses.from_matrix(b)))(
        Ta, Tb
    )
    np.testing.assert_allclose(se3.as_matrix(), out, atol=1e-5)
