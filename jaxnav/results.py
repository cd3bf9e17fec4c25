"""What ``jaxnav run`` and ``jaxnav batch`` report of a method run on an episode (:class:`MethodResult`,
:func:`summarize`), and what ``jaxnav run`` writes: ``report.json`` (:func:`report_dict`), one TUM trajectory per
method, and the figures of the paper's Figures 5-7 (:func:`plot_figures`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxnav.reports import write_report

if TYPE_CHECKING:
    from jaxnav.episodes.episode import Episode
    from jaxnav.filter import FilterOutput
    from jaxnav.smooth import SmoothedOutput


@dataclass
class MethodResult:
    """One method on one sequence."""

    method: str
    out: FilterOutput
    p: np.ndarray  # (K, 3)
    C: np.ndarray  # (K, 3, 3)
    pos_err: np.ndarray  # (K,) m, NaN where no truth
    features: np.ndarray  # (K,) features handed to the sequential/loop updates that ran
    used: np.ndarray  # (K,) features that passed the gate
    ran: np.ndarray  # (K,) an update ran
    update_ms: np.ndarray  # (n_updates,) per-update wall time, ms
    update_k: np.ndarray  # keyframes of update_ms
    run_s: float
    finite: bool
    smoothed: SmoothedOutput | None = None  # the keyframe smoother's output (``--smooth``, MATH.md §16)
    pos_err_smoothed: np.ndarray | None = None  # (K,) m, its position error, NaN where no truth
    smooth_history: list | None = None  # one dict per smoother pass (:func:`jaxnav.smooth.smooth_iterated`)


def report_dict(ep: Episode, results: dict[str, MethodResult], extra: dict | None = None) -> dict:
    """The content of ``report.json``: the episode's provenance (dataset, sequence, features
    and the choices of :func:`jaxnav.episodes.real.prepare`), its keyframe span and noise, ``extra``
    (e.g. the compilation cache) and one entry per method (:func:`summarize`)."""
    from jaxnav.types import ImuNoise

    n: ImuNoise = ep.noise.imu
    prov = dict(ep.provenance)
    return {
        "dataset": prov.pop("dataset", None),
        "sequence": prov.pop("sequence", ep.name),
        "features": prov.pop("features", None),
        "keyframes": int(len(ep.kf_t)),
        "t_start_s": float(ep.kf_t[0]),
        "t_end_s": float(ep.kf_t[-1]),
        "duration_s": float(ep.kf_t[-1] - ep.kf_t[0]),
        "imu_noise": {
            "sigma_a": float(n.sigma_a),
            "sigma_g": float(n.sigma_g),
            "sigma_ba": float(n.sigma_ba),
            "sigma_bg": float(n.sigma_bg),
            "tau_a_s": None if math.isinf(float(n.tau_a)) else float(n.tau_a),  # a random walk
            "tau_g_s": None if math.isinf(float(n.tau_g)) else float(n.tau_g),
            "initial_sigma_scale": float(ep.noise.P0_scale),
        },  # fmt: skip
        "initial_sigma": np.sqrt(np.diag(np.asarray(ep.inputs.P0))).tolist(),
        **prov,
        **(extra or {}),
        "update_time_definition": "wall time of one separately jitted triplet update (jaxnav.filter.triplet_update) "
        "per scheduled keyframe after a warm-up call, block_until_ready; excludes IMU propagation",
        "methods": {m: summarize(ep, r) for m, r in results.items()},
        "notes": list(ep.notes),
    }


def write_outputs(out: Path, ep: Episode, results: dict[str, MethodResult], extra: dict | None = None) -> dict:
    """``report.json`` (:func:`report_dict`), ``trajectory_<method>.tum`` (and
    ``trajectory_<method>_smoothed.tum`` with the smoother), ``truth.tum`` (the
    episode's truth at the keyframes where it holds) and the figures in ``out``."""
    from jaxnav.metrics import write_tum
    from jaxnav.rotations import dcm_to_quat_xyzw

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = report_dict(ep, results, extra)
    for m, r in results.items():
        if r.finite:
            write_tum(out / f"trajectory_{m}.tum", ep.kf_t, r.p, dcm_to_quat_xyzw(r.C))
        if r.finite and r.smoothed is not None:
            ps, Cs = np.asarray(r.smoothed.nav.p), np.asarray(r.smoothed.nav.C)
            write_tum(out / f"trajectory_{m}_smoothed.tum", ep.kf_t, ps, dcm_to_quat_xyzw(Cs))
    v = np.asarray(ep.truth_valid, dtype=bool)
    write_tum(out / "truth.tum", ep.kf_t[v], ep.truth_p[v], dcm_to_quat_xyzw(ep.truth_C[v]))
    plot_figures(out, ep, results)
    write_report(out / "report.json", rep)
    return rep


def plot_figures(out: Path, ep: Episode, results: dict[str, MethodResult]) -> list[Path]:
    """Figures like the paper's 5-7 (:func:`jaxnav.plots.plot_run_figures`)."""
    from jaxnav.plots import plot_run_figures

    features = str(ep.provenance.get("features", ep.provenance.get("source", "")))
    return plot_run_figures(out, ep.name, features, ep.kf_t - ep.kf_t[0], results)


#: the keys of :func:`trajectory_accuracy`
ACCURACY_KEYS = ("ate_rmse_m", "ate_rmse_se3_m", "final_position_error_m", "max_position_error_m")


def trajectory_accuracy(ep: Episode, p: np.ndarray, *, valid: np.ndarray | None = None) -> dict:
    """The one accuracy summary of an estimated keyframe track ``p (K, 3)`` m against the
    episode's truth, over the keyframes with truth and a finite estimate (and ``valid``):
    ATE RMSE without alignment and SE(3)-aligned (:func:`jaxnav.metrics.ate`), the last and the
    largest position error, and ``keyframes_with_truth``; ``None`` values below 3 keyframes."""
    from jaxnav.metrics import ate

    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(ep.truth_valid, dtype=bool) & np.all(np.isfinite(p), axis=1)
    if valid is not None:
        v &= valid
    out: dict = {"keyframes_with_truth": int(v.sum())}
    if v.sum() < 3:
        return {**out, **dict.fromkeys(ACCURACY_KEYS)}
    err = np.linalg.norm(p[v] - ep.truth_p[v], axis=1)
    return {
        **out,
        "ate_rmse_m": ate(p[v], ep.truth_p[v], align="none").rmse,
        "ate_rmse_se3_m": ate(p[v], ep.truth_p[v], align="se3").rmse,
        "final_position_error_m": float(err[-1]),
        "max_position_error_m": float(err.max()),
    }


def summarize(ep: Episode, r: MethodResult) -> dict:
    """The per-method entry of ``report.json``."""
    from jaxnav.filter import update_checks

    acc = trajectory_accuracy(ep, r.p)
    if not r.finite:  # a diverged run has no accuracy to report
        acc.update(dict.fromkeys(ACCURACY_KEYS))
    entry: dict = {"all_finite": r.finite, **acc}
    n_upd = int(r.ran.sum())
    entry["updates"] = n_upd
    ran = np.asarray(r.out.dof) > 0  # (K, 2): the sequential and the loop update of each keyframe
    entry["sequential_updates"], entry["loop_updates"] = int(ran[:, 0].sum()), int(ran[:, 1].sum())
    entry["features_per_update_mean"] = float(r.features[r.ran].mean()) if n_upd else 0.0
    entry["features_used_per_update_mean"] = float(r.used[r.ran].mean()) if n_upd else 0.0
    if len(r.update_ms):
        entry["update_time_ms_median"] = float(np.median(r.update_ms))
        entry["update_time_ms_max"] = float(np.max(r.update_ms))
    else:
        entry["update_time_ms_median"] = entry["update_time_ms_max"] = None
    entry["filter_run_s"] = r.run_s
    entry.update(update_checks(r.out))
    if r.smoothed is not None:
        entry["smoothed"] = smoothed_summary(ep, r)
    return entry


def smoother_passes(ep: Episode, history: list[dict], valid: np.ndarray | None = None) -> list[dict]:
    """The iterated smoother's passes for a report (:func:`jaxnav.smooth.smooth_iterated`'s
    history): each pass's NIS/dof, largest position step (m), seconds and ATE (no alignment,
    m, over ``valid`` keyframes), without its positions."""
    return [{**{k: v for k, v in h.items() if k != "positions"},
             "ate_rmse_m": trajectory_accuracy(ep, h["positions"], valid=valid)["ate_rmse_m"]}
            for h in history]  # fmt: skip


def smoothed_summary(ep: Episode, r: MethodResult) -> dict:
    """``methods.<m>.smoothed`` of ``report.json``: the smoothed keyframe states' ATE (as the
    filter's: no alignment, and SE(3)-aligned), final error and ratio to the filter's ATE, and
    the same ATE of the fixed-lag estimate the clones give (:class:`jaxnav.smooth.SmoothedOutput`),
    and ``passes``: one entry per smoother pass (NIS/dof, largest position step in m, seconds)."""
    assert r.smoothed is not None
    p = np.asarray(r.smoothed.nav.p)
    both = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(r.p), axis=1)
    acc = trajectory_accuracy(ep, p, valid=both)
    if acc["ate_rmse_m"] is None:
        return {**acc, "ate_ratio_to_filter": None, "fixed_lag_ate_rmse_m": None}
    filt = trajectory_accuracy(ep, r.p, valid=both)["ate_rmse_m"]
    lag = trajectory_accuracy(ep, np.asarray(r.smoothed.fixed_lag_p), valid=both)["ate_rmse_m"]
    return {
        **acc,
        "ate_ratio_to_filter": acc["ate_rmse_m"] / max(filt, 1e-300),
        "fixed_lag_ate_rmse_m": lag,
        "passes": smoother_passes(ep, r.smooth_history or [], valid=both),
        "definition": "iterated smoother: an RTS pass over the filter's cloned state, then filter-and-RTS passes with "
        "the triplet factors linearized at the previous pass's smoothed poses (jaxnav.smooth.smooth_iterated, "
        "MATH.md §16); fixed lag: each keyframe as corrected by the updates up to two keyframes later",
    }
