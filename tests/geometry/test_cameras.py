"""Camera models against OpenCV values, round trips, gradients, singularities and jit/vmap."""

from __future__ import annotations

import json

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxvision3d.errors import CalibrationError, CameraParameterError, ShapeError
from jaxvision3d.geometry import cameras as C

MEI_SETS = ["mei_kitti360_image02", "mei_mild"]
KB_SETS = ["kb_wide", "kb_strong"]
# Image sizes the golden sets were drawn for (pixels inside them get the float32 bound).
IMAGE_SIZE = {
    "mei_kitti360_image02": (1400, 1400),
    "mei_mild": (480, 640),
    "kb_wide": (960, 1280),
    "kb_strong": (1024, 1024),
}


@pytest.fixture(scope="module")
def goldens(testdata_dir):
    return dict(np.load(testdata_dir / "camera_goldens.npz"))


def make(name: str, params) -> C.Camera:
    return (C.MeiUnified if name.startswith("mei") else C.KannalaBrandt)(*params)


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- goldens
@pytest.mark.parametrize("name", MEI_SETS + KB_SETS)
def test_golden_project_float64(goldens, name):
    with jax.enable_x64(True):
        cam = make(name, goldens[f"{name}_params"])
        pixels, valid = cam.project(goldens[f"{name}_points"])
        assert pixels.dtype == jnp.float64
        assert bool(jnp.all(valid))
        np.testing.assert_allclose(pixels, goldens[f"{name}_pixels"], atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", MEI_SETS + KB_SETS)
def test_golden_project_float32_inside_image(goldens, name):
    cam = make(name, goldens[f"{name}_params"].astype(np.float32))
    pixels, valid = cam.project(goldens[f"{name}_points"].astype(np.float32))
    assert pixels.dtype == jnp.float32
    ref = goldens[f"{name}_pixels"]
    h, w = IMAGE_SIZE[name]
    inside = (ref[:, 0] >= 0) & (ref[:, 0] < w) & (ref[:, 1] >= 0) & (ref[:, 1] < h)
    assert inside.sum() > 100
    err = np.abs(np.asarray(pixels, np.float64) - ref)[inside]
    assert err.max() <= 2e-3, err.max()
    assert bool(jnp.all(valid[inside]))


@pytest.mark.parametrize("name", MEI_SETS + KB_SETS)
def test_golden_unproject_float64(goldens, name):
    """OpenCV's undistorted (x/z, y/z) define the same ray as ours (up to the sign of z)."""
    with jax.enable_x64(True):
        cam = make(name, goldens[f"{name}_params"])
        rays, valid = cam.unproject(goldens[f"{name}_pixels"])
        rays = np.asarray(rays)
        xy = goldens[f"{name}_undistorted_xy"]
        ref = unit(np.concatenate([xy, np.ones_like(xy[:, :1])], 1)) * np.sign(rays[:, 2:])
        rows = goldens.get(f"{name}_undistort_converged", np.ones(len(xy), bool))
        assert bool(np.all(np.asarray(valid)))
        np.testing.assert_allclose(rays[rows], ref[rows], atol=1e-9)
        # Where OpenCV's own iteration did not converge, ours still recovers the true ray.
        np.testing.assert_allclose(rays, unit(goldens[f"{name}_points"]), atol=1e-9)


def test_pinhole_matches_cv2_project_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-5, -2, 1], [5, 2, 40], size=(500, 3))
    K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0, 0, 1]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, None)
    with jax.enable_x64(True):
        pixels, valid = C.Pinhole.from_K(K).project(pts)
    np.testing.assert_allclose(pixels, ref[:, 0], atol=1e-9)
    assert bool(jnp.all(valid))


def test_kb_matches_cv2_fisheye_on_random_points():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(400, 3)) + np.array([0, 0, 2.5])
    pts = pts[pts[:, 2] > 0.2]
    K = np.array([[380.0, 0, 640.0], [0, 382.0, 480.0], [0, 0, 1]])
    D = np.array([0.08, -0.02, 0.004, -0.0005])
    ref, _ = cv2.fisheye.projectPoints(pts[:, None], np.zeros(3), np.zeros(3), K, D)
    with jax.enable_x64(True):
        pixels, _ = C.KannalaBrandt.from_opencv(K, D).project(pts)
    np.testing.assert_allclose(pixels, ref[:, 0], atol=1e-8)


# --------------------------------------------------------------------------- round trips
def _fov_points(rng, n, max_angle):
    """Random directions within ``max_angle`` of the optical axis, random distances."""
    theta = rng.uniform(0, max_angle, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    return d * rng.uniform(0.5, 80, (n, 1))


@pytest.mark.parametrize(
    "factory, max_angle",
    [
        (lambda g: C.Pinhole(700.0, 710.0, 320.0, 240.0, 0.5), np.deg2rad(70)),
        (lambda g: C.KannalaBrandt(*g["kb_wide_params"]), np.deg2rad(95)),
        (lambda g: C.KannalaBrandt(*g["kb_strong_params"]), np.deg2rad(80)),
        (lambda g: C.MeiUnified(*g["mei_kitti360_image02_params"]), np.deg2rad(100)),
        (lambda g: C.MeiUnified(*g["mei_mild_params"]), np.deg2rad(85)),
    ],
    ids=["pinhole", "kb_wide", "kb_strong", "mei_kitti360", "mei_mild"],
)
def test_roundtrip_float64(goldens, factory, max_angle):
    rng = np.random.default_rng(3)
    pts = _fov_points(rng, 3000, max_angle)
    with jax.enable_x64(True):
        cam = factory(goldens)
        pixels, valid = cam.project(pts)
        rays, rvalid = cam.unproject(pixels)
        assert bool(jnp.all(valid & rvalid))
        np.testing.assert_allclose(rays, unit(pts), atol=1e-9)
        for depth_type, depth in [("z", pts[:, 2]), ("radial", np.linalg.norm(pts, axis=1))]:
            back, bvalid = cam.backproject(pixels, depth, depth_type=depth_type)
            # z-depth cannot place a point on a ray at or behind the image plane.
            expected = pts[:, 2] > 1e-6 * 80 if depth_type == "z" else np.ones(len(pts), bool)
            np.testing.assert_array_equal(bvalid, expected)
            np.testing.assert_allclose(back[expected], pts[expected], atol=1e-9 * 80, rtol=1e-9)


def test_mei_validity_cone_and_wide_field():
    with jax.enable_x64(True):
        cam = C.MeiUnified(1336.0, 1335.0, 717.0, 705.0, 2.2134, 0.0168, 1.65, 4e-4, 4e-4)
        # xi > 1: valid for zs > -1/xi, i.e. up to acos(-1/xi) ~ 117 degrees from the axis.
        limit = np.arccos(-1 / 2.2134)
        angles = np.array([0.0, 1.0, limit - 0.02, limit + 0.02, np.pi])
        pts = np.stack([np.sin(angles), np.zeros(5), np.cos(angles)], 1) * 5
        pixels, valid = cam.project(pts)
        assert np.asarray(valid).tolist() == [True, True, True, False, False]
        assert bool(jnp.all(jnp.isfinite(pixels)))
        # A pixel far outside the lifted sphere is flagged invalid, not NaN.
        rays, rvalid = cam.unproject(jnp.array([[1e5, 1e5]]))
        assert not bool(rvalid[0]) and bool(jnp.all(jnp.isfinite(rays)))


def test_pinhole_invalid_behind_and_finite():
    cam = C.Pinhole(500.0, 500.0, 320.0, 240.0)
    pixels, valid = cam.project(jnp.array([[1.0, 1.0, -2.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))
    assert not bool(jnp.any(valid))
    assert bool(jnp.all(jnp.isfinite(pixels)))


# --------------------------------------------------------------------------- gradients
def _cameras(goldens):
    return {
        "pinhole": C.Pinhole(700.0, 710.0, 320.0, 240.0, 0.3),
        "kb": C.KannalaBrandt(*goldens["kb_wide_params"]),
        "mei": C.MeiUnified(*goldens["mei_kitti360_image02_params"]),
    }


@pytest.mark.parametrize("name", ["pinhole", "kb", "mei"])
def test_check_grads_points_and_parameters(goldens, name):
    with jax.enable_x64(True):
        cam = _cameras(goldens)[name]
        pts = jnp.array([[0.3, -0.2, 2.0], [1.0, 0.5, 3.0], [-2.0, 0.4, 1.0]])
        check_grads(lambda p: cam.project(p)[0], (pts,), order=1, modes=("fwd", "rev"))
        pixels = cam.project(pts)[0]
        check_grads(lambda q: cam.unproject(q)[0], (pixels,), order=1, modes=("fwd", "rev"))
        leaves, treedef = jax.tree.flatten(cam)

        def proj(*params):
            return jax.tree.unflatten(treedef, params).project(pts)[0]

        def unproj(*params):  # implicit gradients through the iterative inverse
            return jax.tree.unflatten(treedef, params).unproject(pixels)[0]

        check_grads(proj, tuple(leaves), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)
        check_grads(unproj, tuple(leaves), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["pinhole", "kb", "mei"])
def test_grad_finite_at_singularities(goldens, name):
    cam = _cameras(goldens)[name]

    def loss_points(p):
        pixels, _ = cam.project(p)
        return jnp.sum(pixels)

    def loss_pixels(q):
        rays, _ = cam.unproject(q)
        return jnp.sum(rays)

    singular = {
        "principal point": jnp.array([[0.0, 0.0, 2.0]]),
        "z -> 0": jnp.array([[0.1, 0.1, 0.0]]),
        "origin": jnp.zeros((1, 3)),
        "behind": jnp.array([[0.0, 0.0, -1.0]]),
    }
    for what, p in singular.items():
        g = jax.grad(loss_points)(p)
        assert bool(jnp.all(jnp.isfinite(g))), (name, what, g)
        # The parameter gradient too.
        gp = jax.grad(lambda c, p=p: jnp.sum(c.project(p)[0]))(cam)
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(gp)), (name, what)
    g = jax.grad(loss_pixels)(jnp.stack([cam.cx, cam.cy])[None])
    assert bool(jnp.all(jnp.isfinite(g)))
    # At the principal point the guarded branch must give the true Jacobian (central
    # differences in float64 around the axis, where the model is smooth).
    with jax.enable_x64(True):
        cam64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), cam)
        axis_point = jnp.array([0.0, 0.0, 2.0])
        jac = jax.jacfwd(lambda p: cam64.project(p)[0])(axis_point)
        h = 1e-6
        fd = [
            (cam64.project(axis_point + h * e)[0] - cam64.project(axis_point - h * e)[0]) / (2 * h)
            for e in jnp.eye(3)
        ]
        np.testing.assert_allclose(jac, jnp.stack(fd, -1), rtol=1e-6, atol=1e-6)


def test_grad_finite_at_mei_boundary():
    cam = C.MeiUnified(1336.0, 1335.0, 717.0, 705.0, 2.2134, 0.0168, 1.65, 4e-4, 4e-4)
    limit = float(np.arccos(-1 / 2.2134))
    for angle in (limit - 1e-6, limit, limit + 1e-6):
        p = jnp.array([np.sin(angle), 0.0, np.cos(angle)]) * 3.0
        g = jax.grad(lambda q: jnp.sum(cam.project(q)[0]))(p)
        assert bool(jnp.all(jnp.isfinite(g)))
    # The lifting's square root vanishes at r^2 = 1 / (xi^2 - 1).
    r_edge = 1.0 / np.sqrt(2.2134**2 - 1)
    cam0 = C.MeiUnified(500.0, 500.0, 320.0, 240.0, 2.2134)
    for r in (r_edge * (1 - 1e-7), r_edge, r_edge * (1 + 1e-7)):
        pix = jnp.array([320.0 + 500.0 * r, 240.0])
        g = jax.grad(lambda q: jnp.sum(cam0.unproject(q)[0]))(pix)
        assert bool(jnp.all(jnp.isfinite(g)))


# --------------------------------------------------------------------------- jit / vmap
def test_vmap_over_cameras_equals_loop(goldens):
    params = np.stack([goldens["kb_wide_params"], goldens["kb_strong_params"]]).astype(np.float32)
    cams = C.KannalaBrandt(*params.T)  # a batch of two cameras
    pts = jnp.asarray(_fov_points(np.random.default_rng(5), 64, 1.2), jnp.float32)
    batched, bvalid = jax.vmap(lambda c: C.project(c, pts))(cams)
    for i in range(2):
        single, svalid = C.KannalaBrandt(*params[i]).project(pts)
        np.testing.assert_allclose(batched[i], single, rtol=1e-6, atol=1e-4)
        assert bool(jnp.all(bvalid[i] == svalid))


def test_vmap_over_points_equals_batch(goldens):
    cam = C.MeiUnified(*goldens["mei_mild_params"].astype(np.float32))
    pix = jnp.asarray(goldens["mei_mild_pixels"][:50], jnp.float32)
    rays_v, _ = jax.vmap(cam.unproject)(pix)
    rays_b, _ = cam.unproject(pix)
    np.testing.assert_allclose(rays_v, rays_b, atol=1e-6)


@pytest.mark.parametrize("name", ["pinhole", "kb", "mei"])
def test_jit_traces_once_and_matches_eager(goldens, name):
    cam = _cameras(goldens)[name]
    pts = jnp.asarray(_fov_points(np.random.default_rng(6), 32, 1.0), jnp.float32)
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def roundtrip(c, p):
        pixels, _ = C.project(c, p)
        return pixels, C.unproject(c, pixels)[0]

    eager = (C.project(cam, pts)[0], C.unproject(cam, C.project(cam, pts)[0])[0])
    for scale in (1.0, 1.5):  # new values, same shapes: no retrace
        out = roundtrip(cam.replace(fx=cam.fx * scale), pts)
    out = roundtrip(cam, pts)
    np.testing.assert_allclose(out[0], eager[0], rtol=1e-5)
    np.testing.assert_allclose(out[1], eager[1], atol=1e-5)


# --------------------------------------------------------------------------- constructors
def test_from_P_and_translation(data_dir):
    lines = (data_dir / "kitti_object/training/calib/000000.txt").read_text().splitlines()
    P2 = np.array([float(x) for x in lines[2].split()[1:]]).reshape(3, 4)
    P3 = np.array([float(x) for x in lines[3].split()[1:]]).reshape(3, 4)
    with jax.enable_x64(True):
        cam = C.Pinhole.from_P(P2)
        np.testing.assert_allclose(cam.K, P2[:, :3])
        t2, t3 = C.translation_from_P(P2), C.translation_from_P(P3)
        baseline = float(t2[0] - t3[0])
        assert 0.5 < baseline < 0.58  # KITTI stereo baseline, about 0.54 m
        # Projecting a rectified point with P2 equals the camera applied to (X + t2).
        X = np.array([2.0, 1.5, 20.0])
        ref = P2 @ np.append(X, 1.0)
        np.testing.assert_allclose(cam.project(X + t2)[0], ref[:2] / ref[2], atol=1e-9)


def test_from_opencv_arrays(goldens):
    p = goldens["kb_wide_params"]
    K = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1]])
    with jax.enable_x64(True):
        a = C.KannalaBrandt.from_opencv(K, p[4:])
        b = C.KannalaBrandt(*p)
        np.testing.assert_allclose(
            a.project(goldens["kb_wide_points"])[0], b.project(goldens["kb_wide_points"])[0]
        )
    m = goldens["mei_mild_params"]
    K = np.array([[m[0], 0, m[2]], [0, m[1], m[3]], [0, 0, 1]])
    cam = C.MeiUnified.from_opencv(K, m[5:], m[4])
    assert float(cam.xi) == pytest.approx(m[4])


KITTI360_YAML = """%YAML:1.0
---
model_type: MEI
camera_name: image_02
image_width: 1400
image_height: 1400
mirror_parameters:
   xi: {xi}
distortion_parameters:
   k1: {k1}
   k2: {k2}
   p1: {p1}
   p2: {p2}
projection_parameters:
   gamma1: {gamma1}
   gamma2: {gamma2}
   u0: {u0}
   v0: {v0}
"""


def _kitti360_values(data_dir):
    sample = json.loads((data_dir / "kitti360_fisheye/kitti360_sample.json").read_text())
    flat = {}

    def walk(d):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v)
            else:
                flat[k] = v

    walk(sample)
    alias = {
        "gamma1": ("gamma1", "fx"),
        "gamma2": ("gamma2", "fy"),
        "u0": ("u0", "cx"),
        "v0": ("v0", "cy"),
        "xi": ("xi",),
        "k1": ("k1",),
        "k2": ("k2",),
        "p1": ("p1",),
        "p2": ("p2",),
    }
    return {k: next(flat[n] for n in names if n in flat) for k, names in alias.items()}


def test_kitti360_yaml_matches_the_official_golden(tmp_path, data_dir, goldens):
    values = _kitti360_values(data_dir)
    path = tmp_path / "image_02.yaml"
    path.write_text(KITTI360_YAML.format(**values))
    with jax.enable_x64(True):
        cam, size = C.read_kitti360_yaml(path)
        assert size == (1400, 1400)
        np.testing.assert_allclose(
            [cam.fx, cam.fy, cam.cx, cam.cy, cam.xi, cam.k1, cam.k2, cam.p1, cam.p2],
            goldens["mei_kitti360_image02_params"],
            rtol=1e-12,
        )


def test_kitti360_yaml_errors(tmp_path):
    with pytest.raises(CalibrationError, match="missing.yaml"):
        C.read_kitti360_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        KITTI360_YAML.format(xi="abc", k1=0, k2=0, p1=0, p2=0, gamma1=1, gamma2=1, u0=0, v0=0)
    )
    with pytest.raises(CalibrationError, match=r"bad.yaml:8: xi: not a number"):
        C.read_kitti360_yaml(bad)
    neg = tmp_path / "neg.yaml"
    neg.write_text(
        KITTI360_YAML.format(xi=-1, k1=0, k2=0, p1=0, p2=0, gamma1=1, gamma2=1, u0=0, v0=0)
    )
    with pytest.raises(CalibrationError, match="xi must be >= 0"):
        C.read_kitti360_yaml(neg)


def test_scaled_and_cropped_keep_projections_consistent(goldens):
    """Projecting with the resized camera equals resizing the projected pixel coordinates."""
    rng = np.random.default_rng(7)
    pts = _fov_points(rng, 200, 1.0)
    with jax.enable_x64(True):
        for cam in _cameras(goldens).values():
            pixels, _ = cam.project(pts)
            sx, sy = 0.5, 0.4
            small, _ = cam.scaled(sx, sy).project(pts)
            np.testing.assert_allclose(small[:, 0], (pixels[:, 0] + 0.5) * sx - 0.5, atol=1e-9)
            np.testing.assert_allclose(small[:, 1], (pixels[:, 1] + 0.5) * sy - 0.5, atol=1e-9)
            crop, _ = cam.cropped(top=100, left=7).project(pts)
            np.testing.assert_allclose(crop, pixels - np.array([7.0, 100.0]), atol=1e-9)


def test_resize_convention_matches_cv2_resize():
    """``scaled`` maps pixel coordinates the way ``cv2.resize`` samples them.

    An image whose value is its own u (or v) coordinate, resized bilinearly, holds at each new
    pixel the old coordinate it was sampled from; the scaled camera must say the same.
    """
    h, w = 60, 80
    v, u = np.mgrid[:h, :w].astype(np.float64)
    cam = C.Pinhole(100.0, 100.0, 30.0, 20.0)
    for new_w, new_h in [(40, 30), (200, 90)]:
        ru = cv2.resize(u, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        rv = cv2.resize(v, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        small = cam.scaled(new_w / w, new_h / h)
        # The new image's pixel (cx', cy') samples the old image at (cx, cy).
        i, j = int(np.floor(small.cy)), int(np.floor(small.cx))
        fy, fx = float(small.cy) - i, float(small.cx) - j

        def bil(img, i=i, j=j, fy=fy, fx=fx):
            return (1 - fy) * ((1 - fx) * img[i, j] + fx * img[i, j + 1]) + fy * (
                (1 - fx) * img[i + 1, j] + fx * img[i + 1, j + 1]
            )

        np.testing.assert_allclose([bil(ru), bil(rv)], [30.0, 20.0], atol=1e-6)


# --------------------------------------------------------------------------- bad input
def test_bad_parameters_raise():
    with pytest.raises(CameraParameterError, match="fx"):
        C.Pinhole(-1.0, 1.0, 0.0, 0.0)
    with pytest.raises(CameraParameterError, match="fy"):
        C.KannalaBrandt(1.0, 0.0, 0.0, 0.0)
    with pytest.raises(CameraParameterError, match="xi must be >= 0"):
        C.MeiUnified(1.0, 1.0, 0.0, 0.0, -0.5)
    with pytest.raises(CameraParameterError, match="finite"):
        C.MeiUnified(1.0, 1.0, float("nan"), 0.0, 0.5)
    with pytest.raises(CameraParameterError, match="incompatible shapes"):
        C.Pinhole(np.ones(2), np.ones(3), 0.0, 0.0)
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        C.Pinhole(1.0, 1.0, 0.0, 0.0).project(jnp.ones((4, 2)))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 2\)"):
        C.Pinhole(1.0, 1.0, 0.0, 0.0).unproject(jnp.ones((4, 3)))
    with pytest.raises(ShapeError):
        C.Pinhole.from_K(np.eye(4))
    with pytest.raises(ValueError, match="depth_type"):
        C.KannalaBrandt(1.0, 1.0, 0.0, 0.0).backproject(
            jnp.zeros((1, 2)), jnp.ones(1), depth_type="disparity"
        )


def test_traced_out_of_range_parameters_mark_outputs_invalid():
    """Under jit the eager checks cannot run: a negative xi must not give valid NaNs."""
    pts = jnp.array([[0.5, 0.2, 2.0], [0.0, 0.0, 1.0]])

    @jax.jit
    def f(xi):
        cam = C.MeiUnified(500.0, 500.0, 320.0, 240.0, xi)
        pixels, valid = cam.project(pts)
        rays, rvalid = cam.unproject(pixels)
        return pixels, valid, rays, rvalid

    pixels, valid, rays, rvalid = f(-0.9)
    for x in (pixels, rays):
        assert bool(jnp.all(jnp.isfinite(x)))
    assert not bool(jnp.any(valid)) and not bool(jnp.any(rvalid))


def test_kannala_brandt_fitted_to_mei_projects_like_it():
    """The KITTI-360 image_02 Mei model and its KB fit agree on rays up to the fitted angle."""
    mei = C.MeiUnified(1336.0, 1335.8, 716.0, 705.7, 2.2134, 0.01657, 1.6797)
    kb, err = C.kannala_brandt_from_mei(mei)
    assert err < 0.1
    theta = np.linspace(0.0, np.radians(95.0), 200)
    phi = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    t, f = np.meshgrid(theta, phi)
    rays = np.stack([np.sin(t) * np.cos(f), np.sin(t) * np.sin(f), np.cos(t)], -1)
    uv_mei, ok_mei = mei.project(jnp.asarray(rays))
    uv_kb, ok_kb = kb.project(jnp.asarray(rays))
    assert bool(jnp.all(ok_mei & ok_kb))
    # fx != fy by 0.2 px: the KB fit shares Mei's focal ratio, so allow a fraction of a pixel.
    assert float(jnp.max(jnp.linalg.norm(uv_mei - uv_kb, axis=-1))) < 0.5
    # A camera at rest on the axis maps to the principal point in both.
    np.testing.assert_allclose(np.asarray(uv_kb[:, 0]), [[716.0, 705.7]] * 16, atol=1e-6)


# --------------------------------------------------------------------------- corrupted yaml
def _write_real_yaml(tmp_path, data_dir):
    """The KITTI-360 image_02.yaml rebuilt from the official values in the shared sample (the
    original file is not in the shared data, see PROVENANCE.md)."""
    path = tmp_path / "image_02.yaml"
    path.write_text(KITTI360_YAML.format(**_kitti360_values(data_dir)))
    return path


def test_kitti360_yaml_corruptions_are_calibration_errors(tmp_path, data_dir):
    real = _write_real_yaml(tmp_path, data_dir)
    text = real.read_text()
    with jax.enable_x64(True):
        cam, size = C.read_kitti360_yaml(real)
    assert size == (1400, 1400)
    assert float(cam.cy) == _kitti360_values(data_dir)["v0"]

    def check(name, content, pattern):
        p = tmp_path / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
        with pytest.raises(CalibrationError, match=pattern) as info:
            C.read_kitti360_yaml(p)
        assert info.value.path == str(p) and info.value.line is not None, str(info.value)
        return info.value

    # Truncated in the middle of the last number: "v0: 7.0" instead of 705.76...
    cut = text.index("v0: ") + len("v0: 7.0")
    e = check("truncated.yaml", text[:cut], r"truncated.yaml:18: .*truncated")
    assert e.line == 18
    # Truncated before the last key: the missing key is named.
    check("short.yaml", text[: text.index("   v0:")], r"short.yaml:\d+: .*missing key 'v0'")
    # A duplicate key is not silently overridden.
    dup = text.replace("   k1:", "   xi: 1.5\n   k1:")
    check("dup.yaml", dup, r"dup.yaml:10: duplicate key 'xi' \(first on line 8\)")
    # Image sizes must be positive integers.
    for bad in ("0", "-5", "12.5", "abc"):
        check(
            f"width{bad}.yaml",
            text.replace("image_width: 1400", f"image_width: {bad}"),
            r":5: image_width",
        )
    # Binary garbage is a CalibrationError, not a UnicodeDecodeError.
    check("binary.yaml", b"%YAML:1.0\n---\n\x89PNG\r\n\x1a\n\xff\xfe\x00\x00", r"binary.yaml:3: ")
    check("nul.yaml", text.encode().replace(b"model_type", b"mo\x00del_type"), r"nul.yaml:3: ")
    # Out-of-range parameters name their line.
    check("neg.yaml", text.replace("xi: 2.", "xi: -2."), r"neg.yaml:8: .*xi must be >= 0")
