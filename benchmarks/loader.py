"""Loader throughput: frames per second of the GAC training pipeline on real KITTI frames.

Run: ``python -m benchmarks.loader [--repeat 8] [--batch-size 8]`` (writes
benchmarks/results/loader.json).

The 4 KITTI object frames of ``../shared/data/kitti_object`` are repeated ``--repeat`` times and
loaded with the GAC training augmentation (ConvertToFloat, PhotometricDistort, CropTop 100,
Resize 288 x 1280, RandomMirror, FilterObjects, Normalize), PNG decoding included, batches of 8
with ``max_objects=32``: synchronously, with 2 worker threads and with 2 worker processes, in the
same run. The same loader with ``stereo=True`` (image_3 stood in by image_2, which the shared
data lacks) measures the stereo pair plus its BM disparity target (YOLOStereo3D).

Beside it, in the same run (when ``grain`` is installed), a grain pipeline over the same dataset,
transforms and ``collate``: ``MapDataset.source(ds).shuffle(seed).repeat(2).random_map(transform)
.batch(8, drop_remainder=True, batch_fn=collate)``, iterated synchronously
(``ReadOptions(num_threads=0)``), with 2 threads (``ReadOptions(num_threads=2)``) and with 2
worker processes (``mp_prefetch``), plus grain's ``DataLoader`` (``IndexSampler`` + operations,
2 workers). ``grain_resume`` checks exact resumption: the batches after restoring an iterator's
``get_state()`` (taken after 3 batches) must equal those of the uninterrupted iterator, and, since
element ``k`` of a ``MapDataset`` is a pure function of ``k``, so must ``dataset[k]``.
``load_avg_1_5_15`` records ``os.getloadavg()`` before and after the run (other processes on the
2 cores slow every row alike).
"""

from __future__ import annotations

import argparse
import functools
import os
import pathlib
import shutil
import tempfile
import time

import numpy as np

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from benchmarks.common import write_result  # noqa: E402
from jaxvision3d.data import stereo_targets as S  # noqa: E402
from jaxvision3d.data import transforms as T  # noqa: E402
from jaxvision3d.data.loader import KittiObjectDataset, Loader, collate  # noqa: E402

try:  # optional: the grain rows are measured only when it is installed
    import grain
    import grain.python as gp
except ImportError:
    grain = gp = None

DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_object" / "training"


class Repeat:
    """A dataset repeated ``times`` times (picklable for worker processes)."""

    def __init__(self, base, times: int):
        self.base, self.times = base, times

    def __len__(self) -> int:
        return len(self.base) * self.times

    def __getitem__(self, i: int) -> dict:
        return self.base[i % len(self.base)]


def gac_pipeline(stereo: bool = False) -> T.Compose:
    steps = [
        T.ConvertToFloat(),
        T.PhotometricDistort(),
        T.CropTop(top=100),
        T.Resize(height=288, width=1280),
        T.RandomMirror(),
        T.FilterObjects(min_size=0.0),
    ]
    if stereo:
        steps.append(S.StereoDisparity())
    return T.Compose([*steps, T.Normalize()])


def measure(dataset, transform, *, batch_size: int, num_workers: int, executor: str) -> dict:
    loader = Loader(
        dataset,
        batch_size=batch_size,
        transform=transform,
        seed=0,
        max_objects=32,
        num_workers=num_workers,
        executor=executor,
        prefetch=2 * max(num_workers, 1),
        num_epochs=2,
        drop_last=True,
    )
    with loader:
        return _frames_per_s(iter(loader))


def _frames_per_s(it) -> dict:
    next(it)  # start-up (process spawn, first reads) excluded
    t0 = time.perf_counter()
    frames = 0
    for batch in it:
        frames += int(batch["batch_mask"].sum())
    dt = time.perf_counter() - t0
    return {"frames": frames, "seconds": dt, "frames_per_s": frames / dt}


def grain_dataset(dataset, transform, *, batch_size: int, num_epochs: int = 2, seed: int = 0):
    """The grain ``MapDataset`` of the same pipeline (grain's own shuffle and per-element rng)."""
    batch_fn = functools.partial(collate, max_objects=32, batch_size=batch_size)
    return (
        grain.MapDataset.source(dataset)
        .shuffle(seed=seed)
        .repeat(num_epochs)
        .random_map(transform, seed=seed)
        .batch(batch_size, drop_remainder=True, batch_fn=batch_fn)
    )


class GrainRandomMap(gp.RandomMapTransform if gp is not None else object):
    """``transform(sample, rng)`` as a grain ``RandomMapTransform`` (for ``grain.DataLoader``)."""

    def __init__(self, transform):
        self.transform = transform

    def random_map(self, element, rng):
        return self.transform(element, rng)


def measure_grain(dataset, transform, *, batch_size: int, mode: str) -> dict:
    if mode == "dataloader_processes_2":
        batch_fn = functools.partial(collate, max_objects=32, batch_size=batch_size)
        loader = grain.DataLoader(
            data_source=dataset,
            sampler=gp.IndexSampler(
                len(dataset), shard_options=gp.NoSharding(), shuffle=True, num_epochs=2, seed=0
            ),
            operations=[
                GrainRandomMap(transform),
                gp.Batch(batch_size, drop_remainder=True, batch_fn=batch_fn),
            ],
            worker_count=2,
        )
        return _frames_per_s(iter(loader))
    ds = grain_dataset(dataset, transform, batch_size=batch_size)
    if mode == "sync":
        it = ds.to_iter_dataset(grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))
    elif mode == "threads_2":
        it = ds.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=4))
    elif mode == "processes_2":
        it = ds.to_iter_dataset(grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=2, per_worker_buffer_size=2))
    else:
        raise ValueError(mode)
    return _frames_per_s(iter(it))


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


def grain_resume(dataset, transform, *, batch_size: int, after: int = 3) -> dict:
    """Does a restored grain iterator continue with exactly the uninterrupted batches?"""
    out = {}
    ds = grain_dataset(dataset, transform, batch_size=batch_size)
    for label, make in (
        ("threads_2", lambda: ds.to_iter_dataset(grain.ReadOptions(num_threads=2))),
        (
            "processes_2",
            lambda: ds.to_iter_dataset(grain.ReadOptions(num_threads=0)).mp_prefetch(
                grain.MultiprocessingOptions(num_workers=2)
            ),
        ),
    ):
        it = iter(make())
        for _ in range(after):
            next(it)
        state = it.get_state()
        rest = list(it)
        it2 = iter(make())
        it2.set_state(state)
        restored = list(it2)
        out[label] = {
            "state": {k: v for k, v in state.items() if isinstance(v, int | str)},
            "batches_after_restore": len(restored),
            "equal_to_uninterrupted": len(rest) == len(restored)
            and all(_same(a, b) for a, b in zip(rest, restored, strict=True)),
        }
    out["random_access_equal"] = all(
        _same(ds[after + k], b) for k, b in enumerate(rest)
    )  # element k of the MapDataset is a pure function of k
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args()
    result: dict = {
        "batch_size": args.batch_size,
        "frames_per_epoch": 4 * args.repeat,
        "input": "KITTI PNG 375x1242 -> 288x1280",
        "load_avg_1_5_15": {"before": list(os.getloadavg())},
    }
    if grain is None:
        print("grain is not installed: only the project's Loader is measured")
    result["grain_version"] = None if grain is None else grain.__version__
    mono = Repeat(
        KittiObjectDataset(DATA, classes=("Car", "Pedestrian", "Cyclist"), is_reproject=True),
        args.repeat,
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp) / "training"
        root.mkdir()
        for name in ("image_2", "label_2", "calib"):
            shutil.copytree(DATA / name, root / name)
        shutil.copytree(DATA / "image_2", root / "image_3")
        stereo = Repeat(KittiObjectDataset(root, classes=("Car",), stereo=True), args.repeat)
        for name, ds, tf in (
            ("mono_gac", mono, gac_pipeline()),
            ("stereo_with_bm_target", stereo, gac_pipeline(stereo=True)),
        ):
            res = {}
            for label, workers, executor in (
                ("sync", 0, "thread"),
                ("threads_2", 2, "thread"),
                ("processes_2", 2, "process"),
            ):
                res[label] = measure(
                    ds, tf, batch_size=args.batch_size, num_workers=workers, executor=executor
                )
                print(f"{name:24s} {label:12s} {res[label]['frames_per_s']:7.1f} frames/s")
            result[name] = res
            if grain is None:
                continue
            res = {}
            for label in ("sync", "threads_2", "processes_2", "dataloader_processes_2"):
                res[label] = measure_grain(ds, tf, batch_size=args.batch_size, mode=label)
                print(f"{name:24s} grain {label:22s} {res[label]['frames_per_s']:7.1f} frames/s")
            result[f"grain_{name}"] = res
        if grain is not None:
            result["grain_resume"] = grain_resume(mono, gac_pipeline(), batch_size=args.batch_size)
            print("grain resume", result["grain_resume"])
    result["load_avg_1_5_15"]["after"] = list(os.getloadavg())
    print("wrote", write_result("loader", result))


if __name__ == "__main__":
    main()
