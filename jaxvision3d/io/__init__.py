"""One I/O layer: images, uint16 depth / disparity PNGs with an explicit scale, atomic writes,
cache keys.

Every reader and writer of the library goes through these functions, so that a missing or
malformed file raises the same typed `jaxvision3d.errors.FileFormatError` naming the path, and a
killed process never leaves a half-written file behind (``atomic_write``: a temporary file in
the same folder, then ``os.replace``).

* `read_image`: PNG / JPEG as ``(H, W, 3)`` uint8 RGB (grey images as ``(H, W, 1)`` with
  ``channels=None``); 16-bit or other non-8-bit images are rejected, not converted.
* `read_png16` / `write_png16`: single-channel uint16 PNGs holding ``value * scale`` (KITTI
  depth: scale 256, 0 = no measurement; disparity targets: scale 16). Writing rounds to the
  nearest count and rejects values that do not fit, or, with ``rounding="devkit"``, follows the
  KITTI depth devkit (truncation, a valid pixel never 0, clipping at 65535).
* `read_depth_png` / `write_depth_png`: the same with the KITTI depth scale 256 as default.
* `atomic_write`, `atomic_write_bytes`, `atomic_write_text`, `atomic_savez`; `staged_directory`
  builds a whole folder (a data set) under a temporary name and publishes it complete, with a
  manifest (`read_manifest`), or not at all.
* `cache_key`: a short SHA-256 digest of a JSON-able description, for cache file names.
"""

from jaxvision3d.io.cache import array_digest, cache_key
from jaxvision3d.io.files import (
    MANIFEST,
    atomic_savez,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    read_manifest,
    staged_directory,
)
from jaxvision3d.io.images import (
    KITTI_DEPTH_SCALE,
    encode_png,
    read_depth_png,
    read_image,
    read_png16,
    write_depth_png,
    write_image,
    write_png16,
)

__all__ = [
    "KITTI_DEPTH_SCALE",
    "MANIFEST",
    "read_manifest",
    "staged_directory",
    "array_digest",
    "atomic_savez",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "cache_key",
    "encode_png",
    "read_depth_png",
    "read_image",
    "read_png16",
    "write_depth_png",
    "write_image",
    "write_png16",
]
