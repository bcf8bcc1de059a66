"""Command line: ``python -m jaxvision3d.data.synthetic {object,sequence,multi} --out DIR ...``.

See :mod:`jaxvision3d.data.synthetic` for the layouts. Examples::

    python -m jaxvision3d.data.synthetic object --out data/kitti_syn --num-frames 200 --seed 0 \\
        --height 288 --width 1280
    python -m jaxvision3d.data.synthetic sequence --out data/odometry_syn --num-frames 300 \\
        --num-sequences 2 --height 192 --width 640
    python -m jaxvision3d.data.synthetic sequence --out data/fisheye_syn --num-frames 100 \\
        --camera kitti360_fisheye --height 352 --width 352 --crossing
    python -m jaxvision3d.data.synthetic multi --out data/multi_syn --num-frames 100 --seed 0 \\
        --height 192 --width 640
"""

from __future__ import annotations

import argparse
import sys
import time

from jaxvision3d.data.synthetic.multi import DEFAULT_SPECS, multi_rigs, write_multi_dataset
from jaxvision3d.data.synthetic.rig import PRESETS, camera_preset
from jaxvision3d.data.synthetic.writers import write_object_dataset, write_sequence_dataset
from jaxvision3d.errors import Jaxvision3dError


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _size(text: str) -> int:
    value = _positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"image sizes must be >= 2 pixels, got {value}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m jaxvision3d.data.synthetic",
        description="Render the procedural driving world in the KITTI object or odometry layout, "
        "or as several unified-JSON datasets with different cameras and label sets (multi).",
    )
    parser.add_argument(
        "kind", choices=("object", "sequence", "multi"), help="which layout to write"
    )
    parser.add_argument(
        "--out",
        required=True,
        help="output folder: written under a temporary name and published complete; a folder "
        "holding a data set of other parameters is refused unless --overwrite",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing folder at --out"
    )
    parser.add_argument(
        "--num-frames",
        type=_positive_int,
        required=True,
        help="frames (object), frames per sequence (sequence) or per dataset (multi)",
    )
    parser.add_argument("--seed", type=int, default=0, help="data-set seed (default 0)")
    parser.add_argument(
        "--camera",
        choices=sorted(PRESETS),
        default=None,
        help="camera preset (default kitti; not for multi, whose datasets have their own)",
    )
    parser.add_argument("--height", type=_size, default=None, help="image height (default: native)")
    parser.add_argument("--width", type=_size, default=None, help="image width (default: native)")
    parser.add_argument("--workers", type=_positive_int, default=1, help="rendering processes")
    g = parser.add_argument_group("object")
    g.add_argument("--val-fraction", type=_fraction, default=0.5, help="share of frames in val.txt")
    g.add_argument("--no-velodyne", action="store_true", help="do not write velodyne/*.bin")
    g = parser.add_argument_group("sequence")
    g.add_argument("--num-sequences", type=_positive_int, default=1, help="number of sequences")
    g.add_argument("--fps", type=_non_negative_float, default=10.0, help="frame rate (Hz)")
    g.add_argument(
        "--vo-points", type=_non_negative_int, default=500, help="sparse VO depths per frame"
    )
    g.add_argument(
        "--vo-noise",
        type=_non_negative_float,
        default=0.05,
        help="multiplicative log-normal noise of the VO depths",
    )
    g.add_argument(
        "--crossing",
        action="store_true",
        help="also road users moving across the road (lane changes, crossing pedestrians and "
        "cyclists), whose flow leaves the epipolar lines",
    )
    g.add_argument(
        "--no-ego-mask",
        action="store_true",
        help="fisheye: no ego-vehicle body in the images and no calibration/ego_mask_image_0X.png",
    )
    g = parser.add_argument_group("multi")
    g.add_argument("--no-depth", action="store_true", help="do not write depth/*.png")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _generate(parser, args)
    except Jaxvision3dError as e:  # bad output folder, parameters: one line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: nothing written to {args.out}", file=sys.stderr)
        return 130


def _generate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.kind == "sequence" and args.fps <= 0:
        parser.error("--fps must be > 0")
    if args.camera == "kitti360_fisheye" and args.kind == "object":
        parser.error("the object layout needs a pinhole camera; kitti360_fisheye is a fisheye")
    if args.kind == "multi" and args.camera is not None:
        parser.error("multi renders each dataset with its own camera preset; drop --camera")
    start = time.perf_counter()
    if args.kind == "multi":
        summary = write_multi_dataset(
            args.out,
            num_frames=args.num_frames,
            seed=args.seed,
            height=args.height,
            width=args.width,
            depth=not args.no_depth,
            workers=args.workers,
            overwrite=args.overwrite,
        )
        rigs = multi_rigs(DEFAULT_SPECS, height=args.height, width=args.width)
        sizes = ", ".join(
            f"{s.name} {r.height}x{r.width}" for s, r in zip(DEFAULT_SPECS, rigs, strict=True)
        )
        elapsed = time.perf_counter() - start
        print(f"multi: {summary} ({sizes}) -> {args.out} in {elapsed:.1f} s", file=sys.stderr)
        return 0
    rig = camera_preset(args.camera or "kitti", height=args.height, width=args.width)
    if args.kind == "object":
        summary = write_object_dataset(
            args.out,
            num_frames=args.num_frames,
            seed=args.seed,
            rig=rig,
            val_fraction=args.val_fraction,
            velodyne=not args.no_velodyne,
            workers=args.workers,
            overwrite=args.overwrite,
        )
    else:
        summary = write_sequence_dataset(
            args.out,
            num_frames=args.num_frames,
            seed=args.seed,
            rig=rig,
            num_sequences=args.num_sequences,
            fps=args.fps,
            vo_points=args.vo_points,
            vo_noise=args.vo_noise,
            workers=args.workers,
            crossing=args.crossing,
            ego_mask=not args.no_ego_mask,
            overwrite=args.overwrite,
        )
    elapsed = time.perf_counter() - start
    print(
        f"{args.kind}: {summary} at {rig.height}x{rig.width} ({rig.name}) -> {args.out} "
        f"in {elapsed:.1f} s",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
