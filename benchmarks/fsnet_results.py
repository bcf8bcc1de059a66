"""Collect finished FSNet runs into ``benchmarks/results/fsnet_*.json``.

The runs themselves are ordinary experiment commands (each run's workdir keeps its
``config.json`` and ``metrics.json``); this script reads them back so the JSON holds exactly what
the runs printed. Usage::

    # the demo: teacher -> student -> evaluation (README command)
    python -m experiments.fsnet --config=experiments/fsnet.py:demo --workdir=runs/fsnet_demo
    python -m benchmarks.fsnet_results demo runs/fsnet_demo --wall-s 800

    # ablations at equal budget: one workdir per variant, NAME=WORKDIR
    python -m benchmarks.fsnet_results ablation fsnet_ablations_demo \\
        multichannel=runs/fsnet_abl_multichannel sigmoid=runs/fsnet_abl_sigmoid ...

``demo`` writes ``fsnet_demo.json`` with ``abs_rel_unscaled`` (full scale: no median scaling),
``abs_rel_median_scaled``, ``median_ratio`` (mean over images of median(gt) / median(pred)) and
``abs_rel_post_opt_unscaled``, plus the post-optimisation variants and the full metrics.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from benchmarks import common

KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")
VARIANTS = ("depth", "post_opt", "post_opt_2d_slic", "post_opt_lambda0_0", "post_opt_lambda2_0")


def read_run(workdir: pathlib.Path) -> tuple[dict, dict]:
    metrics = json.loads((workdir / "metrics.json").read_text())
    config = json.loads((workdir / "config.json").read_text())
    return metrics, config


def summary(metrics: dict) -> dict:
    """Rounded headline metrics of every evaluation a run reports (depth, post-optimisation
    variants, fisheye radial distance, the real KITTI-360 frame)."""
    out = {}
    for v in (*VARIANTS, "radial", "kitti360_real"):
        if f"{v}/abs_rel" not in metrics:
            continue
        out[v] = {k: round(metrics[f"{v}/{k}"], 4) for k in KEYS}
        out[v]["abs_rel_median_scaled"] = round(metrics[f"{v}/abs_rel_median_scaled"], 4)
        out[v]["median_ratio"] = round(metrics[f"{v}/median_ratio"], 4)
    return out


def demo(args) -> None:
    wd = pathlib.Path(args.workdir)
    metrics, config = read_run(wd)
    payload = {
        "run_command": f"python -m experiments.{args.module} --config=experiments/"
        f"{args.module}.py:{config['preset']} --workdir={wd}",
        "wall_s": args.wall_s,
        "wall_s_note": args.note,
        "data": {k: config["data"][k] for k in ("kind", "camera", "render_size", "input_size")}
        | {
            "train": f"{config['data']['num_sequences']} sequences x "
            f"{config['data']['frames_per_sequence']} frames",
            "val": f"{config['data']['val_sequences_count']} sequences x "
            f"{config['data']['val_frames_per_sequence']} frames",
        },
        "model": config["model"],
        "steps": {
            "teacher": config["train"]["teacher_steps"],
            "student": config["train"]["student_steps"],
        },
        "evaluated": config["eval"]["model"],
        "abs_rel_unscaled": round(metrics["depth/abs_rel"], 4),
        "abs_rel_median_scaled": round(metrics["depth/abs_rel_median_scaled"], 4),
        "median_ratio": round(metrics["depth/median_ratio"], 4),
        "abs_rel_post_opt_unscaled": round(metrics.get("post_opt/abs_rel", float("nan")), 4),
        "post_opt_ms_per_image": metrics.get("post_opt/ms_per_image"),
        "summary": summary(metrics),
        "targets": {"median_ratio": [0.95, 1.05]},
    }
    print(common.write_result(args.name, payload))


def ablation(args) -> None:
    rows = {}
    for item in args.runs:
        name, _, path = item.partition("=")
        metrics, config = read_run(pathlib.Path(path))
        rows[name] = {
            "workdir": path,
            "model": {k: config["model"][k] for k in ("head", "num_bins", "d_max")},
            "motion_mask": config["loss"]["motion_mask"],
            "evaluated": metrics.get("eval/model"),
            "steps": config["train"]["teacher_steps"],
            **summary(metrics),
        }
    print(common.write_result(args.name, {"note": args.note, "runs": rows}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    d = sub.add_parser("demo")
    d.add_argument("workdir")
    d.add_argument("--name", default="fsnet_demo")
    d.add_argument("--module", default="fsnet")
    d.add_argument("--wall-s", type=float, default=None)
    d.add_argument("--note", default="")
    d.set_defaults(fn=demo)
    a = sub.add_parser("ablation")
    a.add_argument("name")
    a.add_argument("runs", nargs="+", help="NAME=WORKDIR")
    a.add_argument("--note", default="")
    a.set_defaults(fn=ablation)
    args = parser.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
