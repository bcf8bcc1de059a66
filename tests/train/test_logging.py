"""Tests of jaxvision3d.train.logging: metrics.jsonl, TensorBoard event files, config, progress.

The event files are decoded here with a protobuf wire-format reader written in this test, and,
when the ``tensorboard`` package is importable, with TensorBoard's own event loader.
"""

from __future__ import annotations

import json
import math
import struct

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from jaxvision3d.train import logging as L


def test_crc32c_known_values():
    # RFC 3720 (iSCSI) B.4 test vectors and the classic check value of CRC-32C.
    assert L.crc32c(b"123456789") == 0xE3069283
    assert L.crc32c(bytes(32)) == 0x8A9136AA
    assert L.crc32c(bytes([0xFF] * 32)) == 0x62A8AB43
    assert L.crc32c(bytes(range(32))) == 0x46DD794E


def _varint(buf, i):
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def _fields(buf):
    """Generic protobuf decoding: {field number: [values]} (bytes for length-delimited)."""
    out, i = {}, 0
    while i < len(buf):
        tag, i = _varint(buf, i)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = struct.unpack("<d", buf[i : i + 8])[0], i + 8
        elif wire == 5:
            value, i = struct.unpack("<f", buf[i : i + 4])[0], i + 4
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i : i + n], i + n
        else:
            raise AssertionError(f"unexpected wire type {wire}")
        out.setdefault(number, []).append(value)
    return out


def _masked(crc):
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_events(path):
    data, events, i = path.read_bytes(), [], 0
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        assert struct.unpack("<I", data[i + 8 : i + 12])[0] == _masked(L.crc32c(data[i : i + 8]))
        payload = data[i + 12 : i + 12 + n]
        assert struct.unpack("<I", data[i + 12 + n : i + 16 + n])[0] == _masked(L.crc32c(payload))
        events.append(_fields(payload))
        i += 16 + n
    return events


def test_metric_writer_jsonl_and_events(tmp_path):
    with L.MetricWriter(tmp_path) as w:
        host = w.write(1, {"loss": jnp.float32(0.5), "skipped_nonfinite": jnp.int32(0)})
        w.write(2, {"loss": np.float64(0.25), "lr": 1e-3, "bad": float("nan")})
    assert host == {"loss": 0.5, "skipped_nonfinite": 0}
    assert isinstance(host["skipped_nonfinite"], int)
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2]
    assert lines[0]["loss"] == 0.5 and lines[1]["lr"] == 1e-3 and lines[1]["bad"] == "nan"
    assert all(abs(x["time"] - lines[0]["time"]) < 60 for x in lines)
    assert L.read_metrics(tmp_path) == lines

    (event_file,) = list((tmp_path / "events").glob("events.out.tfevents.*"))
    events = read_events(event_file)
    assert events[0][3] == [b"brain.Event:2"]
    scalars = {}
    for ev in events[1:]:
        step = ev[2][0]
        for value in _fields(ev[5][0])[1]:
            v = _fields(value)
            scalars[(step, v[1][0].decode())] = v[2][0]
        assert isinstance(ev[1][0], float) and ev[1][0] > 1e9  # wall time, seconds
    assert scalars == {
        (1, "loss"): 0.5,
        (1, "skipped_nonfinite"): 0.0,
        (2, "loss"): 0.25,
        (2, "lr"): pytest.approx(1e-3),
    }  # the NaN is not written


def test_events_readable_by_tensorboard(tmp_path):
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    with L.MetricWriter(tmp_path) as w:
        for step in range(1, 4):
            w.write(step, {"loss": 1.0 / step, "loss/mse": 2.0 * step})
    acc = ea.EventAccumulator(str(tmp_path / "events"))
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == {"loss", "loss/mse"}
    got = [(e.step, e.value) for e in acc.Scalars("loss/mse")]
    assert got == [(1, 2.0), (2, 4.0), (3, 6.0)]


def test_metric_writer_not_writer_and_no_tensorboard(tmp_path):
    with L.MetricWriter(tmp_path / "a", is_writer=False) as w:
        assert w.write(3, {"x": 1.0}) == {"x": 1.0}
    assert not (tmp_path / "a").exists()
    with L.MetricWriter(tmp_path / "b", tensorboard=False) as w:
        w.write(1, {"x": 1.0})
    assert (tmp_path / "b" / "metrics.jsonl").is_file() and not (tmp_path / "b" / "events").exists()
    with pytest.raises(ValueError, match="not a scalar"):
        L.to_host({"v": np.zeros(3)})


def test_write_config(tmp_path):
    cfg = ml_collections.ConfigDict({"optim": {"lr": 1e-4, "milestones": (2, 3)}, "seed": 0})
    path = L.write_config(tmp_path, cfg)
    assert path == tmp_path / "config.json"
    assert json.loads(path.read_text()) == {"optim": {"lr": 1e-4, "milestones": [2, 3]}, "seed": 0}
    L.write_config(tmp_path / "plain", {"a": 1, "p": tmp_path})
    assert json.loads((tmp_path / "plain" / "config.json").read_text())["p"] == str(tmp_path)


def test_progress_bar_shows_loss_and_throughput(capsys):
    with L.ProgressBar(10, initial=2, examples_per_step=8, desc="train", disable=False) as bar:
        bar.update(3)
        bar.update(6, {"loss": 0.125})
        bar.update(6)  # no step advance: ignored
        bar.update(10, {"loss": 0.0625})
    err = capsys.readouterr().err
    assert "train" in err and "loss=0.0625" in err and "ex/s=" in err and "10/10" in err
    rate = float(err.rsplit("ex/s=", 1)[1].split("]")[0].split(",")[0])
    assert rate > 0 and math.isfinite(rate)
