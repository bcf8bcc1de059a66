"""KITTI object readers / writer: real frames, round trips, typed errors, corrupted-file fuzzing."""

from __future__ import annotations

import atexit
import pathlib
import shutil
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxvision3d.data import kitti
from jaxvision3d.errors import CalibrationError, FileFormatError, LabelError

GT_LINE = "Car 0.00 0 1.79 343.60 183.17 496.91 295.04 1.50 1.60 3.90 -3.00 1.70 12.00 1.55"
DT_LINE = (
    "Car -1.00 -1 1.74 350.14 181.96 491.83 293.38 1.52 1.62 3.95 -3.05 1.70 12.20 1.50 0.9500"
)
DC_LINE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"


@pytest.fixture(scope="module")
def object_dir(data_dir) -> pathlib.Path:
    path = data_dir / "kitti_object" / "training"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path


# ----------------------------------------------------------------------------------- real data


@pytest.mark.realdata
def test_real_label_000000(object_dir):
    objs = kitti.read_label_file(object_dir / "label_2" / "000000.txt")
    assert len(objs) == 1
    assert objs.name.tolist() == ["Pedestrian"]
    np.testing.assert_array_equal(objs.bbox, [[712.40, 143.00, 810.73, 307.92]])
    np.testing.assert_array_equal(objs.dimensions, [[1.89, 0.48, 1.20]])  # h w l
    np.testing.assert_array_equal(objs.location, [[1.84, 1.47, 8.41]])
    np.testing.assert_array_equal(objs.rotation_y, [0.01])
    assert objs.occluded.dtype == np.int64 and objs.occluded.tolist() == [0]
    assert np.isnan(objs.score).all() and not objs.has_score
    np.testing.assert_array_equal(objs.boxes3d, [[1.84, 1.47, 8.41, 1.89, 0.48, 1.20, 0.01]])


@pytest.mark.realdata
def test_real_label_folder(object_dir):
    frames = kitti.read_label_folder(object_dir / "label_2")
    assert [len(f) for f in frames] == [1, 7, 2, 10]  # 000000, 000001, 000002, 000008
    f1 = frames[1]
    assert f1.name.tolist()[:3] == ["Truck", "Car", "Cyclist"]
    assert (f1.name == "DontCare").sum() == 4
    dc = f1.select(f1.name == "DontCare")
    np.testing.assert_array_equal(dc.dimensions, -1.0)
    np.testing.assert_array_equal(dc.location, -1000.0)
    assert f1.occluded.tolist()[:3] == [0, 0, 3]
    f8 = frames[3]
    assert (f8.name == "Car").sum() == 6 and (f8.name == "DontCare").sum() == 4
    by_int = kitti.read_label_folder(object_dir / "label_2", [0, 8])
    np.testing.assert_array_equal(by_int[1].bbox, f8.bbox)
    with pytest.raises(LabelError, match="000005.txt"):
        kitti.read_label_folder(object_dir / "label_2", ["000000", "000005"])
    with pytest.warns(UserWarning, match="000005.txt"):
        got = kitti.read_label_folder(object_dir / "label_2", ["000005"], missing="warn")
    assert len(got[0]) == 0


@pytest.mark.realdata
def test_real_label_roundtrip(object_dir, tmp_path):
    for path in sorted((object_dir / "label_2").glob("*.txt")):
        objs = kitti.read_label_file(path)
        kitti.write_label_file(tmp_path / path.name, objs)
        again = kitti.read_label_file(tmp_path / path.name)
        for field in ("bbox", "dimensions", "location", "rotation_y", "alpha", "truncated"):
            np.testing.assert_allclose(getattr(again, field), getattr(objs, field), atol=5e-3)
        assert again.name.tolist() == objs.name.tolist()
        assert again.occluded.tolist() == objs.occluded.tolist()


@pytest.mark.realdata
def test_real_calib(object_dir):
    calib = kitti.read_calib_file(object_dir / "calib" / "000000.txt")
    assert calib.P2.shape == (3, 4) and calib.R0_rect.shape == (3, 3)
    np.testing.assert_array_equal(calib.P2[0], [707.0493, 0.0, 604.0814, 45.75831])
    np.testing.assert_array_equal(calib.P2[:, 3], [45.75831, -0.3454157, 4.981016e-03])
    np.testing.assert_array_equal(calib.P(2), calib.P2)
    np.testing.assert_allclose(calib.R0_rect @ calib.R0_rect.T, np.eye(3), atol=1e-5)
    assert calib.Tr_velo_to_cam.shape == (3, 4) and calib.Tr_imu_to_velo.shape == (3, 4)
    np.testing.assert_array_equal(calib.Tr_velo_to_cam[0, 3], -2.457729e-02)
    # The baseline from P3: tx = -f b.
    assert calib.P3[0, 3] / -calib.P3[0, 0] == pytest.approx(0.4725, abs=1e-3)
    assert calib.T_rect_velo.shape == (4, 4)
    for path in sorted((object_dir / "calib").glob("*.txt")):
        c = kitti.read_calib_file(path)
        assert np.all(np.isfinite(c.P2)) and c.P2[2, 2] == 1.0


@pytest.mark.realdata
def test_real_tracking_calib(data_dir):
    path = data_dir / "kitti_tracking" / "training" / "calib" / "0001.txt"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    calib = kitti.read_calib_file(path)  # lines end with two spaces
    np.testing.assert_array_equal(calib.P2[0], [721.5377, 0.0, 609.5593, 44.85728])
    np.testing.assert_array_equal(calib.R0_rect[2, 2], 0.9999631)
    np.testing.assert_array_equal(calib.Tr_imu_to_velo[0, 3], -0.8086759)
    # The same numbers in the older tracking spellings (no colon) parse identically.
    old = (
        path.read_text()
        .replace("R0_rect:", "R_rect")
        .replace("Tr_velo_to_cam:", "Tr_velo_cam")
        .replace("Tr_imu_to_velo:", "Tr_imu_velo")
    )
    calib_old = kitti.parse_calib_text(old)
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(calib_old, key), getattr(calib, key))


@pytest.mark.realdata
def test_real_velodyne(object_dir, tmp_path):
    path = object_dir / "velodyne" / "000000.bin"
    pts = kitti.read_velodyne(path)
    assert pts.dtype == np.float32 and pts.shape == (path.stat().st_size // 16, 4)
    assert pts.shape[0] == 115384
    assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
    assert np.abs(pts[:, :3]).max() < 130  # metres
    (tmp_path / "bad.bin").write_bytes(path.read_bytes()[:100])
    with pytest.raises(FileFormatError, match="multiple of 16"):
        kitti.read_velodyne(tmp_path / "bad.bin")
    with pytest.raises(FileFormatError, match="not found"):
        kitti.read_velodyne(tmp_path / "none.bin")


@pytest.mark.realdata
def test_split_file(testdata_dir, tmp_path):
    ids = kitti.read_split_file(testdata_dir / "kitti_eval_dev" / "val.txt")
    assert ids[:2] == ["000000", "000001"] and len(ids) == 60
    (tmp_path / "s.txt").write_text("000001\n\n000003  \n")
    assert kitti.read_split_file(tmp_path / "s.txt") == ["000001", "000003"]
    (tmp_path / "bad.txt").write_text("000001\n000002 000003\n")
    with pytest.raises(LabelError) as info:
        kitti.read_split_file(tmp_path / "bad.txt")
    assert info.value.line == 2


# ------------------------------------------------------------------------------- format details


def test_parse_gt_dt_dontcare():
    objs = kitti.parse_label_text("\n".join([GT_LINE, DT_LINE, DC_LINE, ""]))
    assert objs.name.tolist() == ["Car", "Car", "DontCare"]
    assert np.isnan(objs.score[0]) and objs.score[1] == 0.95 and np.isnan(objs.score[2])
    np.testing.assert_array_equal(objs.dimensions[2], [-1, -1, -1])
    assert kitti.parse_label_text("").name.shape == (0,)
    assert kitti.parse_label_text("\n\n  \n").bbox.shape == (0, 4)
    assert kitti.parse_label_text(DT_LINE, with_score=True).has_score
    with pytest.raises(LabelError, match="expected 16 fields"):
        kitti.parse_label_text(GT_LINE, with_score=True)
    with pytest.raises(LabelError, match="expected 15 fields"):
        kitti.parse_label_text(DT_LINE, with_score=False)
    tabs = kitti.parse_label_text(GT_LINE.replace(" ", "\t") + "\r\n")
    np.testing.assert_array_equal(tabs.bbox, [[343.60, 183.17, 496.91, 295.04]])
    unknown = kitti.parse_label_text(GT_LINE.replace("Car", "Tram_ß"))
    assert unknown.name.tolist() == ["Tram_ß"]


@pytest.mark.parametrize(
    "line, message",
    [
        (GT_LINE.rsplit(" ", 1)[0], "got 14"),
        (GT_LINE + " 0.5 0.5", "got 17"),
        (GT_LINE.replace("343.60", "abc"), r"field 5 \(x1\)"),
        (GT_LINE.replace("343.60", "nan"), "not a finite number"),
        (GT_LINE.replace("12.00", "inf"), r"field 14 \(z\)"),
        (GT_LINE.replace("12.00", "1e999"), "not a finite number"),
        (GT_LINE.replace("1.50 1.60", "-1.50 1.60"), "negative dimensions"),
        (GT_LINE.replace("1.50 1.60 3.90", "-1 1.60 3.90"), "negative dimensions"),
        (GT_LINE.replace(" 0 1.79", " 0.5 1.79"), "occluded"),
        (GT_LINE.replace("343.60 183.17 496.91", "500.00 183.17 496.91"), "inverted"),
        (GT_LINE.replace("343.60", "３４３"), "not a finite number"),  # full-width digits
        (GT_LINE.replace("343.60", "1_0"), "not a finite number"),
        ("Car\x00 " + GT_LINE.split(" ", 1)[1], "control"),
    ],
)
def test_label_errors_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "000007.txt"
    path.write_text(f"{GT_LINE}\n\n{line}\n")
    with pytest.raises(LabelError, match=message) as info:
        kitti.read_label_file(path)
    assert info.value.path == str(path) and info.value.line == 3
    assert f"{path}:3" in str(info.value)
    assert isinstance(info.value, FileFormatError) and isinstance(info.value, ValueError)


def test_label_missing_and_binary(tmp_path):
    with pytest.raises(LabelError, match="not found") as info:
        kitti.read_label_file(tmp_path / "nope.txt")
    assert info.value.path.endswith("nope.txt") and info.value.line is None
    (tmp_path / "bin.txt").write_bytes(GT_LINE.encode() + b"\n\xff\xfe\n")
    with pytest.raises(LabelError, match="UTF-8") as info:
        kitti.read_label_file(tmp_path / "bin.txt")
    assert info.value.line == 2
    with pytest.raises(LabelError, match="folder not found"):
        kitti.read_label_folder(tmp_path / "nope")


def test_writer_official_rounding(tmp_path):
    objs = kitti.KittiObjects.from_arrays(
        name=["Car", "Pedestrian"],
        truncated=[-1, 0.123],
        occluded=[-1, 2],
        alpha=[1.7449, -0.0001],
        bbox=[[350.144, 181.955, 491.83, 293.38], [1, 2, 3, 4]],
        dimensions=[[1.52, 1.62, 3.95], [1.7, 0.6, 0.8]],
        location=[[-3.05, 1.7, 12.2], [1, 2, 3]],
        rotation_y=[1.5, 0],
        score=[0.95, 0.123456],
    )
    lines = kitti.format_label_lines(objs)
    assert lines[0] == DT_LINE
    assert lines[1] == (
        "Pedestrian 0.12 2 0.00 1.00 2.00 3.00 4.00 1.70 0.60 0.80 1.00 2.00 3.00 0.00 0.1235"
    )
    kitti.write_label_file(tmp_path / "r" / "data" / "000000.txt", objs)
    back = kitti.read_label_file(tmp_path / "r" / "data" / "000000.txt", with_score=True)
    np.testing.assert_array_equal(back.score, [0.95, 0.1235])
    # Ground truth (no score) round-trips to 15 fields; an empty frame to an empty file.
    gt = kitti.parse_label_text(GT_LINE)
    assert kitti.format_label_lines(gt) == [GT_LINE]
    kitti.write_label_file(tmp_path / "e.txt", kitti.KittiObjects.empty())
    assert (tmp_path / "e.txt").read_text() == ""
    # Mappings work too; bad names / values are refused.
    assert kitti.format_label_lines(gt.to_dict()) == [GT_LINE]
    with pytest.raises(LabelError):
        kitti.format_label_lines({**gt.to_dict(), "name": np.array(["Big Car"])})
    with pytest.raises(LabelError):
        kitti.format_label_lines({**gt.to_dict(), "rotation_y": np.array([np.nan])})


_CALIB_ROWS = {
    "P0": "7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.72854e+02 0 0 0 1 0",
    "P1": "7.215377e+02 0 6.095593e+02 -3.875744e+02 0 7.215377e+02 1.72854e+02 0 0 0 1 0",
    "P2": "7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.72854e+02 2.163791e-01 "
    "0 0 1 2.745884e-03",
    "P3": "7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.72854e+02 2.199936e+00 "
    "0 0 1 2.729905e-03",
    "R0_rect": "9.999239e-01 9.83776e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
    "7.402527e-03 4.351614e-03 9.999631e-01",
    "Tr_velo_to_cam": "7.533745e-03 -9.999714e-01 -6.16602e-04 -4.069766e-03 1.480249e-02 "
    "7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.52379e-03 1.480755e-02 -2.717806e-01",
    "Tr_imu_to_velo": "9.999976e-01 7.553071e-04 -2.035826e-03 -8.086759e-01 -7.854027e-04 "
    "9.998898e-01 -1.482298e-02 3.195559e-01 2.024406e-03 1.482454e-02 9.998881e-01 -7.997231e-01",
}
CALIB = "".join(f"{key}: {row}\n" for key, row in _CALIB_ROWS.items())


def test_calib_parse_and_spellings():
    c = kitti.parse_calib_text(CALIB)
    assert c.P2[1, 3] == 2.163791e-01 and c.R0_rect.shape == (3, 3)
    old = CALIB.replace("R0_rect:", "R_rect").replace("Tr_velo_to_cam:", "Tr_velo_cam:")
    old = old.replace("Tr_imu_to_velo:", "Tr_imu_velo")
    c2 = kitti.parse_calib_text(old)
    np.testing.assert_array_equal(c2.Tr_velo_to_cam, c.Tr_velo_to_cam)
    np.testing.assert_array_equal(c2.R0_rect, c.R0_rect)
    np.testing.assert_array_equal(c2.Tr_imu_to_velo, c.Tr_imu_to_velo)
    no_imu = kitti.parse_calib_text(CALIB.rsplit("Tr_imu", 1)[0])
    assert no_imu.Tr_imu_to_velo is None
    extra = kitti.parse_calib_text(CALIB + "S_02: 1.392e+03 5.12e+02\n")
    np.testing.assert_array_equal(extra.extra["S_02"], [1392.0, 512.0])
    only_p2 = kitti.parse_calib_text(CALIB.splitlines()[2], required=("P2",))
    assert only_p2.P0 is None and only_p2.P2.shape == (3, 4)


@pytest.mark.parametrize(
    "mutate, message, line",
    [
        (lambda t: t.replace("P1:", "P1: 5"), "expected 12 values, got 13", 2),
        (lambda t: t.replace(" 9.999631e-01", ""), "expected 9 values, got 8", 5),
        (lambda t: t.replace("4.485728e+01", "4.48x"), "not a finite number", 3),
        (lambda t: t.replace("4.485728e+01", "nan"), "not a finite number", 3),
        (lambda t: t.replace("R0_rect:", "R0 rect:"), "R0: value .rect:. is not", 5),
        (lambda t: t + "P2: " + " ".join(["1"] * 12) + "\n", "appears twice", 8),
        (lambda t: t.replace("P3:", "3P:"), "malformed key", 4),
        (lambda t: "\n".join(t.splitlines()[:4]), "missing R0_rect/R_rect", None),
        (lambda t: "", "missing P0", None),
    ],
)
def test_calib_errors(tmp_path, mutate, message, line):
    path = tmp_path / "000001.txt"
    path.write_text(mutate(CALIB))
    with pytest.raises(CalibrationError, match=message) as info:
        kitti.read_calib_file(path)
    assert info.value.path == str(path) and info.value.line == line


def test_calib_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        kitti.read_calib_file(tmp_path / "none.txt")


# ---------------------------------------------------------------------------------- fuzzing

_GARBAGE = st.one_of(
    st.text(min_size=0, max_size=8),
    st.sampled_from(
        [
            "nan",
            "NaN",
            "inf",
            "-inf",
            "1e999",
            "--1",
            "1.2.3",
            "0x10",
            "1_0",
            "",
            "\u00a0",
            "\u2003",
            "٣",
            "-1",
            "-1000",
            "\x00",
            "\x0b",
            "é",
            "∞",
            ":",
            "P2:",
            "1e5",
            ".5",
            "5.",
            "+3",
            "Car",
            "DontCare",
        ]
    ),
)


def _mutations(max_ops=4):
    op = st.tuples(
        st.sampled_from(["delete", "insert", "replace", "truncate", "blank", "join", "dup"]),
        st.integers(0, 10_000),
        st.integers(0, 10_000),
        _GARBAGE,
    )
    return st.lists(op, min_size=0, max_size=max_ops)


def _apply(lines: list[str], ops) -> str:
    lines = list(lines)
    for kind, a, b, junk in ops:
        if not lines:
            lines = [junk]
            continue
        i = a % len(lines)
        tokens = lines[i].split(" ")
        j = b % (len(tokens) + 1)
        if kind == "delete" and tokens:
            del tokens[j % len(tokens)]
        elif kind == "insert":
            tokens.insert(j, junk)
        elif kind == "replace" and tokens:
            tokens[j % len(tokens)] = junk
        elif kind == "truncate":
            lines[i] = lines[i][: b % (len(lines[i]) + 1)]
            continue
        elif kind == "blank":
            lines.insert(i, junk if junk.strip() == "" else "")
            continue
        elif kind == "join" and i + 1 < len(lines):
            lines[i : i + 2] = [lines[i] + junk + lines[i + 1]]
            continue
        elif kind == "dup":
            lines.insert(i, lines[i])
            continue
        lines[i] = " ".join(tokens)
    return "\n".join(lines)


def _oracle_label(text: str):
    """Independent check of a successful parse: per non-blank line, float() of every field."""
    rows = []
    for raw in text.split("\n"):
        line = raw.strip(" \t\r")
        if line:
            toks = [t for t in line.replace("\t", " ").split(" ") if t]
            rows.append((toks[0], [float(t) for t in toks[1:]]))
    return rows


_FUZZ_DIR = pathlib.Path(tempfile.mkdtemp(prefix="kitti_fuzz_"))
atexit.register(shutil.rmtree, _FUZZ_DIR, True)
_LABEL_POOL = [
    GT_LINE,
    DT_LINE,
    DC_LINE,
    "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01",
    "Misc 0.00 0 -1.82 804.79 167.34 995.43 327.94 1.63 1.48 2.37 3.23 1.59 8.55 -1.47",
]


@settings(max_examples=350, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    base=st.lists(st.sampled_from(_LABEL_POOL), min_size=0, max_size=5),
    ops=_mutations(),
    encoding_junk=st.binary(max_size=3),
    use_file=st.booleans(),
)
def test_fuzz_label_parser(base, ops, encoding_junk, use_file):
    text = _apply(base, ops)
    path = _FUZZ_DIR / "label.txt"
    try:
        if use_file:
            data = text.encode("utf-8", "surrogatepass")
            if encoding_junk:
                data = data + b"\n" + encoding_junk
            path.write_bytes(data)
            objs = kitti.read_label_file(path)
            text = data.decode("utf-8")  # the parse succeeded, so this is valid UTF-8
        else:
            objs = kitti.parse_label_text(text, path="mem.txt")
    except LabelError as err:
        assert err.path is not None
        assert err.line is None or 1 <= err.line <= max(1, text.count("\n") + 1 + 1)
        return
    rows = _oracle_label(text)
    assert len(objs) == len(rows)
    for k, (name, vals) in enumerate(rows):
        assert objs.name[k] == name
        assert len(vals) in (14, 15)
        got = [
            objs.truncated[k],
            objs.occluded[k],
            objs.alpha[k],
            *objs.bbox[k],
            *objs.dimensions[k],
            *objs.location[k],
            objs.rotation_y[k],
        ]
        assert got == vals[:14]
        assert (np.isnan(objs.score[k]) and len(vals) == 14) or objs.score[k] == vals[14]
        assert np.all(np.isfinite(vals))


@settings(max_examples=350, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=_mutations(6), drop=st.integers(0, 7), use_file=st.booleans())
def test_fuzz_calib_parser(ops, drop, use_file):
    lines = CALIB.splitlines()
    if drop < len(lines) and drop % 2:
        del lines[drop]
    text = _apply(lines, ops)
    try:
        if use_file:
            path = _FUZZ_DIR / "calib.txt"
            path.write_bytes(text.encode("utf-8", "surrogatepass"))
            calib = kitti.read_calib_file(path)
        else:
            calib = kitti.parse_calib_text(text, path="mem.txt")
    except CalibrationError as err:
        assert err.path is not None
        assert err.line is None or 1 <= err.line <= text.count("\n") + 1
        return
    # Success: every known matrix is finite with the right shape, and matches float() of the line.
    for key in ("P0", "P1", "P2", "P3", "Tr_velo_to_cam"):
        assert getattr(calib, key).shape == (3, 4)
    assert calib.R0_rect.shape == (3, 3)
    for raw in text.split("\n"):
        toks = [t for t in raw.strip(" \t\r").replace("\t", " ").split(" ") if t]
        if toks and toks[0] in ("P0:", "P1:", "P2:", "P3:"):
            np.testing.assert_array_equal(
                getattr(calib, toks[0][:-1]).ravel(), [float(t) for t in toks[1:]]
            )
