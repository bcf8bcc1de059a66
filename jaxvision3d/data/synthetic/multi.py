"""Several small synthetic datasets with different cameras and label sets, in the unified JSON.

Joint-dataset, camera-aware training (thesis chapter 4) mixes datasets whose cameras (focal
length, principal point, mounting height, resolution) and labelled classes differ. This module
renders such a collection from the procedural world and writes each dataset in the format of
:mod:`jaxvision3d.data.unified_json` (with its ``write_unified_json``)::

    OUT/datasets.json                      index of the collection (below)
    OUT/<name>/dataset.json                one unified-JSON dataset
    OUT/<name>/image/NNNNNN.png            8-bit RGB left image
    OUT/<name>/depth/NNNNNN.png            dense z-depth, uint16 round(256 depth), 0 = none
                                           (the frame's ``depth``; left out with depth=False)

The default collection (:data:`DEFAULT_SPECS`):

==============  ==================  ==============================================  ==========
name            camera preset       classes                                         3D labels
==============  ==================  ==============================================  ==========
``kitti_like``  ``kitti``           ``Car``, ``Pedestrian``                         yes
``wide_cam``    ``wide``            ``Car``                                         yes
``nusc_like``   ``nuscenes_front``  ``Car``, ``Van``, ``Pedestrian``, ``Cyclist``   no (2D)
==============  ==================  ==============================================  ==========

Labels are those of :func:`~jaxvision3d.data.synthetic.labels.object_labels` (the KITTI labels of
the object layout): a 3D dataset lists its classes' objects in ``boxes_3d`` (camera frame of the
image, bottom centre, ``dims = [h, w, l]``, with ``box_2d`` = the visible-pixel box and the
``truncation`` / ``occlusion`` flags); a 2D dataset lists them in ``boxes_2d``. Objects of
classes a dataset does not label are left out (an unlisted class is *unlabelled* there), and
``DontCare`` regions (objects too small or too far to annotate, any class) become ``ignore_2d``.
The camera is ``{"model": "pinhole", fx, fy, cx, cy, skew 0}`` with the rig's exact numbers;
``meta`` holds ``camera_preset``, ``mount_height`` (metres from the camera down to the flat
ground), ``seed`` and ``frame``.

Sizes: ``height`` / ``width`` set the size of the ``kitti`` preset (as
:meth:`~jaxvision3d.data.synthetic.rig.CameraRig.scaled`: one alone keeps the aspect ratio); every
dataset's preset is scaled by the same factors from its native size (rounded), so the resolutions
and focal lengths differ as those of the native presets do. None: native sizes.

Scenes: frame ``i`` of dataset ``name`` is object frame ``i`` (:func:`.writers.object_scene`, left
camera, as :func:`.writers.render_object_frame`) of the data-set seed
:func:`dataset_seed` ``(seed, name)``, so the datasets show different worlds and the output is a
deterministic function of ``seed`` (whatever the number of workers).

``datasets.json``::

    {"format": "jaxvision3d.synthetic_multi", "version": 1, "seed": 0, "num_frames": 4,
     "datasets": [{"name": "kitti_like", "path": "kitti_like/dataset.json",
                   "camera_preset": "kitti", "image_size": [H, W], "camera": {...},
                   "mount_height": 1.65, "classes": ["Car", "Pedestrian"],
                   "is_labeled_3d": true, "seed": 123, "frames": 4, "objects": 17}, ...]}

(``path`` relative to ``datasets.json``'s folder); :func:`read_multi_dataset` reads it back.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxvision3d.data.synthetic import scene as sc
from jaxvision3d.data.synthetic import writers as wr
from jaxvision3d.data.synthetic.labels import object_labels
from jaxvision3d.data.synthetic.render import render_view
from jaxvision3d.data.synthetic.rig import PRESETS, CameraRig
from jaxvision3d.errors import Jaxvision3dError

__all__ = [
    "DEFAULT_SPECS",
    "INDEX_FORMAT",
    "MultiDatasetSpec",
    "camera_json",
    "dataset_seed",
    "multi_rigs",
    "read_multi_dataset",
    "write_multi_dataset",
]

PathLike = str | os.PathLike

INDEX_FORMAT = "jaxvision3d.synthetic_multi"
_INDEX_VERSION = 1
_REFERENCE = "kitti"


@dataclasses.dataclass(frozen=True)
class MultiDatasetSpec:
    """One dataset of a collection.

    Attributes:
      name: folder name (letters, digits, ``_``, ``-``, ``.``), unique in a collection.
      camera: camera preset (:data:`~jaxvision3d.data.synthetic.rig.PRESETS`, pinhole).
      classes: the labelled classes (a subset of :data:`~jaxvision3d.data.synthetic.CLASSES`).
      is_labeled_3d: 3D boxes (True) or 2D boxes only (False).
    """

    name: str
    camera: str
    classes: tuple[str, ...]
    is_labeled_3d: bool

    def __post_init__(self):
        object.__setattr__(self, "classes", tuple(self.classes))
        if (
            not self.name
            or self.name in (".", "..")
            or not all(c.isalnum() or c in "_-." for c in self.name)
        ):
            raise Jaxvision3dError(f"bad dataset name {self.name!r}")
        if self.camera not in PRESETS or not PRESETS[self.camera].is_pinhole:
            pinhole = sorted(k for k, v in PRESETS.items() if v.is_pinhole)
            raise Jaxvision3dError(
                f"dataset {self.name!r}: camera must be a pinhole preset {pinhole}, "
                f"got {self.camera!r}"
            )
        if not self.classes or len(set(self.classes)) != len(self.classes):
            raise Jaxvision3dError(f"dataset {self.name!r}: classes must be non-empty, unique")
        unknown = [c for c in self.classes if c not in sc.CLASSES]
        if unknown:
            raise Jaxvision3dError(
                f"dataset {self.name!r}: unknown classes {unknown}; the world has {sc.CLASSES}"
            )


#: The default collection (see the module docstring).
DEFAULT_SPECS: tuple[MultiDatasetSpec, ...] = (
    MultiDatasetSpec("kitti_like", "kitti", ("Car", "Pedestrian"), True),
    MultiDatasetSpec("wide_cam", "wide", ("Car",), True),
    MultiDatasetSpec("nusc_like", "nuscenes_front", sc.CLASSES, False),
)


def dataset_seed(seed: int, name: str) -> int:
    """The data-set seed of dataset ``name`` of a collection with ``seed`` (a 32-bit integer)."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode("utf-8"))])
    return int(ss.generate_state(1)[0])


def multi_rigs(
    specs: Sequence[MultiDatasetSpec] = DEFAULT_SPECS,
    *,
    height: int | None = None,
    width: int | None = None,
) -> list[CameraRig]:
    """The rig of each dataset: its preset scaled like ``kitti`` to ``height x width``."""
    ref = PRESETS[_REFERENCE]
    scaled = ref.scaled(height=height, width=width)
    sy, sx = scaled.height / ref.height, scaled.width / ref.width
    rigs = []
    for spec in specs:
        native = PRESETS[spec.camera]
        if height is None and width is None:
            rigs.append(native)
            continue
        h = max(2, round(native.height * sy))
        w = max(2, round(native.width * sx))
        rigs.append(scaled if spec.camera == _REFERENCE else native.scaled(height=h, width=w))
    return rigs


def camera_json(rig: CameraRig) -> dict[str, Any]:
    """The unified-JSON camera object of a pinhole rig's left camera (exact float64 numbers)."""
    wr._require_pinhole(rig, "the unified JSON writer")
    return {"model": "pinhole", "fx": float(rig.fx), "fy": float(rig.fy), "cx": float(rig.cx),
            "cy": float(rig.cy), "skew": 0.0}  # fmt: skip


def _frame(labels: dict, spec: MultiDatasetSpec, rig: CameraRig, i: int, seed: int, depth: bool):
    """The unified ``Frame`` of one rendered frame (imports the JAX-backed reader lazily)."""
    from jaxvision3d.data import unified_json as uj

    names = labels["name"]
    dont_care = names == "DontCare"
    keep = ~dont_care & np.isin(names, list(spec.classes))
    box3d = np.concatenate(
        [labels["location"], labels["dimensions"], labels["rotation_y"][:, None]], axis=1
    )[keep]
    objects = uj.Objects.build(
        names[keep],
        box3d if spec.is_labeled_3d else None,
        labels["bbox"][keep],
        np.clip(labels["truncated"][keep], 0.0, 1.0),
        labels["occluded"][keep],
    )
    name = f"{i:06d}"
    return uj.Frame(
        image=f"image/{name}.png",
        image_size=(rig.height, rig.width),
        camera_params=camera_json(rig),
        objects_3d=objects if spec.is_labeled_3d else uj.Objects.empty(),
        objects_2d=uj.Objects.empty() if spec.is_labeled_3d else objects,
        ignore_2d=labels["bbox"][dont_care].astype(np.float64),
        depth=f"depth/{name}.png" if depth else None,
        depth_type="z" if depth else None,
        meta={
            "camera_preset": spec.camera,
            "mount_height": float(rig.mount_height),
            "seed": int(seed),
            "frame": int(i),
        },
    )


_LABEL_KEYS = ("name", "truncated", "occluded", "bbox", "dimensions", "location", "rotation_y")


def _multi_chunk(job) -> list[dict[str, np.ndarray]]:
    """Renders and writes the images of some frames of one dataset; returns their labels."""
    folder, rig, indices, seed, depth = job
    folder = pathlib.Path(folder)
    out = []
    writer = wr._Writer()
    try:
        for i in indices:
            scene = wr.object_scene(i, seed=seed, rig=rig)
            view = render_view(scene, rig, camera=2)
            labels = object_labels(scene, view, rig)
            writer.submit(wr.write_image, folder / "image" / f"{i:06d}.png", view.image)
            if depth:
                writer.submit(wr.write_depth_png, folder / "depth" / f"{i:06d}.png", view.depth)
            out.append({k: labels[k] for k in _LABEL_KEYS})
    finally:
        writer.close()
    return out


@wr.published("multi")
def write_multi_dataset(
    out: PathLike,
    *,
    num_frames: int,
    seed: int = 0,
    height: int | None = None,
    width: int | None = None,
    specs: Sequence[MultiDatasetSpec] = DEFAULT_SPECS,
    depth: bool = True,
    workers: int = 1,
) -> dict:
    """Writes a collection of unified-JSON datasets (layout and contents: module docstring).

    Args:
      out: output folder, published complete (`writers.published`; ``overwrite=True``
        replaces a folder of other parameters).
      num_frames: frames per dataset, >= 1.
      seed: collection seed (each dataset renders with :func:`dataset_seed` ``(seed, name)``).
      height, width: size of the ``kitti`` preset; the other presets scale by the same factors
        (None: native sizes).
      specs: the datasets (default :data:`DEFAULT_SPECS`); names must be unique.
      depth: also write each frame's dense depth PNG.
      workers: processes rendering in parallel (the output does not depend on it).

    Returns:
      A summary: ``{"datasets": count, "frames": per dataset, "objects": {name: labelled
      objects}}``.
    """
    from jaxvision3d.data import unified_json as uj

    num_frames = wr._check_count("num_frames", num_frames)
    workers = wr._check_count("workers", workers)
    specs = tuple(specs)
    if not specs:
        raise Jaxvision3dError("specs must name at least one dataset")
    if not all(isinstance(s, MultiDatasetSpec) for s in specs):
        raise Jaxvision3dError("specs must be MultiDatasetSpec instances")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise Jaxvision3dError(f"dataset names must be unique, got {names}")
    rigs = multi_rigs(specs, height=height, width=width)
    out = pathlib.Path(out)
    jobs, owners, seeds = [], [], []
    per_dataset = max(1, workers // len(specs))
    for k, (spec, rig) in enumerate(zip(specs, rigs, strict=True)):
        folder = out / spec.name
        for sub in ("image", "depth") if depth else ("image",):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        seeds.append(dataset_seed(seed, spec.name))
        for chunk in np.array_split(np.arange(num_frames), min(per_dataset, num_frames)):
            jobs.append((str(folder), rig, [int(i) for i in chunk], seeds[-1], bool(depth)))
            owners.append(k)
    results = wr._run(_multi_chunk, jobs, workers)
    entries, objects = [], {}
    for k, (spec, rig, ds_seed) in enumerate(zip(specs, rigs, seeds, strict=True)):
        labels = [lab for o, part in zip(owners, results, strict=True) if o == k for lab in part]
        frames = [_frame(lab, spec, rig, i, ds_seed, depth) for i, lab in enumerate(labels)]
        folder = out / spec.name
        dataset = uj.UnifiedDataset(
            classes=spec.classes,
            is_labeled_3d=spec.is_labeled_3d,
            frames=frames,
            name=spec.name,
            base_dir=folder,
        )
        uj.write_unified_json(folder / "dataset.json", dataset)
        count = sum(len(f.objects_3d) + len(f.objects_2d) for f in frames)
        objects[spec.name] = count
        entries.append(
            {
                "name": spec.name,
                "path": f"{spec.name}/dataset.json",
                "camera_preset": spec.camera,
                "image_size": [rig.height, rig.width],
                "camera": camera_json(rig),
                "mount_height": float(rig.mount_height),
                "classes": list(spec.classes),
                "is_labeled_3d": bool(spec.is_labeled_3d),
                "seed": ds_seed,
                "frames": num_frames,
                "objects": count,
            }
        )
    index = {
        "format": INDEX_FORMAT,
        "version": _INDEX_VERSION,
        "seed": int(seed),
        "num_frames": num_frames,
        "datasets": entries,
    }
    (out / "datasets.json").write_text(json.dumps(index, indent=1, allow_nan=False) + "\n")
    return {"datasets": len(specs), "frames": num_frames, "objects": objects}


def read_multi_dataset(out: PathLike) -> dict:
    """Reads a collection written by :func:`write_multi_dataset`.

    Args:
      out: the collection folder (holding ``datasets.json``) or the ``datasets.json`` file.

    Returns:
      ``{name: UnifiedDataset}`` in the order of ``datasets.json``.

    Raises:
      FileFormatError: missing or malformed ``datasets.json``.
      UnifiedJsonError: a malformed dataset file.
    """
    from jaxvision3d.data import unified_json as uj
    from jaxvision3d.errors import FileFormatError

    path = pathlib.Path(out)
    if path.is_dir():
        path = path / "datasets.json"
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"cannot read the collection index: {exc}", path=str(path)) from None
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
        raise FileFormatError(f"not a {INDEX_FORMAT!r} index", path=str(path))
    if index.get("version") != _INDEX_VERSION or not isinstance(index.get("datasets"), list):
        raise FileFormatError("unsupported version or no 'datasets' list", path=str(path))
    out_sets = {}
    for entry in index["datasets"]:
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            raise FileFormatError(f"bad dataset entry {entry!r}", path=str(path))
        dataset = uj.read_unified_json(path.parent / entry["path"])
        out_sets[entry.get("name") or dataset.name] = dataset
    return out_sets
