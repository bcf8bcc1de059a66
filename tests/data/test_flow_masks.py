"""Tests of jaxvision3d.data.flow_masks: OpenCV flow, epipolar motion masks, their cache.

References, none written for this module:

* the synthetic renderer's exact geometry (depth, instance ids, object poses at two times) gives
  the true correspondence of every pixel, hence which pixels move off their epipolar line; the
  distances are evaluated here in plain NumPy (``x_src^T F x_tgt / |l|``);
* the real KITTI odometry sample (sequence 02, a static scene) with its ground-truth poses; the
  photometric error of the source warped by the flow (``cv2.remap``) and OpenCV's other flow
  method (DIS) check the flow itself;
* ``np.packbits`` / ``np.unpackbits`` and the files on disk for the cache.
"""

from __future__ import annotations

import dataclasses
import pathlib
import pickle

import cv2
import numpy as np
import pytest

from jaxvision3d.data import flow_masks as fm
from jaxvision3d.data import kitti_odometry as ko
from jaxvision3d.data import synthetic as S
from jaxvision3d.data.synthetic.scene import Scene, rot_y
from jaxvision3d.errors import FileFormatError, Jaxvision3dError, ShapeError

# =====================================================================================
# Helpers
# =====================================================================================
RIG = S.camera_preset("kitti", height=96, width=320)
TINY = S.camera_preset("kitti", height=64, width=224)
THRESHOLD_5PX = fm.scaled_threshold(5.0, RIG.width)  # the reference hook's 5 px at 1242 px


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _numpy_epipolar_distance(flow, K, T_src_tgt) -> np.ndarray:
    """``|x_src^T F x_tgt| / |(F x_tgt)[:2]|`` in float64 NumPy (Hartley & Zisserman ch. 9)."""
    H, W = flow.shape[:2]
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ _skew(T_src_tgt[:3, 3]) @ T_src_tgt[:3, :3] @ Kinv
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    xt = np.stack([u, v, np.ones_like(u)], -1)
    xs = xt.copy()
    xs[..., :2] += flow
    lines = xt @ F.T
    return np.abs(np.sum(xs * lines, -1)) / np.linalg.norm(lines[..., :2], axis=-1)


def _warp_error(target: np.ndarray, source: np.ndarray, flow: np.ndarray) -> float:
    """Mean |gray(target) - gray(source) sampled at x + flow| over pixels that land inside."""
    g = cv2.cvtColor(target, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gs = cv2.cvtColor(source, cv2.COLOR_RGB2GRAY).astype(np.float32)
    H, W = g.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    mu, mv = u + flow[..., 0], v + flow[..., 1]
    warped = cv2.remap(gs, mu, mv, cv2.INTER_LINEAR)
    inside = (mu >= 0) & (mu <= W - 1) & (mv >= 0) & (mv <= H - 1)
    return float(np.abs(warped - g)[inside].mean())


# =====================================================================================
# Synthetic scene with objects moving across the epipolar lines
# =====================================================================================
@dataclasses.dataclass
class _LateralScene(Scene):
    """The generated world with its moving road users also drifting sideways (``obj_vd`` m/s).

    The generator's traffic drives along the road, i.e. (nearly) parallel to the ego's
    translation: its flow stays on the epipolar lines and no epipolar test can find it (measured:
    0 pixels more than 2.6 px off their line at 320 px width). A lane change gives the motion a
    component across the lines, which the mask must find.
    """

    obj_vd: np.ndarray | None = None

    def object_poses(self, t: float = 0.0):
        s = self.obj_s + self.obj_v * t
        x, z = self.road.point(s, self.obj_d + self.obj_vd * t)
        y = np.full_like(x, self.mount_height)
        return np.stack([x, y, z], -1), self.road.ry(s) + self.obj_yaw


def _true_flow(scene, view, t_tgt, t_src, T_world_src, K):
    """Exact target -> source correspondence from the rendered depth and the object poses."""
    H, W = view.depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    T_w_t = view.T_world_cam
    Xw = (rays * view.depth[..., None]) @ T_w_t[:3, :3].T + T_w_t[:3, 3]
    loc_t, ry_t = scene.object_poses(t_tgt)
    loc_s, ry_s = scene.object_poses(t_src)
    for o in np.unique(view.instance[view.instance >= 0]):
        m = view.instance == o  # object frame at t_tgt -> world at t_src
        Xw[m] = ((Xw[m] - loc_t[o]) @ rot_y(ry_t[o])) @ rot_y(ry_s[o]).T + loc_s[o]
    T_s_w = np.linalg.inv(T_world_src)
    Xs = Xw @ T_s_w[:3, :3].T + T_s_w[:3, 3]
    x = Xs @ K.T
    pix = x[..., :2] / np.where(np.abs(x[..., 2:]) < 1e-9, 1e-9, x[..., 2:])
    valid = (
        (view.depth > 0)
        & (Xs[..., 2] > 0.1)
        & (pix[..., 0] >= 0)
        & (pix[..., 0] <= W - 1)
        & (pix[..., 1] >= 0)
        & (pix[..., 1] <= H - 1)
    )
    return pix - np.stack([u, v], -1), valid


class _ViewSequence:
    """PosedSequence-like samples (targets 1 .. n-2, sources prev/next) of rendered views."""

    def __init__(self, views, K):
        self.views, self.K = views, K

    def __len__(self):
        return len(self.views) - 2

    def __getitem__(self, i):
        t = i + 1
        names = {"prev": t - 1, "next": t + 1}
        T_w_t = self.views[t].T_world_cam
        return {
            "frame": t,
            "K": self.K.copy(),
            "image": {
                "cur": self.views[t].image,
                **{n: self.views[s].image for n, s in names.items()},
            },
            "T_src_tgt": {
                n: np.linalg.inv(self.views[s].T_world_cam) @ T_w_t for n, s in names.items()
            },
        }


@pytest.fixture(scope="module")
def lateral():
    num_frames, fps = 5, 10.0
    base = S.sequence_scene(0, seed=3, rig=RIG, num_frames=num_frames, fps=fps)
    moving = np.abs(base.obj_v) > 0
    assert moving.sum() >= 5
    # Moving users drift 3 m/s towards the road's centre line, parked ones stay put.
    vd = np.where(moving, -3.0 * np.sign(base.obj_d), 0.0)
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    scene = _LateralScene(**fields, obj_vd=vd)
    views = [S.render_view(scene, RIG, time=i / fps, camera=2) for i in range(num_frames)]
    return scene, views, moving, fps


@pytest.mark.parametrize("method", ["farneback", "dis"])
def test_synthetic_moving_objects_are_masked(lateral, tmp_path, method):
    scene, views, moving_obj, fps = lateral
    K = RIG.P(2)[:, :3].copy()
    data = _ViewSequence(views, K)
    cache = fm.precompute_motion_masks(
        data,
        tmp_path,
        method=method,
        threshold=THRESHOLD_5PX,
        identity={"test": "lateral", "seed": 3},
        progress=False,
    )
    masked = fm.MotionMaskedDataset(data, cache)
    rows = []
    cover_all, static_all = [], []
    for i in range(len(masked)):
        sample = masked[i]
        t = sample["frame"]
        view = views[t]
        inst = view.instance
        on_moving = (inst >= 0) & moving_obj[np.maximum(inst, 0)]
        for name, s in (("prev", t - 1), ("next", t + 1)):
            flow, valid = _true_flow(scene, view, t / fps, s / fps, views[s].T_world_cam, K)
            d = _numpy_epipolar_distance(flow, K, sample["T_src_tgt"][name])
            static = valid & ~on_moving
            # The reference itself: static pixels lie on their epipolar lines.
            assert np.abs(d[static]).max() < 0.05
            detectable = valid & on_moving & (d > 2 * THRESHOLD_5PX)
            mask = sample["motion_mask"][name]
            assert mask.dtype == np.uint8 and mask.shape == inst.shape
            assert set(np.unique(mask)) <= {0, 1}
            assert detectable.sum() > 500
            cover, false_pos = mask[detectable].mean(), mask[static].mean()
            rows.append((t, name, int(detectable.sum()), cover, false_pos))
            cover_all.append(mask[detectable])
            static_all.append(mask[static])
            # Per pair: measured coverage 0.77-0.94 (farneback), 0.83-1.0 (dis); static 2-7 %.
            assert cover > 0.6, rows[-1]
            assert false_pos < 0.12, rows[-1]
            assert cover > 8 * false_pos, rows[-1]
    cover = np.concatenate(cover_all).mean()
    false_pos = np.concatenate(static_all).mean()
    print(f"\nsynthetic lateral movers, {method}, threshold {THRESHOLD_5PX:.2f} px at 320 px:")
    for t, name, n, c, f in rows:
        print(f"  target {t} {name:4s}: {n:5d} movable px, covered {c:.3f}, static masked {f:.3f}")
    print(f"  all: covered {cover:.3f}, static masked {false_pos:.3f}")
    assert cover > 0.75 and false_pos < 0.08


# =====================================================================================
# Real KITTI odometry
# =====================================================================================
@pytest.fixture(scope="module")
def kitti(data_dir):
    root = data_dir / "kitti_odometry"
    if not root.is_dir():
        pytest.skip(f"no KITTI odometry sample at {root}")
    seq = ko.KittiOdometrySequence(root, 2, filter_static=False)
    pairs = []
    for i in range(len(seq)):
        sample = seq[i]
        for name in ("prev", "next"):
            tgt, src = sample["image"]["cur"], sample["image"][name]
            pairs.append(
                {
                    "frame": sample["frame"],
                    "name": name,
                    "target": tgt,
                    "source": src,
                    "K": sample["K"],
                    "T": sample["T_src_tgt"][name],
                    "farneback": fm.optical_flow(tgt, src),
                    "dis": fm.optical_flow(tgt, src, method="dis"),
                }
            )
    return seq, pairs


@pytest.mark.realdata
def test_real_kitti_static_scene_is_mostly_unmasked(kitti):
    _, pairs = kitti
    print("\nKITTI 02 (static scene, GT poses), farneback flow:")
    for p in pairs:
        flow = p["farneback"]
        assert flow.shape == p["target"].shape[:2] + (2,) and flow.dtype == np.float32
        m5 = fm.motion_mask(p["target"], p["source"], p["K"], p["K"], p["T"], threshold=5.0)
        m10 = fm.motion_mask(p["target"], p["source"], p["K"], p["K"], p["T"], flow=flow)
        # flow=None recomputes the same flow (deterministic).
        np.testing.assert_array_equal(
            m5, fm.motion_mask(None, None, p["K"], p["K"], p["T"], threshold=5.0, flow=flow)
        )
        # Against the NumPy float64 distances of the same flow (boundary pixels may flip).
        d = _numpy_epipolar_distance(flow, p["K"], p["T"])
        assert np.mean(m5 != (d > 5.0)) < 1e-3
        wrong = p["T"].copy()
        wrong[:3, 3] = [0.0, 1.5, 0.0]  # a vertical motion the car never makes
        m_wrong = fm.motion_mask(None, None, p["K"], p["K"], wrong, threshold=10.0, flow=flow)
        we = _warp_error(p["target"], p["source"], flow)
        we_dis = _warp_error(p["target"], p["source"], p["dis"])
        we0 = _warp_error(p["target"], p["source"], np.zeros_like(flow))
        central = (slice(125, 250), slice(400, 840))  # well-textured road and horizon
        epe = np.median(np.linalg.norm(flow - p["dis"], axis=-1)[central])
        print(
            f"  {p['frame']} {p['name']:4s}: masked {m5.mean():.3f} @5px {m10.mean():.3f} @10px "
            f"(wrong pose {m_wrong.mean():.3f}); warp error {we:.1f} (dis {we_dis:.1f}, "
            f"identity {we0:.1f}); central median |fb - dis| {epe:.2f} px"
        )
        # Measured 3.4-7.0 % @5px, 1.0-2.4 % @10px; wrong pose 23-29 % @10px.
        assert m5.mean() < 0.10
        assert m10.mean() < 0.04
        assert m10.mean() <= m5.mean()
        assert m_wrong.mean() > 3 * m10.mean()
        # Measured: warp error 6.3-7.1 (dis 4.8-5.3) against identity 13.6-16.2.
        assert we < 0.6 * we0 and we_dis < 0.6 * we0
        assert epe < 1.0


@pytest.mark.realdata
def test_real_kitti_precompute_matches_direct_masks(kitti, tmp_path):
    seq, pairs = kitti
    cache = fm.precompute_motion_masks(seq, tmp_path, method="dis", threshold=5.0, progress=True)
    assert cache.sources == ("prev", "next") and cache.shape == (376, 1241)
    assert cache.frames == tuple(int(f) for f in seq.frames)
    for p in pairs:
        direct = fm.motion_mask(None, None, p["K"], p["K"], p["T"], threshold=5.0, flow=p["dis"])
        np.testing.assert_array_equal(cache.get(p["frame"])[p["name"]], direct.astype(np.uint8))
    # Compact: one packed npz per target, far below the 2 x 376 x 1241 bytes of raw masks.
    sizes = [cache.file(f).stat().st_size for f in cache.frames]
    assert max(sizes) < 2 * 376 * 1241 / 8


# =====================================================================================
# Cache
# =====================================================================================
@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("flow_masks_seq")
    S.write_sequence_dataset(out, num_frames=4, seed=1, rig=TINY, vo_points=0)
    return out


def _counting(monkeypatch):
    calls = []
    real = fm.optical_flow

    def spy(*args, **kwargs):
        calls.append(kwargs.get("method"))
        return real(*args, **kwargs)

    monkeypatch.setattr(fm, "optical_flow", spy)
    return calls


def test_pack_round_trip_is_exact():
    rng = np.random.default_rng(0)
    for shape in ((1, 1), (7, 13), (64, 224), (5, 3)):
        mask = rng.random(shape) < 0.3
        packed = fm.pack_mask(mask)
        assert packed.dtype == np.uint8 and packed.shape == ((mask.size + 7) // 8,)
        np.testing.assert_array_equal(packed, np.packbits(mask.ravel()))
        out = fm.unpack_mask(packed, shape)
        assert out.dtype == np.uint8
        np.testing.assert_array_equal(out, mask.astype(np.uint8))
    with pytest.raises(ShapeError):
        fm.unpack_mask(np.zeros(3, np.uint8), (7, 13))
    with pytest.raises(ShapeError):
        fm.pack_mask(np.zeros(5, bool))


def test_cache_reuse_keys_and_dataset_wrapper(tiny_root, tmp_path, monkeypatch):
    seq = ko.KittiOdometrySequence(tiny_root, 0, stereo=True, filter_static=False)
    assert len(seq) == 2
    thr = fm.scaled_threshold(5.0, TINY.width)
    calls = _counting(monkeypatch)
    cache = fm.precompute_motion_masks(seq, tmp_path, threshold=thr, progress=False)
    assert len(calls) == 4  # 2 targets x (prev, next); "stereo" skipped
    assert cache.sources == ("prev", "next") and cache.shape == (64, 224)
    assert cache.path.parent == tmp_path and len(cache.path.name) == 16
    assert (cache.path / "index.json").is_file()

    # Exactly what motion_mask gives, bit for bit after the packbits round trip.
    for i in range(len(seq)):
        sample = seq[i]
        got = cache.get(sample["frame"])
        assert sorted(got) == ["next", "prev"]
        for name in ("prev", "next"):
            ref = fm.motion_mask(
                sample["image"]["cur"],
                sample["image"][name],
                sample["K"],
                sample["K"],
                sample["T_src_tgt"][name],
                threshold=thr,
            )
            np.testing.assert_array_equal(got[name], ref.astype(np.uint8))

    # Second call: the same folder, no flow computed.
    def boom(*args, **kwargs):
        raise AssertionError("optical_flow called on a cached mask set")

    monkeypatch.setattr(fm, "optical_flow", boom)
    again = fm.precompute_motion_masks(seq, tmp_path, threshold=thr, progress=False)
    assert again.path == cache.path
    np.testing.assert_array_equal(again.get(1)["prev"], cache.get(1)["prev"])
    with pytest.raises(AssertionError, match="cached"):  # a new key does compute
        fm.precompute_motion_masks(seq, tmp_path, threshold=thr * 2, progress=False)

    # Every argument of the mask is in the key.
    keys = {
        fm.cache_key("d", method=m, threshold=t, normalized=n, shape=(64, 224), K=np.eye(3))
        for m, t, n in [
            ("farneback", 1.0, False),
            ("farneback", 2.0, False),
            ("dis", 1.0, False),
            ("farneback", 1.0, True),
        ]
    }
    keys.add(
        fm.cache_key(
            "e", method="farneback", threshold=1.0, normalized=False, shape=(64, 224), K=np.eye(3)
        )
    )
    keys.add(
        fm.cache_key(
            "d", method="farneback", threshold=1.0, normalized=False, shape=(64, 225), K=np.eye(3)
        )
    )
    assert len(keys) == 6
    assert all(len(k) == 16 for k in keys)
    # ... and the dataset identity: other frames (offsets) give another folder.
    monkeypatch.undo()  # the real optical_flow again
    seq_far = ko.KittiOdometrySequence(tiny_root, 0, frame_offsets=(-1,), filter_static=False)
    other = fm.precompute_motion_masks(seq_far, tmp_path, threshold=thr, progress=False)
    assert other.path != cache.path and other.sources == ("prev",)

    # The wrapper: sample plus masks, cheap to pickle, identical after unpickling.
    wrapped = fm.MotionMaskedDataset(seq, cache)
    sample = wrapped[1]
    assert sample["frame"] == 2 and sorted(sample["motion_mask"]) == ["next", "prev"]
    assert "stereo" in sample["image"]
    np.testing.assert_array_equal(sample["motion_mask"]["next"], cache.get(2)["next"])
    blob = pickle.dumps(wrapped)
    assert len(blob) < 20_000, len(blob)
    clone = pickle.loads(blob)
    np.testing.assert_array_equal(clone[0]["motion_mask"]["prev"], cache.get(1)["prev"])
    with pytest.raises(Jaxvision3dError):
        fm.MotionMaskedDataset(seq_far, cache)  # 3 targets vs 2 frames


def test_interrupted_and_corrupted_caches(tiny_root, tmp_path, monkeypatch):
    seq = ko.KittiOdometrySequence(tiny_root, 0, filter_static=False)
    kwargs = dict(method="dis", threshold=0.9, progress=False)
    cache = fm.precompute_motion_masks(seq, tmp_path, **kwargs)

    # No index (an interrupted run): recomputed.
    (cache.path / "index.json").unlink()
    calls = _counting(monkeypatch)
    cache = fm.precompute_motion_masks(seq, tmp_path, **kwargs)
    assert len(calls) == 4
    # An unreadable index: MotionMaskCache names it; precompute recomputes.
    (cache.path / "index.json").write_text("{not json")
    with pytest.raises(FileFormatError, match="index.json"):
        fm.MotionMaskCache(cache.path)
    cache = fm.precompute_motion_masks(seq, tmp_path, **kwargs)
    assert len(calls) == 8
    with pytest.raises(FileFormatError, match="index.json"):
        fm.MotionMaskCache(tmp_path / "nothing_here")

    wrapped = fm.MotionMaskedDataset(seq, cache)
    f1, f2 = cache.file(1), cache.file(2)
    f1.write_bytes(b"this is not an npz file")
    with pytest.raises(FileFormatError, match=f1.name) as info:
        cache.get(1)
    assert info.value.path == str(f1)
    with pytest.raises(FileFormatError, match=f1.name):
        wrapped[0]
    f2.unlink()
    with pytest.raises(FileFormatError, match=f2.name):
        cache.get(2)
    with pytest.raises(KeyError):
        cache.get(3)
    # A file of the wrong size or without a source.
    np.savez(f2, prev=np.zeros(5, np.uint8), next=np.zeros(64 * 224 // 8, np.uint8))
    with pytest.raises(FileFormatError, match=f2.name):
        cache.get(2)
    np.savez(f2, prev=np.zeros(64 * 224 // 8, np.uint8))
    with pytest.raises(FileFormatError, match="next"):
        cache.get(2)


# =====================================================================================
# Bad input, thresholds, compilation
# =====================================================================================
def test_bad_inputs_raise_typed_errors(tmp_path):
    img = np.zeros((20, 30, 3), np.uint8)
    K, T = np.eye(3), np.eye(4)
    with pytest.raises(Jaxvision3dError, match="unknown optical flow method"):
        fm.optical_flow(img, img, method="arflow")
    with pytest.raises(Jaxvision3dError, match="unknown"):
        fm.motion_mask(img, img, K, K, T, method="raft")
    with pytest.raises(Jaxvision3dError, match="unknown"):
        fm.precompute_motion_masks([{}], tmp_path, method="raft")
    with pytest.raises(ShapeError, match="differ"):
        fm.optical_flow(img, np.zeros((20, 31, 3), np.uint8))
    with pytest.raises(ShapeError, match="differ"):
        fm.motion_mask(img, img[:, :, 0][:19], K, K, T)
    with pytest.raises(ShapeError):
        fm.optical_flow(np.zeros((20, 30, 4), np.uint8), np.zeros((20, 30, 4), np.uint8))
    with pytest.raises(Jaxvision3dError, match="uint8"):
        fm.optical_flow(img.astype(np.float32), img.astype(np.float32))
    with pytest.raises(ShapeError, match="K_tgt"):
        fm.motion_mask(img, img, np.eye(4), K, T)
    with pytest.raises(ShapeError, match="T_src_tgt"):
        fm.motion_mask(img, img, K, K, np.eye(3))
    with pytest.raises(ShapeError, match="flow"):
        fm.motion_mask(img, None, K, K, T, flow=np.zeros((20, 29, 2)))
    with pytest.raises(Jaxvision3dError, match="threshold"):
        fm.motion_mask(img, img, K, K, T, threshold=-1.0)
    with pytest.raises(Jaxvision3dError, match="empty"):
        fm.precompute_motion_masks([], tmp_path)
    with pytest.raises(Jaxvision3dError, match="identity"):  # a plain list has no image paths
        fm.precompute_motion_masks(
            [{"image": {"cur": img, "next": img}, "K": K, "T_src_tgt": {"next": T}}], tmp_path
        )
    # Grey inputs are accepted in all three layouts and give the same flow.
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.integers(0, 255, (40, 60), dtype=np.uint8), (5, 5), 1.5)
    b = np.roll(a, 2, axis=1)
    f2 = fm.optical_flow(a, b)
    np.testing.assert_array_equal(f2, fm.optical_flow(a[..., None], b[..., None]))
    rgb = np.repeat(a[..., None], 3, -1)
    np.testing.assert_array_equal(f2, fm.optical_flow(rgb, np.repeat(b[..., None], 3, -1)))
    # A 2 px shift to the right: x_src = x_tgt + (2, 0) in the interior.
    np.testing.assert_allclose(np.median(f2[10:30, 10:50], axis=(0, 1)), [2.0, 0.0], atol=0.1)


def test_scaled_threshold():
    assert fm.scaled_threshold(5.0, 1242) == 5.0
    assert fm.scaled_threshold(10.0, 621) == pytest.approx(5.0)
    assert fm.scaled_threshold(5.0, 320) == pytest.approx(5.0 * 320 / 1242)
    assert fm.scaled_threshold(5.0, 100, reference_width=200) == pytest.approx(2.5)
    for bad in ((0.0, 320), (5.0, 0), (float("nan"), 320), (5.0, -3)):
        with pytest.raises(Jaxvision3dError):
            fm.scaled_threshold(*bad)


def test_threshold_semantics_and_single_compilation():
    # A forward-moving camera: epipolar lines through the principal point (the epipole).
    K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 20.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[2, 3] = -1.0  # target points come 1 m closer in the source
    H, W = 40, 80
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 1] = 3.0  # 3 px straight down everywhere
    u = np.arange(W) - 40.0
    v = np.arange(H)[:, None] - 20.0
    # Distance of (u, v + 3) to the line through the epipole and (u, v): 3 |u| / sqrt(u^2 + v^2).
    d_ref = 3.0 * np.abs(u) / np.maximum(np.hypot(u, v), 1e-9)
    size = fm._mask_jit._cache_size()
    for threshold in (1.0, 2.0, 2.9):
        mask = fm.motion_mask(None, None, K, K, T, threshold=threshold, flow=flow)
        assert mask.dtype == bool and mask.shape == (H, W)
        near = np.abs(d_ref - threshold) < 1e-3
        np.testing.assert_array_equal(mask[~near], (d_ref > threshold)[~near])
    assert fm._mask_jit._cache_size() <= size + 1  # one compilation for all thresholds
    # Defaults: 10 px (nothing here is that far), normalised 5.0 (ratio <= 1 here).
    assert not fm.motion_mask(None, None, K, K, T, flow=flow).any()
    assert not fm.motion_mask(None, None, K, K, T, flow=flow, normalized=True).any()
    ratio = fm.motion_mask(None, None, K, K, T, flow=flow, normalized=True, threshold=0.5)
    np.testing.assert_array_equal(ratio, d_ref / 3.0 > 0.5)
