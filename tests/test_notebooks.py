"""The notebooks run top to bottom at a small setting (their code cells, in order; in-process,
except the tuning notebook, see its test)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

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
