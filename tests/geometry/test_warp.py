"""Tests of jaxvision3d.geometry.warp against scikit-image, OpenCV and real KITTI stereo + poses."""

from __future__ import annotations

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from skimage.metrics import structural_similarity

from jaxvision3d.geometry import cameras, poses, warp


def _rng(seed=0):
    return np.random.default_rng(seed)


def _smooth_image(H, W, C=3, seed=0):
    rng = _rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    chans = []
    for _ in range(C):
        a, b, c, d = rng.uniform(0.15, 0.6, 4)
        chans.append(0.5 + 0.25 * np.sin(a * u + b * v + c) + 0.2 * np.cos(d * u - c * v))
    return np.stack(chans, -1)


# --------------------------------------------------------------------------------------
# SSIM and the photometric error
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_matches_skimage_on_interior(seed):
    rng = _rng(seed)
    x = rng.uniform(0, 1, (14, 19, 3))
    y = np.clip(0.7 * x + 0.3 * rng.uniform(0, 1, x.shape), 0, 1)  # correlated: SSIM far from 0
    _, ref = structural_similarity(
        x, y, win_size=3, use_sample_covariance=False, data_range=1, channel_axis=-1, full=True
    )
    with jax.enable_x64(True):
        ours = np.asarray(warp.ssim(jnp.asarray(x), jnp.asarray(y)))
    chex.assert_shape(ours, x.shape)
    np.testing.assert_allclose(ours[1:-1, 1:-1], ref[1:-1, 1:-1], atol=1e-6, rtol=0)
    assert np.abs(ref[1:-1, 1:-1]).mean() > 0.2


def test_ssim_border_uses_reflect_padding():
    """The border follows numpy's 'reflect' (torch ReflectionPad2d), computed here by hand."""
    rng = _rng(2)
    x, y = rng.uniform(0, 1, (6, 7, 1)), rng.uniform(0, 1, (6, 7, 1))
    xp = np.pad(x, ((1, 1), (1, 1), (0, 0)), mode="reflect")
    yp = np.pad(y, ((1, 1), (1, 1), (0, 0)), mode="reflect")
    i, j = 0, 0  # corner pixel: window rows/cols {1, 0, 1}
    wx, wy = xp[i : i + 3, j : j + 3, 0], yp[i : i + 3, j : j + 3, 0]
    mx, my = wx.mean(), wy.mean()
    vx, vy, cxy = wx.var(), wy.var(), ((wx - mx) * (wy - my)).mean()
    c1, c2 = 0.01**2, 0.03**2
    expected = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    with jax.enable_x64(True):
        ours = warp.ssim(jnp.asarray(x), jnp.asarray(y))
    assert float(ours[0, 0, 0]) == pytest.approx(expected, abs=1e-12)


def test_photometric_error_matches_reference_formula():
    rng = _rng(3)
    x = rng.uniform(0, 1, (12, 15, 3))
    y = np.clip(x + 0.1 * rng.normal(size=x.shape), 0, 1)
    _, S = structural_similarity(
        x, y, win_size=3, use_sample_covariance=False, data_range=1, channel_axis=-1, full=True
    )
    expected = 0.85 * np.clip((1 - S) / 2, 0, 1).mean(-1) + 0.15 * np.abs(x - y).mean(-1)
    with jax.enable_x64(True):
        pe = np.asarray(warp.photometric_error(jnp.asarray(x), jnp.asarray(y)))
        pe_a = np.asarray(warp.photometric_error(jnp.asarray(x), jnp.asarray(y), alpha=0.0))
        same = np.asarray(warp.photometric_error(jnp.asarray(x), jnp.asarray(x)))
    chex.assert_shape(pe, (12, 15))
    np.testing.assert_allclose(pe[1:-1, 1:-1], expected[1:-1, 1:-1], atol=1e-7)
    np.testing.assert_allclose(pe_a, np.abs(x - y).mean(-1), atol=1e-12)
    np.testing.assert_allclose(same, 0.0, atol=1e-12)


def test_ssim_and_photometric_grads():
    rng = _rng(4)
    x = jnp.asarray(rng.uniform(0.1, 0.9, (5, 6, 2)))
    y = jnp.asarray(rng.uniform(0.1, 0.9, (5, 6, 2)))
    with jax.enable_x64(True):
        x, y = x.astype(jnp.float64), y.astype(jnp.float64)
        check_grads(jax.jit(lambda a: warp.ssim(a, y)), (x,), order=1, modes=("fwd", "rev"))
        check_grads(jax.jit(lambda a: warp.photometric_error(a, y)), (x,), order=1, modes=("rev",))
        # Identical constant images: zero variance and zero L1 (kinks), still finite.
        g = jax.grad(lambda a: warp.photometric_error(a, jnp.full_like(a, 0.5)).sum())(
            jnp.full_like(x, 0.5)
        )
        assert np.all(np.isfinite(g))


# --------------------------------------------------------------------------------------
# Bilinear sampling
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("padding", "border"), [("border", cv2.BORDER_REPLICATE), ("zeros", cv2.BORDER_CONSTANT)]
)
def test_bilinear_sample_matches_cv2_remap(padding, border):
    rng = _rng(5)
    H, W = 11, 17
    image = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    # cv2.remap quantises coordinates to 1/32 px: use coordinates on that grid, partly outside.
    u = np.round(rng.uniform(-3, W + 2, (9, 13)) * 32) / 32
    v = np.round(rng.uniform(-3, H + 2, (9, 13)) * 32) / 32
    ref = cv2.remap(
        image,
        u.astype(np.float32),
        v.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=border,
        borderValue=0,
    )
    pixels = jnp.asarray(np.stack([u, v], -1), jnp.float32)
    ours, in_bounds = warp.bilinear_sample(jnp.asarray(image), pixels, padding=padding)
    chex.assert_shape(ours, (9, 13, 3))
    np.testing.assert_allclose(ours, ref, atol=2e-6)
    inside = (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
    np.testing.assert_array_equal(in_bounds, inside)
    assert 0 < inside.mean() < 1


def test_bilinear_sample_at_pixel_centres_is_exact():
    image = _smooth_image(7, 9).astype(np.float32)
    grid = cameras.pixel_grid(7, 9)
    out, ok = warp.bilinear_sample(jnp.asarray(image), grid)
    np.testing.assert_array_equal(out, image)
    assert bool(ok.all())
    # Half-way between two columns: the mean of the two.
    mid, _ = warp.bilinear_sample(jnp.asarray(image), jnp.array([[2.5, 3.0]]))
    np.testing.assert_allclose(mid[0], (image[3, 2] + image[3, 3]) / 2, atol=1e-6)


@pytest.mark.parametrize("padding", ["border", "zeros"])
def test_bilinear_sample_grads(padding):
    rng = _rng(6)
    H, W = 6, 8
    # Fractional parts away from the kinks at integers; some coordinates in the padding band.
    base = rng.integers(-1, [W, H], size=(5, 2)).astype(np.float64)
    pixels = base + rng.uniform(0.2, 0.8, (5, 2))
    with jax.enable_x64(True):
        image = jnp.asarray(rng.uniform(0, 1, (H, W, 2)))
        pixels = jnp.asarray(pixels)

        @jax.jit
        def f(img, pix):
            return warp.bilinear_sample(img, pix, padding=padding)[0]

        check_grads(f, (image, pixels), order=1, modes=("fwd", "rev"))
        # Gradients exist and stay finite for coordinates far outside, infinite or NaN.
        bad = jnp.array([[1e9, 2.0], [-jnp.inf, 1.0], [jnp.nan, 3.0], [2.0, 3.0]])
        vals, ok = warp.bilinear_sample(image, bad, padding=padding)
        assert np.all(np.isfinite(vals))
        np.testing.assert_array_equal(ok, [False, False, False, True])
        g_img, g_pix = jax.grad(lambda i, p: f(i, p).sum(), argnums=(0, 1))(image, bad)
        assert np.all(np.isfinite(g_img)) and np.all(np.isfinite(g_pix))


def test_bilinear_sample_rejects_integer_images():
    with pytest.raises(TypeError):
        warp.bilinear_sample(jnp.zeros((3, 3, 1), jnp.uint8), jnp.zeros((2, 2)))


# --------------------------------------------------------------------------------------
# Reprojection and warping on synthetic scenes
# --------------------------------------------------------------------------------------
_PINHOLE = cameras.Pinhole(fx=28.0, fy=29.0, cx=15.2, cy=10.7)


def _depth(H, W, seed=0):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rng = _rng(seed)
    return (4.0 + 3.0 * rng.uniform() + 0.05 * u + 0.1 * v + 0.3 * np.sin(u / 3.0)).astype(
        np.float32
    )


def _fisheyes():
    kb = cameras.KannalaBrandt(
        fx=20.0, fy=20.0, cx=15.5, cy=11.0, k1=0.02, k2=-0.005, k3=0.001, k4=0.0
    )
    mei = cameras.MeiUnified(
        fx=30.0, fy=30.0, cx=15.5, cy=11.0, xi=0.8, k1=-0.05, k2=0.01, p1=0.001, p2=-0.001
    )
    return [kb, mei]


def test_depth_to_points_z_and_radial():
    H, W = 8, 10
    depth = jnp.asarray(_depth(H, W))
    pts_z, ok_z = warp.depth_to_points(_PINHOLE, depth)
    chex.assert_shape(pts_z, (H, W, 3))
    np.testing.assert_allclose(pts_z[..., 2], depth, rtol=1e-6)
    pix, _ = cameras.project(_PINHOLE, pts_z)
    np.testing.assert_allclose(pix, cameras.pixel_grid(H, W), atol=1e-4)
    pts_r, ok_r = warp.depth_to_points(_PINHOLE, depth, depth_type="radial")
    np.testing.assert_allclose(jnp.linalg.norm(pts_r, axis=-1), depth, rtol=1e-6)
    assert bool(ok_z.all()) and bool(ok_r.all())
    # Non-positive depth is invalid.
    _, ok = warp.depth_to_points(_PINHOLE, depth.at[0, 0].set(0.0).at[1, 1].set(-1.0))
    assert not bool(ok[0, 0]) and not bool(ok[1, 1]) and bool(ok[2, 2])


@pytest.mark.parametrize("cam", [_PINHOLE, *_fisheyes()], ids=["pinhole", "kb", "mei"])
def test_identity_pose_reproduces_image(cam):
    H, W = 22, 32
    image = jnp.asarray(_smooth_image(H, W), jnp.float32)
    depth_type = "z" if isinstance(cam, cameras.Pinhole) else "radial"
    for seed in (0, 1):
        depth = jnp.asarray(_depth(H, W, seed)) * (1 + 3 * seed)  # any depth
        pix, ok = warp.reproject(cam, cam, depth, jnp.eye(4), depth_type=depth_type)
        assert ok.mean() > 0.9
        np.testing.assert_allclose(
            np.asarray(pix)[np.asarray(ok)], cameras.pixel_grid(H, W)[np.asarray(ok)], atol=2e-3
        )
        warped, valid = warp.warp_image(image, cam, cam, depth, jnp.eye(4), depth_type=depth_type)
        np.testing.assert_allclose(
            np.asarray(warped)[np.asarray(valid)], np.asarray(image)[np.asarray(valid)], atol=2e-3
        )
    # The SE3 identity works the same way.
    w2, _ = warp.warp_image(
        image, cam, cam, depth, poses.from_matrix(jnp.eye(4)), depth_type=depth_type
    )
    np.testing.assert_allclose(w2, warped, atol=1e-6)


def _plane_scene(H=30, W=44):
    """Target camera looking at the plane n . X = d (target frame); a known camera motion."""
    cam_tgt = cameras.Pinhole(fx=36.0, fy=35.0, cx=21.4, cy=14.8)
    cam_src = cameras.Pinhole(fx=33.0, fy=34.0, cx=22.6, cy=15.3)
    n = np.array([0.1, -0.35, -0.93])
    n /= np.linalg.norm(n)
    d = -6.0  # n . X = d with X in front of the camera (z > 0, n_z < 0)
    T_src_tgt = np.asarray(
        poses.axis_angle_translation_to_matrix(
            jnp.array([0.03, -0.06, 0.02]), jnp.array([0.35, 0.1, -0.6])
        ),
        np.float64,
    )
    K_tgt, K_src = np.asarray(cam_tgt.K, np.float64), np.asarray(cam_src.K, np.float64)
    grid = np.asarray(cameras.pixel_grid(H, W), np.float64)
    rays = np.concatenate([grid, np.ones((H, W, 1))], -1) @ np.linalg.inv(K_tgt).T  # z = 1
    depth = d / (rays @ n)  # z-depth of the ray-plane intersection
    # Plane-induced homography target -> source: x_src ~ K_src (R + t n^T / d) K_tgt^-1 x_tgt.
    R, t = T_src_tgt[:3, :3], T_src_tgt[:3, 3]
    Hmg = K_src @ (R + np.outer(t, n) / d) @ np.linalg.inv(K_tgt)
    return cam_tgt, cam_src, depth.astype(np.float32), T_src_tgt, Hmg


def test_plane_scene_warps_exactly():
    H, W = 30, 44
    cam_tgt, cam_src, depth, T_src_tgt, Hmg = _plane_scene(H, W)
    assert depth.min() > 2 and depth.max() < 20
    pix, ok = warp.reproject(
        cam_tgt, cam_src, jnp.asarray(depth), jnp.asarray(T_src_tgt, jnp.float32)
    )
    assert bool(ok.all())
    grid = np.asarray(cameras.pixel_grid(H, W), np.float64)
    xh = np.concatenate([grid, np.ones((H, W, 1))], -1) @ Hmg.T
    pix_h = xh[..., :2] / xh[..., 2:]
    np.testing.assert_allclose(pix, pix_h, atol=2e-3)

    # The warped image equals OpenCV's homography warp of the source image.
    image_src = _smooth_image(H, W, seed=7).astype(np.float32)
    ref = cv2.warpPerspective(
        image_src,
        Hmg,
        (W, H),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    warped, valid = warp.warp_image(
        jnp.asarray(image_src),
        cam_tgt,
        cam_src,
        jnp.asarray(depth),
        jnp.asarray(T_src_tgt, jnp.float32),
    )
    valid = np.asarray(valid)
    assert 0.3 < valid.mean() < 1.0
    np.testing.assert_allclose(np.asarray(warped)[valid], ref[valid], atol=5e-3)

    # A wrong pose gives a visibly different warp (the comparison can fail).
    T_wrong = T_src_tgt.copy()
    T_wrong[0, 3] += 0.3
    w_bad, _ = warp.warp_image(
        jnp.asarray(image_src),
        cam_tgt,
        cam_src,
        jnp.asarray(depth),
        jnp.asarray(T_wrong, jnp.float32),
    )
    assert (
        np.abs(np.asarray(w_bad)[valid] - ref[valid]).mean()
        > 20 * np.abs(np.asarray(warped)[valid] - ref[valid]).mean()
    )


def test_reproject_marks_points_behind_the_source_invalid():
    H, W = 8, 10
    depth = jnp.full((H, W), 2.0)
    T = jnp.asarray(np.diag([1.0, 1.0, 1.0, 1.0])).at[2, 3].set(-5.0)  # source 5 m in front
    pix, ok = warp.reproject(_PINHOLE, _PINHOLE, depth, T)
    assert not bool(ok.any())
    assert np.all(np.isfinite(pix))
    warped, valid = warp.warp_image(jnp.ones((H, W, 1)), _PINHOLE, _PINHOLE, depth, T)
    assert not bool(valid.any()) and np.all(np.isfinite(warped))


def test_warp_grads_finite_and_correct():
    H, W = 8, 10
    cam = cameras.Pinhole(fx=12.0, fy=12.5, cx=4.6, cy=3.4)
    image_src = _smooth_image(H, W, seed=3)
    image_tgt = _smooth_image(H, W, seed=4)  # differs from the warp: no |x - y| kinks at zero
    depth = _depth(H, W)
    with jax.enable_x64(True):
        img, tgt, dep = (
            jnp.asarray(image_src),
            jnp.asarray(image_tgt),
            jnp.asarray(depth, jnp.float64),
        )

        @jax.jit
        def loss(d, aa, trans):
            T = poses.axis_angle_translation_to_matrix(aa, trans)
            w, v = warp.warp_image(img, cam, cam, d, T)
            return jnp.sum(warp.photometric_error(w, tgt)), v

        args = (dep, jnp.array([0.01, 0.02, -0.01]), jnp.array([0.05, -0.02, 0.03]))
        assert bool(loss(*args)[1].all())  # small motion: every pixel stays inside
        check_grads(lambda *a: loss(*a)[0], args, order=1, modes=("fwd", "rev"))
        # Zero and negative depths (invalid pixels) keep every gradient finite.
        bad = dep.at[0, 0].set(0.0).at[1, 2].set(-3.0)
        grads = jax.grad(lambda *a: loss(*a)[0], argnums=(0, 1, 2))(bad, jnp.zeros(3), jnp.zeros(3))
        assert all(np.all(np.isfinite(g)) for g in grads)


def test_vmap_equals_loop_and_jit_traces_once():
    H, W, B = 10, 14, 3
    rng = _rng(8)
    images = jnp.asarray(np.stack([_smooth_image(H, W, seed=s) for s in range(B)]), jnp.float32)
    depths = jnp.asarray(np.stack([_depth(H, W, seed=s) for s in range(B)]))
    Ts = jnp.stack(
        [
            poses.axis_angle_translation_to_matrix(
                jnp.asarray(rng.normal(0, 0.03, 3)), jnp.asarray(rng.normal(0, 0.3, 3))
            )
            for _ in range(B)
        ]
    )
    cams = [cameras.Pinhole(fx=20.0 + s, fy=21.0, cx=7.0 + 0.3 * s, cy=5.0) for s in range(B)]
    cam_batch = jax.tree.map(lambda *xs: jnp.stack(xs), *cams)

    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batched(images, cams, depths, Ts):
        return jax.vmap(warp.warp_image)(images, cams, cams, depths, Ts)

    warped, valid = batched(images, cam_batch, depths, Ts)
    chex.assert_shape(warped, (B, H, W, 3))
    for b in range(B):
        w_b, v_b = warp.warp_image(images[b], cams[b], cams[b], depths[b], Ts[b])
        np.testing.assert_allclose(warped[b], w_b, atol=1e-5)
        np.testing.assert_array_equal(valid[b], v_b)
    batched(images * 0.5, cam_batch, depths * 2.0, Ts)  # new values, same shapes: no retrace


# --------------------------------------------------------------------------------------
# Real data: KITTI odometry 02, SGBM stereo depth, ground-truth poses
# --------------------------------------------------------------------------------------
def _load_kitti(data_dir):
    root = data_dir / "kitti_odometry"
    rows = np.loadtxt(root / "poses" / "02.txt")
    T_world_cam0 = np.tile(np.eye(4), (len(rows), 1, 1))
    T_world_cam0[:, :3] = rows.reshape(-1, 3, 4)
    P = {}
    for line in (root / "sequences" / "02" / "calib.txt").read_text().splitlines():
        key, values = line.split(":")
        P[key] = np.array(values.split(), dtype=np.float64).reshape(3, 4)

    def image(cam, i):
        bgr = cv2.imread(str(root / "sequences" / "02" / cam / f"{i:06d}.png"))
        return bgr[..., ::-1].copy()

    return T_world_cam0, P, image


def _sgbm_depth(left, right, fx, baseline):
    """Test-side reference depth from the rectified colour pair (OpenCV semi-global matching)."""
    block = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=64,
        blockSize=block,
        P1=8 * 3 * block**2,
        P2=32 * 3 * block**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
    )
    disp = (
        sgbm.compute(
            cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        ).astype(np.float32)
        / 16.0
    )
    valid = disp > 1.0
    depth = np.where(valid, fx * baseline / np.where(valid, disp, 1.0), 0.0)
    return depth.astype(np.float32), valid


@pytest.mark.realdata
def test_real_kitti_warp_prefers_true_pose_and_scale(data_dir):
    T_world_cam0, P, image = _load_kitti(data_dir)
    # Rectified colour cameras: T_cam_cam0 = [I | K^-1 P[:, 3]] (computed here with numpy).
    t2 = np.linalg.solve(P["P2"][:, :3], P["P2"][:, 3])
    t3 = np.linalg.solve(P["P3"][:, :3], P["P3"][:, 3])
    baseline = t2[0] - t3[0]
    assert baseline == pytest.approx(0.533, abs=0.002)
    T_c2_c0 = np.eye(4)
    T_c2_c0[:3, 3] = t2
    T_world_cam2 = T_world_cam0 @ np.linalg.inv(T_c2_c0)

    H0, W0 = 376, 1241
    H, W = H0 // 2, W0 // 2  # half resolution keeps SGBM and the warps fast
    cam = cameras.Pinhole.from_K(jnp.asarray(P["P2"][:, :3])).scaled(W / W0, H / H0)
    fx = float(cam.fx)

    def half(img):
        return cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)

    @jax.jit
    def error_map(src, tgt, depth, T):
        warped, valid = warp.warp_image(src, cam, cam, depth, T)
        return warp.photometric_error(warped, tgt), valid

    yaw2 = np.asarray(
        poses.axis_angle_translation_to_matrix(
            jnp.array([0.0, np.deg2rad(2.0), 0.0]), jnp.zeros(3)
        ),
        np.float64,
    )
    totals = {}
    for t in (1, 2, 3):
        left, right = half(image("image_2", t)), half(image("image_3", t))
        depth, depth_ok = _sgbm_depth(left, right, fx, baseline)
        assert depth_ok.mean() > 0.5
        tgt = jnp.asarray(left / 255.0, jnp.float32)
        for s in (t - 1, t + 1):
            src = jnp.asarray(half(image("image_2", s)) / 255.0, jnp.float32)
            # Target points -> source frame: T_src_tgt = inv(T_world_src) @ T_world_tgt.
            T_gt = np.linalg.inv(T_world_cam2[s]) @ T_world_cam2[t]
            T_no_t = T_gt.copy()
            T_no_t[:3, 3] = 0.0
            variants = {
                "gt": (T_gt, 1.0),
                "translation=0": (T_no_t, 1.0),
                "yaw+2deg": (yaw2 @ T_gt, 1.0),
                "depth x0.5": (T_gt, 0.5),
                "depth x2": (T_gt, 2.0),
            }
            maps, masks = {}, []
            for name, (T, scale) in variants.items():
                pe, valid = error_map(
                    src, tgt, jnp.asarray(depth * scale), jnp.asarray(T, jnp.float32)
                )
                maps[name] = np.asarray(pe)
                masks.append(np.asarray(valid) & depth_ok)
            common = np.logical_and.reduce(masks)  # compare every variant on the same pixels
            assert common.mean() > 0.3
            for name, pe in maps.items():
                totals.setdefault(name, []).append(float(pe[common].mean()))
    means = {name: float(np.mean(v)) for name, v in totals.items()}
    print("\nKITTI 02 frames 1-3 <- t+-1, half resolution, mean photometric error:", means)
    for name, values in totals.items():
        print(f"  {name:14s}", " ".join(f"{x:.4f}" for x in values))
    for name in ("translation=0", "yaw+2deg", "depth x0.5", "depth x2"):
        # Every pair individually, and by a clear margin on average.
        assert all(g < w for g, w in zip(totals["gt"], totals[name], strict=True)), name
        assert means["gt"] < 0.8 * means[name], name
