"""Tests of jaxvision3d.depth.slic3d: Lab against scikit-image, the assignment against a plain
NumPy SLIC with the same rules, and the 2D variant against ``skimage.segmentation.slic``."""

from __future__ import annotations

import cv2
import jax
import numpy as np
import pytest
from skimage import color, segmentation

from jaxvision3d.depth import slic3d as S
from jaxvision3d.errors import ShapeError


def _kitti_rgb(data_dir, size=(640, 192)):
    path = data_dir / "kitti_depth" / "kitti_rgb.png"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)[..., ::-1])


def _asa(a, b):
    """Achievable segmentation accuracy of segmentation ``a`` with respect to ``b``."""
    hist = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(hist, (a.ravel(), b.ravel()), 1)
    return hist.max(axis=1).sum() / a.size


def _boundary_recall(a, b, tol=2):
    """Fraction of ``b``'s boundary pixels within ``tol`` px of a boundary of ``a``."""
    ea = segmentation.find_boundaries(a, mode="thick").astype(np.uint8)
    eb = segmentation.find_boundaries(b, mode="thick")
    near = cv2.dilate(ea, np.ones((2 * tol + 1, 2 * tol + 1), np.uint8)) > 0
    return (near & eb).sum() / eb.sum()


def _grid_labels(h, w, rows, cols):
    r = np.minimum((np.arange(h) // (h / rows)).astype(int), rows - 1)
    c = np.minimum((np.arange(w) // (w / cols)).astype(int), cols - 1)
    return r[:, None] * cols + c[None, :]


def test_lab_matches_skimage():
    rng = np.random.default_rng(0)
    dark = rng.random((100, 3)) * 0.05  # both branches of the gamma and of f(t)
    rgb = np.concatenate([rng.random((500, 3)), dark, np.eye(3), np.zeros((1, 3))])
    with jax.enable_x64(True):
        lab = np.asarray(S.rgb_to_lab(rgb))
    np.testing.assert_allclose(lab, color.rgb2lab(rgb), atol=1e-9)
    lab32 = np.asarray(S.rgb_to_lab(rgb.astype(np.float32)))
    np.testing.assert_allclose(lab32, color.rgb2lab(rgb), atol=5e-4)
    u8 = (rng.random((7, 5, 3)) * 255).astype(np.uint8)
    np.testing.assert_allclose(np.asarray(S.rgb_to_lab(u8)), color.rgb2lab(u8), atol=5e-4)


def _numpy_slic(image, depth, rows, cols, iters, w_lab, w_depth, w_img):
    """Straightforward per-pixel SLIC with the module's rules (seeds, window, distance, update)."""
    h, w = depth.shape
    sv, su = h / rows, w / cols
    lab = color.rgb2lab(image).reshape(-1, 3)
    vv, uu = np.mgrid[0:h, 0:w]
    feats = np.concatenate(
        [lab, depth.reshape(-1, 1), (uu / su).reshape(-1, 1), (vv / sv).reshape(-1, 1)], axis=1
    )
    seeds = []
    for r in range(rows):
        for c in range(cols):
            v = int(np.clip(np.round((r + 0.5) * sv - 0.5), 0, h - 1))
            u = int(np.clip(np.round((c + 0.5) * su - 0.5), 0, w - 1))
            seeds.append(feats[v * w + u])
    seeds = np.array(seeds)
    cell_r = np.minimum((vv.ravel() // sv).astype(int), rows - 1)
    cell_c = np.minimum((uu.ravel() // su).astype(int), cols - 1)
    cand = np.stack(
        [
            np.clip(cell_r + dr, 0, rows - 1) * cols + np.clip(cell_c + dc, 0, cols - 1)
            for dr in (-1, 0, 1)
            for dc in (-1, 0, 1)
        ],
        axis=1,
    )
    for _ in range(iters):
        diff = feats[:, None, :] - seeds[cand]
        dist = (
            w_lab * np.linalg.norm(diff[..., :3], axis=-1)
            + w_depth * np.abs(diff[..., 3])
            + w_img * np.linalg.norm(diff[..., 4:], axis=-1)
        )
        labels = cand[np.arange(h * w), np.argmin(dist, axis=1)]
        for k in range(rows * cols):
            sel = labels == k
            if sel.any():
                seeds[k] = feats[sel].mean(axis=0)
    return labels.reshape(h, w), seeds


@pytest.mark.parametrize(("w_depth", "w_img"), [(1.0, 1.0), (0.5, 10.0)])
def test_matches_numpy_slic(w_depth, w_img):
    rng = np.random.default_rng(1)
    h, w, rows, cols = 27, 41, 3, 4
    image = cv2.GaussianBlur(rng.random((h, w, 3)), (0, 0), 2.0)
    depth = 5.0 + 40.0 * cv2.GaussianBlur(rng.random((h, w)), (0, 0), 3.0)
    ref_labels, ref_seeds = _numpy_slic(image, depth, rows, cols, 3, 1.0, w_depth, w_img)
    with jax.enable_x64(True):
        out = S.slic3d(
            image, depth, n_rows=rows, n_cols=cols, num_iters=3, w_depth=w_depth, w_img=w_img
        )
        labels = np.asarray(out.labels)
    assert labels.dtype == np.int32 and labels.shape == (h, w)
    np.testing.assert_array_equal(labels, ref_labels)
    np.testing.assert_allclose(np.asarray(out.mean_lab), ref_seeds[:, :3], atol=1e-9)
    np.testing.assert_allclose(np.asarray(out.mean_depth), ref_seeds[:, 3], atol=1e-9)
    np.testing.assert_allclose(
        np.asarray(out.centers_uv), ref_seeds[:, 4:] * [w / cols, h / rows], atol=1e-9
    )


def test_statistics_and_locality():
    rng = np.random.default_rng(2)
    h, w, rows, cols = 40, 72, 4, 6
    image = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.5)
    depth = (3.0 + 50.0 * rng.random((h, w))).astype(np.float32)
    out = S.slic3d(image, depth, n_rows=rows, n_cols=cols)
    labels = np.asarray(out.labels)
    k = rows * cols
    assert labels.min() >= 0 and labels.max() < k
    counts = np.bincount(labels.ravel(), minlength=k)
    np.testing.assert_array_equal(np.asarray(out.counts), counts)
    vv, uu = np.mgrid[0:h, 0:w]
    for i in np.flatnonzero(counts):
        sel = labels == i
        np.testing.assert_allclose(out.centers_uv[i], [uu[sel].mean(), vv[sel].mean()], atol=1e-3)
        np.testing.assert_allclose(out.mean_depth[i], depth[sel].mean(), rtol=1e-4)
    # Every pixel lies within the 3 x 3 cells around its own grid cell's seed.
    cell = _grid_labels(h, w, rows, cols)
    assert np.all(np.abs(labels // cols - cell // cols) <= 1)
    assert np.all(np.abs(labels % cols - cell % cols) <= 1)


def test_depth_term_separates_what_colour_cannot():
    # Uniform colour, a depth step at an off-grid column: only the 3D variant follows it.
    h, w = 40, 60
    image = np.full((h, w, 3), 0.5, np.float32)
    depth = np.where(np.arange(w)[None, :] < 30, 10.0, 40.0) * np.ones((h, 1), np.float32)
    truth = (np.arange(w)[None, :] >= 30) * np.ones((h, 1), int)
    seg3 = np.asarray(S.slic3d(image, depth, n_rows=2, n_cols=3).labels)
    seg2 = np.asarray(S.slic2d(image, n_rows=2, n_cols=3).labels)
    assert _asa(seg3, truth) == 1.0
    assert _asa(seg2, truth) < 0.9


def test_colour_edges_followed():
    # Two colours split along a slanted line; every 2D superpixel stays on one side.
    h, w = 48, 80
    vv, uu = np.mgrid[0:h, 0:w]
    truth = (uu + 0.5 * vv > 37).astype(int)
    image = np.where(truth[..., None] == 1, [0.9, 0.2, 0.1], [0.1, 0.3, 0.8]).astype(np.float32)
    seg = np.asarray(S.slic2d(image, n_rows=3, n_cols=5, w_img=1.0).labels)
    assert _asa(seg, truth) > 0.995


def test_against_skimage_slic(data_dir):
    """2D SLIC vs ``skimage.segmentation.slic`` on the real KITTI image at 192 x 640.

    skimage turns ``n_segments=180`` into a 7 x 25 seed grid here (175 segments). With that grid
    and ``w_img = compactness = 5`` (measured): 90 % of each one's boundary pixels lie within 2 px
    of the other's (0.906 / 0.904; the fixed grid's boundaries: 0.38), and the achievable
    segmentation accuracy is 0.633 / 0.598 both ways (the fixed grid: 0.549 / 0.471). Label maps
    are far from identical: root-of-squares vs sum-of-norms distance, isotropic vs per-axis step,
    skimage's 2S x 2S window around the moving seeds vs the fixed 3 x 3 cell window. (At
    compactness 20 both stay close to the grid: ASA 0.68 / 0.67 vs the grid's 0.66 / 0.64.)
    """
    rgb = _kitti_rgb(data_dir)
    img = rgb.astype(np.float64) / 255.0
    sk = segmentation.slic(
        img,
        n_segments=180,
        compactness=5,
        max_num_iter=3,
        start_label=0,
        enforce_connectivity=False,
    )
    assert sk.max() + 1 == 175
    ours = np.asarray(S.slic2d(rgb, n_rows=7, n_cols=25, w_img=5.0).labels)
    grid = _grid_labels(192, 640, 7, 25)
    a1, a2 = _asa(ours, sk), _asa(sk, ours)
    g1, g2 = _asa(grid, sk), _asa(sk, grid)
    print(f"ASA ours->skimage {a1:.3f}, skimage->ours {a2:.3f}; grid {g1:.3f}, {g2:.3f}")
    assert a1 > 0.6 and a2 > 0.57
    assert a1 > g1 + 0.06 and a2 > g2 + 0.1
    assert _boundary_recall(ours, sk) > 0.85 and _boundary_recall(sk, ours) > 0.85
    assert _boundary_recall(grid, sk) < 0.5
    # The default 10 x 18 grid: the same mean segment size as skimage's 180-segment request.
    default = np.asarray(S.slic2d(rgb).labels)
    mean_ours = 192 * 640 / len(np.unique(default))
    mean_sk = 192 * 640 / len(np.unique(sk))
    assert abs(mean_ours / mean_sk - 1) < 0.05


def test_bad_inputs():
    with pytest.raises(ShapeError):
        S.slic3d(np.zeros((8, 8)), np.zeros((8, 8)))
    with pytest.raises(ShapeError):
        S.slic3d(np.zeros((8, 8, 3)), np.zeros((8, 9)))
    with pytest.raises(ValueError):
        S.slic2d(np.zeros((8, 8, 3)), n_rows=9)
    with pytest.raises(ShapeError):
        S.rgb_to_lab(np.zeros((4, 2)))
