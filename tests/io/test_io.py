"""The I/O layer against OpenCV's own reading and writing, and its failure behaviour."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jaxvision3d import io
from jaxvision3d.errors import FileFormatError


def test_read_image_matches_cv2_and_handles_grey_alpha_and_16bit(tmp_path):
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (5, 7, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    np.testing.assert_array_equal(io.read_image(tmp_path / "c.png"), bgr[..., ::-1])
    bgra = np.concatenate([bgr, np.full((5, 7, 1), 9, np.uint8)], -1)
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(io.read_image(tmp_path / "a.png"), bgr[..., ::-1])
    grey = bgr[..., 0]
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    assert io.read_image(tmp_path / "g.png", channels=None).shape == (5, 7, 1)
    np.testing.assert_array_equal(
        io.read_image(tmp_path / "g.png"), np.repeat(grey[..., None], 3, -1)
    )
    cv2.imwrite(str(tmp_path / "d.png"), np.ones((5, 7), np.uint16))
    with pytest.raises(FileFormatError, match="8-bit") as e:
        io.read_image(tmp_path / "d.png")
    assert e.value.path == str(tmp_path / "d.png")
    with pytest.raises(FileFormatError, match="not found"):
        io.read_image(tmp_path / "missing.png")


def test_png16_round_trip_rounding_and_range(tmp_path):
    depth = np.array([[0.0, 1.0 / 256, 12.34375], [79.8515625, 255.99, 3.3]])
    io.write_depth_png(tmp_path / "d.png", depth)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(raw, np.round(depth * 256).astype(np.uint16))
    np.testing.assert_allclose(io.read_depth_png(tmp_path / "d.png"), raw / 256.0, rtol=0, atol=0)
    # the devkit convention: truncation, a valid pixel never 0, clipping
    io.write_png16(
        tmp_path / "k.png", np.array([[0.0, 3.7e-3, 1e-6, 300.0]]), scale=256, rounding="devkit"
    )
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "k.png"), -1), [[0, 1, 1, 65535]])
    with pytest.raises(FileFormatError, match="do not fit"):
        io.write_depth_png(tmp_path / "e.png", np.full((2, 2), 300.0))
    with pytest.raises(FileFormatError, match="non-negative"):
        io.write_png16(tmp_path / "n.png", np.array([[np.nan, 1.0]]), scale=16)
    assert not (tmp_path / "e.png").exists() and not (tmp_path / "n.png").exists()
    np.testing.assert_array_equal(io.read_png16(tmp_path / "d.png", scale=16.0) * 16, raw)


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    target = tmp_path / "sub" / "x.txt"
    io.atomic_write_text(target, "old")

    def broken(p):
        p.write_text("partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        io.atomic_write(target, broken)
    assert target.read_text() == "old"
    assert sorted(p.name for p in target.parent.iterdir()) == ["x.txt"]  # no temporary left
    io.atomic_savez(tmp_path / "a.npz", x=np.arange(3))
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["x"], [0, 1, 2])
    with pytest.raises(ValueError, match=".npz"):
        io.atomic_savez(tmp_path / "a.bin", x=np.arange(3))


def test_atomic_write_survives_sigkill_mid_write(tmp_path):
    """A process killed while writing leaves the previous file intact."""
    target = tmp_path / "big.bin"
    io.atomic_write_bytes(target, b"previous")
    code = (
        "import sys, time; from jaxvision3d import io\n"
        "def w(p):\n"
        "    f = open(p, 'wb'); f.write(b'x' * 1000); f.flush(); print('writing', flush=True)\n"
        "    time.sleep(60)\n"
        f"io.atomic_write({str(target)!r}, w)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert target.read_bytes() == b"previous"


def test_cache_key_is_stable_and_order_independent_for_dicts():
    a = io.cache_key({"b": 1, "a": [1, 2.5, "x"]})
    assert a == io.cache_key({"a": [1, 2.5, "x"], "b": 1})
    assert len(a) == 16 and int(a, 16) >= 0
    assert a != io.cache_key({"b": 2, "a": [1, 2.5, "x"]})
    assert len(io.cache_key([1], length=24)) == 24
    with pytest.raises(ValueError):
        io.cache_key([1], length=2)
    x = np.arange(6, dtype=np.float32)
    assert io.array_digest(x) != io.array_digest(x.reshape(2, 3))
    assert io.array_digest(x) != io.array_digest(x.astype(np.float64))
