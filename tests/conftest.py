"""Test configuration: float64 on, shared fixtures, and the real-data rule.

A test that needs ``../shared/data`` (or ``$JAXNAV_DATA``) skips when the folder is absent,
except under ``CI=true``, where it fails: CI always has the data.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# float64, single-threaded XLA:CPU Eigen (its pool can wedge on large vmapped scans) and the
# persistent compilation cache shared by the pytest-xdist workers and every subprocess the
# tests start ($JAXNAV_CACHE_DIR, default ~/.cache/jaxnav/xla; "off" disables it)
from jaxnav.jax_setup import configure_jax, worker_cores

# each pytest-xdist worker on its own core, as jaxnav's own worker pools do (jax_setup:
# XLA:CPU sizes its thread pool by the affinity, and two unpinned processes slow each other)
_xdist = os.environ.get("PYTEST_XDIST_WORKER", "")
_cores = worker_cores(int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)) if _xdist.startswith("gw") else None
if _cores:
    os.sched_setaffinity(0, {_cores[int(_xdist[2:]) % len(_cores)]})
configure_jax()

# CI replays the same examples every run; local runs keep exploring new ones
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI", "").lower() == "true":
    settings.load_profile("ci")

from jaxnav.datasets import DataError, data_root  # noqa: E402
from jaxnav.sim import build_world, get_preset, world_arrays  # noqa: E402


def require_data(sub: str = "") -> Path:
    """The data folder (or a sub-path of it); skip, or fail in CI, when it is missing."""
    try:
        root = data_root()
    except DataError as e:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"real data required in CI: {e}")
        pytest.skip(str(e))
    path = root / sub
    if not path.exists():
        msg = f"real data not found: {path}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def short_world():
    """paper-loop geometry, 12 s (no loop closure), shared by many tests."""
    cfg = get_preset("paper-loop").replace(duration=12.0)
    w = build_world(cfg)
    return w, world_arrays(w)


@pytest.fixture(scope="session")
def full_world():
    """The whole 215 s paper-loop world (built once, about 3 s)."""
    w = build_world(get_preset("paper-loop"))
    return w, world_arrays(w)
