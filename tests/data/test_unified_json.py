"""Unified JSON: reader / writer, cameras, typed errors, KITTI and nuScenes converters on real data.

References nobody here wrote: the labelled KITTI 2D boxes (``../shared/data/kitti_object``) and,
for nuScenes, mmdetection3d's own camera-frame boxes (``cam_instances`` in ``sample_info.json``)
and the real LiDAR sweep.
"""

from __future__ import annotations

import copy
import json
import math
import pathlib
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxvision3d.data import kitti
from jaxvision3d.data import unified_json as uj
from jaxvision3d.errors import FileFormatError, LabelError
from jaxvision3d.geometry.boxes3d import project_box
from jaxvision3d.geometry.cameras import KannalaBrandt, MeiUnified, Pinhole

NUSCENES_CAMERAS = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)  # fmt: skip


def _example() -> dict:
    """The module docstring's example as valid JSON."""
    return {
        "format": "jaxvision3d.unified",
        "version": 1,
        "name": "example",
        "classes": ["Car", "Pedestrian", "Cyclist"],
        "is_labeled_3d": True,
        "frames": [
            {
                "image": "training/image_2/000001.png",
                "image_size": [375, 1242],
                "camera": {
                    "model": "pinhole",
                    "fx": 721.5377,
                    "fy": 721.5377,
                    "cx": 609.5593,
                    "cy": 172.854,
                },  # fmt: skip
                "T_world_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                "boxes_3d": [
                    {
                        "class": "Car",
                        "location": [-16.47, 2.39, 58.49],
                        "dims": [1.67, 1.87, 3.69],
                        "ry": 1.57,
                        "box_2d": [387.63, 181.54, 423.81, 203.12],
                        "truncation": 0.0,
                        "occlusion": 0,
                    },
                    {
                        "class": "Cyclist",
                        "location": [4.6, 1.32, 45.84],
                        "dims": [1.86, 0.6, 2.02],
                        "ry": -1.55,
                    },
                ],  # fmt: skip
                "boxes_2d": [
                    {"class": "Pedestrian", "box": [676.6, 163.95, 688.98, 193.93], "visibility": 3}
                ],  # fmt: skip
                "ignore_2d": [[503.89, 169.71, 590.61, 190.13]],
                "sequence": "drive_0001",
                "timestamp": 0.1,
                "depth": "depth/000001.png",
                "depth_type": "z",
                "mask": "mask.png",
                "meta": {"kitti_id": "000001"},
            },
            {
                "image": "fisheye.png",
                "image_size": [1400, 1400],
                "camera": {
                    "model": "mei",
                    "fx": 1336.3,
                    "fy": 1335.8,
                    "cx": 716.9,
                    "cy": 705.8,
                    "xi": 2.2134,
                    "k1": 0.0168,
                    "k2": 1.6549,
                    "p1": 4.2e-4,
                    "p2": 4.2e-4,
                },
            },  # fmt: skip
        ],
    }


def _write(path: pathlib.Path, doc) -> pathlib.Path:
    path.write_text(json.dumps(doc))
    return path


# ----------------------------------------------------------------------------- reader/writer
def test_example_reads_and_round_trips(tmp_path):
    ds = uj.read_unified_json(_write(tmp_path / "data.json", _example()))
    assert ds.classes == ("Car", "Pedestrian", "Cyclist") and ds.is_labeled_3d
    assert ds.name == "example" and len(ds) == 2 and ds.base_dir == tmp_path
    f0, f1 = ds.frames
    assert f0.image_size == (375, 1242) and isinstance(f0.camera, Pinhole)
    np.testing.assert_allclose(
        f0.objects_3d.box3d[0], [-16.47, 2.39, 58.49, 1.67, 1.87, 3.69, 1.57]
    )
    assert f0.objects_3d.name.tolist() == ["Car", "Cyclist"]
    assert np.isnan(f0.objects_3d.box2d[1]).all() and f0.objects_3d.occlusion.tolist() == [0, -1]
    assert f0.objects_2d.name.tolist() == ["Pedestrian"] and np.isnan(f0.objects_2d.box3d).all()
    assert f0.objects_2d.visibility.tolist() == [3.0]
    assert f0.ignore_2d.shape == (1, 4) and f0.depth_type == "z" and f0.meta["kitti_id"] == "000001"
    assert isinstance(f1.camera, MeiUnified) and len(f1.objects_3d) == 0 and f1.T_world_cam is None
    assert ds.image_path(1) == tmp_path / "fisheye.png"
    # Writing into another folder rewrites the relative paths; reading back gives the same data.
    out = tmp_path / "sub" / "dir" / "copy.json"
    uj.write_unified_json(out, ds)
    back = uj.read_unified_json(out)
    assert back.image_path(0).resolve() == ds.image_path(0).resolve()
    assert back.resolve(back.frames[0].depth).resolve() == (tmp_path / "depth/000001.png")
    assert json.loads(out.read_text())["frames"][0]["image"] == "../../training/image_2/000001.png"
    for a, b in zip(ds.frames, back.frames, strict=True):
        np.testing.assert_array_equal(a.objects_3d.box3d, b.objects_3d.box3d)
        np.testing.assert_array_equal(a.objects_3d.box2d, b.objects_3d.box2d)
        np.testing.assert_array_equal(a.objects_2d.box2d, b.objects_2d.box2d)
        assert uj.camera_to_json(a.camera) == uj.camera_to_json(b.camera)
    # Writing in place reproduces the document's entries.
    uj.write_unified_json(tmp_path / "same.json", ds)
    again = json.loads((tmp_path / "same.json").read_text())
    doc = _example()
    assert set(again) == set(doc) and set(again["frames"][0]) == set(doc["frames"][0])
    for key in ("boxes_3d", "boxes_2d", "ignore_2d", "image", "depth", "mask", "meta"):
        assert again["frames"][0][key] == doc["frames"][0][key], key
    assert again["frames"][1]["camera"] == doc["frames"][1]["camera"]


def test_frame_from_camera_model(tmp_path):
    cam = Pinhole(700.0, 700.0, 320.0, 240.0)
    fr = uj.Frame(image="a.png", image_size=(480, 640), camera_params=cam)
    assert fr.camera_params == {"model": "pinhole", "fx": 700.0, "fy": 700.0, "cx": 320.0,
                                "cy": 240.0, "skew": 0.0}  # fmt: skip
    assert isinstance(fr.camera, Pinhole)
    ds = uj.UnifiedDataset(("car",), True, [fr])
    uj.write_unified_json(tmp_path / "one.json", ds)
    assert uj.read_unified_json(tmp_path / "one.json").frames[0].camera_params == fr.camera_params


def test_class_mask_for_selective_training(tmp_path):
    doc = _example()
    doc["classes"] = ["Pedestrian"]
    doc["is_labeled_3d"] = False
    doc["frames"][0]["boxes_3d"] = []
    ds = uj.parse_unified(doc)
    joint = ["Car", "Pedestrian", "Cyclist", "Truck"]
    np.testing.assert_array_equal(ds.class_mask(joint), [False, True, False, False])
    assert not ds.is_labeled_3d


@pytest.mark.parametrize(
    "camera",
    [
        Pinhole(700.0, 710.0, 600.0, 180.0, 0.5),
        KannalaBrandt(300.0, 301.0, 640.0, 480.0, 0.05, -0.01, 0.002, -0.0005),
        MeiUnified(1336.3, 1335.8, 716.9, 705.8, 2.2134, 0.0168, 1.6549, 4.2e-4, 4.2e-4),
    ],
)
def test_camera_json_round_trip(camera):
    obj = uj.camera_to_json(camera)
    assert obj["model"] in ("pinhole", "kannala_brandt", "mei")
    back = uj.camera_from_json(json.loads(json.dumps(obj)))
    assert type(back) is type(camera)
    pts = np.array([[0.5, -0.2, 4.0], [-1.0, 0.3, 2.0], [0.0, 0.0, 10.0]])
    np.testing.assert_array_equal(
        np.asarray(back.project(pts)[0]), np.asarray(camera.project(pts)[0])
    )


def _bad(doc_edit, json_path, message):
    doc = _example()
    doc_edit(doc)
    return doc, json_path, message


def _set(path, value):
    def edit(doc):
        obj = doc
        for k in path[:-1]:
            obj = obj[k]
        if value is _DELETE:
            del obj[path[-1]]
        else:
            obj[path[-1]] = value

    return edit


_DELETE = object()
_F0 = ("frames", 0)
_B = ("frames", 0, "boxes_3d", 1)
_BAD_CASES = [
    (_set(("format",), "visionfactory"), "format", "expected 'jaxvision3d.unified'"),
    (_set(("version",), 2), "version", "unsupported version"),
    (_set(("classes",), []), "classes", "non-empty list"),
    (_set(("classes",), ["Car", "Car"]), "classes[1]", "duplicate class"),
    (_set(("is_labeled_3d",), "yes"), "is_labeled_3d", "true or false"),
    (_set((*_F0, "image"), ""), "frames[0].image", "non-empty string"),
    (_set((*_F0, "image_size"), [375, 0]), "frames[0].image_size", "positive integers"),
    (_set((*_F0, "image_size"), [375.0, 1242]), "frames[0].image_size", "positive integers"),
    (_set((*_F0, "image_size"), [375, 10**400]), "frames[0].image_size", "positive integers"),
    (_set((*_F0, "camera", "cx"), 10**400), "frames[0].camera.cx", "finite number"),
    (_set((*_F0, "camera", "model"), "fisheye"), "frames[0].camera.model", "expected one of"),
    (_set((*_F0, "camera", "fx"), -3.0), "frames[0].camera", "must be > 0"),
    (_set((*_F0, "camera", "fy"), "700"), "frames[0].camera.fy", "finite number"),
    (_set((*_F0, "camera", "xi"), 1.0), "frames[0].camera.xi", "unknown key"),
    (_set(("frames", 1, "camera", "xi"), _DELETE), "frames[1].camera", "missing key 'xi'"),
    (_set((*_F0, "T_world_cam"), [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     "frames[0].T_world_cam", "not a rotation"),
    (_set((*_F0, "T_world_cam"), [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "frames[0].T_world_cam",
     "4x4"),
    (_set((*_B, "dims"), [1.5, -2, 4]), "frames[0].boxes_3d[1].dims", "3 positive numbers"),
    (_set((*_B, "dims"), [1.5, True, 4]), "frames[0].boxes_3d[1].dims", "3 positive numbers"),
    (_set((*_B, "location"), [1, 2]), "frames[0].boxes_3d[1].location", "[x, y, z]"),
    (_set((*_B, "ry"), None), "frames[0].boxes_3d[1].ry", "finite number"),
    (_set((*_B, "class"), "Truck"), "frames[0].boxes_3d[1].class", "not in the dataset's classes"),
    (_set((*_B, "box_2d"), [10, 10, 5, 20]), "frames[0].boxes_3d[1].box_2d", "inverted"),
    (_set((*_B, "truncation"), 1.5), "frames[0].boxes_3d[1].truncation", "[0, 1]"),
    (_set((*_B, "occlusion"), True), "frames[0].boxes_3d[1].occlusion", "non-negative integer"),
    (_set((*_B, "center"), [0, 0, 0]), "frames[0].boxes_3d[1].center", "unknown key"),
    (_set(("frames", 0, "boxes_2d", 0, "box"), [1, 2, 3]), "frames[0].boxes_2d[0].box",
     "4 finite numbers"),
    (_set((*_F0, "box3d"), []), "frames[0].box3d", "unknown key"),
    (_set((*_F0, "ignore_2d"), [[0, 0, 1]]), "frames[0].ignore_2d[0]", "4 finite numbers"),
    (_set((*_F0, "depth_type"), "disparity"), "frames[0].depth_type", "'z' or 'radial'"),
    (_set((*_F0, "meta"), [1]), "frames[0].meta", "expected an object"),
    (_set(("is_labeled_3d",), False), "frames[0].boxes_3d", "is_labeled_3d = false"),
    (_set(("frames",), {}), "frames", "expected a list"),
]  # fmt: skip


@pytest.mark.parametrize(("edit", "json_path", "message"), _BAD_CASES)
def test_reader_errors_name_file_and_json_path(tmp_path, edit, json_path, message):
    doc = _example()
    edit(doc)
    path = _write(tmp_path / "bad.json", doc)
    with pytest.raises(uj.UnifiedJsonError, match=re.escape(message)) as e:
        uj.read_unified_json(path)
    err = e.value
    assert isinstance(err, LabelError) and err.path == str(path)
    assert err.json_path == json_path
    assert str(err).startswith(f"{path}: {json_path}: ")


def test_reader_syntax_errors(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text('{\n  "format": "jaxvision3d.unified",\n  "version": 1,\n  "classes": [\n}')
    with pytest.raises(uj.UnifiedJsonError, match="invalid JSON") as e:
        uj.read_unified_json(p)
    assert e.value.line == 5 and e.value.path == str(p) and e.value.json_path is None
    text = json.dumps(_example()).replace('"ry": -1.55', '"ry": NaN')
    p.write_text(text)
    with pytest.raises(uj.UnifiedJsonError, match="NaN is not allowed"):
        uj.read_unified_json(p)
    p.write_text('{"format": "jaxvision3d.unified", "format": "x"}')
    with pytest.raises(uj.UnifiedJsonError, match="duplicate key 'format'"):
        uj.read_unified_json(p)
    with pytest.raises(uj.UnifiedJsonError, match="not found"):
        uj.read_unified_json(tmp_path / "missing.json")
    p.write_text("[]")
    with pytest.raises(uj.UnifiedJsonError, match="expected an object"):
        uj.read_unified_json(p)


def _leaves(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, (*prefix, i))
    yield prefix


_LEAVES = [p for p in _leaves(_example()) if p and p[-1] != "meta" and "meta" not in p]
_JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 5000) | st.floats(-1e4, 1e4) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                 max_size=3),
    max_leaves=6,
)  # fmt: skip


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(_LEAVES), _JSON_VALUES)
def test_reader_fuzz_one_entry(where, value):
    """Replacing any entry by any JSON value parses or raises UnifiedJsonError, nothing else."""
    doc = copy.deepcopy(_example())
    obj = doc
    for k in where[:-1]:
        obj = obj[k]
    obj[where[-1]] = value
    try:
        ds = uj.parse_unified(doc, path="fuzz.json")
    except uj.UnifiedJsonError as e:
        assert e.path == "fuzz.json" and e.json_path is not None
        return
    for fr in ds.frames:
        assert np.all(np.isfinite(fr.objects_3d.box3d)) and np.all(fr.objects_3d.box3d[:, 3:6] > 0)
        assert fr.image_size[0] > 0 and fr.image_size[1] > 0


# ------------------------------------------------------------------------------------- KITTI
@pytest.fixture(scope="module")
def kitti_root(data_dir) -> pathlib.Path:
    path = data_dir / "kitti_object"
    if not (path / "training" / "label_2").is_dir():
        pytest.skip(f"{path} not found")
    return path


def _iou(a, b):
    iw = np.maximum(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0)
    ih = np.maximum(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0)
    inter = iw * ih
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])
    return inter / (area(a) + area(b) - inter)


@pytest.mark.realdata
def test_kitti_converter_round_trip_projects_to_labelled_boxes(kitti_root, tmp_path):
    ds = uj.from_kitti_object(kitti_root)
    assert [f.meta["kitti_id"] for f in ds.frames] == ["000000", "000001", "000002", "000008"]
    assert [len(f.objects_3d) for f in ds.frames] == [1, 3, 2, 6]
    assert [len(f.ignore_2d) for f in ds.frames] == [0, 4, 0, 4]
    assert ds.frames[0].image_size == (370, 1224) and ds.frames[1].image_size == (375, 1242)
    out = tmp_path / "kitti.json"
    uj.write_unified_json(out, ds)
    back = uj.read_unified_json(out)
    ious = []

    def project(P, boxes, size):  # padded to 8 boxes: one shape, fewer compilations
        padded = np.concatenate([boxes, np.repeat(boxes[:1], 8 - len(boxes), axis=0)])
        rect, valid = project_box(P, padded, image_size=size)
        return np.asarray(rect, np.float64)[: len(boxes)], np.asarray(valid)[: len(boxes)]

    for fr in back.frames:
        assert back.resolve(fr.image).is_file()
        P = np.hstack([np.asarray(fr.camera.K, np.float64), np.zeros((3, 1))])
        rect, valid = project(P, fr.objects_3d.box3d, fr.image_size)
        assert valid.all()
        ious.append(_iou(rect, fr.objects_3d.box2d))
        # Same rectangles as the KITTI label projected with P2 (the offset is handled exactly).
        kid = fr.meta["kitti_id"]
        calib = kitti.read_calib_file(kitti_root / "training" / "calib" / f"{kid}.txt")
        lab = kitti.read_label_file(kitti_root / "training" / "label_2" / f"{kid}.txt")
        lab = lab.select(lab.name != "DontCare")
        ref, _ = project(calib.P2, lab.boxes3d, fr.image_size)
        np.testing.assert_allclose(rect, ref, atol=0.02)
        np.testing.assert_allclose(np.asarray(fr.meta["P2_offset"])[0], 0.06, atol=0.01)
    ious = np.concatenate(ious)
    assert ious.mean() >= 0.85 and ious.min() > 0.8, ious  # PROVENANCE: 0.89 .. 0.98 per frame
    f1 = back.frames[1]
    assert f1.objects_3d.name.tolist() == ["Truck", "Car", "Cyclist"]
    assert f1.objects_3d.occlusion.tolist() == [0, 0, 3]


@pytest.mark.realdata
def test_kitti_converter_class_map(kitti_root):
    ds = uj.from_kitti_object(
        kitti_root,
        ids=[1, "000008"],
        classes=("car", "pedestrian", "bicycle"),
        class_map={"Car": "car", "Pedestrian": "pedestrian", "Cyclist": "bicycle"},
    )
    assert ds.frames[0].objects_3d.name.tolist() == ["car", "bicycle"]  # Truck dropped
    assert ds.frames[1].objects_3d.name.tolist() == ["car"] * 6
    assert ds.classes == ("car", "pedestrian", "bicycle")
    np.testing.assert_array_equal(ds.class_mask(["car", "truck", "bicycle"]), [True, False, True])
    with pytest.raises(FileFormatError, match="KITTI object layout"):
        uj.from_kitti_object(kitti_root / "nowhere")
    with pytest.raises(FileFormatError, match="999999.txt: file not found"):
        uj.from_kitti_object(kitti_root, ids=[999999])


# ----------------------------------------------------------------------------------- nuScenes
@pytest.fixture(scope="module")
def nuscenes(data_dir):
    root = data_dir / "nuscenes"
    if not (root / "sample_info.json").is_file():
        pytest.skip(f"{root} not found")
    info = json.loads((root / "sample_info.json").read_text())
    ds = uj.from_nuscenes_sample(root / "sample_info.json", root, keep_invalid=True)
    return root, info, ds


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


@pytest.mark.realdata
def test_nuscenes_boxes_match_mmdet3d_camera_boxes(nuscenes):
    """Every converted box is one of mmdetection3d's camera-frame boxes (same counts per camera)."""
    root, info, ds = nuscenes
    assert [f.meta["camera"] for f in ds.frames] == list(NUSCENES_CAMERAS)
    assert len(ds.classes) == 10 and ds.classes[0] == "car" and ds.is_labeled_3d
    cats = {v: k for k, v in info["metainfo"]["categories"].items()}
    for fr in ds.frames:
        ref = info["sample"]["cam_instances"][fr.meta["camera"]]
        assert len(fr.objects_3d) == len(ref)
        # mmdet3d camera boxes: [x, y, z (bottom centre), l, h, w, yaw].
        ref_boxes = np.asarray([r["bbox_3d"] for r in ref], dtype=np.float64)
        ref_names = [cats[r["bbox_label_3d"]] for r in ref]
        for box, name in zip(fr.objects_3d.box3d, fr.objects_3d.name, strict=True):
            j = np.argmin(np.linalg.norm(ref_boxes[:, :3] - box[:3], axis=1))
            r = ref_boxes[j]
            assert np.linalg.norm(r[:3] - box[:3]) < 0.1  # ego motion between timestamps
            np.testing.assert_allclose(box[3:6], r[[4, 5, 3]], atol=1e-9)  # h w l
            assert abs(_wrap(box[6] - r[6])) < 0.02
            assert name == ref_names[j]
    default = uj.from_nuscenes_sample(root / "sample_info.json", root, cameras=["CAM_FRONT"])
    assert len(default.frames[0].objects_3d) == len(ds.frames[0].objects_3d) - 3  # 3 invalid


@pytest.mark.realdata
def test_nuscenes_boxes_project_inside_and_round_trip(nuscenes, tmp_path):
    root, info, ds = nuscenes
    for fr in ds.frames:
        h, w = fr.image_size
        assert (h, w) == (900, 1600)
        o = fr.objects_3d
        assert np.all(o.box3d[:, 2] > 0)
        b = o.box2d
        assert np.all((b[:, 0] >= 0) & (b[:, 1] >= 0) & (b[:, 2] <= w - 1) & (b[:, 3] <= h - 1))
        assert np.all((b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1]))
        # T_world_cam agrees with ego2global @ cam2ego up to the ego motion (< 0.5 m).
        cam = info["sample"]["images"][fr.meta["camera"]]
        approx = np.asarray(info["sample"]["ego2global"]) @ np.asarray(cam["cam2ego"])
        assert np.linalg.norm(fr.T_world_cam[:3, 3] - approx[:3, 3]) < 0.5
        assert np.abs(fr.T_world_cam[:3, :3] - approx[:3, :3]).max() < 0.01
    out = tmp_path / "nusc.json"
    uj.write_unified_json(out, ds)
    back = uj.read_unified_json(out)
    assert back.image_path(0).resolve() == (root / ds.frames[0].image).resolve()
    np.testing.assert_allclose(back.frames[0].T_world_cam, ds.frames[0].T_world_cam)
    np.testing.assert_array_equal(back.frames[3].objects_3d.box3d, ds.frames[3].objects_3d.box3d)


def _lidar(root, info):
    path = root / "samples" / "LIDAR_TOP" / info["sample"]["lidar_points"]["lidar_path"]
    return np.fromfile(path, dtype=np.float32).reshape(-1, 5)


def _in_box(points, box):
    x, y, z, h, w, l, ry = box
    c, s = math.cos(ry), math.sin(ry)
    d = points - [x, y, z]
    # Object frame: p_cam = R_y(ry) p_obj + loc, R_y = [[c, 0, s], [0, 1, 0], [-s, 0, c]].
    xo = c * d[:, 0] - s * d[:, 2]
    zo = s * d[:, 0] + c * d[:, 2]
    return (np.abs(xo) <= l / 2) & (np.abs(zo) <= w / 2) & (d[:, 1] <= 0) & (d[:, 1] >= -h)


@pytest.mark.realdata
def test_nuscenes_lidar_projects_into_cameras_and_boxes(nuscenes):
    root, info, ds = nuscenes
    pts = _lidar(root, info)
    assert pts.shape == (34688, 5)
    counts = []
    inside_rect, total = 0, 0
    for fr in ds.frames:
        T = np.asarray(info["sample"]["images"][fr.meta["camera"]]["lidar2cam"])
        p_cam = pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        uv, valid = fr.camera.project(p_cam)
        uv, valid = np.asarray(uv, np.float64), np.asarray(valid)
        h, w = fr.image_size
        inside = valid & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0)
        inside &= (uv[:, 1] <= h - 1) & (p_cam[:, 2] > 1.0)
        counts.append(int(inside.sum()))
        for box, rect in zip(fr.objects_3d.box3d, fr.objects_3d.box2d, strict=True):
            sel = _in_box(p_cam, box) & inside
            if sel.sum() < 5:
                continue
            u, v = uv[sel, 0], uv[sel, 1]
            ok = (u >= rect[0] - 1) & (u <= rect[2] + 1) & (v >= rect[1] - 1) & (v <= rect[3] + 1)
            inside_rect += int(ok.sum())
            total += int(sel.sum())
    # PROVENANCE: "3000-4800 points each"; measured 3056 (CAM_FRONT) .. 4822 (CAM_BACK).
    assert all(3000 <= c <= 5000 for c in counts), counts
    assert total > 400 and inside_rect / total > 0.97, (inside_rect, total)


def test_nuscenes_converter_errors(tmp_path):
    p = tmp_path / "info.json"
    p.write_text(json.dumps({"metainfo": {"categories": {"car": 0}}}))
    with pytest.raises(FileFormatError, match="missing sample") as e:
        uj.from_nuscenes_sample(p, tmp_path)
    assert e.value.path == str(p)
    p.write_text("{not json")
    with pytest.raises(FileFormatError, match="cannot read JSON"):
        uj.from_nuscenes_sample(p, tmp_path)


def test_lidar_boxes_to_camera_conventions():
    """A car 10 m ahead (LiDAR x forward, z up) heading left, seen by a forward camera."""
    T_cam_lidar = np.array([[0, -1, 0, 0], [0, 0, -1, 0.5], [1, 0, 0, 0], [0, 0, 0, 1.0]])
    box = np.array([[10.0, 0.0, -1.5, 4.0, 1.8, 1.6, math.pi / 2]])  # length along LiDAR +y
    cam = uj.lidar_boxes_to_camera(box, T_cam_lidar)[0]
    # bottom centre: LiDAR z = -1.5 -> camera y = 1.5 + 0.5; dims h, w, l; heading along cam -x.
    np.testing.assert_allclose(cam[:6], [0.0, 2.0, 10.0, 1.6, 1.8, 4.0], atol=1e-12)
    assert abs(_wrap(cam[6] - math.pi)) < 1e-12


def test_nan_rotation_is_rejected(tmp_path):
    # A NaN in a pose's rotation (reachable only from Python: JSON parsing rejects NaN) fails the
    # number check before the rotation check, with the typed error naming file and JSON path.
    p = tmp_path / "data.json"
    T = [[1.0, 0.0, 0.0, 0.0], [0.0, math.nan, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]
    with pytest.raises(uj.UnifiedJsonError, match="4x4 matrix") as e:
        uj._pose(uj._Ctx(str(p)), T, "frames[0].T_world_cam")
    assert e.value.path == str(p) and e.value.json_path == "frames[0].T_world_cam"


def test_deeply_nested_json_is_a_typed_error(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(uj.UnifiedJsonError, match="nested too deeply") as e:
        uj.read_unified_json(path)
    assert e.value.path == str(path)
