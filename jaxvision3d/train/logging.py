"""Run logging: ``metrics.jsonl``, TensorBoard scalars, ``config.json`` and a progress bar.

Workdir layout (DESIGN.md): ``<workdir>/config.json``, ``<workdir>/metrics.jsonl`` (one JSON object
per logged step: ``step``, ``time`` = wall-clock seconds since the epoch, then the metrics) and
``<workdir>/events/events.out.tfevents.*`` (TensorBoard scalars).

The TensorBoard event files are written by a small built-in writer (TFRecord framing with masked
CRC-32C, ``Event``/``Summary`` protobufs encoded by hand, scalars as ``simple_value``), so no
TensorFlow, tensorboard or tensorboardX is needed; ``tensorboard --logdir runs/`` reads them.
Only process 0 of a multi-host run writes.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import socket
import struct
import time
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

__all__ = [
    "EventFileWriter",
    "MetricWriter",
    "ProgressBar",
    "crc32c",
    "read_metrics",
    "to_host",
    "write_config",
]


# ------------------------------------------------------------------------- TensorBoard events


def _crc32c_table() -> list[int]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1  # Castagnoli, reflected
        table.append(c)
    return table


_CRC_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``, as used by TFRecord framing."""
    crc = 0xFFFFFFFF
    for b in data:
        crc = _CRC_TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(value: int) -> bytes:
    out = bytearray()
    value &= (1 << 64) - 1
    while True:
        bits = value & 0x7F
        value >>= 7
        if value:
            out.append(bits | 0x80)
        else:
            out.append(bits)
            return bytes(out)


def _field_bytes(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _event(wall_time: float, step: int, *, file_version: str | None = None, scalars=()) -> bytes:
    """Serialised ``tensorflow.Event`` (wall_time=1, step=2, file_version=3, summary=5)."""
    msg = _varint(1 << 3 | 1) + struct.pack("<d", wall_time) + _varint(2 << 3 | 0) + _varint(step)
    if file_version is not None:
        msg += _field_bytes(3, file_version.encode())
    if scalars:
        summary = b""
        for tag, value in scalars:  # Summary.Value: tag=1 (string), simple_value=2 (float)
            val = _field_bytes(1, tag.encode()) + _varint(2 << 3 | 5) + struct.pack("<f", value)
            summary += _field_bytes(1, val)
        msg += _field_bytes(5, summary)
    return msg


class EventFileWriter:
    """Append-only TensorBoard event file with scalar summaries.

    Args:
      logdir: folder of the event file (created).
    """

    def __init__(self, logdir: str | pathlib.Path):
        self.logdir = pathlib.Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
        self.path = self.logdir / name
        self._file = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self._record(_event(time.time(), 0, file_version="brain.Event:2"))
        self.flush()

    def _record(self, data: bytes) -> None:
        header = struct.pack("<Q", len(data))
        self._file.write(header + struct.pack("<I", _masked_crc(header)))
        self._file.write(data + struct.pack("<I", _masked_crc(data)))

    def scalars(self, step: int, values: Mapping[str, float], *, wall_time: float | None = None):
        """Write one event holding the finite scalars ``values`` at ``step``."""
        items = [(k, float(v)) for k, v in values.items() if math.isfinite(float(v))]
        if items:
            self._record(
                _event(time.time() if wall_time is None else wall_time, int(step), scalars=items)
            )

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


# ------------------------------------------------------------------------- metrics and config


def to_host(metrics: Mapping[str, Any]) -> dict[str, float | int]:
    """Device scalars to Python numbers (ints stay ints); one transfer for the whole dict."""
    host = jax.device_get(dict(metrics))
    out: dict[str, float | int] = {}
    for k, v in host.items():
        a = np.asarray(v)
        if a.size != 1:
            raise ValueError(f"metric {k!r} is not a scalar (shape {a.shape})")
        out[k] = int(a) if np.issubdtype(a.dtype, np.integer) or a.dtype == bool else float(a)
    return out


def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)  # "nan" / "inf": metrics.jsonl stays strict JSON
    return v


class MetricWriter:
    """Writes ``metrics.jsonl`` and TensorBoard scalars in a workdir.

    Args:
      workdir: the run folder (created).
      tensorboard: also write ``events/`` (default True).
      is_writer: write at all; default: ``jax.process_index() == 0``.
    """

    def __init__(
        self,
        workdir: str | pathlib.Path,
        *,
        tensorboard: bool = True,
        is_writer: bool | None = None,
    ):
        self.workdir = pathlib.Path(workdir)
        self.is_writer = jax.process_index() == 0 if is_writer is None else bool(is_writer)
        self._jsonl = None
        self._events = None
        if self.is_writer:
            self.workdir.mkdir(parents=True, exist_ok=True)
            self._jsonl = open(self.workdir / "metrics.jsonl", "a")  # noqa: SIM115
            if tensorboard:
                self._events = EventFileWriter(self.workdir / "events")

    @property
    def jsonl_path(self) -> pathlib.Path:
        return self.workdir / "metrics.jsonl"

    def write(self, step: int, metrics: Mapping[str, Any]) -> dict[str, float | int]:
        """Log ``metrics`` (device or host scalars) at ``step``; returns them as host numbers."""
        host = to_host(metrics)
        if self.is_writer:
            now = time.time()
            line = {"step": int(step), "time": now, **{k: _json_value(v) for k, v in host.items()}}
            self._jsonl.write(json.dumps(line) + "\n")
            self._jsonl.flush()
            if self._events is not None:
                self._events.scalars(int(step), host, wall_time=now)
                self._events.flush()
        return host

    def close(self) -> None:
        if self._jsonl is not None and not self._jsonl.closed:
            self._jsonl.close()
        if self._events is not None:
            self._events.close()

    def __enter__(self) -> MetricWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_metrics(workdir: str | pathlib.Path) -> list[dict]:
    """The records of ``<workdir>/metrics.jsonl`` (empty list if absent)."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def write_config(workdir: str | pathlib.Path, config: Any) -> pathlib.Path:
    """Dump the run's config as ``<workdir>/config.json`` (ConfigDict or plain mapping)."""
    path = pathlib.Path(workdir) / "config.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    if hasattr(config, "to_json_best_effort"):
        text = config.to_json_best_effort(indent=2, sort_keys=True)
    else:
        text = json.dumps(dict(config), indent=2, sort_keys=True, default=str)
    if jax.process_index() == 0:
        path.write_text(text + "\n")
    return path


# ------------------------------------------------------------------------- progress bar


class ProgressBar:
    """A tqdm bar over training steps showing the loss and the throughput.

    Args:
      total: last step (the bar counts steps ``initial..total``).
      initial: first step (a resumed run starts at its checkpoint).
      examples_per_step: global batch size, to show examples per second.
      desc: bar title.
      disable: hide the bar (default: on non-zero processes).
    """

    def __init__(
        self,
        total: int,
        *,
        initial: int = 0,
        examples_per_step: int | None = None,
        desc: str | None = None,
        disable: bool | None = None,
    ):
        from tqdm.auto import tqdm

        if disable is None:
            disable = jax.process_index() != 0
        self._bar = tqdm(
            total=total, initial=initial, desc=desc, disable=disable, dynamic_ncols=True
        )
        self._examples = examples_per_step
        self._last_step = initial
        self._rate_step = initial  # step and time of the last throughput measurement
        self._rate_time = time.perf_counter()

    def update(self, step: int, metrics: Mapping[str, Any] | None = None) -> None:
        """Advance to ``step``; with ``metrics`` (host numbers) refresh loss and throughput."""
        n = int(step) - self._last_step
        if n <= 0:
            return
        if metrics is not None:
            now = time.perf_counter()
            postfix = {}
            if "loss" in metrics:
                postfix["loss"] = f"{float(metrics['loss']):.4g}"
            if self._examples:
                dt = max(now - self._rate_time, 1e-9)
                postfix["ex/s"] = f"{(int(step) - self._rate_step) * self._examples / dt:.1f}"
            self._rate_step, self._rate_time = int(step), now
            self._bar.set_postfix(postfix, refresh=False)
        self._bar.update(n)
        self._last_step = int(step)

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
