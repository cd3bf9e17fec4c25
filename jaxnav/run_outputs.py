"""What ``jaxnav run`` writes: ``report.json`` (:func:`report_dict`), one TUM trajectory per
method, and the figures of the paper's Figures 5-7 (:func:`plot_figures`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxnav.reports import json_default as _json_default

if TYPE_CHECKING:
    from jaxnav.pipeline import MethodResult, Prepared


def report_dict(prep: Prepared, results: dict[str, MethodResult]) -> dict:
    """The content of ``report.json``."""
    from jaxnav.pipeline import summarize  # the pipeline imports this module
    from jaxnav.types import ImuNoise

    n: ImuNoise = prep.noise.imu
    return {
        "dataset": prep.dataset,
        "sequence": prep.name,
        "features": prep.features,
        "keyframes": int(len(prep.kf_t)),
        "t_start_s": float(prep.kf_t[0]),
        "t_end_s": float(prep.kf_t[-1]),
        "duration_s": float(prep.kf_t[-1] - prep.kf_t[0]),
        "imu_noise": {
            "sigma_a": float(n.sigma_a),
            "sigma_g": float(n.sigma_g),
            "sigma_ba": float(n.sigma_ba),
            "sigma_bg": float(n.sigma_bg),
        },  # fmt: skip
        "initial_sigma": np.sqrt(np.diag(np.asarray(prep.inputs.P0))).tolist(),
        **prep.extra,
        "update_time_definition": "wall time of one separately jitted triplet update (jaxnav.filter.triplet_update) "
        "per scheduled keyframe after a warm-up call, block_until_ready; excludes IMU propagation",
        "methods": {m: summarize(prep, r) for m, r in results.items()},
        "notes": prep.notes,
    }


def write_outputs(out: Path, prep: Prepared, results: dict[str, MethodResult]) -> dict:
    """``report.json``, ``trajectory_<method>.tum``, ``truth.tum`` and the figures in ``out``."""
    from jaxnav.metrics import write_tum
    from jaxnav.rotations_np import dcm_to_quat_xyzw

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = report_dict(prep, results)
    for m, r in results.items():
        if r.finite:
            write_tum(out / f"trajectory_{m}.tum", prep.kf_t, r.p, dcm_to_quat_xyzw(r.C))
    from jaxnav.sim.along import interpolate_truth

    assert prep.seq.truth is not None
    at = interpolate_truth(prep.seq.truth, prep.kf_t)
    v = at.valid
    write_tum(out / "truth.tum", prep.kf_t[v], at.p[v], dcm_to_quat_xyzw(at.C[v]))
    plot_figures(out, prep, results)
    with open(out / "report.json", "w") as fh:
        json.dump(rep, fh, indent=2, default=_json_default)
    return rep


def plot_figures(out: Path, prep: Prepared, results: dict[str, MethodResult]) -> list[Path]:
    """Figures like the paper's 5-7 (:func:`jaxnav.plots.plot_run_figures`)."""
    from jaxnav.plots import plot_run_figures

    return plot_run_figures(out, prep.name, prep.features, prep.kf_t - prep.kf_t[0], results)
