"""Test-wide settings: CPU only, light compilation, float64 available on demand."""

from __future__ import annotations

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402
import pytest  # noqa: E402

# Tests use tiny shapes: optimising the compiled programs costs more than it saves.
jax.config.update("jax_disable_most_optimizations", True)

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> pathlib.Path:
    """The project's shared folder (real data, fixtures); skips when absent."""
    if not SHARED.is_dir():
        pytest.skip(f"shared folder not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def data_dir(shared_dir) -> pathlib.Path:
    return shared_dir / "data"


@pytest.fixture(scope="session")
def testdata_dir(shared_dir) -> pathlib.Path:
    return shared_dir / "testdata"
