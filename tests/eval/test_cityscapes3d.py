"""Tests of jaxvision3d.eval.cityscapes3d: hand-computed values and cityscapesscripts parity."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxvision3d.errors import FileFormatError, LabelError
from jaxvision3d.eval import cityscapes3d as C

SENSOR = {
    "fx": 1000.0,
    "fy": 1000.0,
    "u0": 1024.0,
    "v0": 512.0,
    # camera 1.5 m above the vehicle origin, axes as ISO 8855
    "sensor_T_ISO_8855": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.5]],
}
CAMERA = C.parse_gt({"sensor": SENSOR, "objects": []}).camera


def _quat_yaw(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> list[float]:
    """(qw, qx, qy, qz) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return [
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    ]


def _obj(label, center, dims, rotation, score=1.0, amodal=None, modal=None, camera=CAMERA):
    """A json object; the amodal box defaults to the projection of the 3D box."""
    if amodal is None:
        box = C.CsBox3d(
            label, np.array(center), np.array(dims), np.array(rotation), np.zeros(4), np.zeros(4)
        )
        x1, y1, x2, y2 = C.amodal_box_2d(box, camera)
        amodal = [x1, y1, x2 - x1, y2 - y1]
    box2d = {"amodal": [float(v) for v in amodal]}
    if modal is not None:
        box2d["modal"] = [float(v) for v in modal]
    return {
        "2d": box2d,
        "3d": {
            "center": [float(v) for v in center],
            "dimensions": [float(v) for v in dims],
            "rotation": [float(v) for v in rotation],
        },
        "label": label,
        "score": float(score),
    }


# ------------------------------------------------------------------------------------------------
# geometry and matching primitives
# ------------------------------------------------------------------------------------------------


def test_iou_plus_one_pixel_convention():
    a = np.array([[0.0, 0.0, 9.0, 9.0]])  # 10 x 10 pixels
    b = np.array([[5.0, 0.0, 14.0, 9.0], [10.0, 0.0, 19.0, 9.0], [0.0, 0.0, 9.0, 9.0]])
    iou = C.iou_matrix(a, b)
    np.testing.assert_allclose(iou, [[50 / 150, 0.0, 1.0]], atol=1e-9)
    # ignore overlap is relative to the predicted box only
    ign = np.array([[0.0, 0.0, 99.0, 99.0]])
    np.testing.assert_allclose(C.ignore_overlap_matrix(ign, b), [[1.0, 1.0, 1.0]], atol=1e-9)
    np.testing.assert_allclose(C.ignore_overlap_matrix(a, b), [[0.5, 0.0, 1.0]], atol=1e-9)
    assert C.iou_matrix(np.zeros((0, 4)), b).shape == (0, 3)


def test_greedy_match_is_not_hungarian():
    iou = np.array([[0.9, 0.8], [0.85, 0.1]])
    assert C.greedy_match(iou, 0.7) == [(0, 0)]  # Hungarian would pair (0, 1), (1, 0)
    assert C.greedy_match(np.array([[0.75, 0.75], [0.75, 0.75]]), 0.7) == [(0, 0), (1, 1)]
    assert C.greedy_match(np.array([[0.7]]), 0.7) == []  # strict
    assert C.greedy_match(np.zeros((0, 3)), 0.7) == []


def test_yaw_pitch_roll_and_rotation_hand_cases():
    np.testing.assert_allclose(C.yaw_pitch_roll(_quat_yaw(0.3)), [0.3, 0, 0], atol=1e-12)
    half = math.pi / 8  # rotation by pi/4 about one axis
    np.testing.assert_allclose(
        C.yaw_pitch_roll([math.cos(half), 0, math.sin(half), 0]), [0, math.pi / 4, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        C.yaw_pitch_roll([math.cos(half), math.sin(half), 0, 0]), [0, 0, math.pi / 4], atol=1e-12
    )
    # not normalised: same angles
    np.testing.assert_allclose(C.yaw_pitch_roll(np.array(_quat_yaw(-2.0)) * 3), [-2.0, 0, 0])
    R = C.quaternion_to_matrix(_quat_yaw(math.pi / 2))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # x (forward) -> y (left)


def test_amodal_box_hand_cases():
    cube = C.CsBox3d("car", np.array([20.0, 0, 1.5]), np.full(3, 2.0), np.array([1.0, 0, 0, 0]),
                     np.zeros(4), np.zeros(4))  # fmt: skip
    r = 1000.0 / 19.0  # nearest face at 19 m, half size 1 m
    np.testing.assert_allclose(
        C.amodal_box_2d(cube, CAMERA), [1024 - r, 512 - r, 1024 + r, 512 + r], rtol=1e-12
    )
    # straddling the camera plane: edges cut at z = 0.01 m project far outside -> image clip
    straddle = dataclass_replace(cube, center=np.array([0.0, 0, 1.5]))
    np.testing.assert_allclose(C.amodal_box_2d(straddle, CAMERA), [0, 0, 2047, 1023])
    behind = dataclass_replace(cube, center=np.array([-5.0, 0, 1.5]))
    np.testing.assert_array_equal(C.amodal_box_2d(behind, CAMERA), [0, 0, 0, 0])


def dataclass_replace(box, **kw):
    import dataclasses

    return dataclasses.replace(box, **kw)


def test_image_key():
    assert C.image_key("x/aachen_000000_000019_gtBbox3d.json") == "aachen_000000_000019"
    assert C.image_key("frame.json") == "frame"


# ------------------------------------------------------------------------------------------------
# hand-computed detection score
# ------------------------------------------------------------------------------------------------

CAR = (4.0, 2.0, 1.5)
TRUCK = (8.0, 2.5, 3.0)
IGNORE = [100.0, 300.0, 200.0, 150.0]


def _hand_scene():
    gt = {
        "sensor": SENSOR,
        "objects": [
            _obj("car", (20, 0, 0.75), CAR, _quat_yaw(0.0)),  # bin 20
            _obj("car", (40, 3, 0.75), CAR, _quat_yaw(0.0)),  # BEV 40.11 m -> bin 40
            _obj("car", (60, -4, 0.75), CAR, _quat_yaw(0.0)),  # missed
            _obj("truck", (25, -8, 1.5), TRUCK, _quat_yaw(0.5)),  # only one truck: one bin
            _obj("bus", (30, 10, 1.5), TRUCK, _quat_yaw(0.0)),  # not evaluated
        ],
        "ignore": [{"2d": IGNORE}],
    }
    pred = {
        "objects": [
            # TP: centre 0.5 m off, yaw 0.2 rad off
            _obj("car", (20.5, 0, 0.75), CAR, _quat_yaw(0.2), score=0.91, amodal=[0, 0, 1, 1]),
            # FP inside the ignore region (by its modal box): dropped
            _obj("car", (35, 12, 0.75), CAR, _quat_yaw(0), 0.81, modal=[110, 310, 150, 100]),
            # TP: 10 % too long
            _obj("car", (40, 3, 0.75), (4.4, 2.0, 1.5), _quat_yaw(0.0), score=0.71),
            # FP far from everything
            _obj("car", (30, -15, 0.75), CAR, _quat_yaw(1.0), score=0.51),
            _obj("truck", (25, -8, 1.5), TRUCK, _quat_yaw(0.5), score=0.95),
            _obj("bus", (30, 10, 1.5), TRUCK, _quat_yaw(0.0), score=0.9),
        ]
    }
    return {"img_000001": gt}, {"img_000001": pred}


def test_hand_computed_detection_score():
    gts, preds = _hand_scene()
    res = C.evaluate_cityscapes3d_detailed(gts, preds, labels=("car", "truck", "pedestrian"))
    m = res.metrics
    assert len(res.thresholds) == 51
    # car, thresholds <= 0.50: TP 2, FP 1 (the ignored FP does not count), FN 1 -> P = R = 2/3;
    # 0.52..0.70: P = 1, R = 2/3; 0.72..0.90: P = 1, R = 1/3; >= 0.92: 0, 0.
    t = res.thresholds
    np.testing.assert_allclose(res.precision["car"][t < 0.51], 2 / 3)
    np.testing.assert_allclose(res.recall["car"][(t > 0.51) & (t < 0.71)], 2 / 3)
    np.testing.assert_allclose(res.recall["car"][(t > 0.71) & (t < 0.91)], 1 / 3)
    assert np.all(res.precision["car"][t > 0.91] == 0)
    # envelope: precision 1 up to recall 2/3, then 0 -> AP = 2/3
    assert m["cityscapes3d/car/AP"] == pytest.approx(2 / 3, rel=1e-12)
    assert m["cityscapes3d/car/working_confidence"] == pytest.approx(0.52)  # first best P x R
    assert m["cityscapes3d/car/num_gt"] == 3
    # TP metrics at 0.52: bin 20 (centre 0.5 m off, yaw 0.2 off) and bin 40 (length 4 vs 4.4)
    bevcd = ((1 - 0.5 / 100) + 1.0) / 2
    size = (1.0 + 4.0 / 4.4) / 2
    yaw = ((1 + math.cos(0.2)) / 2 + 1.0) / 2
    assert m["cityscapes3d/car/BEVCD"] == pytest.approx(bevcd, rel=1e-12)
    assert m["cityscapes3d/car/SizeSim"] == pytest.approx(size, rel=1e-12)
    assert m["cityscapes3d/car/YawSim"] == pytest.approx(yaw, rel=1e-12)
    assert m["cityscapes3d/car/PRSim"] == pytest.approx(1.0, rel=1e-12)
    ds_car = 2 / 3 * (bevcd + size + yaw + 1.0) / 4
    assert m["cityscapes3d/car/DS"] == pytest.approx(ds_car, rel=1e-12)
    assert res.per_depth["car"]["SizeSim"] == {20: (1.0, 1), 40: (pytest.approx(4 / 4.4), 1)}
    # truck: perfect, AP 1, but its TPs fill only one depth bin -> every TP "AUC" is 0 -> DS 0
    assert m["cityscapes3d/truck/AP"] == pytest.approx(1.0)
    assert m["cityscapes3d/truck/BEVCD"] == 0.0 and m["cityscapes3d/truck/DS"] == 0.0
    # pedestrian has no GT: reported, but left out of the means
    assert m["cityscapes3d/pedestrian/num_gt"] == 0 and m["cityscapes3d/pedestrian/AP"] == 0
    assert m["cityscapes3d/mDS"] == pytest.approx(ds_car / 2, rel=1e-12)
    assert m["cityscapes3d/mAP"] == pytest.approx((2 / 3 + 1) / 2, rel=1e-12)
    assert "cityscapes3d/bus/AP" not in m


def test_fixed_working_confidence_and_modal_matching():
    gts, preds = _hand_scene()
    m = C.evaluate_cityscapes3d(gts, preds, labels=("car",), working_confidence=0.8)
    # snapped to 0.8 -> only the first car TP (bin 20) -> one bin -> TP AUCs are 0
    assert m["cityscapes3d/car/working_confidence"] == pytest.approx(0.8)
    assert m["cityscapes3d/car/AP"] == pytest.approx(2 / 3)
    assert m["cityscapes3d/car/DS"] == 0.0
    m = C.evaluate_cityscapes3d(gts, preds, labels=("car",), working_confidence=0.515)
    assert m["cityscapes3d/car/working_confidence"] == pytest.approx(0.52)
    # modal matching uses the json modal (= amodal when absent) boxes of the predictions: the
    # deliberately wrong amodal box of the first car turns it into a FP. Thresholds <= 0.50:
    # TP 1, FP 2, FN 2 (P = R = 1/3); 0.52..0.70: TP 1, FP 1 (P = 1/2, R = 1/3); then nothing.
    m = C.evaluate_cityscapes3d(gts, preds, labels=("car",), matching="modal")
    assert m["cityscapes3d/car/AP"] == pytest.approx(1 / 3 * 1 / 2)


def test_bad_input_raises_typed_errors(tmp_path):
    gts, preds = _hand_scene()
    with pytest.raises(FileFormatError, match="img_000001"):
        C.evaluate_cityscapes3d(gts, {}, labels=("car",))
    m = C.evaluate_cityscapes3d(gts, {}, labels=("car",), allow_missing=True)
    assert m["cityscapes3d/car/AP"] == 0.0
    bad = json.loads(json.dumps(preds["img_000001"]))
    del bad["objects"][2]["score"]
    with pytest.raises(LabelError, match=r"objects\[2\].*score"):
        C.parse_prediction(bad, path="p.json")
    bad = json.loads(json.dumps(preds["img_000001"]))
    bad["objects"][0]["3d"]["dimensions"] = [4.0, 0.0, 1.5]
    with pytest.raises(LabelError, match="dimensions"):
        C.evaluate_cityscapes3d(gts, {"img_000001": bad})
    with pytest.raises(LabelError, match="sensor"):
        C.parse_gt({"objects": []})
    (tmp_path / "a_gt.json").write_text("{\n  oops")
    with pytest.raises(FileFormatError) as exc:
        C.load_gt_folder(tmp_path)
    assert exc.value.line == 2 and exc.value.path.endswith("a_gt.json")


def test_folder_loader_roundtrip(tmp_path):
    gts, preds = _hand_scene()
    (tmp_path / "gt" / "city").mkdir(parents=True)
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt" / "city" / "img_000001_gtBbox3d.json").write_text(
        json.dumps(gts["img_000001"])
    )
    (tmp_path / "pred" / "img_000001_pred.json").write_text(json.dumps(preds["img_000001"]))
    (tmp_path / "pred" / "results.json").write_text("{}")  # skipped, as the reference does
    a = C.evaluate_cityscapes3d_folders(tmp_path / "gt", tmp_path / "pred", labels=("car", "truck"))
    b = C.evaluate_cityscapes3d(gts, preds, labels=("car", "truck"))
    assert a == b


# ------------------------------------------------------------------------------------------------
# parity with cityscapesscripts (reference; only when installed)
# ------------------------------------------------------------------------------------------------


def _cs_camera_sensor(rng):
    pitch = rng.uniform(-0.05, 0.05)
    cp, sp = math.cos(pitch), math.sin(pitch)
    R = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    t = -R @ np.array([1.7, 0.1, 1.2])
    T = np.concatenate([R, t[:, None]], axis=1)
    return {"fx": 2262.5, "fy": 2265.3, "u0": 1096.9, "v0": 513.1, "sensor_T_ISO_8855": T.tolist()}


def _random_scene(rng, n_images=4):
    gts, preds = {}, {}
    size = {"car": (4.3, 1.8, 1.5), "pedestrian": (0.7, 0.7, 1.75), "bus": (11.0, 2.6, 3.2)}
    for i in range(n_images):
        sensor = _cs_camera_sensor(rng)
        cam = C.parse_gt({"sensor": sensor, "objects": []}).camera
        g_objs, p_objs, ignores = [], [], []
        for k in range(rng.integers(4, 9)):
            label = ["car", "car", "pedestrian", "bus"][k % 4]
            x = rng.uniform(-2.0, 115.0) if k else 4.0  # some behind/near the camera, some > 100 m
            y = rng.uniform(-0.3, 0.3) * max(x, 5.0)
            dims = np.array(size[label]) * rng.uniform(0.9, 1.1, 3)
            yaw, pitch, roll = rng.uniform(-math.pi, math.pi), *rng.normal(0, 0.03, 2)
            center = (x, y, dims[2] / 2)
            g_objs.append(_obj(label, center, dims, _quat_yaw(yaw, pitch, roll), camera=cam))
            if rng.uniform() < 0.8:
                noise = 0.02 * max(x, 1.0)
                pc = np.array(center) + rng.normal(0, [noise, noise / 3, 0.05])
                pd = dims * rng.uniform(0.85, 1.15, 3)
                q = _quat_yaw(yaw + rng.normal(0, 0.2), *rng.normal(0, 0.05, 2) + [pitch, roll])
                modal = None if rng.uniform() < 0.5 else g_objs[-1]["2d"]["amodal"]
                p_objs.append(
                    _obj(label, pc, pd, q, score=rng.uniform(), amodal=[0, 0, 5, 5], modal=modal)
                )
        # false positives, some inside an ignore region
        ign = [rng.uniform(0, 1500), rng.uniform(300, 600), 300.0, 200.0]
        ignores.append({"2d": ign})
        for _ in range(rng.integers(1, 4)):
            label = ["car", "pedestrian"][int(rng.integers(2))]
            c = (rng.uniform(5, 60), rng.uniform(-10, 10), 0.8)
            modal = [ign[0] + 10, ign[1] + 10, 100, 80] if rng.uniform() < 0.5 else None
            p_objs.append(
                _obj(label, c, size[label], _quat_yaw(rng.uniform(-3, 3)), rng.uniform(0, 0.7),
                     amodal=[0, 0, 10, 10], modal=modal)
            )  # fmt: skip
        key = f"city_{i:06d}_000019"
        gts[key] = {"sensor": sensor, "objects": g_objs, "ignore": ignores}
        preds[key] = {"objects": p_objs}
    return gts, preds


@pytest.fixture
def cs_eval(tmp_path, monkeypatch):
    """cityscapesscripts' module, imported with the CWD in tmp_path (its import writes eval.log)."""
    monkeypatch.chdir(tmp_path)
    mod = pytest.importorskip("cityscapesscripts.evaluation.evalObjectDetection3d")
    return mod


def _reference_results(mod, tmp_path, gts, preds, labels, **params):
    gt_dir, pred_dir = tmp_path / "ref_gt", tmp_path / "ref_pred"
    gt_dir.mkdir(exist_ok=True)
    pred_dir.mkdir(exist_ok=True)
    for k, v in gts.items():
        (gt_dir / f"{k}_gtBbox3d.json").write_text(json.dumps(v))
    for k, v in preds.items():
        (pred_dir / f"{k}_pred.json").write_text(json.dumps(v))
    ev = mod.Box3dEvaluator(mod.EvaluationParameters(list(labels), **params))
    ev.checkCw()
    ev.loadGT(str(gt_dir))
    ev.loadPredictions(str(pred_dir))
    ev.evaluate()
    return ev.results


_NAMES = {
    "BEVCD": "Center_Dist",
    "SizeSim": "Size_Similarity",
    "YawSim": "OS_Yaw",
    "PRSim": "OS_Pitch_Roll",
}


_REF_WARNINGS = pytest.mark.filterwarnings("ignore::DeprecationWarning:cityscapesscripts.*")


@_REF_WARNINGS
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_cityscapesscripts(cs_eval, tmp_path, seed):
    rng = np.random.default_rng(seed)
    gts, preds = _random_scene(rng)
    labels = ("car", "pedestrian", "truck")
    ref = _reference_results(cs_eval, tmp_path, gts, preds, labels)
    ours = C.evaluate_cityscapes3d(gts, preds, labels=labels)
    checked = 0
    for lab in labels:
        assert ours[f"cityscapes3d/{lab}/AP"] == pytest.approx(ref["AP"][lab]["auc"], abs=1e-12)
        for k, name in _NAMES.items():
            assert ours[f"cityscapes3d/{lab}/{k}"] == pytest.approx(
                ref[name][lab]["auc"], abs=1e-12
            ), (lab, k)
        assert ours[f"cityscapes3d/{lab}/DS"] == pytest.approx(
            ref["Detection_Score"][lab], abs=1e-12
        )
        assert ours[f"cityscapes3d/{lab}/working_confidence"] == pytest.approx(
            ref["working_confidence"][lab]
        )
        assert ours[f"cityscapes3d/{lab}/num_gt"] == ref["GT_stats"][lab]
        checked += ours[f"cityscapes3d/{lab}/DS"] > 0
    assert checked >= 1  # the comparison is not vacuous
    assert ours["cityscapes3d/mDS"] == pytest.approx(ref["mDetection_Score"], abs=1e-12)
    assert ours["cityscapes3d/mAP"] == pytest.approx(ref["mAP"], abs=1e-12)


@_REF_WARNINGS
def test_matches_cityscapesscripts_options(cs_eval, tmp_path):
    rng = np.random.default_rng(7)
    gts, preds = _random_scene(rng, n_images=3)
    labels = ("car", "pedestrian")
    params = dict(min_iou_to_match=0.5, max_depth=60, step_size=10, matching_method=1, cw=0.33)
    ref = _reference_results(cs_eval, tmp_path, gts, preds, labels, **params)
    ours = C.evaluate_cityscapes3d(
        gts, preds, labels=labels, min_iou=0.5, max_depth=60, step_size=10, matching="modal",
        working_confidence=0.33,
    )  # fmt: skip
    for lab in labels:
        assert ours[f"cityscapes3d/{lab}/AP"] == pytest.approx(ref["AP"][lab]["auc"], abs=1e-12)
        assert ours[f"cityscapes3d/{lab}/DS"] == pytest.approx(
            ref["Detection_Score"][lab], abs=1e-12
        )
        assert ours[f"cityscapes3d/{lab}/working_confidence"] == pytest.approx(
            ref["working_confidence"][lab]
        )
    assert ours["cityscapes3d/mDS"] == pytest.approx(ref["mDetection_Score"], abs=1e-12)


def test_amodal_box_and_angles_match_cityscapesscripts(cs_eval):
    from cityscapesscripts.helpers.annotation import CsBbox3d
    from cityscapesscripts.helpers.box3dImageTransform import Box3dImageTransform, Camera
    from pyquaternion import Quaternion

    rng = np.random.default_rng(3)
    sensor = _cs_camera_sensor(rng)
    cam = C.parse_gt({"sensor": sensor, "objects": []}).camera
    ref_cam = Camera(sensor["fx"], sensor["fy"], sensor["u0"], sensor["v0"],
                     sensor["sensor_T_ISO_8855"])  # fmt: skip
    transform = Box3dImageTransform(ref_cam)
    for _ in range(40):
        # include boxes straddling the camera plane and fully behind it
        center = (rng.uniform(-6, 40), rng.uniform(-8, 8), rng.uniform(0, 2))
        q = rng.normal(size=4)
        obj = _obj("car", center, rng.uniform(0.5, 5, 3), q, amodal=[0, 0, 1, 1], camera=cam)
        ref_box = CsBbox3d()
        ref_box.fromJsonText(obj)
        transform.initialize_box_from_annotation(ref_box)
        ref_box.bbox_2d.setAmodalBox(transform.get_amodal_box_2d())
        ours = C.amodal_box_2d(C.parse_prediction([obj])[0], cam)
        np.testing.assert_allclose(ours, ref_box.bbox_2d.bbox_amodal, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(C.yaw_pitch_roll(q), Quaternion(q).yaw_pitch_roll, atol=1e-12)
        np.testing.assert_allclose(
            C.quaternion_to_matrix(q), Quaternion(q).rotation_matrix, atol=1e-12
        )
