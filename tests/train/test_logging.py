"""Tests of jaxvision3d.train.logging: metrics.jsonl, TensorBoard event files, config, progress.

The event files (written by tensorboardX) are read back by two readers that share no code with
tensorboardX: TensorBoard's own ``event_accumulator`` (the ``tensorboard`` package, in the
``test`` extra), and a TFRecord + protobuf wire-format reader written in this test, which also
checks the masked CRC-32C of every record with its own CRC implementation.
"""

from __future__ import annotations

import json
import math
import struct
import sys
import warnings

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from jaxvision3d.train import logging as L


def _crc32c_table():
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1  # Castagnoli, reflected
        table.append(c)
    return table


_TABLE = _crc32c_table()


def crc32c(data):
    crc = 0xFFFFFFFF
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def test_crc32c_known_values():
    # RFC 3720 (iSCSI) B.4 test vectors and the classic check value of CRC-32C: the test's own
    # CRC, which the framing check below relies on.
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(bytes([0xFF] * 32)) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E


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
    """TFRecord framing: u64 length, masked CRC of it, payload, masked CRC of the payload."""
    data, events, i = path.read_bytes(), [], 0
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        assert struct.unpack("<I", data[i + 8 : i + 12])[0] == _masked(crc32c(data[i : i + 8]))
        payload = data[i + 12 : i + 12 + n]
        assert len(payload) == n, "truncated record"
        assert struct.unpack("<I", data[i + 12 + n : i + 16 + n])[0] == _masked(crc32c(payload))
        events.append(_fields(payload))
        i += 16 + n
    return events


def _scalars(events):
    """{(step, tag): simple_value} over events (Event: step=2, summary=5; Value: tag=1,
    simple_value=2)."""
    out = {}
    for ev in events:
        if 5 not in ev:
            continue
        assert isinstance(ev[1][0], float) and ev[1][0] > 1e9  # wall time, seconds
        for value in _fields(ev[5][0])[1]:
            v = _fields(value)
            out[(ev.get(2, [0])[0], v[1][0].decode())] = v[2][0]
    return out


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
    assert _scalars(events) == {
        (1, "loss"): 0.5,
        (1, "skipped_nonfinite"): 0.0,
        (2, "loss"): 0.25,
        (2, "lr"): pytest.approx(1e-3),
    }  # the NaN is not written


def test_events_readable_by_tensorboard(tmp_path):
    # Not importorskip: ``tensorboard`` is in the test extra, so a missing reader is a failure.
    from tensorboard.backend.event_processing import event_accumulator as ea

    with L.MetricWriter(tmp_path) as w:
        for step in range(1, 4):
            w.write(step, {"loss": 1.0 / step, "loss/mse": 2.0 * step, "bad": float("inf")})
    acc = ea.EventAccumulator(str(tmp_path / "events"))
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == {"loss", "loss/mse"}
    got = [(e.step, e.value) for e in acc.Scalars("loss/mse")]
    assert got == [(1, 2.0), (2, 4.0), (3, 6.0)]
    got = [(e.step, e.value) for e in acc.Scalars("loss")]
    assert got == [(1, 1.0), (2, 0.5), (3, pytest.approx(1 / 3))]
    lines = L.read_metrics(tmp_path)
    assert [e.wall_time for e in acc.Scalars("loss")] == pytest.approx([x["time"] for x in lines])


def test_resumed_writer_keeps_earlier_events(tmp_path):
    # Two writers of one process on one workdir, within the same second (a resumed fit).
    with L.MetricWriter(tmp_path) as w:
        w.write(1, {"loss": 1.0})
    with L.MetricWriter(tmp_path) as w:
        w.write(2, {"loss": 2.0})
    files = sorted((tmp_path / "events").glob("events.out.tfevents.*"))
    assert len(files) == 2
    got = {}
    for f in files:
        got.update(_scalars(read_events(f)))
    assert got == {(1, "loss"): 1.0, (2, "loss"): 2.0}
    assert [x["step"] for x in L.read_metrics(tmp_path)] == [1, 2]


def test_without_tensorboardx_jsonl_and_one_warning(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import raises ImportError
    monkeypatch.setattr(L, "_tensorboard_warned", False)
    with pytest.warns(UserWarning, match="tensorboardX is not installed") as record:
        for name in ("a", "b"):
            with L.MetricWriter(tmp_path / name) as w:
                w.write(1, {"loss": 0.5})
    assert len([r for r in record if "tensorboardX" in str(r.message)]) == 1
    for name in ("a", "b"):
        assert [x["loss"] for x in L.read_metrics(tmp_path / name)] == [0.5]
        assert not (tmp_path / name / "events").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        L.MetricWriter(tmp_path / "c", tensorboard=False).close()  # no warning when not asked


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
