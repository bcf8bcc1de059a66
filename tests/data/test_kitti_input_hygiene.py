"""KITTI parsers on hostile input: BOMs, Unicode format characters, CR line endings, field ranges.

Every bad input must raise a typed error naming file:line; nothing is silently altered.
"""

from __future__ import annotations

import math
import unicodedata
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxvision3d.data import kitti
from jaxvision3d.errors import CalibrationError, LabelError

GT_LINE = "Car 0.00 0 1.79 343.60 183.17 496.91 295.04 1.50 1.60 3.90 -3.00 1.70 12.00 1.55"
DT_LINE = (
    "Car -1.00 -1 1.74 350.14 181.96 491.83 293.38 1.52 1.62 3.95 -3.05 1.70 12.20 1.50 0.9500"
)
DC_LINE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
CALIB = "".join(
    f"{key}: {' '.join(['1.0'] * n)}\n"
    for key, n in (
        ("P0", 12),
        ("P1", 12),
        ("P2", 12),
        ("P3", 12),
        ("R0_rect", 9),
        ("Tr_velo_to_cam", 12),
        ("Tr_imu_to_velo", 12),
    )
)


# ----------------------------------------------------------------------- BOM / format characters


def test_label_leading_bom_is_stripped_with_a_warning(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_bytes(("\ufeff" + GT_LINE + "\n" + GT_LINE + "\n").encode("utf-8"))
    with pytest.warns(UserWarning, match=r"000000\.txt.*byte-order mark"):
        objs = kitti.read_label_file(path)
    assert objs.name.tolist() == ["Car", "Car"]
    with pytest.warns(UserWarning, match="byte-order mark"):
        assert kitti.parse_label_text("\ufeff" + GT_LINE, path="x.txt").name.tolist() == ["Car"]


@pytest.mark.parametrize(
    "line",
    [
        GT_LINE.replace("Car", "Car\u200b"),  # zero-width space after the class name
        GT_LINE.replace("Car", "\u200dCar"),  # zero-width joiner
        GT_LINE.replace("Car", "C\u00adar"),  # soft hyphen
        GT_LINE.replace(" 0 1.79", " 0 \u2061.79"),  # invisible function application
        "\ufeff" + GT_LINE,  # a BOM that is not at the start of the file
        GT_LINE + "\u200e",  # left-to-right mark at the end
    ],
)
def test_label_format_characters_rejected_with_line(tmp_path, line):
    path = tmp_path / "000003.txt"
    path.write_text(f"{GT_LINE}\n{line}\n", encoding="utf-8")
    with pytest.raises(LabelError, match="format character U\\+") as info:
        kitti.read_label_file(path)
    assert info.value.path == str(path) and info.value.line == 2


def test_calib_bom_and_format_characters_consistent_with_labels(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_bytes(("\ufeff" + CALIB).encode("utf-8"))
    with pytest.warns(UserWarning, match=r"000000\.txt.*byte-order mark"):
        calib = kitti.read_calib_file(path)
    np.testing.assert_array_equal(calib.P0, np.ones((3, 4)))
    bad = CALIB.replace("P2:", "P2\u200b:")
    with pytest.raises(CalibrationError, match="format character U\\+200B") as info:
        kitti.parse_calib_text(bad, path="c.txt")
    assert info.value.line == 3


def test_writer_rejects_format_characters():
    objs = kitti.KittiObjects.from_arrays(name=["Car\u200b"])
    with pytest.raises(LabelError, match="format"):
        kitti.format_label_lines(objs)


# ------------------------------------------------------------------------------ CR line endings


def test_label_cr_only_line_endings(tmp_path):
    path = tmp_path / "000001.txt"
    path.write_bytes((GT_LINE + "\r" + GT_LINE + "\r").encode())
    with pytest.raises(LabelError, match="CR line endings") as info:
        kitti.read_label_file(path)
    assert info.value.path == str(path) and info.value.line == 1
    # CRLF stays fine.
    path.write_bytes((GT_LINE + "\r\n" + GT_LINE + "\r\n").encode())
    assert len(kitti.read_label_file(path)) == 2


def test_calib_and_split_cr_only_line_endings(tmp_path):
    with pytest.raises(CalibrationError, match="CR line endings"):
        kitti.parse_calib_text(CALIB.replace("\n", "\r"), path="c.txt")
    split = tmp_path / "val.txt"
    split.write_bytes(b"000000\r000001\r")
    with pytest.raises(LabelError, match="CR line endings"):
        kitti.read_split_file(split)


# ---------------------------------------------------------------------------------- split files


def test_empty_split_file_raises(tmp_path):
    split = tmp_path / "val.txt"
    split.write_text("\n  \n")
    with pytest.raises(LabelError, match="no frame ids") as info:
        kitti.read_split_file(split)
    assert info.value.path == str(split)


# --------------------------------------------------------------------------------- field ranges


@pytest.mark.parametrize(
    "line, message",
    [
        (GT_LINE.replace("Car 0.00", "Car 1.50", 1), "truncated"),
        (GT_LINE.replace("Car 0.00", "Car -0.50", 1), "truncated"),
        (GT_LINE.replace("Car 0.00", "Car -2", 1), "truncated"),
        (GT_LINE.replace(" 0 1.79", " 4 1.79"), "occluded"),
        (GT_LINE.replace(" 0 1.79", " -2 1.79"), "occluded"),
        (GT_LINE.replace("1.50 1.60 3.90", "0.00 1.60 3.90"), "dimensions"),
        (GT_LINE.replace("1.50 1.60 3.90", "1.50 1.60 0"), "dimensions"),
        (GT_LINE.replace("496.91", "343.60"), "zero-area"),
        (GT_LINE.replace("295.04", "183.17"), "zero-area"),
        (DT_LINE.replace("-1.00 -1", "2.00 -1"), "truncated"),
        (DT_LINE.replace("-1.00 -1", "-1.00 7"), "occluded"),
        (DT_LINE.replace("1.52 1.62 3.95", "0 0 0"), "dimensions"),
    ],
)
def test_label_out_of_range_fields(tmp_path, line, message):
    path = tmp_path / "000009.txt"
    path.write_text(f"{GT_LINE}\n{line}\n")
    with pytest.raises(LabelError, match=message) as info:
        kitti.read_label_file(path)
    assert info.value.path == str(path) and info.value.line == 2
    # The offending value is named.
    assert any(tok in str(info.value) for tok in line.split()[1:11])


def test_label_legitimate_placeholders_accepted():
    text = "\n".join(
        [
            GT_LINE,
            DC_LINE,
            DT_LINE,
            GT_LINE.replace("Car 0.00", "Car 1.00", 1).replace(" 0 1.79", " 3 1.79"),
            # A detection with a zero-area 2D box is a legal (if useless) result line.
            DT_LINE.replace("491.83", "350.14"),
            # 2D-only results carry the -1 -1 -1 dimension placeholder.
            DT_LINE.replace("1.52 1.62 3.95", "-1 -1 -1"),
        ]
    )
    objs = kitti.parse_label_text(text)
    assert len(objs) == 6
    assert objs.truncated.tolist()[:4] == [0.0, -1.0, -1.0, 1.0]


def test_written_results_parse_back(tmp_path):
    objs = kitti.KittiObjects.from_arrays(
        name=["Car"], bbox=[[1, 2, 3, 4]], dimensions=[[1.5, 1.6, 3.9]], score=[0.5]
    )
    kitti.write_label_file(tmp_path / "r.txt", objs)
    back = kitti.read_label_file(tmp_path / "r.txt", with_score=True)
    assert back.truncated.tolist() == [-1.0] and back.occluded.tolist() == [-1]


# ------------------------------------------------------------------------- property-based test

_FORMAT_CHARS = ["\ufeff", "\u200b", "\u200c", "\u200d", "\u200e", "\u2060", "\u00ad", "\u061c"]
_TOKENS = st.one_of(
    st.sampled_from(
        [
            "-1",
            "-1.00",
            "0",
            "0.00",
            "0.5",
            "1",
            "1.00",
            "1.01",
            "-0.01",
            "2",
            "3",
            "4",
            "-2",
            "-10",
            "-1000",
            "1.5",
            "343.60",
            "nan",
            "1e999",
            "Car",
            "DontCare",
            "Van",
        ]
    ),
    st.floats(-5, 5, allow_nan=False).map(lambda v: f"{v:.2f}"),
    st.integers(-3, 5).map(str),
)
_JUNK = st.sampled_from(_FORMAT_CHARS + ["\r", "\r\n", "\n", "\x00", " ", "\t", "\u00a0"])


@st.composite
def _label_texts(draw):
    lines = []
    for _ in range(draw(st.integers(0, 4))):
        base = draw(st.sampled_from([GT_LINE, DT_LINE, DC_LINE])).split(" ")
        for _ in range(draw(st.integers(0, 3))):
            base[draw(st.integers(1, len(base) - 1))] = draw(_TOKENS)
        line = " ".join(base)
        if draw(st.booleans()):
            pos = draw(st.integers(0, len(line)))
            line = line[:pos] + draw(_JUNK) + line[pos:]
        lines.append(line)
    sep = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = sep.join(lines) + draw(st.sampled_from(["", sep]))
    if draw(st.booleans()):
        text = "\ufeff" + text
    return text


def _check_objects(objs: kitti.KittiObjects) -> None:
    n = len(objs)
    for name in objs.name:
        assert name and not any(unicodedata.category(c) in ("Cc", "Cf") for c in name)
    for arr in (objs.truncated, objs.alpha, objs.bbox, objs.dimensions, objs.location):
        assert np.all(np.isfinite(arr))
    assert objs.bbox.shape == (n, 4)
    for k in range(n):
        t = objs.truncated[k]
        assert t == -1 or 0 <= t <= 1
        assert objs.occluded[k] in (-1, 0, 1, 2, 3)
        dims = objs.dimensions[k].tolist()
        assert dims == [-1, -1, -1] or min(dims) > 0
        x1, y1, x2, y2 = objs.bbox[k]
        assert x2 >= x1 and y2 >= y1
        if math.isnan(objs.score[k]):  # ground truth: positive area
            assert x2 > x1 and y2 > y1


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=_label_texts())
def test_property_label_parser(text):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            objs = kitti.parse_label_text(text, path="p.txt")
        except LabelError as err:
            assert err.path == "p.txt"
            return
    stripped = text[1:] if text.startswith("\ufeff") else text
    assert bool(caught) == (stripped is not text)
    # Success: values are exactly float() of the (BOM-stripped) text's fields.
    rows = [ln.rstrip("\r").strip(" \t").split() for ln in stripped.split("\n")]
    rows = [r for r in rows if r]
    assert len(objs) == len(rows)
    for k, toks in enumerate(rows):
        assert objs.name[k] == toks[0]
        assert objs.truncated[k] == float(toks[1]) and objs.bbox[k, 2] == float(toks[6])
        assert objs.location[k, 2] == float(toks[13])
    _check_objects(objs)


@st.composite
def _calib_texts(draw):
    lines = CALIB.splitlines()
    for _ in range(draw(st.integers(0, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        pos = draw(st.integers(0, len(lines[i])))
        junk = draw(st.one_of(_JUNK, _TOKENS))
        lines[i] = lines[i][:pos] + junk + lines[i][pos:]
    sep = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = sep.join(lines) + sep
    if draw(st.booleans()):
        text = "\ufeff" + text
    return text


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=_calib_texts())
def test_property_calib_parser(text):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            calib = kitti.parse_calib_text(text, path="c.txt")
        except CalibrationError as err:
            assert err.path == "c.txt"
            return
    assert "\r" not in text.replace("\r\n", "")
    body = text[1:] if text.startswith("\ufeff") else text
    assert not any(unicodedata.category(c) == "Cf" for c in body)
    for key in ("P0", "P1", "P2", "P3", "Tr_velo_to_cam"):
        m = getattr(calib, key)
        assert m.shape == (3, 4) and np.all(np.isfinite(m))
    assert calib.R0_rect.shape == (3, 3) and np.all(np.isfinite(calib.R0_rect))


def test_no_break_space_is_rejected_at_its_line(tmp_path):
    """Found by the property test: U+00A0 before a class name made it '\\xa0Car' (dropped)."""
    path = tmp_path / "000000.txt"
    line = "Car 0.00 0 1.79 343.60 183.17 496.91 295.04 1.50 1.60 3.90 -3.00 1.70 12.00 1.55"
    path.write_text(line + "\n\xa0" + line + "\n", encoding="utf-8")
    with pytest.raises(LabelError, match="U\\+00A0") as e:
        kitti.read_label_file(path)
    assert e.value.line == 2
