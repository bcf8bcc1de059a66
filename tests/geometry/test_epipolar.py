"""Tests of jaxvision3d.geometry.epipolar: OpenCV's fundamental matrix, synthetic and real data."""

from __future__ import annotations

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxvision3d.geometry import cameras, epipolar, poses, warp

_K_TGT = np.array([[60.0, 0.0, 29.5], [0.0, 61.0, 19.5], [0.0, 0.0, 1.0]])
_K_SRC = np.array([[58.0, 0.0, 30.2], [0.0, 59.0, 20.1], [0.0, 0.0, 1.0]])


def _pose(aa, t) -> np.ndarray:
    with jax.enable_x64(True):
        return np.asarray(
            poses.axis_angle_translation_to_matrix(jnp.asarray(aa), jnp.asarray(t)), np.float64
        )


def _project(K, T, X):
    """Pinhole projection (numpy) of world/target points X (N, 3) through T (4, 4)."""
    Xc = X @ T[:3, :3].T + T[:3, 3]
    x = Xc @ K.T
    return x[:, :2] / x[:, 2:], Xc[:, 2]


def test_skew_and_essential_by_hand():
    v, w = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.7, -1.1])
    np.testing.assert_allclose(epipolar.skew(jnp.asarray(v)) @ w, np.cross(v, w), atol=1e-6)
    E = epipolar.essential_matrix(jnp.asarray(_pose(np.zeros(3), [1.0, 0.0, 0.0])))
    np.testing.assert_allclose(E, [[0, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-7)
    T = _pose([0.1, -0.2, 0.05], [0.3, 0.1, 1.0])
    E = np.asarray(epipolar.essential_matrix(jnp.asarray(T)))
    np.testing.assert_allclose(
        E, np.asarray(epipolar.skew(jnp.asarray(T[:3, 3]))) @ T[:3, :3], atol=1e-6
    )
    # SE3 input gives the same matrix.
    np.testing.assert_allclose(epipolar.essential_matrix(poses.from_matrix(T)), E, atol=1e-6)


def test_fundamental_matrix_matches_cv2_up_to_scale():
    rng = np.random.default_rng(0)
    T_src_tgt = _pose([0.05, -0.1, 0.03], [0.4, -0.1, 1.2])
    X = np.column_stack([rng.uniform(-4, 4, 40), rng.uniform(-3, 3, 40), rng.uniform(5, 20, 40)])
    x_tgt, _ = _project(_K_TGT, np.eye(4), X)
    x_src, z_src = _project(_K_SRC, T_src_tgt, X)
    assert np.all(z_src > 0)
    F_cv, _ = cv2.findFundamentalMat(x_tgt, x_src, cv2.FM_8POINT)  # x_src^T F x_tgt = 0
    with jax.enable_x64(True):
        F = np.asarray(
            epipolar.fundamental_matrix(
                jnp.asarray(_K_TGT), jnp.asarray(_K_SRC), jnp.asarray(T_src_tgt)
            )
        )
        d = np.asarray(
            epipolar.epipolar_distance(jnp.asarray(F), jnp.asarray(x_tgt), jnp.asarray(x_src))
        )
    np.testing.assert_allclose(d, 0.0, atol=1e-9)

    def normalise(M):
        M = M / np.linalg.norm(M)
        return M * np.sign(M.flat[np.argmax(np.abs(M))])

    np.testing.assert_allclose(normalise(F), normalise(F_cv), atol=1e-7)
    # The formula K_src^-T [t]x R K_tgt^-1, by hand.
    E = np.asarray(epipolar.skew(jnp.asarray(T_src_tgt[:3, 3]))) @ T_src_tgt[:3, :3]
    np.testing.assert_allclose(
        F, np.linalg.inv(_K_SRC).T @ E @ np.linalg.inv(_K_TGT), rtol=1e-5, atol=1e-9
    )


def test_epipolar_distance_against_two_point_line():
    """The epipolar line of x_tgt passes through the projections of its ray at any two depths."""
    rng = np.random.default_rng(1)
    T_src_tgt = _pose([0.02, 0.08, -0.01], [0.7, 0.2, 0.9])
    x_tgt = rng.uniform([0, 0], [60, 40], (25, 2))
    q_src = rng.uniform([-10, -10], [70, 50], (25, 2))
    rays = np.column_stack([x_tgt, np.ones(25)]) @ np.linalg.inv(_K_TGT).T
    p1, _ = _project(_K_SRC, T_src_tgt, rays * 2.0)
    p2, _ = _project(_K_SRC, T_src_tgt, rays * 30.0)
    e = p2 - p1
    ref = (
        e[:, 0] * (q_src[:, 1] - p1[:, 1]) - e[:, 1] * (q_src[:, 0] - p1[:, 0])
    ) / np.linalg.norm(e, axis=1)
    with jax.enable_x64(True):
        F = epipolar.fundamental_matrix(
            jnp.asarray(_K_TGT), jnp.asarray(_K_SRC), jnp.asarray(T_src_tgt)
        )
        d = np.asarray(epipolar.epipolar_distance(F, jnp.asarray(x_tgt), jnp.asarray(q_src)))
        lines = np.asarray(epipolar.epipolar_lines(F, jnp.asarray(x_tgt)))
    chex.assert_shape(lines, (25, 3))
    np.testing.assert_allclose(np.abs(d), np.abs(ref), atol=1e-8)
    # Signed: the sign agrees with the two-point line's side everywhere (up to one global sign).
    side = np.sign(d * ref)
    assert np.all(side == side[0])


def test_sparse_random_points_static_vs_moving():
    rng = np.random.default_rng(2)
    T_src_tgt = _pose([0.01, -0.03, 0.0], [0.1, 0.0, -1.0])  # driving forward 1 m
    X = np.column_stack([rng.uniform(-6, 6, 200), rng.uniform(-2, 2, 200), rng.uniform(6, 30, 200)])
    x_tgt, _ = _project(_K_TGT, np.eye(4), X)
    x_src, _ = _project(_K_SRC, T_src_tgt, X)
    moving = np.arange(200) < 50
    X_moved = X + moving[:, None] * rng.normal(0, 1.0, (200, 3)) * [1.0, 0.3, 1.0]
    x_src_obs, _ = _project(_K_SRC, T_src_tgt, X_moved)
    F = epipolar.fundamental_matrix(
        jnp.asarray(_K_TGT), jnp.asarray(_K_SRC), jnp.asarray(T_src_tgt)
    )
    d_static = np.asarray(epipolar.epipolar_distance(F, jnp.asarray(x_tgt), jnp.asarray(x_src)))
    d_obs = np.asarray(epipolar.epipolar_distance(F, jnp.asarray(x_tgt), jnp.asarray(x_src_obs)))
    assert np.abs(d_static).max() < 1e-2
    np.testing.assert_allclose(d_obs[~moving], d_static[~moving], atol=1e-6)
    assert np.median(np.abs(d_obs[moving])) > 1.0


def _dynamic_scene(H=40, W=60):
    """Dense target depth, a forward ego-motion and an object that moves 2 m sideways."""
    cam_tgt = cameras.Pinhole.from_K(jnp.asarray(_K_TGT))
    cam_src = cameras.Pinhole.from_K(jnp.asarray(_K_SRC))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = 8.0 + 6.0 * np.cos(u / 17.0) + 0.1 * v
    T_src_tgt = _pose([0.01, 0.02, -0.005], [0.05, 0.02, -1.0])
    # Above the principal point the epipolar lines are near vertical: sideways motion crosses them.
    obj = (v >= 2) & (v <= 12) & (u >= 22) & (u <= 38)
    depth[obj] = 6.0
    T_obj = _pose(np.zeros(3), [2.0, 0.0, 0.0])  # the object's motion, in the target frame
    grid = np.asarray(cameras.pixel_grid(H, W), np.float64)
    pix_static, ok_s = warp.reproject(
        cam_tgt, cam_src, jnp.asarray(depth, jnp.float32), jnp.asarray(T_src_tgt, jnp.float32)
    )
    pix_obj, ok_o = warp.reproject(
        cam_tgt,
        cam_src,
        jnp.asarray(depth, jnp.float32),
        jnp.asarray(T_src_tgt @ T_obj, jnp.float32),
    )
    assert bool(ok_s.all()) and bool(ok_o.all())
    pix = np.where(obj[..., None], np.asarray(pix_obj), np.asarray(pix_static))
    return (pix - grid).astype(np.float32), obj, T_src_tgt


@pytest.mark.parametrize("threshold", [10.0, 5.0])
def test_dynamic_mask_finds_the_moving_object(threshold):
    flow, obj, T_src_tgt = _dynamic_scene()
    mask = np.asarray(
        epipolar.dynamic_mask(
            jnp.asarray(flow),
            jnp.asarray(_K_TGT, jnp.float32),
            jnp.asarray(_K_SRC, jnp.float32),
            jnp.asarray(T_src_tgt, jnp.float32),
            threshold=threshold,
        )
    )
    chex.assert_shape(mask, obj.shape)
    assert mask.dtype == bool
    assert mask[obj].mean() > 0.95, mask[obj].mean()
    assert not mask[~obj].any()
    # The distances agree with an independent numpy evaluation of x_src^T F x_tgt / |l_12|.
    d = np.asarray(
        epipolar.epipolar_distance_from_flow(
            jnp.asarray(flow),
            jnp.asarray(_K_TGT, jnp.float32),
            jnp.asarray(_K_SRC, jnp.float32),
            jnp.asarray(T_src_tgt, jnp.float32),
        )
    )
    F = (
        np.linalg.inv(_K_SRC).T
        @ np.asarray(epipolar.skew(jnp.asarray(T_src_tgt[:3, 3])), np.float64)
        @ T_src_tgt[:3, :3]
        @ np.linalg.inv(_K_TGT)
    )
    H, W = obj.shape
    xt = np.concatenate([np.asarray(cameras.pixel_grid(H, W), np.float64), np.ones((H, W, 1))], -1)
    xs = xt.copy()
    xs[..., :2] += flow
    lines = xt @ F.T
    d_ref = np.sum(xs * lines, -1) / np.linalg.norm(lines[..., :2], axis=-1)
    np.testing.assert_allclose(d, d_ref, atol=2e-2)


def test_flow_normalized_variant():
    flow, obj, T_src_tgt = _dynamic_scene()
    flow = flow.copy()
    flow[-1, -1] = 0.0  # a pixel without flow: never masked, no NaN
    args = (
        jnp.asarray(flow),
        jnp.asarray(_K_TGT, jnp.float32),
        jnp.asarray(_K_SRC, jnp.float32),
        jnp.asarray(T_src_tgt, jnp.float32),
    )
    d = np.asarray(epipolar.epipolar_distance_from_flow(*args))
    ratio = np.abs(d) / np.maximum(np.linalg.norm(flow, axis=-1), 1e-12)
    mask = np.asarray(epipolar.dynamic_mask_flow_normalized(*args, threshold=0.5))
    expected = ratio > 0.5
    expected[-1, -1] = False
    np.testing.assert_array_equal(mask, expected)
    assert mask[obj].mean() > 0.9 and not mask[~obj].any()
    assert not np.asarray(epipolar.dynamic_mask_flow_normalized(*args)).any()  # default 5.0


def test_zero_translation_masks_nothing_and_grads_are_finite():
    flow, _, T_src_tgt = _dynamic_scene()
    T_rot = T_src_tgt.copy()
    T_rot[:3, 3] = 0.0
    K_t, K_s = jnp.asarray(_K_TGT, jnp.float32), jnp.asarray(_K_SRC, jnp.float32)
    d = epipolar.epipolar_distance_from_flow(
        jnp.asarray(flow), K_t, K_s, jnp.asarray(T_rot, jnp.float32)
    )
    np.testing.assert_array_equal(d, 0.0)
    assert not bool(
        epipolar.dynamic_mask(jnp.asarray(flow), K_t, K_s, jnp.asarray(T_rot, jnp.float32)).any()
    )

    with jax.enable_x64(True):
        f64 = jnp.asarray(flow[:6, :8], jnp.float64)
        K_t64, K_s64 = jnp.asarray(_K_TGT), jnp.asarray(_K_SRC)

        def dist(flow, trans):
            T = poses.axis_angle_translation_to_matrix(jnp.array([0.01, 0.02, 0.0]), trans)
            return epipolar.epipolar_distance_from_flow(flow, K_t64, K_s64, T)

        check_grads(
            jax.jit(dist), (f64, jnp.array([0.1, 0.0, -1.0])), order=1, modes=("fwd", "rev")
        )
        for trans in (jnp.zeros(3), jnp.array([0.1, 0.0, -1.0])):
            g = jax.grad(lambda f, t: jnp.sum(dist(f, t) ** 2), argnums=(0, 1))(f64, trans)
            assert all(np.all(np.isfinite(x)) for x in g)
        # Zero flow and a pixel at the epipole (degenerate line) keep gradients finite.
        gz = jax.grad(lambda f: jnp.sum(dist(f, jnp.zeros(3)) ** 2))(jnp.zeros_like(f64))
        assert np.all(np.isfinite(gz))
        e = _K_TGT @ np.array([0.0, 0.0, 1.0])  # forward motion: the epipole is the principal point
        F = epipolar.fundamental_matrix(K_t64, K_t64, jnp.asarray(_pose(np.zeros(3), [0, 0, 1.0])))
        x = jnp.asarray(e[None, :2])
        g = jax.grad(lambda q: epipolar.epipolar_distance(F, x, q).sum())(x + 0.3)
        assert np.all(np.isfinite(g))
        assert float(epipolar.epipolar_distance(F, x, x + 0.3)[0]) == 0.0


def test_vmap_and_jit_trace_once():
    flow, _, T = _dynamic_scene(16, 20)
    flows = jnp.stack([jnp.asarray(flow), jnp.asarray(flow) * 0.5])
    Ts = jnp.stack([jnp.asarray(T, jnp.float32)] * 2)
    K = jnp.asarray(_K_TGT, jnp.float32)
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(flows, Ts):
        return jax.vmap(lambda fl, t: epipolar.dynamic_mask(fl, K, K, t, threshold=5.0))(flows, Ts)

    out = f(flows, Ts)
    f(flows * 2.0, Ts)
    for b in range(2):
        np.testing.assert_array_equal(
            out[b], epipolar.dynamic_mask(flows[b], K, K, Ts[b], threshold=5.0)
        )


@pytest.mark.realdata
def test_real_kitti_static_background_is_mostly_unmasked(data_dir):
    root = data_dir / "kitti_odometry"
    rows = np.loadtxt(root / "poses" / "02.txt")
    T_world_cam0 = np.tile(np.eye(4), (len(rows), 1, 1))
    T_world_cam0[:, :3] = rows.reshape(-1, 3, 4)
    calib = dict(
        line.split(":", 1)
        for line in (root / "sequences" / "02" / "calib.txt").read_text().splitlines()
    )
    P2 = np.array(calib["P2"].split(), dtype=np.float64).reshape(3, 4)
    T_c2_c0 = np.eye(4)
    T_c2_c0[:3, 3] = np.linalg.solve(P2[:, :3], P2[:, 3])
    T_world_cam2 = T_world_cam0 @ np.linalg.inv(T_c2_c0)
    K = jnp.asarray(P2[:, :3], jnp.float32)

    def gray(i):
        return cv2.imread(
            str(root / "sequences" / "02" / "image_2" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE
        )

    fractions = {"gt@10px": [], "gt@5px": [], "wrong pose@10px": []}
    for t in range(4):
        # Farneback(prev=target, next=source): flow from frame t to t+1, x_src = x_tgt + flow.
        flow = cv2.calcOpticalFlowFarneback(gray(t), gray(t + 1), None, 0.5, 3, 15, 3, 5, 1.2, 0)
        T_src_tgt = np.linalg.inv(T_world_cam2[t + 1]) @ T_world_cam2[t]
        T_wrong = T_src_tgt.copy()
        T_wrong[:3, 3] = [0.0, 1.5, 0.0]  # a vertical motion the car never makes
        for name, T, th in (
            ("gt@10px", T_src_tgt, 10.0),
            ("gt@5px", T_src_tgt, 5.0),
            ("wrong pose@10px", T_wrong, 10.0),
        ):
            mask = epipolar.dynamic_mask(
                jnp.asarray(flow), K, K, jnp.asarray(T, jnp.float32), threshold=th
            )
            fractions[name].append(float(np.mean(np.asarray(mask))))
    print("\nKITTI 02, Farneback flow t -> t+1, masked fraction per frame:")
    for name, values in fractions.items():
        print(f"  {name:16s}", " ".join(f"{x:.3f}" for x in values))
    # Measured 1.5-2.4 % (10 px) and 4.7-7.0 % (5 px); the scene is static.
    assert max(fractions["gt@10px"]) < 0.08
    assert max(fractions["gt@5px"]) < 0.15
    assert min(fractions["wrong pose@10px"]) > 3 * max(fractions["gt@10px"])
