"""Differentiable geometry: pure jnp, written for one example and batched with ``jax.vmap``.

Conventions: camera frame x right, y down, z forward (KITTI); pixel coordinates ``(u, v)`` with pixel
centres at integers (never normalised [-1, 1] grids); frame-explicit names (``T_tgt_src`` maps points
from the source frame into the target frame); metres, pixels and radians.
"""
