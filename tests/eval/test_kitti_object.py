"""KITTI object evaluation vs the official printout, the protocol fixtures and a loop oracle."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest

from jaxvision3d.data.kitti import KittiObjects, parse_label_text, write_label_file
from jaxvision3d.errors import LabelError, ShapeError
from jaxvision3d.eval import kitti_object as ko

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dev_dir(testdata_dir):
    path = testdata_dir / "kitti_eval_dev"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path


@pytest.fixture(scope="module")
def dev_result(dev_dir):
    gt, dt, ids = ko.read_eval_folders(dev_dir / "label_2", dev_dir / "pred", dev_dir / "val.txt")
    text, metrics = ko.get_official_eval_result(gt, dt, frame_ids=ids)
    return gt, dt, ids, text, metrics


_NUM = re.compile(r"-?\d+\.\d+")


def _compare_printouts(got: str, expected: str):
    got_lines, exp_lines = got.splitlines(), expected.splitlines()
    assert len(got_lines) == len(exp_lines)
    for g, e in zip(got_lines, exp_lines, strict=True):
        assert g == e
        gn, en = _NUM.findall(g), _NUM.findall(e)
        assert [float(x) for x in gn] == [float(x) for x in en]


# ----------------------------------------------------------------------- official printout


@pytest.mark.realdata
def test_dev_set_matches_official_printout(dev_dir, dev_result):
    _, _, ids, text, metrics = dev_result
    expected = (dev_dir / "expected_official.txt").read_text()
    assert len(ids) == 60
    _compare_printouts(text, expected)
    assert text == expected
    # The dict holds the printed numbers: parse every block and check the values round alike.
    lines = expected.splitlines()
    header = re.compile(r"(\w+) (AP|AP_R40)@([\d.]+), ([\d.]+), ([\d.]+):")
    checked = 0
    for i in range(0, len(lines), 5):
        cls, kind, *ovs = header.fullmatch(lines[i]).groups()
        kind = "AP11" if kind == "AP" else "AP40"
        rows = (("bbox", 0, 4), ("bev", 1, 4), ("3d", 2, 4), ("aos", 0, 2))
        for row, (metric, m, dec) in zip(lines[i + 1 : i + 5], rows, strict=True):
            values = [float(v) for v in _NUM.findall(row)]
            ov = f"{float(ovs[m]):g}"
            for diff, value in zip(ko.DIFFICULTIES, values, strict=True):
                got = metrics[f"{cls}/{metric}/{diff}/{kind}@{ov}"]
                assert f"{got:.{dec}f}" == f"{value:.{dec}f}"
                assert abs(got - value) <= 0.5 * 10**-dec + 1e-9
                checked += 1
    assert checked == 3 * 2 * 2 * 4 * 3


@pytest.mark.realdata
def test_cli_prints_table_and_writes_json(dev_dir, tmp_path, capsys):
    out = tmp_path / "m.json"
    # --pred as the data folder itself (the folder holding data/ is tested via the fixture).
    rc = ko.main(
        [
            "--gt",
            str(dev_dir / "label_2"),
            "--pred",
            str(dev_dir / "pred" / "data"),
            "--split",
            str(dev_dir / "val.txt"),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    assert capsys.readouterr().out == (dev_dir / "expected_official.txt").read_text()
    metrics = json.loads(out.read_text())
    assert len(metrics) == 108
    assert f"{metrics['Car/3d/moderate/AP40@0.7']:.4f}" == "28.9362"
    assert f"{metrics['Pedestrian/bev/hard/AP11@0.25']:.4f}" == "48.0958"


@pytest.mark.realdata
@pytest.mark.slow
def test_cli_module_entry_point(dev_dir, tmp_path):
    out = tmp_path / "c.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxvision3d.eval.kitti_object",
            "--gt",
            str(dev_dir / "label_2"),
            "--pred",
            str(dev_dir / "pred"),
            "--classes",
            "Car",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
        env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == 0, proc.stderr
    expected = (dev_dir / "expected_official.txt").read_text().splitlines()[:20]
    assert proc.stdout.splitlines() == expected
    assert all(k.startswith("Car/") for k in json.loads(out.read_text()))


# ----------------------------------------------------------------------------- fixture A / C

FIXTURE_A = {
    "label_2/000000.txt": """\
Car 0.00 0 1.79 343.60 183.17 496.91 295.04 1.50 1.60 3.90 -3.00 1.70 12.00 1.55
Car 0.00 1 -1.66 699.58 180.83 758.84 227.98 1.45 1.65 4.10 4.00 1.75 25.00 -1.50
Car 0.00 2 0.26 451.93 177.47 540.16 208.00 1.55 1.70 4.30 -6.00 1.80 38.00 0.10
Van 0.00 0 1.18 862.03 163.51 1026.20 261.42 2.10 1.90 5.00 8.00 1.90 18.00 1.60
Pedestrian 0.00 0 0.15 689.46 169.07 753.61 300.63 1.75 0.60 0.80 1.50 1.70 10.00 0.30
DontCare -1 -1 -10 700.00 160.00 760.00 190.00 -1 -1 -1 -1000 -1000 -1000 -10
""",
    "label_2/000001.txt": """\
Car 0.00 0 -1.87 721.97 184.06 956.29 340.97 1.48 1.62 3.80 2.50 1.65 9.00 -1.60
Car 0.20 0 1.94 190.81 180.03 338.45 260.76 1.52 1.60 4.00 -7.50 1.70 16.00 1.50
Cyclist 0.00 0 1.47 543.34 170.08 581.08 263.76 1.70 0.55 1.75 -1.00 1.65 14.00 1.40
""",
    "label_2/000002.txt": """\
Car 0.00 0 1.55 599.00 179.40 665.12 240.98 1.50 1.65 4.00 0.50 1.70 20.00 1.57
Car 0.00 0 -1.68 676.22 176.02 702.84 195.97 1.45 1.60 3.90 6.00 1.70 55.00 -1.57
Pedestrian 0.00 1 0.02 435.78 174.81 467.02 242.30 1.65 0.55 0.75 -4.00 1.70 18.00 -0.20
""",
    "label_2/000003.txt": """\
Car 0.00 0 1.57 542.47 177.33 583.92 216.89 1.50 1.60 4.20 -2.00 1.70 30.00 1.50
DontCare -1 -1 -10 900.00 150.00 1000.00 200.00 -1 -1 -1 -1000 -1000 -1000 -10
""",
    "pred/data/000000.txt": """\
Car -1.00 -1 1.74 350.14 181.96 491.83 293.38 1.52 1.62 3.95 -3.05 1.70 12.20 1.50 0.9500
Car -1.00 -1 -1.61 703.12 180.42 751.76 223.07 1.40 1.60 4.00 4.20 1.70 26.50 -1.45 0.8000
Car -1.00 -1 0.35 456.31 177.17 539.64 205.94 1.55 1.70 4.30 -6.30 1.80 40.50 0.20 0.4000
Car -1.00 -1 1.19 859.81 166.00 1015.90 259.46 2.05 1.85 4.90 8.00 1.90 18.30 1.60 0.7000
Car -1.00 -1 -0.04 614.42 174.04 662.09 192.35 1.50 1.60 3.90 2.30 1.60 60.00 0.00 0.3000
Pedestrian -1.00 -1 0.10 691.49 172.83 751.99 296.56 1.70 0.60 0.80 1.55 1.70 10.30 0.25 0.8500
""",
    "pred/data/000001.txt": """\
Car -1.00 -1 -1.89 721.96 183.94 959.36 338.97 1.48 1.62 3.80 2.55 1.65 9.10 -1.62 0.9000
Car -1.00 -1 1.83 258.95 179.47 374.25 252.38 1.52 1.60 4.00 -7.00 1.70 17.50 1.45 0.6000
Car -1.00 -1 0.14 273.36 191.32 727.03 370.57 1.50 1.60 3.90 -1.00 1.70 7.00 0.00 0.5000
Cyclist -1.00 -1 1.42 540.71 170.16 581.45 261.10 1.70 0.55 1.75 -1.05 1.65 14.40 1.35 0.7500
""",
    "pred/data/000002.txt": """\
Car -1.00 -1 1.57 601.01 179.16 664.35 238.16 1.50 1.65 4.00 0.60 1.70 20.80 1.60 0.8800
Car -1.00 -1 -1.68 677.41 176.07 704.63 196.41 1.45 1.60 3.90 6.00 1.70 54.00 -1.57 0.3500
Pedestrian -1.00 -1 0.00 447.54 174.86 479.57 244.33 1.65 0.55 0.75 -3.60 1.70 17.50 -0.20 0.4500
Pedestrian -1.00 -1 -0.24 765.56 172.83 822.88 277.65 1.70 0.60 0.80 3.00 1.70 12.00 0.00 0.6500
""",
    "pred/data/000003.txt": """\
Car -1.00 -1 1.52 540.89 177.13 582.84 214.68 1.50 1.60 4.20 -2.20 1.70 31.50 1.45 0.5500
Car -1.00 -1 -0.21 703.51 178.44 828.97 223.52 1.50 1.60 4.00 5.30 1.70 25.00 0.00 0.2000
""",
}

# EVAL_PROTOCOLS §1.3, fixture A: (key stem, overlap) -> (easy, moderate, hard).
FIXTURE_A_EXPECTED = {
    ("Car/bbox/{}/AP11", 0.7): (9.0909, 16.6667, 16.6667),
    ("Car/bev/{}/AP11", 0.7): (9.0909,) * 3,
    ("Car/3d/{}/AP11", 0.7): (9.0909,) * 3,
    ("Car/bbox/{}/AP40", 0.7): (5.0, 9.5833, 11.4583),
    ("Car/bev/{}/AP40", 0.7): (2.5,) * 3,
    ("Car/3d/{}/AP40", 0.7): (2.5,) * 3,
    ("Car/bev/{}/AP11", 0.5): (9.0909,) * 3,
    ("Car/3d/{}/AP11", 0.5): (9.0909,) * 3,
    ("Car/bev/{}/AP40", 0.5): (5.0,) * 3,
    ("Car/3d/{}/AP40", 0.5): (5.0,) * 3,
    ("Pedestrian/bbox/{}/AP11", 0.5): (9.0909,) * 3,
    ("Pedestrian/bev/{}/AP11", 0.5): (0.0,) * 3,
    ("Pedestrian/3d/{}/AP11", 0.5): (0.0,) * 3,
    ("Pedestrian/bev/{}/AP11", 0.25): (9.0909,) * 3,
    ("Pedestrian/3d/{}/AP11", 0.25): (9.0909,) * 3,
    ("Pedestrian/bbox/{}/AP40", 0.5): (0.0,) * 3,
    ("Pedestrian/bev/{}/AP40", 0.5): (0.0,) * 3,
    ("Pedestrian/3d/{}/AP40", 0.5): (0.0,) * 3,
    ("Pedestrian/bev/{}/AP40", 0.25): (0.0,) * 3,
    ("Pedestrian/3d/{}/AP40", 0.25): (0.0,) * 3,
    ("Cyclist/bbox/{}/AP11", 0.5): (9.0909,) * 3,
    ("Cyclist/bev/{}/AP11", 0.5): (9.0909,) * 3,
    ("Cyclist/3d/{}/AP11", 0.5): (9.0909,) * 3,
    ("Cyclist/bbox/{}/AP40", 0.5): (0.0,) * 3,
    ("Cyclist/bev/{}/AP40", 0.5): (0.0,) * 3,
    ("Cyclist/3d/{}/AP40", 0.5): (0.0,) * 3,
}
FIXTURE_A_AOS = {  # printed with 2 decimals
    ("Car/aos/{}/AP11", 0.7): ("9.09", "16.66", "16.66"),
    ("Pedestrian/aos/{}/AP11", 0.5): ("9.09",) * 3,
    ("Cyclist/aos/{}/AP11", 0.5): ("9.09",) * 3,
}


def _write_tree(root, files):
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_fixture_a(tmp_path):
    _write_tree(tmp_path, FIXTURE_A)
    gt, dt, ids = ko.read_eval_folders(tmp_path / "label_2", tmp_path / "pred")
    assert ids == ["000000", "000001", "000002", "000003"]
    metrics = ko.evaluate(gt, dt)
    for (stem, ov), values in FIXTURE_A_EXPECTED.items():
        for diff, value in zip(ko.DIFFICULTIES, values, strict=True):
            key = stem.format(diff) + f"@{ov:g}"
            assert f"{metrics[key]:.4f}" == f"{value:.4f}", key
    for (stem, ov), values in FIXTURE_A_AOS.items():
        for diff, value in zip(ko.DIFFICULTIES, values, strict=True):
            assert f"{metrics[stem.format(diff) + f'@{ov:g}']:.2f}" == value
    # The loose Car bbox equals the strict one (same 0.7 overlap: a single key).
    table = ko.format_table(metrics)
    assert "Car AP@0.70, 0.50, 0.50:\nbbox AP:9.0909, 16.6667, 16.6667\n" in table
    assert "Car AP_R40@0.70, 0.50, 0.50:\nbbox AP:5.0000, 9.5833, 11.4583\n" in table


CAR_41 = "Car 0.00 0 0.00 500 150 600 191 1.50 1.60 3.90 0.00 1.70 20.00 0.00"
CAR_40 = "Car 0.00 0 0.00 500 150 600 190 1.50 1.60 3.90 0.00 1.70 20.00 0.00"


def _fixture_c(tmp_path, line, n):
    files = {}
    for i in range(n):
        files[f"label_2/{i:06d}.txt"] = line + "\n"
        files[f"pred/data/{i:06d}.txt"] = line + " 0.9\n"
    _write_tree(tmp_path, files)
    gt, dt, _ = ko.read_eval_folders(tmp_path / "label_2", tmp_path / "pred")
    return gt, dt


def _car(metrics, kind, diff, metrics_list=("bbox", "bev", "3d", "aos")):
    return [round(metrics[f"Car/{m}/{diff}/{kind}@0.7"], 4) for m in metrics_list]


def test_fixture_c_small_n_gt_quirk(tmp_path):
    gt, dt = _fixture_c(tmp_path / "a", CAR_41, 40)
    m = ko.evaluate(gt, dt, classes=("Car",))
    for diff in ko.DIFFICULTIES:
        assert _car(m, "AP11", diff) == [90.9091] * 4
        assert _car(m, "AP40", diff) == [97.5] * 4
    gt, dt = _fixture_c(tmp_path / "b", CAR_41, 41)
    m = ko.evaluate(gt, dt, classes=("Car",))
    assert all(v == pytest.approx(100.0, abs=1e-9) for v in m.values())
    assert len(m) == 1 * 6 * 3 * 2


def test_fixture_c_40px_boundary(tmp_path):
    gt, dt = _fixture_c(tmp_path, CAR_40, 40)
    official = ko.evaluate(gt, dt, classes=("Car",))
    assert _car(official, "AP40", "easy") == [0.0] * 4
    assert _car(official, "AP11", "easy") == [0.0] * 4
    assert _car(official, "AP40", "moderate") == [97.5] * 4
    assert _car(official, "AP40", "hard") == [97.5] * 4
    prclibo = ko.evaluate(gt, dt, classes=("Car",), height_convention="prclibo")
    for diff in ko.DIFFICULTIES:
        assert _car(prclibo, "AP40", diff) == [97.5] * 4
    with pytest.raises(ValueError, match="height_convention"):
        ko.evaluate(gt, dt, height_convention="<")


# --------------------------------------------------------------------------------- behaviour


@pytest.mark.realdata
def test_perfect_detector(dev_result):
    gt, _, _, _, _ = dev_result
    rng = np.random.default_rng(0)
    dets = []
    for g in gt:
        keep = np.isin(g.name, ["Car", "Pedestrian", "Cyclist"])
        d = g.select(keep)
        dets.append(dataclasses.replace(d, score=rng.uniform(0.1, 1.0, len(d))))
    detail = ko.evaluate_detailed(gt, dets)
    m = detail["metrics"]
    for key, value in m.items():
        cls, _, diff, rest = key.split("/")
        n = detail["num_valid_gt"][f"{cls}/{diff}"]
        if n > 40:
            assert value == pytest.approx(100.0, abs=1e-9), key
        elif rest.startswith("AP40"):  # every TP score is a threshold (EVAL_PROTOCOLS §1.2 g)
            assert value == pytest.approx(100.0 * (n - 1) / 40, abs=1e-9), key
        else:
            assert value == pytest.approx(100.0 * len(range(0, n, 4)) / 11, abs=1e-9), key
    assert any(v > 40 for v in detail["num_valid_gt"].values())


def test_missing_prediction_file_warns(tmp_path):
    _write_tree(tmp_path, FIXTURE_A)
    (tmp_path / "pred" / "data" / "000002.txt").unlink()
    with pytest.warns(UserWarning, match="000002.txt"):
        gt, dt, _ = ko.read_eval_folders(tmp_path / "label_2", tmp_path / "pred")
    assert len(dt[2]) == 0 and len(dt) == 4
    ref = [parse_label_text(FIXTURE_A[f"pred/data/{i:06d}.txt"]) for i in (0, 1, 3)]
    ref.insert(2, KittiObjects.empty())
    assert ko.evaluate(gt, dt) == ko.evaluate(gt, ref)
    # A GT frame that is missing is an error, a result line without score too.
    with pytest.raises(LabelError, match="000009.txt"):
        ko.read_eval_folders(tmp_path / "label_2", tmp_path / "pred", ["000000", "000009"])
    (tmp_path / "pred" / "data" / "000003.txt").write_text(CAR_41 + "\n")
    with pytest.raises(LabelError, match="expected 16 fields") as info:
        ko.read_eval_folders(tmp_path / "label_2", tmp_path / "pred")
    assert info.value.path.endswith("000003.txt") and info.value.line == 1


def test_nan_raises_typed_error(tmp_path):
    g = parse_label_text(CAR_41)
    d = parse_label_text(CAR_41 + " 0.9")
    with pytest.raises(LabelError, match="score"):
        ko.evaluate([g], [dataclasses.replace(d, score=np.array([np.nan]))])
    with pytest.raises(LabelError, match="bbox"):
        bad = d.bbox.copy()
        bad[0, 2] = np.nan
        ko.evaluate([g], [dataclasses.replace(d, bbox=bad)])
    with pytest.raises(LabelError, match=r"frame 0 \(000042\).*location"):
        ko.evaluate(
            [g], [dataclasses.replace(d, location=np.full((1, 3), np.inf))], frame_ids=["000042"]
        )
    with pytest.raises(LabelError, match="score"):
        ko.evaluate([g], [g])  # ground truth given as detections: no scores
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "000000.txt").write_text(CAR_41 + "\n")
    (tmp_path / "pred" / "000000.txt").write_text(CAR_41 + " nan\n")
    with pytest.raises(LabelError, match="not a finite number") as info:
        ko.read_eval_folders(tmp_path / "gt", tmp_path / "pred")
    assert info.value.line == 1
    with pytest.raises(ShapeError):
        ko.evaluate([g, g], [d])


def test_key_naming_and_empty_sets():
    g = parse_label_text(CAR_41)
    d = parse_label_text(CAR_41 + " 0.9")
    m = ko.evaluate([g] * 3, [d] * 3)
    metrics, diffs = ("bbox", "bev", "3d", "aos"), ko.DIFFICULTIES
    expected = set()
    for cls, ovs in (
        ("Car", {"bbox": [0.7], "bev": [0.7, 0.5], "3d": [0.7, 0.5], "aos": [0.7]}),
        ("Pedestrian", {"bbox": [0.5], "bev": [0.5, 0.25], "3d": [0.5, 0.25], "aos": [0.5]}),
        ("Cyclist", {"bbox": [0.5], "bev": [0.5, 0.25], "3d": [0.5, 0.25], "aos": [0.5]}),
    ):
        for metric in metrics:
            for diff in diffs:
                for ov in ovs[metric]:
                    for kind in ("AP11", "AP40"):
                        expected.add(f"{cls}/{metric}/{diff}/{kind}@{ov:g}")
    assert set(m) == expected
    for key in (
        "Car/3d/moderate/AP40@0.7",
        "Car/bev/easy/AP11@0.5",
        "Pedestrian/3d/hard/AP40@0.25",
        "Car/aos/hard/AP40@0.7",
    ):
        assert key in m
    assert m["Car/3d/moderate/AP40@0.7"] == pytest.approx(100 * 2 / 40)
    assert m["Pedestrian/3d/moderate/AP40@0.5"] == 0.0
    # Empty sets: no frames, frames without objects, GT without detections.
    assert set(ko.evaluate([], []).values()) == {0.0}
    empty = KittiObjects.empty()
    no_dets = ko.evaluate([g, empty], [empty, empty])
    assert set(no_dets.values()) == {0.0} and not any("/aos/" in k for k in no_dets)
    only_fp = ko.evaluate([empty], [d])
    assert set(only_fp.values()) == {0.0}
    assert ko.format_table(no_dets).count("aos") == 0
    # Metrics subset and forced AOS off.
    sub = ko.evaluate([g], [d], metrics=("3d",), compute_aos=False)
    assert sub and all("/3d/" in k for k in sub)
    # Plain mappings (dimensions h, w, l) are accepted.
    as_dicts = ko.evaluate([g.to_dict()] * 3, [d.to_dict()] * 3)
    assert as_dicts == m


def test_extra_classes_and_neighbours():
    van = parse_label_text(CAR_41.replace("Car", "Van"))
    van_det = parse_label_text(CAR_41.replace("Car", "Van") + " 0.8")
    car_det = parse_label_text(CAR_41 + " 0.8")
    m = ko.evaluate([van] * 41, [van_det] * 41, classes=("Van",))
    assert m["Van/3d/moderate/AP40@0.7"] == pytest.approx(100.0)
    # For Car a Van GT is ignored: a Car detection on it is no FP, and there are no valid GTs.
    m = ko.evaluate([van], [car_det], classes=("Car",))
    assert set(m.values()) == {0.0}
    # Without the neighbour rule the Car detection on the Van is an FP against nothing: still 0,
    # but a Car GT next to it now competes with an FP of higher score.
    g2 = parse_label_text(
        CAR_41
        + "\n"
        + CAR_41.replace("500 150 600 191", "800 150 900 191").replace(
            "0.00 1.70 20.00", "5.00 1.70 20.00"
        )
    )
    d2 = parse_label_text(
        (CAR_41 + " 0.9\n")
        + CAR_41.replace("500 150 600 191", "800 150 900 191").replace(
            "0.00 1.70 20.00", "5.00 1.70 20.00"
        )
        + " 0.5"
    )
    g2 = dataclasses.replace(g2, name=np.array(["Van", "Car"]))
    with_rule = ko.evaluate([g2], [d2], classes=("Car",), metrics=("bbox",), compute_aos=False)
    no_rule = ko.evaluate(
        [g2], [d2], classes=("Car",), metrics=("bbox",), compute_aos=False, neighbours={}
    )
    assert with_rule["Car/bbox/easy/AP40@0.7"] == 0.0  # n_gt = 1: the quirk gives (1-1)/40
    assert with_rule["Car/bbox/easy/AP11@0.7"] == pytest.approx(100 / 11)
    assert no_rule["Car/bbox/easy/AP11@0.7"] == pytest.approx(50 / 11)
    # A custom class needs its overlaps.
    truck = parse_label_text(CAR_41.replace("Car", "Tram"))
    with pytest.raises(ValueError, match="Tram"):
        ko.evaluate([truck], [truck], classes=("Tram",))
    tram_det = dataclasses.replace(truck, score=np.array([1.0]))
    m = ko.evaluate([truck], [tram_det], classes=("Tram",), overlaps={"Tram": [(0.6, 0.6, 0.6)]})
    assert m["Tram/bev/easy/AP11@0.6"] == pytest.approx(100 / 11)
    assert ko.format_table(m, ("Tram",), {"Tram": [(0.6, 0.6, 0.6)]}).startswith(
        "Tram AP@0.60, 0.60, 0.60:\nbbox AP:9.0909, 9.0909, 9.0909\n"
    )


def test_dontcare_absorbs_fp_for_bbox_only():
    g = parse_label_text(
        CAR_41 + "\nDontCare -1 -1 -10 700.00 150.00 800.00 200.00 -1 -1 -1 -1000 -1000 -1000 -10"
    )
    # A 2nd detection 75 % inside the DontCare box (area(det & dc) / area(det) = 0.75 > 0.7).
    fp = CAR_41.replace("500 150 600 191", "725 150 825 191").replace("0.00 1.70", "9.00 1.70")
    d = parse_label_text(f"{CAR_41} 0.5\n{fp} 0.9")
    m = ko.evaluate([g] * 41, [d] * 41, classes=("Car",))
    assert m["Car/bbox/moderate/AP40@0.7"] == pytest.approx(100.0)
    assert m["Car/3d/moderate/AP40@0.7"] == pytest.approx(50.0)  # FP above every TP
    fp_out = fp.replace("725 150 825 191", "735 150 835 191")  # 65 % inside: an FP
    d = parse_label_text(f"{CAR_41} 0.5\n{fp_out} 0.9")
    m = ko.evaluate([g] * 41, [d] * 41, classes=("Car",))
    assert m["Car/bbox/moderate/AP40@0.7"] == pytest.approx(50.0)


# ------------------------------------------------------------------------ loop oracle vs fast
# A direct, per-image, per-threshold transcription of EVAL_PROTOCOLS §1.2 (the reference's
# computeStatistics / getThresholds loops) with shapely polygons for BEV / 3D IoU.


def _bev_polygon(box):
    from shapely.geometry import Polygon

    x, _, z, _, w, l, ry = box
    c, s = np.cos(ry), np.sin(ry)
    pts = []
    for sl, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        px, pz = sl * l / 2, sw * w / 2
        pts.append((c * px + s * pz + x, -s * px + c * pz + z))
    return Polygon(pts)


def _oracle_overlap(metric, det, gt):
    if metric == "bbox":
        iw = min(det.bbox[2], gt.bbox[2]) - max(det.bbox[0], gt.bbox[0])
        ih = min(det.bbox[3], gt.bbox[3]) - max(det.bbox[1], gt.bbox[1])
        if iw <= 0 or ih <= 0:
            return 0.0
        ad = (det.bbox[2] - det.bbox[0]) * (det.bbox[3] - det.bbox[1])
        ag = (gt.bbox[2] - gt.bbox[0]) * (gt.bbox[3] - gt.bbox[1])
        return iw * ih / (ad + ag - iw * ih)
    pa, pb = _bev_polygon(det.box), _bev_polygon(gt.box)
    inter = pa.intersection(pb).area
    if metric == "bev":
        return inter / (pa.area + pb.area - inter)
    (y1, h1), (y2, h2) = (det.box[1], det.box[3]), (gt.box[1], gt.box[3])
    inter = inter * max(0.0, min(y1, y2) - max(y1 - h1, y2 - h2))
    return inter / (pa.area * h1 + pb.area * h2 - inter)


@dataclasses.dataclass
class _Obj:
    name: str
    bbox: np.ndarray
    box: np.ndarray
    alpha: float
    trunc: float
    occ: int
    score: float


def _objs(frame: KittiObjects):
    return [
        _Obj(
            str(frame.name[i]),
            frame.bbox[i],
            frame.boxes3d[i],
            frame.alpha[i],
            frame.truncated[i],
            frame.occluded[i],
            frame.score[i],
        )
        for i in range(len(frame))
    ]


def _oracle_stats(ov, gts, dets, ign_gt, ign_det, dc_cov, min_ov, thresh, compute_fp, metric):
    NO = -10000000
    assigned = [False] * len(dets)
    below = [compute_fp and d.score < thresh for d in dets]
    tp = fp = fn = 0
    sim = 0.0
    tp_scores = []
    for i in range(len(gts)):
        if ign_gt[i] == -1:
            continue
        det_idx, valid, max_ov, ignored_pick = -1, NO, 0.0, False
        for j in range(len(dets)):
            if ign_det[j] == -1 or assigned[j] or below[j]:
                continue
            o = ov[j][i]
            if not compute_fp and o > min_ov and dets[j].score > valid:
                det_idx, valid = j, dets[j].score
            elif compute_fp and o > min_ov and (o > max_ov or ignored_pick) and ign_det[j] == 0:
                max_ov, det_idx, valid, ignored_pick = o, j, 1, False
            elif compute_fp and o > min_ov and valid == NO and ign_det[j] == 1:
                det_idx, valid, ignored_pick = j, 1, True
        if valid == NO and ign_gt[i] == 0:
            fn += 1
        elif valid != NO and (ign_gt[i] == 1 or ign_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid != NO:
            tp += 1
            tp_scores.append(dets[det_idx].score)
            sim += (1 + np.cos(gts[i].alpha - dets[det_idx].alpha)) / 2
            assigned[det_idx] = True
    if compute_fp:
        for j in range(len(dets)):
            if not (assigned[j] or ign_det[j] != 0 or below[j]):
                if metric == "bbox" and dc_cov[j] > min_ov:
                    continue
                fp += 1
    return tp, fp, fn, sim, tp_scores


def _oracle_thresholds(scores, n_gt):
    scores = sorted(scores, reverse=True)
    cur, out = 0.0, []
    for i, s in enumerate(scores):
        l = (i + 1) / n_gt
        r = (i + 2) / n_gt if i < len(scores) - 1 else l
        if (r - cur) < (cur - l) and i < len(scores) - 1:
            continue
        out.append(s)
        cur += 1 / 40.0
    return out


def _oracle_evaluate(gt_frames, dt_frames, classes=ko.DEFAULT_CLASSES):
    gts = [_objs(f) for f in gt_frames]
    dts = [_objs(f) for f in dt_frames]
    neighbours = {"car": "van", "pedestrian": "person_sitting"}
    ovs = {}
    for f in range(len(gts)):
        for metric in ("bbox", "bev", "3d"):
            ovs[f, metric] = [
                [_oracle_overlap(metric, d, g) if g.name != "DontCare" else 0.0 for g in gts[f]]
                for d in dts[f]
            ]
    dc_cov = []
    for f in range(len(gts)):
        cov = []
        for d in dts[f]:
            best = 0.0
            for g in gts[f]:
                if g.name == "DontCare":
                    iw = min(d.bbox[2], g.bbox[2]) - max(d.bbox[0], g.bbox[0])
                    ih = min(d.bbox[3], g.bbox[3]) - max(d.bbox[1], g.bbox[1])
                    if iw > 0 and ih > 0:
                        a = (d.bbox[2] - d.bbox[0]) * (d.bbox[3] - d.bbox[1])
                        best = max(best, iw * ih / a)
            cov.append(best)
        dc_cov.append(cov)
    out = {}
    for cls in classes:
        c = cls.lower()
        for dd, diff in enumerate(ko.DIFFICULTIES):
            ign_g, ign_d, n_gt = [], [], 0
            for f in range(len(gts)):
                row = []
                for g in gts[f]:
                    name = g.name.lower()
                    vc = 1 if name == c else (0 if neighbours.get(c) == name else -1)
                    h = g.bbox[3] - g.bbox[1]
                    ignore = (
                        g.occ > ko.MAX_OCCLUSION[dd]
                        or g.trunc > ko.MAX_TRUNCATION[dd]
                        or h <= ko.MIN_HEIGHT[dd]
                    )
                    if vc == 1 and not ignore:
                        row.append(0)
                        n_gt += 1
                    elif vc == 0 or (vc == 1 and ignore):
                        row.append(1)
                    else:
                        row.append(-1)
                ign_g.append(row)
                ign_d.append(
                    [
                        1
                        if d.bbox[3] - d.bbox[1] < ko.MIN_HEIGHT[dd]
                        else (0 if d.name.lower() == c else -1)
                        for d in dts[f]
                    ]
                )
            for m, metric in enumerate(("bbox", "bev", "3d")):
                for ov in dict.fromkeys(s[m] for s in ko.DEFAULT_OVERLAPS[cls]):
                    scores = []
                    for f in range(len(gts)):
                        scores += _oracle_stats(
                            ovs[f, metric],
                            gts[f],
                            dts[f],
                            ign_g[f],
                            ign_d[f],
                            dc_cov[f],
                            ov,
                            0.0,
                            False,
                            metric,
                        )[4]
                    thresholds = _oracle_thresholds(scores, n_gt) if scores else []
                    pr = np.zeros((len(thresholds), 4))
                    for f in range(len(gts)):
                        for t, th in enumerate(thresholds):
                            tp, fp, fn, sim, _ = _oracle_stats(
                                ovs[f, metric],
                                gts[f],
                                dts[f],
                                ign_g[f],
                                ign_d[f],
                                dc_cov[f],
                                ov,
                                th,
                                True,
                                metric,
                            )
                            pr[t] += (tp, fp, fn, sim)
                    prec = np.zeros(41)
                    aos = np.zeros(41)
                    for t in range(len(thresholds)):
                        prec[t] = pr[t, 0] / (pr[t, 0] + pr[t, 1])
                        aos[t] = pr[t, 3] / (pr[t, 0] + pr[t, 1])
                    for t in range(len(thresholds)):
                        prec[t] = prec[t:].max()
                        aos[t] = aos[t:].max()
                    curves = [(metric, prec)] + ([("aos", aos)] if metric == "bbox" else [])
                    for name, curve in curves:
                        key = f"{cls}/{name}/{diff}"
                        out[f"{key}/AP11@{ov:g}"] = sum(curve[0::4]) / 11 * 100
                        out[f"{key}/AP40@{ov:g}"] = sum(curve[1:]) / 40 * 100
    return out


def _crowded_scene(rng, n_frames):
    """Clustered objects: GTs compete for detections, score ties, small boxes, Van/DontCare."""
    names = [
        "Car",
        "Car",
        "Car",
        "Van",
        "Pedestrian",
        "Pedestrian",
        "Person_sitting",
        "Cyclist",
        "Truck",
        "DontCare",
    ]
    gts, dts = [], []
    for _ in range(n_frames):
        n = int(rng.integers(0, 9))
        gname = rng.choice(names, n)
        cx, cz = rng.uniform(-2, 2), rng.uniform(10, 20)
        loc = np.stack(
            [cx + rng.normal(0, 1.0, n), 1.7 + rng.normal(0, 0.1, n), cz + rng.normal(0, 1.5, n)], 1
        )
        dims = np.stack(
            [rng.uniform(1.4, 1.8, n), rng.uniform(0.5, 1.8, n), rng.uniform(0.6, 4.5, n)], 1
        )
        ry = rng.uniform(-np.pi, np.pi, n)
        x1 = 400 + rng.normal(0, 40, n)
        y1 = 150 + rng.normal(0, 10, n)
        hgt = rng.choice([20.0, 25.0, 30.0, 40.0, 45.0, 60.0, 80.0, 120.0], n)
        hgt = hgt + rng.choice([0, 0.5], n)
        bbox = np.stack([x1, y1, x1 + rng.uniform(20, 120, n), y1 + hgt], 1)
        occ = rng.choice(4, n, p=[0.55, 0.25, 0.12, 0.08])
        trunc = rng.choice([0.0, 0.0, 0.0, 0.1, 0.2, 0.4, 0.6], n)
        dc = gname == "DontCare"
        g = KittiObjects.from_arrays(
            name=gname,
            truncated=np.where(dc, -1, trunc),
            occluded=np.where(dc, -1, occ),
            alpha=np.where(dc, -10, rng.uniform(-3, 3, n)),
            bbox=np.round(bbox, 2),
            dimensions=np.where(dc[:, None], -1, np.round(dims, 2)),
            location=np.where(dc[:, None], -1000, np.round(loc, 2)),
            rotation_y=np.where(dc, -10, np.round(ry, 2)),
        )
        rows = []
        for i in range(n):
            for _ in range(int(rng.choice([0, 1, 1, 2, 3]))):
                nm = (
                    gname[i] if rng.random() < 0.8 else rng.choice(["Car", "Pedestrian", "Cyclist"])
                )
                if nm == "DontCare" or nm in ("Van", "Person_sitting", "Truck"):
                    nm = "Car" if rng.random() < 0.5 else "Pedestrian"
                noise = rng.choice([0.2, 1.0])
                b = bbox[i] + rng.normal(0, 6 * noise, 4)
                b[2:] = np.maximum(b[2:], b[:2] + 1)
                box = np.concatenate(
                    [
                        loc[i] + rng.normal(0, 0.3 * noise, 3) * [1, 0.2, 1],
                        dims[i] * np.exp(rng.normal(0, 0.1 * noise, 3)),
                        [ry[i] + rng.normal(0, 0.2 * noise)],
                    ]
                )
                rows.append((nm, b, box, rng.uniform(-3, 3), round(rng.uniform(0, 1), 1)))
                if rng.random() < 0.15:  # duplicate box and score, other alpha: a tie
                    rows.append(rows[-1][:3] + (rng.uniform(-3, 3),) + rows[-1][4:])
        for _ in range(int(rng.integers(0, 3))):  # stray false positives
            b = np.array([400, 150, 400, 150]) + rng.normal(0, 60, 4)
            b[2:] = b[:2] + rng.uniform(10, 90, 2)
            box = np.array(
                [
                    cx + rng.normal(0, 2),
                    1.7,
                    cz + rng.normal(0, 2),
                    1.6,
                    1.6,
                    3.9,
                    rng.uniform(-3, 3),
                ]
            )
            rows.append(
                (
                    rng.choice(["Car", "Pedestrian", "Cyclist"]),
                    b,
                    box,
                    rng.uniform(-3, 3),
                    round(rng.uniform(0, 1), 2),
                )
            )
        d = KittiObjects.from_arrays(
            name=[r[0] for r in rows],
            alpha=np.round([r[3] for r in rows], 2),
            bbox=np.round(np.array([r[1] for r in rows]).reshape(-1, 4), 2),
            location=np.round(np.array([r[2][:3] for r in rows]).reshape(-1, 3), 2),
            dimensions=np.round(np.array([r[2][3:6] for r in rows]).reshape(-1, 3), 2),
            rotation_y=np.round([r[2][6] for r in rows], 2),
            score=[r[4] for r in rows],
        )
        gts.append(g)
        dts.append(d)
    return gts, dts


@pytest.mark.parametrize("seed", [0, 1])
def test_vectorised_matching_equals_loop_oracle(seed):
    pytest.importorskip("shapely")
    rng = np.random.default_rng(seed)
    gts, dts = _crowded_scene(rng, 60)
    fast = ko.evaluate(gts, dts)
    slow = _oracle_evaluate(gts, dts)
    assert set(fast) == set(slow)
    assert any(v > 0 for v in fast.values())
    for key in sorted(slow):
        assert fast[key] == pytest.approx(slow[key], abs=1e-6), key


def test_get_thresholds_reference_walk():
    rng = np.random.default_rng(3)
    for n_gt, n in ((10, 7), (40, 40), (41, 41), (100, 63), (1000, 870), (3, 1)):
        scores = np.round(rng.uniform(0, 1, n), 3)
        np.testing.assert_array_equal(
            ko.get_thresholds(scores, n_gt), _oracle_thresholds(list(scores), n_gt)
        )
    assert ko.get_thresholds(np.zeros(0), 5).shape == (0,)


def test_written_results_roundtrip(tmp_path, dev_dir, dev_result):
    """Results written with the official rounding evaluate like the in-memory detections."""
    gt, dt, ids, _, metrics = dev_result
    for frame_id, d in zip(ids, dt, strict=True):
        write_label_file(tmp_path / "res" / "data" / f"{frame_id}.txt", d)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, dt2, _ = ko.read_eval_folders(dev_dir / "label_2", tmp_path / "res", ids)
    assert ko.evaluate(gt, dt2) == metrics
