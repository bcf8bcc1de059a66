"""Run logging: ``metrics.jsonl``, TensorBoard scalars, ``config.json`` and a progress bar.

Workdir layout (DESIGN.md): ``<workdir>/config.json``, ``<workdir>/metrics.jsonl`` (one JSON object
per logged step: ``step``, ``time`` = wall-clock seconds since the epoch, then the metrics) and
``<workdir>/events/events.out.tfevents.*`` (TensorBoard scalars).

``metrics.jsonl`` is the record of a run. The TensorBoard event files are a view of it, written
with ``tensorboardX.SummaryWriter`` (an optional dependency: ``pip install
'jaxvision3d[tensorboard]'``; scalars as ``simple_value``, non-finite values left out);
``tensorboard --logdir runs/`` reads them. Without tensorboardX the events are skipped with one
warning per process and everything else works. Only process 0 of a multi-host run writes.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import pathlib
import time
import warnings
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from jaxvision3d.io import atomic_write_text

__all__ = [
    "MetricWriter",
    "ProgressBar",
    "read_metrics",
    "to_host",
    "write_config",
]


# ------------------------------------------------------------------------- TensorBoard events

_tensorboard_warned = False
_event_files = itertools.count()


def _summary_writer(logdir: pathlib.Path):
    """A ``tensorboardX.SummaryWriter`` on ``logdir``; None (one warning) without tensorboardX."""
    global _tensorboard_warned
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        if not _tensorboard_warned:
            _tensorboard_warned = True
            warnings.warn(
                "tensorboardX is not installed: no TensorBoard events are written "
                "(metrics.jsonl still is); pip install 'jaxvision3d[tensorboard]'",
                stacklevel=3,
            )
        return None
    # tensorboardX names the file by the second and the host only and opens it with "wb": the
    # pid and a counter keep two writers of one process (a resumed fit) from overwriting.
    suffix = f".{os.getpid()}.{next(_event_files)}"
    return SummaryWriter(logdir=str(logdir), filename_suffix=suffix)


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
      tensorboard: also write ``events/`` (default True; skipped with a warning when
        tensorboardX is not installed).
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
                self._events = _summary_writer(self.workdir / "events")

    @property
    def jsonl_path(self) -> pathlib.Path:
        return self.workdir / "metrics.jsonl"

    def truncate_after(self, step: int) -> int:
        """Drops the ``metrics.jsonl`` records of steps after ``step``; returns how many.

        A run killed after its last checkpoint logged steps it will train again when it
        resumes from that checkpoint; dropping them keeps one record per step.
        """
        if not self.is_writer or not self.jsonl_path.is_file():
            return 0
        lines = self.jsonl_path.read_text().splitlines(keepends=True)
        keep = [ln for ln in lines if ln.strip() and json.loads(ln).get("step", 0) <= step]
        dropped = sum(1 for ln in lines if ln.strip()) - len(keep)
        if dropped:
            self._jsonl.close()
            atomic_write_text(self.jsonl_path, "".join(keep))
            self._jsonl = open(self.jsonl_path, "a")  # noqa: SIM115
        return dropped

    def write(self, step: int, metrics: Mapping[str, Any]) -> dict[str, float | int]:
        """Log ``metrics`` (device or host scalars) at ``step``; returns them as host numbers."""
        host = to_host(metrics)
        if self.is_writer:
            now = time.time()
            line = {"step": int(step), "time": now, **{k: _json_value(v) for k, v in host.items()}}
            self._jsonl.write(json.dumps(line) + "\n")
            self._jsonl.flush()
            if self._events is not None:
                for k, v in host.items():
                    if math.isfinite(v):
                        self._events.add_scalar(k, float(v), int(step), walltime=now)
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
