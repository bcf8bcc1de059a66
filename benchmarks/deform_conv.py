"""Speed of the pure-JAX DCNv2 (`jaxvision3d.models.deform_conv`) against a plain 3x3 conv.

The shapes are the three deformable layers of the GAC U-Net decoder (reference widths) for a
352x1216 KITTI crop: each ``DoubleConv`` ends with a 3x3 DCNv2 from its mid width (= its input
width) to its output width, at the resolution after the x2 upsampling:

* ``up0``: 1/16 (22x76), 768 -> 256 channels (512 + 256 concatenated);
* ``up1``: 1/8 (44x152), 384 -> 64 (256 + 128);
* ``up2``: 1/4 (88x304), 128 -> 64 (64 + 64).

Forward and forward + backward (gradients of a sum w.r.t. input, offsets, mask and kernel; the
plain conv: input and kernel), jitted, median of repeats. Run::

    python -m benchmarks.deform_conv [--repeats 5] [--batch 1]

and it writes ``benchmarks/results/deform_conv.json`` (with the load average: the CPU may be
shared).
"""

from __future__ import annotations

import argparse
import os

import jax

from benchmarks import common
from jaxvision3d.models import deform_conv as D

SHAPES = {  # name: (H, W, C_in, C_out) at a 352x1216 input
    "up0_1/16": (22, 76, 768, 256),
    "up1_1/8": (44, 152, 384, 64),
    "up2_1/4": (88, 304, 128, 64),
}


def _plain(x, k):
    return jax.lax.conv_general_dilated(
        x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def _deform(x, o, m, k):
    return D.deform_conv2d(x, o, m, k, padding=1)


def bench(batch: int, repeats: int) -> dict:
    results = {}
    for name, (H, W, cin, cout) in SHAPES.items():
        results[name] = _bench_shape(name, batch, H, W, cin, cout, repeats)
    return results


def _bench_shape(name, batch, H, W, cin, cout, repeats) -> dict:
    keys = jax.random.split(jax.random.key(0), 4)
    x = jax.random.normal(keys[0], (batch, H, W, cin))
    o = jax.random.uniform(keys[1], (batch, H, W, 18), minval=-2, maxval=2)
    m = jax.random.uniform(keys[2], (batch, H, W, 9))
    k = jax.random.normal(keys[3], (3, 3, cin, cout)) * 0.05
    plain_f = jax.jit(_plain)
    deform_f = jax.jit(_deform)
    plain_g = jax.jit(jax.grad(lambda x, k: _plain(x, k).sum(), argnums=(0, 1)))
    deform_g = jax.jit(jax.grad(lambda x, o, m, k: _deform(x, o, m, k).sum(), argnums=(0, 1, 2, 3)))
    row = {
        "input": [batch, H, W, cin],
        "output_channels": cout,
        "plain_fwd": common.time_fn(lambda: plain_f(x, k).block_until_ready(), repeats=repeats),
        "deform_fwd": common.time_fn(
            lambda: deform_f(x, o, m, k).block_until_ready(), repeats=repeats
        ),
        "plain_fwd_bwd": common.time_fn(
            lambda: jax.block_until_ready(plain_g(x, k)), repeats=repeats
        ),
        "deform_fwd_bwd": common.time_fn(
            lambda: jax.block_until_ready(deform_g(x, o, m, k)), repeats=repeats
        ),
    }
    row["deform_over_plain_fwd"] = row["deform_fwd"]["median_s"] / row["plain_fwd"]["median_s"]
    row["deform_over_plain_fwd_bwd"] = (
        row["deform_fwd_bwd"]["median_s"] / row["plain_fwd_bwd"]["median_s"]
    )
    print(
        f"{name:10s} {str(row['input']):22s} fwd plain"
        f" {row['plain_fwd']['median_s'] * 1e3:8.1f}"
        f" ms  deform {row['deform_fwd']['median_s'] * 1e3:8.1f} ms | fwd+bwd plain"
        f" {row['plain_fwd_bwd']['median_s'] * 1e3:8.1f} ms  deform"
        f" {row['deform_fwd_bwd']['median_s'] * 1e3:8.1f} ms",
        flush=True,
    )
    return row


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--name", default="deform_conv")
    args = p.parse_args(argv)
    load_before = os.getloadavg()
    results = bench(args.batch, args.repeats)
    path = common.write_result(
        args.name,
        {
            "what": "pure-JAX DCNv2 3x3 vs plain 3x3 conv at the GAC U-Net decoder's shapes "
            "(352x1216 input), jitted, median of repeats",
            "loadavg_before": list(load_before),
            "loadavg_after": list(os.getloadavg()),
            "results": results,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
