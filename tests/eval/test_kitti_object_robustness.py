"""KITTI evaluation on hostile input: unknown classes, empty splits, huge frames, pair pruning."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from jaxvision3d.data.kitti import KittiObjects, parse_label_text
from jaxvision3d.errors import LabelError
from jaxvision3d.eval import kitti_object as ko

CAR_41 = "Car 0.00 0 0.00 500 150 600 191 1.50 1.60 3.90 0.00 1.70 20.00 0.00"


def _scene(rng, n, spread=30.0):
    x = rng.uniform(-spread, spread, n)
    z = rng.uniform(5, 60, n)
    h, w, le = rng.uniform(1.4, 1.8, n), rng.uniform(0.5, 1.9, n), rng.uniform(0.6, 4.5, n)
    ry = np.round(rng.uniform(-np.pi, np.pi, n), 2)
    f, cx, cy = 720.0, 620.0, 180.0
    bbox = np.stack(
        [
            cx + f * (x - le / 2) / z,
            cy + f * (1.7 - h) / z,
            cx + f * (x + le / 2) / z,
            cy + f * 1.7 / z,
        ],
        1,
    )
    bbox = np.round(bbox, 0)  # coarse: many exact ties and touching edges
    bbox[:, 2:] = np.maximum(bbox[:, 2:], bbox[:, :2] + 1)
    names = rng.choice(["Car", "Van", "Pedestrian", "Cyclist", "DontCare"], n)
    dc = names == "DontCare"
    loc = np.round(np.stack([x, np.full(n, 1.7), z], 1), 1)
    dims = np.round(np.stack([h, w, le], 1), 1)
    g = KittiObjects.from_arrays(
        name=names,
        truncated=np.where(dc, -1, rng.choice([0.0, 0.2, 0.4], n)),
        occluded=np.where(dc, -1, rng.choice(3, n)),
        alpha=np.round(rng.uniform(-3, 3, n), 2),
        bbox=bbox,
        dimensions=np.where(dc[:, None], -1, dims),
        location=np.where(dc[:, None], -1000, loc),
        rotation_y=np.where(dc, -10, ry),
    )
    m = 2 * n
    src = rng.integers(0, n, m)
    jb = np.round(bbox[src] + rng.normal(0, 3, (m, 4)), 0)
    jb[:, 2:] = np.maximum(jb[:, 2:], jb[:, :2])
    d = KittiObjects.from_arrays(
        name=rng.choice(["Car", "Pedestrian", "Cyclist"], m),
        alpha=np.round(rng.uniform(-3, 3, m), 2),
        bbox=jb,
        dimensions=np.round(np.abs(dims[src]) * np.exp(rng.normal(0, 0.1, (m, 3))), 1),
        location=np.round(np.abs(loc[src]) + rng.normal(0, 0.5, (m, 3)) * [1, 0.1, 1], 1),
        rotation_y=np.round(ry[src] + rng.normal(0, 0.2, m), 2),
        score=np.round(rng.uniform(0, 1, m), 1),
    )
    return g, d


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pruned_pairs_bit_identical_to_all_pairs(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    frames = [_scene(rng, int(rng.integers(0, 60))) for _ in range(6)]
    gts, dts = [f[0] for f in frames], [f[1] for f in frames]
    fast = ko.evaluate_detailed(gts, dts)

    def all_pairs(a_sel, a, b_sel, b, need_2d, need_bev):
        return ko._frame_pairs(a_sel, a, b_sel, b)

    monkeypatch.setattr(ko, "_near_pairs", all_pairs)
    slow = ko.evaluate_detailed(gts, dts)
    assert fast["metrics"] == slow["metrics"]  # exact, not approx
    assert any(v > 0 for v in fast["metrics"].values())
    for key in slow["curves"]:
        np.testing.assert_array_equal(fast["curves"][key], slow["curves"][key])
        np.testing.assert_array_equal(fast["thresholds"][key], slow["thresholds"][key])


def test_unknown_classes_warn_once_or_raise_when_strict():
    g = parse_label_text(
        "\n".join(
            [
                CAR_41,
                CAR_41.replace("Car", "Van"),
                CAR_41.replace("Car", "Person_sitting"),
                CAR_41.replace("Car", "Truck"),
                CAR_41.replace("Car", "Tram"),
                CAR_41.replace("Car", "Misc"),
                "DontCare -1 -1 -10 10 10 50 50 -1 -1 -1 -1000 -1000 -1000 -10",
            ]
        )
    )
    d = parse_label_text(CAR_41 + " 0.9")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        clean = ko.evaluate([g], [d], strict=True)
    bad_gt = KittiObjects.from_arrays(
        **{
            **g.to_dict(),
            "name": ["\ufeffCar", "Van", "Lorry", "Lorry", "Tram", "Misc", "DontCare"],
        }
    )
    with pytest.warns(UserWarning) as record:
        got = ko.evaluate([bad_gt, g], [d, d], frame_ids=["000007", "000008"])
    msgs = [str(w.message) for w in record if "unknown classes" in str(w.message)]
    assert len(msgs) == 1  # once per evaluation run
    assert "'Lorry' x2" in msgs[0] and "'\\ufeffCar' x1" in msgs[0] and "000007" in msgs[0]
    assert got.keys() == clean.keys()
    with pytest.raises(LabelError, match="Lorry"):
        ko.evaluate([bad_gt], [d], strict=True)
    with pytest.raises(LabelError, match="Lorry"):
        ko.get_official_eval_result(
            [g], [parse_label_text("Lorry" + CAR_41[3:] + " 0.9")], strict=True
        )


def _tree(tmp_path, gt_line, pred_line, split_text="000000\n"):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred" / "data").mkdir(parents=True)
    (tmp_path / "gt" / "000000.txt").write_text(gt_line + "\n")
    (tmp_path / "pred" / "data" / "000000.txt").write_text(pred_line + "\n")
    (tmp_path / "val.txt").write_text(split_text)
    return ["--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred")]


def test_cli_strict_and_empty_split(tmp_path, capsys):
    args = _tree(tmp_path, CAR_41.replace("Car", "Lorry"), CAR_41 + " 0.9")
    with pytest.warns(UserWarning, match="Lorry"):
        assert ko.main(args) == 0
    with pytest.raises(LabelError, match="Lorry"):
        ko.main(args + ["--strict"])
    (tmp_path / "val.txt").write_text("\n\n")
    with pytest.raises(LabelError, match="no frame ids") as info:
        ko.main(args + ["--split", str(tmp_path / "val.txt")])
    assert info.value.path == str(tmp_path / "val.txt")
    with pytest.raises(LabelError, match="no frame ids"):
        ko.read_eval_folders(tmp_path / "gt", tmp_path / "pred", [])


def test_objects_per_frame_cap():
    n = ko.MAX_OBJECTS_PER_FRAME + 1
    big = KittiObjects.from_arrays(
        name=["Car"] * n,
        bbox=np.tile([0.0, 0.0, 10.0, 10.0], (n, 1)),
        dimensions=np.ones((n, 3)),
        score=np.full(n, 0.5),
    )
    small = parse_label_text(CAR_41)
    with pytest.raises(LabelError, match=f"{n} objects in one frame") as info:
        ko.evaluate(
            [small, small], [small.select(np.zeros(0, int)), big], frame_ids=["000001", "000042"]
        )
    assert "prediction frame 1 (000042)" in str(info.value)
    with pytest.raises(LabelError, match="max_objects_per_frame=5"):
        ko.evaluate(
            [big.select(np.arange(6))], [small.select(np.zeros(0, int))], max_objects_per_frame=5
        )


def test_progress_bar_does_not_change_results():
    rng = np.random.default_rng(5)
    g, d = _scene(rng, 30)
    assert ko.evaluate([g], [d], progress=True) == ko.evaluate([g], [d], progress=False)
