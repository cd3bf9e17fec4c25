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

#: XLA's LLVM back end at optimization level 0, for the subprocesses of the tests whose cost is
#: compiling ``jax.grad`` of the whole filter (the tuning commands, the gradient checks, the
#: tuning notebook): measured 59 → 41 s for the finite-difference gradient check, while a
#: run-time-bound test gets slower (test_filter_consistency.py: 112 → 162 s), so only those.
#: The arithmetic is the same program; the assertions' tolerances come from the math, far
#: above the rounding-level differences of the generated code.
COMPILE_BOUND_XLA_FLAG = "--xla_backend_optimization_level=0"


def compile_bound_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) for a compile-bound subprocess: OpenBLAS on one
    thread and :data:`COMPILE_BOUND_XLA_FLAG` added to ``XLA_FLAGS``."""
    env = dict(os.environ if env is None else env)
    env["OPENBLAS_NUM_THREADS"] = "1"
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {COMPILE_BOUND_XLA_FLAG}".strip()
    return env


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


#: the test files by their measured cold cost on 2 cores, heaviest first (README, "Tests"):
#: ``-n 2 --dist loadfile`` hands whole files to the workers in collection order, so the long
#: files start first and the short ones fill in at the end (longest-processing-time-first
#: scheduling) instead of the alphabetical order leaving the heaviest for last
HEAVY_FIRST = (
    "test_tune_cli.py", "test_tune.py", "test_tune_gradients.py", "test_filter_consistency.py", "test_batch.py",
    "test_loop_anchors.py", "test_linearization.py", "test_constraints.py", "test_run_e2e.py", "test_pipeline.py",
    "test_smooth.py", "test_analytic.py", "test_validate.py", "test_notebooks.py", "test_iekf.py", "test_cli.py",
)  # fmt: skip


def pytest_configure(config: pytest.Config) -> None:
    """Keep :data:`HEAVY_FIRST`'s order under pytest-xdist: its ``loadscope``/``loadfile``
    scheduler otherwise re-sorts the files by their number of tests (``--loadscope-reorder``,
    on by default), which puts the few long tuning tests last."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Order the collected tests by :data:`HEAVY_FIRST` (a stable sort: within a file, and
    among the files not listed, which come after, the order stays as collected)."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(Path(str(it.fspath)).name, len(HEAVY_FIRST)))
