"""Cache keys: short, stable digests of what a cached result depends on."""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np


def cache_key(payload: Any, *, length: int = 16) -> str:
    """``length`` hex digits of the SHA-256 of ``payload`` as canonical JSON.

    ``payload`` is anything ``json.dumps`` takes (dict keys are sorted; other objects, paths for
    instance, enter through ``str``). Put everything the cached value depends on into it,
    including a format version, so that a change of any of them names a new file.
    """
    if not 4 <= length <= 64:
        raise ValueError(f"length must be in [4, 64], got {length}")
    text = json.dumps(payload, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def array_digest(array) -> str:
    """SHA-256 hex digest of an array's dtype, shape and bytes (C order)."""
    a = np.ascontiguousarray(array)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()
