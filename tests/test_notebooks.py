"""The notebooks run top to bottom at a small setting (their code cells, in order; in-process,
except the tuning notebook, see its test)."""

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
    # the two methods the assertions need (the other two compile 4 more filter programs;
    # they run in tests/test_cli.py and tests/test_filter_consistency.py)
    ns = _run("paper_simulation.ipynb", {"JAXNAV_NB_RUNS": "1", "JAXNAV_NB_DURATION": "110",
                                         "JAXNAV_NB_METHODS": "ins,trifocal"})  # fmt: skip
    stats = ns["stats"]
    # one loop update at 107.5 s; the trifocal filter beats INS only at the end
    tri = stats[("loop", "trifocal")].summary()
    ins = stats[("loop", "ins")].summary()
    assert len(tri["loop_updates"]) >= 1
    assert tri["final_position_error_m"] < ins["final_position_error_m"]


_NB_STEPS = 8  # Adam steps of the notebook's simulated tuning (lr 0.15) in the test
_TUNING_SUMMARY = """
import json, numpy as np
from jaxnav.jax_setup import configure_jax
configure_jax()  # float64 and the shared compilation cache, as in conftest.py
from tests.test_notebooks import _run
ns = _run("noise_tuning.ipynb", {"JAXNAV_NB_RUNS": "1", "JAXNAV_NB_DURATION": "6", "JAXNAV_NB_STEPS": "@STEPS@",
                                 "JAXNAV_NB_HELD_OUT": "1", "JAXNAV_NB_EUROC_STEPS": "3",
                                 "JAXNAV_NB_EUROC_KEYFRAMES": "40"})
eu = ns["res_euroc"]
print("RESULT " + json.dumps({
    "skipped": ns["res"].skipped, "ratio_px": ns["ratio"]["pixel_sigma_px"],
    "nees_tuned": ns["rows"]["tuned"]["nees_mean"], "nees_initial": ns["rows"]["initial (5x)"]["nees_mean"],
    "eu_skipped": eu.skipped, "eu_loss": [float(eu.loss[0]), float(eu.loss[-1])],
    "eu_accel": [float(eu.final.log_accel_noise), float(ns["sheet"].log_accel_noise)],
    "eu_finite": bool(all(np.isfinite(v["tuned"][0]) for v in ns["euroc_rows"].values())),
}))
""".replace("@STEPS@", str(_NB_STEPS))


def test_noise_tuning_notebook_runs():
    """The tuning notebook at its smallest setting (1 run of 6 s, 8 Adam steps, 1 held-out run,
    3 EuRoC steps over 8 s segments), in a fresh process: its gradient programs are among the
    largest XLA:CPU compiles of the suite, and compiling them late in one long pytest process
    segfaulted XLA in CI (they pass alone).  Recovery itself is asserted by
    ``tests/test_tune.py``'s recovery test; here, that the notebook runs through and that every
    step goes the right way: Adam moves each log-σ by up to the learning rate per step, so 8
    steps from 5× must bring the pixel σ at least halfway along that path (ln 5 − ½·8·0.15)."""
    import subprocess
    import sys

    from .conftest import require_data

    require_data()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", _TUNING_SUMMARY], cwd=NB.parent, env=env, capture_output=True,
                       text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    assert res["skipped"] == []
    assert abs(np.log(res["ratio_px"])) < np.log(5.0) - 0.5 * _NB_STEPS * 0.15
    assert res["nees_tuned"] > res["nees_initial"]  # less conservative than the 5x start
    # real IMU: every step finite, and the NLL raises the datasheet's IMU densities (Adam moves
    # each log-σ by about the learning rate per step, here in the direction of larger noise)
    assert res["eu_skipped"] == [] and res["eu_loss"][1] < res["eu_loss"][0]
    assert res["eu_accel"][0] > res["eu_accel"][1]
    assert res["eu_finite"]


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
