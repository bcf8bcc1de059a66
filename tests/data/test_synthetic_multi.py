"""Tests of the synthetic multi-dataset collections (jaxvision3d.data.synthetic.multi).

The files are read with the project's unified-JSON reader; the labels are checked against an
independent in-memory render (``render_object_frame``) and against ``geometry.boxes3d.project_box``
with a projection matrix built from each file's own camera.
"""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np
import pytest

from jaxvision3d.data import synthetic as S
from jaxvision3d.data import unified_json as uj
from jaxvision3d.data.synthetic import __main__ as cli
from jaxvision3d.errors import Jaxvision3dError
from jaxvision3d.geometry import boxes3d

SEED = 7
FRAMES = 3
H, W = 64, 192
NAMES = ("kitti_like", "wide_cam", "nusc_like")
EXPECTED = {
    "kitti_like": ("kitti", ("Car", "Pedestrian"), True),
    "wide_cam": ("wide", ("Car",), True),
    "nusc_like": ("nuscenes_front", ("Car", "Van", "Pedestrian", "Cyclist"), False),
}


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ix = np.maximum(0, np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]))
    iy = np.maximum(0, np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]))
    inter = ix * iy
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    return inter / (area(a) + area(b) - inter)


def _P(camera: dict) -> np.ndarray:
    """``K [I | 0]`` from a unified-JSON pinhole camera object."""
    assert camera["model"] == "pinhole"
    K = np.array(
        [
            [camera["fx"], camera.get("skew", 0.0), camera["cx"]],
            [0.0, camera["fy"], camera["cy"]],
            [0.0, 0.0, 1.0],
        ]
    )
    return np.concatenate([K, np.zeros((3, 1))], axis=1)


def _files(root: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def multi_dir(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("multi")
    summary = S.write_multi_dataset(out, num_frames=FRAMES, seed=SEED, height=H, width=W)
    assert summary["datasets"] == 3 and summary["frames"] == FRAMES
    return out


@pytest.fixture(scope="module")
def datasets(multi_dir) -> dict[str, uj.UnifiedDataset]:
    return {n: uj.read_unified_json(multi_dir / n / "dataset.json") for n in NAMES}


@pytest.fixture(scope="module")
def references(datasets) -> dict[str, list[S.ObjectFrame]]:
    """The same frames rendered in memory by the object-layout code path."""
    rigs = dict(zip(NAMES, S.multi_rigs(S.DEFAULT_SPECS, height=H, width=W), strict=True))
    return {
        n: [
            S.render_object_frame(i, seed=S.dataset_seed(SEED, n), rig=rigs[n], velodyne=False)
            for i in range(FRAMES)
        ]
        for n in NAMES
    }


# =====================================================================================
# Files
# =====================================================================================
def test_files_parse_and_index_lists_them(multi_dir, datasets):
    index = json.loads((multi_dir / "datasets.json").read_text())
    assert index["format"] == "jaxvision3d.synthetic_multi" and index["version"] == 1
    assert index["seed"] == SEED and index["num_frames"] == FRAMES
    assert [e["name"] for e in index["datasets"]] == list(NAMES)
    assert [s.name for s in S.DEFAULT_SPECS] == list(NAMES)
    for entry in index["datasets"]:
        ds = datasets[entry["name"]]
        assert entry["path"] == f"{entry['name']}/dataset.json"
        assert ds.name == entry["name"] and len(ds) == FRAMES == entry["frames"]
        assert list(ds.classes) == entry["classes"] and ds.is_labeled_3d == entry["is_labeled_3d"]
        assert entry["objects"] == sum(len(f.objects_3d) + len(f.objects_2d) for f in ds.frames)
        assert entry["seed"] == S.dataset_seed(SEED, entry["name"])
        for i, frame in enumerate(ds.frames):
            assert frame.image == f"image/{i:06d}.png"
            assert dict(frame.camera_params) == entry["camera"]
            assert list(frame.image_size) == entry["image_size"]
            assert frame.meta["camera_preset"] == entry["camera_preset"]
            assert frame.meta["mount_height"] == entry["mount_height"]
            image = cv2.imread(str(ds.image_path(i)))
            assert image is not None and image.shape == (*frame.image_size, 3)
            assert frame.depth_type == "z"
            depth = S.read_depth_png(ds.resolve(frame.depth))
            assert depth.shape == tuple(frame.image_size) and np.mean(depth > 0) > 0.3
    together = S.read_multi_dataset(multi_dir)
    assert list(together) == list(NAMES)
    assert all(len(together[n]) == FRAMES for n in NAMES)


def test_frames_are_the_object_renders(datasets, references):
    """Images and depths are the left views of render_object_frame with the dataset's seed."""
    for n in NAMES:
        ds = datasets[n]
        for i, ref in enumerate(references[n]):
            image = cv2.imread(str(ds.image_path(i)))[..., ::-1]
            np.testing.assert_array_equal(image, ref.left.image)
            depth = S.read_depth_png(ds.resolve(ds.frames[i].depth))
            np.testing.assert_allclose(depth, S.depth_to_png16(ref.left.depth) / 256.0)


# =====================================================================================
# Label sets
# =====================================================================================
def test_classes_and_label_kinds(datasets, references):
    dropped = set()
    for n in NAMES:
        preset, classes, is_3d = EXPECTED[n]
        ds = datasets[n]
        assert ds.classes == classes and ds.is_labeled_3d is is_3d
        for frame, ref in zip(ds.frames, references[n], strict=True):
            assert frame.meta["camera_preset"] == preset
            objs = frame.objects_3d if is_3d else frame.objects_2d
            other = frame.objects_2d if is_3d else frame.objects_3d
            assert len(other) == 0
            assert set(objs.name) <= set(classes)
            if is_3d:
                assert np.all(np.isfinite(objs.box3d))
            else:
                assert np.all(np.isnan(objs.box3d))
            assert np.all(np.isfinite(objs.box2d)) and np.all(objs.occlusion >= 0)
            # Exactly the reference's objects of the labelled classes, in order; others absent.
            L = ref.labels
            keep = np.isin(L["name"], classes)
            np.testing.assert_array_equal(objs.name, L["name"][keep])
            np.testing.assert_allclose(objs.box2d, L["bbox"][keep])
            np.testing.assert_array_equal(objs.occlusion, L["occluded"][keep])
            if is_3d:
                np.testing.assert_allclose(objs.box3d[:, :3], L["location"][keep])
                np.testing.assert_allclose(objs.box3d[:, 3:6], L["dimensions"][keep])
                np.testing.assert_allclose(objs.box3d[:, 6], L["rotation_y"][keep])
            unlabelled = ~keep & (L["name"] != "DontCare")
            dropped |= set(L["name"][unlabelled])
            np.testing.assert_allclose(frame.ignore_2d, L["bbox"][L["name"] == "DontCare"])
    # The world has the classes the smaller label sets leave out (so "absent" was exercised).
    assert dropped & {"Van", "Cyclist"}


def test_projected_3d_boxes_land_on_2d_boxes(datasets, references):
    """``project_box`` with each file's own camera hits the labelled 2D boxes.

    For the 2D-only dataset the 3D boxes come from the reference render (they are not in its file),
    which checks that its camera is the one its images were rendered with.
    """
    for n in NAMES:
        ds = datasets[n]
        boxes, rects = [], []
        for frame, ref in zip(ds.frames, references[n], strict=True):
            assert dict(frame.camera_params) == dict(ds.frames[0].camera_params)
            if ds.is_labeled_3d:
                o = frame.objects_3d
                box3d = o.box3d
            else:
                L = ref.labels
                real = L["name"] != "DontCare"
                box3d = np.concatenate(
                    [L["location"], L["dimensions"], L["rotation_y"][:, None]], axis=1
                )[real]
                o = frame.objects_2d
                np.testing.assert_allclose(o.box2d, L["bbox"][real])
            keep = (
                (o.occlusion == 0) & (o.truncation < 0.05) & (o.box2d[:, 3] - o.box2d[:, 1] >= 10)
            )
            boxes.append(box3d[keep])
            rects.append(o.box2d[keep])
        frame = ds.frames[0]  # one camera per dataset: one projection call
        proj, ok = boxes3d.project_box(
            _P(frame.camera_params), np.concatenate(boxes), image_size=frame.image_size
        )
        assert np.all(np.asarray(ok))
        ious = _iou(np.asarray(proj, np.float64), np.concatenate(rects))
        assert len(ious) >= 4, (n, ious)
        # Unoccluded, untruncated: the projected box is the silhouette's rectangle up to the
        # compound shape (cabins, riders) and the pixel grid.
        assert np.median(ious) >= 0.8 and ious.min() >= 0.6, (n, np.sort(ious))


# =====================================================================================
# Cameras
# =====================================================================================
def test_cameras_differ_between_datasets(datasets):
    cams = {n: dict(datasets[n].frames[0].camera_params) for n in NAMES}
    sizes = {n: tuple(datasets[n].frames[0].image_size) for n in NAMES}
    mounts = {n: datasets[n].frames[0].meta["mount_height"] for n in NAMES}
    assert sizes["kitti_like"] == (H, W)
    for a in NAMES:
        for b in NAMES:
            if a < b:
                assert sizes[a] != sizes[b]
                assert mounts[a] != mounts[b]
                assert cams[a]["fx"] != pytest.approx(cams[b]["fx"], rel=0.05)
    # Each camera is its preset scaled by the kitti preset's factors.
    sy, sx = H / S.PRESETS["kitti"].height, W / S.PRESETS["kitti"].width
    for n in NAMES:
        native = S.PRESETS[EXPECTED[n][0]]
        assert sizes[n] == (round(native.height * sy), round(native.width * sx))
        rig = S.camera_preset(EXPECTED[n][0], height=sizes[n][0], width=sizes[n][1])
        assert cams[n] == {
            "model": "pinhole", "fx": rig.fx, "fy": rig.fy, "cx": rig.cx, "cy": rig.cy, "skew": 0.0
        }  # fmt: skip
        assert mounts[n] == rig.mount_height
        for frame in datasets[n].frames:  # one camera per dataset
            assert dict(frame.camera_params) == cams[n]
    # Field of view: the wide camera sees more than the kitti-like one per pixel of width.
    assert cams["wide_cam"]["fx"] / sizes["wide_cam"][1] < cams["kitti_like"]["fx"] / W


def test_native_sizes_without_height_and_width():
    rigs = S.multi_rigs()
    assert [(r.name, r.height, r.width) for r in rigs] == [
        (p.name, p.height, p.width) for p in (S.PRESETS[EXPECTED[n][0]] for n in NAMES)
    ]
    one = S.multi_rigs(height=H)  # one side: kitti keeps its aspect ratio
    assert one[0] == S.camera_preset("kitti", height=H)


# =====================================================================================
# Determinism, API, CLI
# =====================================================================================
def test_deterministic_per_seed(tmp_path, multi_dir, datasets):
    S.write_multi_dataset(tmp_path / "a", num_frames=FRAMES, seed=SEED, height=H, width=W)
    assert _files(tmp_path / "a") == _files(multi_dir)
    S.write_multi_dataset(
        tmp_path / "b", num_frames=1, seed=SEED + 1, height=H, width=W, depth=False
    )
    b = _files(tmp_path / "b")
    assert not any(k.startswith(f"{n}/depth") for k in b for n in NAMES)
    for n in NAMES:
        assert b[f"{n}/image/000000.png"] != _files(multi_dir)[f"{n}/image/000000.png"]
    # Different datasets of one collection show different worlds (not one world re-rendered).
    assert len({S.dataset_seed(SEED, n) for n in NAMES}) == len(NAMES)
    ground = [
        {tuple(np.round(b[[0, 2]], 1)) for b in datasets[n].frames[0].objects_3d.box3d}
        for n in ("kitti_like", "wide_cam")
    ]
    assert ground[0] and ground[1] and not ground[0] & ground[1]


def test_custom_specs_and_errors(tmp_path):
    spec = S.MultiDatasetSpec("peds", "wide", ("Pedestrian", "Cyclist"), False)
    summary = S.write_multi_dataset(
        tmp_path, num_frames=1, seed=1, height=32, width=96, specs=[spec], depth=False
    )
    assert summary["datasets"] == 1
    (ds,) = S.read_multi_dataset(tmp_path / "datasets.json").values()
    assert ds.classes == ("Pedestrian", "Cyclist") and not ds.is_labeled_3d
    assert ds.frames[0].depth is None
    with pytest.raises(Jaxvision3dError):
        S.MultiDatasetSpec("fish", "kitti360_fisheye", ("Car",), True)
    with pytest.raises(Jaxvision3dError):
        S.MultiDatasetSpec("trucks", "kitti", ("Truck",), True)
    with pytest.raises(Jaxvision3dError):
        S.MultiDatasetSpec("../up", "kitti", ("Car",), True)
    with pytest.raises(Jaxvision3dError):
        S.write_multi_dataset(tmp_path / "x", num_frames=1, specs=[spec, spec])
    with pytest.raises(Jaxvision3dError):
        S.write_multi_dataset(tmp_path / "x", num_frames=0)


def test_cli_writes_layout(tmp_path):
    out = tmp_path / "m"
    args = ["multi", "--out", str(out), "--num-frames", "2", "--seed", "3"]
    assert cli.main([*args, "--height", "32", "--width", "96", "--workers", "2"]) == 0
    expected = {"datasets.json", "manifest.json"}
    for n in NAMES:
        expected.add(f"{n}/dataset.json")
        expected |= {f"{n}/{d}/00000{i}.png" for d in ("image", "depth") for i in range(2)}
    assert set(_files(out)) == expected
    ref = tmp_path / "ref"
    S.write_multi_dataset(ref, num_frames=2, seed=3, height=32, width=96)
    assert _files(out) == _files(ref)  # CLI == API, with two workers as with one
    assert S.KINDS == ("object", "sequence", "multi")
    for bad in (
        [*args, "--camera", "wide"],
        ["multi", "--out", str(out), "--num-frames", "0"],
        ["multi", "--num-frames", "1"],
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main(bad)
        assert exc.value.code == 2
