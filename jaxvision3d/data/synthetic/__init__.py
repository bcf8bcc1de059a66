"""Procedural driving world, written in the KITTI object and KITTI odometry layouts.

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
         --vo-points P --vo-noise E]

Presets (``--camera``): ``kitti`` (default), ``nuscenes_front``, ``wide``, ``kitti360_fisheye``
(sequences only); ``--height``/``--width`` scale them (one alone keeps the aspect ratio). The
output is a deterministic function of the seed, whatever the number of workers. Object frames
are independent scenes (each with its own lighting); a sequence is one scene with one lighting,
an ego car driving its lane and road users moving on their own.

Python::

    from jaxvision3d.data import synthetic
    rig = synthetic.camera_preset("kitti", height=192, width=640)
    synthetic.write_object_dataset("/tmp/kitti_syn", num_frames=100, seed=0, rig=rig)
    frame = synthetic.render_object_frame(0, seed=0, rig=rig)  # the same frame, in memory

Modules: :mod:`.rig` (camera presets), :mod:`.road`, :mod:`.scene` (world generation and
motion), :mod:`.render` (ray casting and shading), :mod:`.labels` (KITTI labels), :mod:`.writers`
(file layouts, encodings), :mod:`.noise` (anti-aliased procedural textures).
"""

from jaxvision3d.data.synthetic.labels import OCCLUSION_THRESHOLDS, object_labels, truncation
from jaxvision3d.data.synthetic.render import View, camera_pose, render_view
from jaxvision3d.data.synthetic.rig import PRESETS, CameraRig, camera_preset
from jaxvision3d.data.synthetic.scene import (
    CLASS_DIMS,
    CLASSES,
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
    format_label_lines,
    object_scene,
    read_depth_png,
    render_object_frame,
    sequence_scene,
    velodyne_points,
    vo_depth,
    write_depth_png,
    write_object_dataset,
    write_sequence_dataset,
)

KINDS = ("object", "sequence")

__all__ = [
    "CLASSES",
    "CLASS_DIMS",
    "KINDS",
    "OCCLUSION_THRESHOLDS",
    "PRESETS",
    "TR_IMU_TO_VELO",
    "TR_VELO_TO_CAM",
    "CameraRig",
    "Lighting",
    "ObjectFrame",
    "Scene",
    "View",
    "calib_object_text",
    "calib_odometry_text",
    "camera_pose",
    "camera_preset",
    "depth_to_png16",
    "format_label_lines",
    "generate_scene",
    "object_labels",
    "object_parts",
    "object_scene",
    "read_depth_png",
    "render_object_frame",
    "render_view",
    "sequence_scene",
    "truncation",
    "velodyne_points",
    "vo_depth",
    "write_depth_png",
    "write_object_dataset",
    "write_sequence_dataset",
]
