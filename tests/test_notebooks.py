"""The notebooks run top to bottom at a small setting (their code cells, in order, in-process)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")

NB = Path(__file__).resolve().parents[1] / "notebooks"


def _run(name: str, env: dict[str, str]) -> dict:
    nb = json.loads((NB / name).read_text())
    code = "\n\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        ns: dict = {"__name__": "__main__"}
        exec(compile(code, str(NB / name), "exec"), ns)  # noqa: S102
        return ns
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def test_paper_simulation_notebook_runs():
    ns = _run("paper_simulation.ipynb", {"JAXNAV_NB_RUNS": "1", "JAXNAV_NB_DURATION": "110"})
    stats = ns["stats"]
    # one loop update at 107.5 s; the trifocal filter beats INS only at the end
    tri = stats[("loop", "trifocal")].summary()
    ins = stats[("loop", "ins")].summary()
    assert len(tri["loop_updates"]) >= 1
    assert tri["final_position_error_m"] < ins["final_position_error_m"]


def test_noise_tuning_notebook_runs():
    """Same data shapes and optimizer settings as tests/test_tune.py's recovery test (so the
    compiled step is shared); 2 held-out runs; the EuRoC part with 5 steps."""
    from .conftest import require_data

    require_data()
    ns = _run("noise_tuning.ipynb", {"JAXNAV_NB_HELD_OUT": "2", "JAXNAV_NB_EUROC_STEPS": "5"})
    assert ns["res"].skipped == []
    assert abs(np.log(ns["ratio"]["pixel_sigma_px"])) < np.log(1.25)
    rows = ns["rows"]
    assert rows["tuned"]["nees_mean"] > rows["initial (5x)"]["nees_mean"]  # less conservative than the start
    # real IMU: every step finite, and the NLL raises the datasheet's IMU densities (Adam moves
    # each log-σ by about the learning rate per step, here in the direction of larger noise)
    eu = ns["res_euroc"]
    assert eu.skipped == [] and eu.loss[-1] < eu.loss[0]
    assert float(eu.final.log_accel_noise) > float(ns["sheet"].log_accel_noise)
    assert all(np.isfinite(v["tuned"][0]) for v in ns["euroc_rows"].values())


def test_real_data_notebook_runs():
    """1LoopDown and EuRoC at the shapes of tests/test_pipeline.py (compiles shared): the
    vision-aided filters beat INS only by the factors that test argues (trifocal 20x, three-view
    5x on 1LoopDown; 3x on EuRoC with synthetic features and 4x with the real EqVIO tracks)."""
    from .conftest import require_data

    require_data()
    ns = _run("real_data.ipynb", {})
    ate = ns["ate"]
    assert ate["trifocal"] * 20 < ate["ins"] and ate["threeview"] * 5 < ate["ins"]
    rows = ns["rows"]
    assert rows["EuRoC V1_01, synthetic"]["trifocal"] * 3 < rows["EuRoC V1_01, synthetic"]["ins"]
    assert rows["EqVIO V1_01, real tracks"]["trifocal"] * 4 < rows["EqVIO V1_01, real tracks"]["ins"]
