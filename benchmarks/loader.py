"""Loader throughput: frames per second of the GAC training pipeline on real KITTI frames.

Run: ``python -m benchmarks.loader [--repeat 8] [--batch-size 8]`` (writes
benchmarks/results/loader.json).

The 4 KITTI object frames of ``../shared/data/kitti_object`` are repeated ``--repeat`` times and
loaded with the GAC training augmentation (ConvertToFloat, PhotometricDistort, CropTop 100,
Resize 288 x 1280, RandomMirror, FilterObjects, Normalize), PNG decoding included, batches of 8
with ``max_objects=32``: synchronously, with 2 worker threads and with 2 worker processes, in the
same run. The same loader with ``stereo=True`` (image_3 stood in by image_2, which the shared
data lacks) measures the stereo pair plus its BM disparity target (YOLOStereo3D).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import tempfile
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from benchmarks.common import write_result  # noqa: E402
from jaxvision3d.data import stereo_targets as S  # noqa: E402
from jaxvision3d.data import transforms as T  # noqa: E402
from jaxvision3d.data.loader import KittiObjectDataset, Loader  # noqa: E402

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
        it = iter(loader)
        next(it)  # start-up (process spawn, first reads) excluded
        t0 = time.perf_counter()
        frames = 0
        for batch in it:
            frames += int(batch["batch_mask"].sum())
        dt = time.perf_counter() - t0
    return {"frames": frames, "seconds": dt, "frames_per_s": frames / dt}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args()
    result: dict = {
        "batch_size": args.batch_size,
        "frames_per_epoch": 4 * args.repeat,
        "input": "KITTI PNG 375x1242 -> 288x1280",
    }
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
    print("wrote", write_result("loader", result))


if __name__ == "__main__":
    main()
