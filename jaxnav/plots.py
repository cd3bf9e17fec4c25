"""Matplotlib figures written as PNG files (headless: :class:`matplotlib.figure.Figure` drawn by
the Agg canvas, without ``pyplot``: no global figure registry to close, and a shorter import)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import ticker
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def _subplots(*grid: int, figsize: tuple[float, float], **kw: Any) -> tuple[Figure, Any]:
    """``plt.subplots`` without pyplot: a :class:`Figure` on an Agg canvas and its axes."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(*grid, **kw)


def _plain_log_labels(ax: Any) -> None:
    """Tick labels of a log y axis as plain text (``1e−02``, ``10``) instead of mathtext
    (``10⁻²``): parsing mathtext labels took most of a figure's time."""
    ax.yaxis.set_major_formatter(ticker.LogFormatter())
    ax.yaxis.set_minor_formatter(ticker.LogFormatter(labelOnlyBase=False))
    # minor ticks at 2 and 5 of each decade (not 2-9): a tick is an artist of its own, and
    # making them was most of the rest; 2, 5, 10, 20 still label an axis under a decade
    ax.yaxis.set_minor_locator(ticker.LogLocator(subs=(2.0, 5.0)))


def plot_top_view(
    path: str | Path,
    true_p: np.ndarray,
    est_p: dict[str, np.ndarray],
    landmarks: np.ndarray | None = None,
    title: str = "Top view",
) -> Path:
    """Top view (x east, y north, m): left the world (truth, landmarks, estimates clipped to
    it), right the full extent of the estimates (INS-only drift leaves the world quickly)."""
    path = Path(path)
    fig, axes = _subplots(1, 2, figsize=(13, 5.5))
    for k, ax in enumerate(axes):
        if k == 0 and landmarks is not None and len(landmarks):
            ax.scatter(landmarks[:, 0], landmarks[:, 1], s=1, c="0.75", label="landmarks",
                       rasterized=True)  # fmt: skip
        ax.plot(true_p[:, 0], true_p[:, 1], "k-", lw=1.5, label="truth")
        ax.plot(true_p[0, 0], true_p[0, 1], "ko", ms=6, label="start")
        for name, p in est_p.items():
            ax.plot(p[:, 0], p[:, 1], lw=1.0, label=name)
        ax.set_xlabel("east x [m]")
        ax.set_ylabel("north y [m]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    lo = true_p[:, :2].min(axis=0)
    hi = true_p[:, :2].max(axis=0)
    if landmarks is not None and len(landmarks):
        lo = np.minimum(lo, landmarks[:, :2].min(axis=0))
        hi = np.maximum(hi, landmarks[:, :2].max(axis=0))
    pad = 0.05 * (hi - lo).max()
    axes[0].set_xlim(lo[0] - pad, hi[0] + pad)
    axes[0].set_ylim(lo[1] - pad, hi[1] + pad)
    axes[0].set_aspect("equal")
    axes[0].set_title(f"{title}: world")
    axes[1].set_aspect("equal", adjustable="datalim")
    axes[1].set_title(f"{title}: full extent of the estimates")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


_GROUPS = (
    ("position [m]", slice(0, 3), 1.0),
    ("velocity [m/s]", slice(3, 6), 1.0),
    ("attitude [deg]", slice(6, 9), 180.0 / np.pi),
    ("accel. bias [mg]", slice(9, 12), 1000.0 / 9.80665),
    ("gyro bias [deg/h]", slice(12, 15), 180.0 / np.pi * 3600.0),
)


def plot_monte_carlo(
    path: str | Path,
    t: np.ndarray,
    curves: dict[str, tuple[np.ndarray, np.ndarray]],
    title: str = "Monte Carlo RMS error (solid) and filter σ (dashed)",
    runs: int | None = None,
) -> Path:
    """The paper's Figure 3 layout: for position, velocity, attitude, accelerometer and gyro
    bias, the Monte Carlo RMS of the error norm (solid) and the filter's ``√(mean tr P)``
    (dashed) against time, one colour per method.  With ``runs``, each σ curve carries the
    shaded band in which the RMS of ``runs`` runs lies with 95 % probability when the filter
    is consistent (``σ √(χ²_{3R}(q)/3R)``, q = 2.5 %, 97.5 %, treating the block's 3 axes as
    equally uncertain).

    ``curves[method] = (err_sq_mean (K, 15), var_mean (K, 15))`` in MATH.md §2.2 units.
    """
    from jaxnav.stats import chi2_quantile

    path = Path(path)
    band = None
    if runs:
        k = 3 * runs
        band = (np.sqrt(chi2_quantile(0.025, k) / k), np.sqrt(chi2_quantile(0.975, k) / k))
    fig, axes = _subplots(len(_GROUPS), 1, figsize=(8.5, 12), sharex=True)
    for (name, sl, scale), ax in zip(_GROUPS, axes, strict=True):
        for k, (method, (e2, var)) in enumerate(curves.items()):
            col = f"C{k}"
            sig = scale * np.sqrt(var[:, sl].sum(1))
            ax.plot(t, scale * np.sqrt(e2[:, sl].sum(1)), color=col, lw=1.2, label=f"{method} RMS")
            ax.plot(t, sig, color=col, lw=1.0, ls="--", label=f"{method} σ")
            if band is not None:
                ax.fill_between(t, band[0] * sig, band[1] * sig, color=col, alpha=0.15, lw=0)
        ax.set_ylabel(name)
    return _finish_log_panels(fig, axes, title, path, ncol=2)


def plot_tuning(
    path: str | Path,
    loss: np.ndarray,
    params: dict[str, np.ndarray],
    true: dict[str, float] | None = None,
    title: str = "Noise tuning",
) -> Path:
    """Loss against step (left) and each parameter against step (right), as the ratio to its
    true value when ``true`` is given, else to its initial value (log scale)."""
    path = Path(path)
    fig, axes = _subplots(1, 2, figsize=(13, 4.8))
    steps = np.arange(len(loss))
    axes[0].plot(steps, loss, "k-")
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].grid(alpha=0.3)
    ref = "true" if true is not None else "initial"
    for name, v in params.items():
        base = true[name] if true is not None else v[0]
        axes[1].semilogy(steps, v / base, label=name)
    _plain_log_labels(axes[1])
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].set_xlabel("step")
    axes[1].set_ylabel(f"value / {ref} value")
    axes[1].grid(alpha=0.3, which="both")
    axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


_NEES_BLOCKS = (
    ("15-state", slice(0, 15)),
    ("position", slice(0, 3)),
    ("velocity", slice(3, 6)),
    ("attitude", slice(6, 9)),
    ("yaw (φ_z)", slice(8, 9)),
    ("accel. bias", slice(9, 12)),
    ("gyro bias", slice(12, 15)),
)


def plot_nees(
    path: str | Path,
    t: np.ndarray,
    nees: dict[str, dict[str, np.ndarray]],
    runs: int,
    title: str = "Run-averaged NEES per block",
) -> Path:
    """Run-averaged NEES against time for each block of the error state (15-state, position,
    velocity, attitude, yaw, biases), one colour per method, with the two-sided 95 % band of
    ``χ²_{d·R}/R`` shaded for the block's ``d`` degrees of freedom (MATH.md §13 item 15).

    ``nees[method][block]`` is ``(K,)`` (sum over the ``runs`` runs); blocks as named in
    :data:`_NEES_BLOCKS`.
    """
    from jaxnav.stats import nees_band

    path = Path(path)
    fig, axes = _subplots(len(_NEES_BLOCKS), 1, figsize=(8.5, 14), sharex=True)
    for (name, sl), ax in zip(_NEES_BLOCKS, axes, strict=True):
        d = sl.stop - sl.start
        lo, hi = nees_band(d, runs)
        ax.axhspan(lo, hi, color="0.85", lw=0, label=f"95 % band ({d} dof)")
        for k, (method, blocks) in enumerate(nees.items()):
            if name in blocks:
                ax.plot(t, blocks[name] / runs, color=f"C{k}", lw=1.0, label=method)
        ax.set_ylabel(f"{name}")
    return _finish_log_panels(fig, axes, title, path, ncol=3)


def plot_run_figures(out: Path, name: str, features: str, t: np.ndarray, results: dict[str, Any]) -> list[Path]:
    """Figures like the paper's 5-7 of ``jaxnav run`` in folder ``out``: matched features per
    update (``features_per_update.png``), time per update (``update_time.png``) and the
    position error against time (``position_error.png``) for each method.

    ``t (K,)`` keyframe times from the first, s; ``results`` by method name, each with the
    ``jaxnav.results.MethodResult`` fields ``ran``, ``features``, ``used``, ``update_k``,
    ``update_ms``, ``pos_err`` (m) and ``finite`` (and ``pos_err_smoothed``, dashed, where the
    smoother ran); ``features`` names the feature source.
    """
    out = Path(out)
    col = {"ins": "C0", "epipolar": "C1", "threeview": "C2", "trifocal": "C3"}
    paths = []
    aided = [m for m in ("threeview", "trifocal", "epipolar") if m in results]

    def finish(fig, ax, ylabel: str, title: str, file: str, legend: int | None, grid: str = "major") -> None:  # noqa: ANN001
        """Labels, grid, legend (font size ``legend``; ``None``: no legend), save ``out/file``."""
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{name}: {title}")
        ax.grid(alpha=0.3, which=grid)
        if legend is not None:
            ax.legend(fontsize=legend)
        fig.tight_layout()
        paths.append(out / file)
        fig.savefig(paths[-1], dpi=110)

    fig, ax = _subplots(figsize=(8, 4))
    for m in aided:
        r = results[m]
        ax.plot(t[r.ran], r.features[r.ran], ".", ms=4, color=col[m], label=f"{m}: handed in")
        ax.plot(t[r.ran], r.used[r.ran], "-", lw=0.8, color=col[m], label=f"{m}: passed the gate")
    finish(fig, ax, "features per update", f"matched features per update ({features})", "features_per_update.png",
           7 if aided else None)  # fmt: skip

    fig, ax = _subplots(figsize=(8, 4))
    for m in aided:
        r = results[m]
        if len(r.update_ms):
            ax.plot(t[r.update_k], r.update_ms, ".", ms=4, color=col[m], label=m)
    finish(fig, ax, "update time [ms]", "computation time per update (one jitted update, CPU)", "update_time.png",
           8 if any(len(results[m].update_ms) for m in aided) else None)  # fmt: skip

    fig, ax = _subplots(figsize=(8, 4))
    for meth in ("ins", "epipolar", "threeview", "trifocal"):
        if meth in results and results[meth].finite:
            ax.semilogy(t, np.maximum(results[meth].pos_err, 1e-4), lw=1.2, color=col[meth], label=meth)
            err_s = getattr(results[meth], "pos_err_smoothed", None)
            if err_s is not None:
                ax.semilogy(t, np.maximum(err_s, 1e-4), "--", lw=1.2, color=col[meth], label=f"{meth} smoothed")
    _plain_log_labels(ax)
    finish(fig, ax, "position error [m]", "position error (no alignment)", "position_error.png", 8, grid="both")
    return paths


def _finish_log_panels(fig: Any, axes: Any, title: str, path: Path, ncol: int) -> Path:
    """Log y axes and grids on every panel, title and legend on the first, time label on the
    last; save at 110 dpi.  Returns ``path``."""
    for ax in axes:
        ax.set_yscale("log")
        _plain_log_labels(ax)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_title(title)
    axes[0].legend(fontsize=7, ncol=ncol, loc="upper left")
    axes[-1].set_xlabel("time [s]")
    # fixed margins for the stacked panels: tight_layout measured every tick label of every
    # log axis first (most of the figure's time); these fit the labels the panels carry
    h = fig.get_figheight()
    fig.subplots_adjust(left=0.11, right=0.98, top=1.0 - 0.45 / h, bottom=0.5 / h, hspace=0.12)
    fig.savefig(path, dpi=110)
    return path
