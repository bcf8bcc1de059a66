"""Speed of the synthetic world (jaxvision3d.data.synthetic): rendering and writing data sets.

Command::

    python benchmarks/synthetic_render.py [--frames 24] [--sizes 192x640,288x1280]

Target (project brief): at least 20 frames/s at 192 x 640 on 2 CPU cores. A "frame" is one sample
of a data set: a stereo pair (image_2 and image_3) with dense depth plus labels and LiDAR points
(object layout) or sparse VO depth (odometry layout), encoded and written as PNG.

Measured per image size (``kitti`` preset):

* ``render_view_ms``: one view (ray casting and shading) of an object scene, wall clock, median
  and minimum over frames; ``render_view_fps`` = 1000 / median: views per second of one core;
* ``object_frame_ms``: scene generation + both views + labels + LiDAR points, in memory;
* ``{object,sequence}_dataset``: ``write_object_dataset`` / ``write_sequence_dataset`` end to
  end (process start-up included) with 1 and 2 worker processes: frames/s (wall clock) and CPU
  milliseconds per frame (user + system of this process and its workers).

The machine may be shared with other jobs, which slows the wall-clock numbers but hardly the CPU
time; ``fps_2_cores_from_cpu = 2000 / cpu_ms_per_frame`` is the throughput two otherwise idle
cores would give with perfect scaling. The load average before and after is recorded, and
``previous`` keeps the date, command and results of the file this run replaces (for
before/after comparisons; its own ``previous`` is dropped).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from benchmarks.common import RESULTS, write_result  # noqa: E402
from jaxvision3d.data import synthetic as S  # noqa: E402


def _cpu_seconds() -> float:
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def _per_frame_ms(fn, n: int) -> dict:
    fn(0)  # warm-up (ray and texture caches)
    times = []
    for i in range(1, n + 1):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return {"median": 1e3 * statistics.median(times), "min": 1e3 * min(times)}


def _dataset(kind: str, rig, frames: int, workers: int) -> dict:
    with tempfile.TemporaryDirectory() as out:
        c0, t0 = _cpu_seconds(), time.perf_counter()
        if kind == "object":
            S.write_object_dataset(out, num_frames=frames, seed=0, rig=rig, workers=workers)
        else:
            S.write_sequence_dataset(out, num_frames=frames, seed=0, rig=rig, workers=workers)
        wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    return {"fps": frames / wall, "cpu_ms_per_frame": 1e3 * cpu / frames}


def _measure(rig, frames: int, dataset_frames: int) -> dict:
    scenes = [S.object_scene(i, seed=0, rig=rig) for i in range(frames + 1)]

    def view(i):
        S.render_view(scenes[i], rig)

    def object_frame(i):
        S.render_object_frame(i, seed=0, rig=rig)

    out = {"render_view_ms": _per_frame_ms(view, frames)}
    out["render_view_fps"] = 1000.0 / out["render_view_ms"]["median"]
    out["object_frame_ms"] = _per_frame_ms(object_frame, frames)
    for kind in ("object", "sequence"):
        for workers in (1, 2):
            out[f"{kind}_dataset_workers{workers}"] = _dataset(kind, rig, dataset_frames, workers)
        cpu = out[f"{kind}_dataset_workers1"]["cpu_ms_per_frame"]
        out[f"{kind}_fps_2_cores_from_cpu"] = 2000.0 / cpu
    return out


def _rounded(x):
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return round(x, 2) if isinstance(x, float) else x


def _previous() -> dict | None:
    """Date, command and results of the result file this run replaces, if any."""
    try:
        old = json.loads((RESULTS / "synthetic_render.json").read_text())
    except (OSError, ValueError):
        return None
    return {k: old[k] for k in ("date", "command", "results") if k in old}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=24, help="frames per in-memory timing")
    parser.add_argument(
        "--dataset-frames",
        type=int,
        default=60,
        help="frames per data-set run (amortises start-up)",
    )
    parser.add_argument("--sizes", default="192x640,288x1280")
    args = parser.parse_args()
    previous = _previous()
    load_before = os.getloadavg()
    results = {}
    for size in args.sizes.split(","):
        h, w = (int(x) for x in size.split("x"))
        rig = S.camera_preset("kitti", height=h, width=w)
        results[size] = _rounded(_measure(rig, args.frames, args.dataset_frames))
        print(size, results[size], flush=True)
    small = results.get("192x640", {})
    measured = {
        kind: small.get(f"{kind}_dataset_workers2", {}).get("fps", 0.0)
        for kind in ("object", "sequence")
    }
    path = write_result(
        "synthetic_render",
        {
            "frames_per_timing": args.frames,
            "frames_per_dataset_run": args.dataset_frames,
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
            "results": results,
            "target": ">= 20 frames/s at 192x640 on 2 cores (stereo + depth + labels, written)",
            "target_met_wall_clock_2_workers": {k: v >= 20 for k, v in measured.items()},
            "target_met_cpu_estimate_2_cores": {
                k: small.get(f"{k}_fps_2_cores_from_cpu", 0.0) >= 20 for k in measured
            },
            "previous": previous,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
