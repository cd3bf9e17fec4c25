"""Matplotlib figures written as PNG files (headless: the Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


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
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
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
    plt.close(fig)
    return path


def plot_position_error(
    path: str | Path,
    t: np.ndarray,
    err: np.ndarray,
    sigma: np.ndarray,
    title: str = "Position error",
    label: str = "error",
) -> Path:
    """Per-axis position error ``(N, 3)`` m against time with the ±3σ envelope ``(N, 3)``."""
    path = Path(path)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ("x (east)", "y (north)", "z (up)"), strict=True)):
        ax.plot(t, err[:, i], lw=1.0, label=label)
        ax.plot(t, 3 * sigma[:, i], "r--", lw=0.8, label="±3σ")
        ax.plot(t, -3 * sigma[:, i], "r--", lw=0.8)
        ax.set_ylabel(f"{name} [m]")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_rms_vs_sigma(
    path: str | Path,
    t: np.ndarray,
    rms: np.ndarray,
    sigma: np.ndarray,
    title: str = "Monte Carlo RMS error and filter σ",
) -> Path:
    """Norm-wise position RMS over runs ``(N,)`` against the mean filter σ ``(N,)``."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, rms, lw=1.2, label="Monte Carlo RMS |δp|")
    ax.plot(t, sigma, "r--", lw=1.0, label="filter sqrt(tr P_pp)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("[m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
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
    fig, axes = plt.subplots(len(_GROUPS), 1, figsize=(8.5, 12), sharex=True)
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
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    steps = np.arange(len(loss))
    axes[0].plot(steps, loss, "k-")
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].grid(alpha=0.3)
    ref = "true" if true is not None else "initial"
    for name, v in params.items():
        base = true[name] if true is not None else v[0]
        axes[1].semilogy(steps, v / base, label=name)
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].set_xlabel("step")
    axes[1].set_ylabel(f"value / {ref} value")
    axes[1].grid(alpha=0.3, which="both")
    axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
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
    fig, axes = plt.subplots(len(_NEES_BLOCKS), 1, figsize=(8.5, 14), sharex=True)
    for (name, sl), ax in zip(_NEES_BLOCKS, axes, strict=True):
        d = sl.stop - sl.start
        lo, hi = nees_band(d, runs)
        ax.axhspan(lo, hi, color="0.85", lw=0, label=f"95 % band ({d} dof)")
        for k, (method, blocks) in enumerate(nees.items()):
            if name in blocks:
                ax.plot(t, blocks[name] / runs, color=f"C{k}", lw=1.0, label=method)
        ax.set_ylabel(f"{name}")
    return _finish_log_panels(fig, axes, title, path, ncol=3)


def _finish_log_panels(fig: Any, axes: Any, title: str, path: Path, ncol: int) -> Path:
    """Log y axes and grids on every panel, title and legend on the first, time label on the
    last; save at 110 dpi and close.  Returns ``path``."""
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_title(title)
    axes[0].legend(fontsize=7, ncol=ncol, loc="upper left")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
