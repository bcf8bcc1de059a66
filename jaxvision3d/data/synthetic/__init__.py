"""Procedural driving world, written in the KITTI object and odometry layouts and unified JSON.

Every experiment of the library runs on a fresh machine without any download: this package
generates driving scenes (a curving road with lanes, markings, kerbs and sidewalks; buildings,
walls, poles and trees; cars, vans, pedestrians and cyclists that park, drive and walk), renders
them by vectorised ray casting with exact geometry (depth, 3D boxes, occlusion, truncation) and
writes them where the real data sets keep theirs, so the ordinary readers
(:mod:`jaxvision3d.data.kitti`, :mod:`jaxvision3d.data.kitti_odometry`) load them.

Command line::

    python -m jaxvision3d.data.synthetic object   --out DIR --num-frames N --seed S \\
        [--height H --width W --camera PRESET --workers K --val-fraction F --no-velodyne]
    python -m jaxvision3d.data.synthetic sequence --out DIR --num-frames N --seed S \\
        [--height H --width W --camera PRESET --workers K --num-sequences Q --fps R \\
         --vo-points P --vo-noise E --crossing --no-ego-mask]
    python -m jaxvision3d.data.synthetic multi    --out DIR --num-frames N --seed S \\
        [--height H --width W --workers K --no-depth]

Presets (``--camera``): ``kitti`` (default), ``nuscenes_front``, ``wide``, ``kitti360_fisheye``
(sequences only); ``--height``/``--width`` scale them (one alone keeps the aspect ratio). The
output is a deterministic function of the seed, whatever the number of workers. Object frames
are independent scenes (each with its own lighting); a sequence is one scene with one lighting,
an ego car driving its lane and road users moving on their own: along the road, and with
``--crossing`` (``crossing=True``) also across it (cars changing lanes, pedestrians and cyclists
crossing the road), so that some independent motion leaves the epipolar lines of the ego motion
(what epipolar motion masks detect). Fisheye sequences (``kitti360_fisheye``) show the ego car's
body at the image bottom like KITTI-360's: painted the same in every frame, with depth 0, and
masked in ``DIR/calibration/ego_mask_image_02.png`` / ``ego_mask_image_03.png`` (uint8, 255 =
usable pixel, 0 = ego vehicle or outside the image circle; read by
:func:`jaxvision3d.data.kitti360.read_mask`; ``--no-ego-mask`` / ``ego_mask=False`` leaves both
out).

``multi`` writes a collection of small datasets for joint-dataset, camera-aware training
(thesis chapter 4), each with its own camera preset and labelled classes, in the unified JSON
format (:mod:`jaxvision3d.data.unified_json`; details in :mod:`.multi`)::

    DIR/datasets.json                 index: name, path, camera, classes, is_labeled_3d per dataset
    DIR/kitti_like/dataset.json       kitti preset, 3D boxes of Car and Pedestrian
    DIR/wide_cam/dataset.json         wide preset (short focal, 1.5 m), 3D boxes of Car
    DIR/nusc_like/dataset.json        nuscenes_front preset, 2D boxes only of every class
    DIR/<name>/image/NNNNNN.png, DIR/<name>/depth/NNNNNN.png

There ``--height``/``--width`` size the ``kitti`` preset and the other presets scale by the same
factors from their native sizes; each dataset renders different scenes (seed
``dataset_seed(S, name)``), the output a deterministic function of ``S``.

Python::

    from jaxvision3d.data import synthetic
    rig = synthetic.camera_preset("kitti", height=192, width=640)
    synthetic.write_object_dataset("/tmp/kitti_syn", num_frames=100, seed=0, rig=rig)
    synthetic.write_sequence_dataset("/tmp/odo_syn", num_frames=50, rig=rig, crossing=True)
    frame = synthetic.render_object_frame(0, seed=0, rig=rig)  # the same frame, in memory
    synthetic.write_multi_dataset("/tmp/multi_syn", num_frames=50, seed=0, height=96, width=320)
    datasets = synthetic.read_multi_dataset("/tmp/multi_syn")  # {name: UnifiedDataset}

Modules: :mod:`.rig` (camera presets), :mod:`.road`, :mod:`.scene` (world generation and
motion), :mod:`.render` (ray casting and shading), :mod:`.labels` (KITTI labels), :mod:`.writers`
(file layouts, encodings), :mod:`.multi` (unified-JSON collections), :mod:`.noise`
(anti-aliased procedural textures).
"""

from jaxvision3d.data.synthetic.labels import OCCLUSION_THRESHOLDS, object_labels, truncation
from jaxvision3d.data.synthetic.multi import (
    DEFAULT_SPECS,
    MultiDatasetSpec,
    dataset_seed,
    multi_rigs,
    read_multi_dataset,
    write_multi_dataset,
)
from jaxvision3d.data.synthetic.render import View, camera_pose, render_view
from jaxvision3d.data.synthetic.rig import PRESETS, CameraRig, camera_preset
from jaxvision3d.data.synthetic.scene import (
    CLASS_DIMS,
    CLASSES,
    LateralMotion,
    Lighting,
    Scene,
    generate_scene,
    object_parts,
)
from jaxvision3d.data.synthetic.writers import (
    TR_IMU_TO_VELO,
    TR_VELO_TO_CAM,
    ObjectFrame,
    calib_object_text,
    calib_odometry_text,
    depth_to_png16,
    ego_mask,
    ego_vehicle_region,
    format_label_lines,
    is_complete,
    object_scene,
    paint_ego_vehicle,
    read_depth_png,
    render_object_frame,
    sequence_scene,
    velodyne_points,
    vo_depth,
    write_depth_png,
    write_object_dataset,
    write_sequence_dataset,
)

KINDS = ("object", "sequence", "multi")

__all__ = [
    "CLASSES",
    "CLASS_DIMS",
    "DEFAULT_SPECS",
    "KINDS",
    "OCCLUSION_THRESHOLDS",
    "PRESETS",
    "TR_IMU_TO_VELO",
    "TR_VELO_TO_CAM",
    "CameraRig",
    "LateralMotion",
    "Lighting",
    "MultiDatasetSpec",
    "ObjectFrame",
    "Scene",
    "View",
    "calib_object_text",
    "calib_odometry_text",
    "camera_pose",
    "camera_preset",
    "dataset_seed",
    "depth_to_png16",
    "ego_mask",
    "ego_vehicle_region",
    "format_label_lines",
    "generate_scene",
    "is_complete",
    "multi_rigs",
    "object_labels",
    "object_parts",
    "object_scene",
    "paint_ego_vehicle",
    "read_depth_png",
    "read_multi_dataset",
    "render_object_frame",
    "render_view",
    "sequence_scene",
    "truncation",
    "velodyne_points",
    "vo_depth",
    "write_depth_png",
    "write_multi_dataset",
    "write_object_dataset",
    "write_sequence_dataset",
]
