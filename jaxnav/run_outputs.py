"""What ``jaxnav run`` writes: ``report.json`` (:func:`report_dict`), one TUM trajectory per
method, and the figures of the paper's Figures 5-7 (:func:`plot_figures`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxnav._cli_util import json_default as _json_default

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
    """Figures like the paper's 5-7: matched features per update, time per update, and the
    position error against time for INS only, three-view and trifocal (and epipolar)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = prep.kf_t - prep.kf_t[0]
    col = {"ins": "C0", "epipolar": "C1", "threeview": "C2", "trifocal": "C3"}
    paths = []
    aided = [m for m in ("threeview", "trifocal", "epipolar") if m in results]

    def finish(fig, ax, ylabel: str, title: str, name: str, legend: int | None, grid: str = "major") -> None:  # noqa: ANN001
        """Labels, grid, legend (font size ``legend``; ``None``: no legend), save ``out/name``."""
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{prep.name}: {title}")
        ax.grid(alpha=0.3, which=grid)
        if legend is not None:
            ax.legend(fontsize=legend)
        fig.tight_layout()
        paths.append(out / name)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    for m in aided:
        r = results[m]
        ax.plot(t[r.ran], r.features[r.ran], ".", ms=4, color=col[m], label=f"{m}: handed in")
        ax.plot(t[r.ran], r.used[r.ran], "-", lw=0.8, color=col[m], label=f"{m}: passed the gate")
    finish(fig, ax, "features per update", f"matched features per update ({prep.features})", "features_per_update.png",
           7 if aided else None)  # fmt: skip

    fig, ax = plt.subplots(figsize=(8, 4))
    for m in aided:
        r = results[m]
        if len(r.update_ms):
            ax.plot(t[r.update_k], r.update_ms, ".", ms=4, color=col[m], label=m)
    finish(fig, ax, "update time [ms]", "computation time per update (one jitted update, CPU)", "update_time.png",
           8 if any(len(results[m].update_ms) for m in aided) else None)  # fmt: skip

    fig, ax = plt.subplots(figsize=(8, 4))
    for name in ("ins", "epipolar", "threeview", "trifocal"):
        if name in results and results[name].finite:
            ax.semilogy(t, np.maximum(results[name].pos_err, 1e-4), lw=1.2, color=col[name], label=name)
    finish(fig, ax, "position error [m]", "position error (no alignment)", "position_error.png", 8, grid="both")
    return paths
