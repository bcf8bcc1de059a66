"""Shared helpers of the benchmarks: timing, machine description, JSON results."""

from __future__ import annotations

import datetime
import json
import os
import pathlib
import platform
import statistics
import sys
import time
from collections.abc import Callable

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_config(spec: str):
    """An experiment's config from ``"experiments/<task>.py:<preset>"``, read as a config file.

    The file is loaded by path, the way ``--config=`` loads it on the command line
    (ml_collections config files); the benchmarks import nothing from the ``experiments``
    package and need only ``get_config``.
    """
    import importlib.util

    path, _, preset = spec.partition(":")
    file = ROOT / path
    module_spec = importlib.util.spec_from_file_location(f"_config_{file.stem}", file)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module.get_config(preset or None)


def machine() -> dict:
    """What the numbers were measured on."""
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


def time_fn(fn: Callable[[], object], *, repeats: int = 7, warmup: int = 2) -> dict:
    """Median / min wall time (s) of ``fn()``; ``fn`` must block until its result is ready."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def write_result(name: str, payload: dict) -> pathlib.Path:
    """Write ``benchmarks/results/<name>.json`` with the command, machine and date added."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {
        "command": "python "
        + " ".join([sys.argv[0].replace(os.getcwd() + "/", "")] + sys.argv[1:]),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        **payload,
    }
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    return path
