"""Whole-filter timing on one 215 s ``paper-loop`` run (issue 4, performance section).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_filter.py`` (``--help`` for options).
Prints four tables (nothing is asserted; the goals are printed next to the numbers):

1. per method and update mode: compile time (first call minus the median warm call),
   median of ``--repeats`` warm calls, ratio to INS only (``--skip-methods`` to leave out);
2. the default filter (trifocal rows=3, clone, sequential, gate 0.999, 2 Gauss-Newton
   iterations, scale-normalized): JAX compile and run time against the plain-NumPy
   reference ``tests/reference/numpy_filter.py`` in the same process, their ratio and the largest
   state/covariance difference between the two over the run (``--numpy-duration`` times a
   shorter run and extrapolates linearly, labelled as such);
3. ``--runs`` Monte Carlo runs with ``monte_carlo_filter(cfg, seeds, ("trifocal",),
   ("sequential",), workers=2)``: total wall time (worker start-up, world build and compile
   included) and runs per second (fewer than 200 runs: the 200-run time is extrapolated
   linearly, labelled);
4. one triplet update (``jaxnav.filter.triplet_update``, jitted, 2 Gauss-Newton iterations,
   gate) for ``--sizes`` features of a synthetic triplet on the paper-loop geometry, against
   the NumPy reference's update; µs per feature and the incremental slope (linearity).
   JAX's update includes the consensus rounds' leave-one-out test, the NumPy one here does
   not; on this clean triplet no feature is dropped, so both give the same correction.
   ``bench_update.py`` times the bare ``structured_update`` (random H, R) against the dense
   form; this one adds the residual and analytic/forward-mode Jacobians and the iteration.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

import jax
import jax.numpy as jnp
import numpy as np

from jaxnav.jax_setup import configure_jax

configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from jaxnav.episodes.simulated import filter_inputs, filter_noise
from jaxnav.error_state import nav_error
from jaxnav.evaluate import filter_config
from jaxnav.filter import run_filter, triplet_update
from jaxnav.monte_carlo import monte_carlo_filter
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
from jaxnav.types import (
    FilterConfig,
    NavState,
)
from tests.reference import numpy_filter as nf


def _table(head: tuple, rows: list) -> None:
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(str(c).ljust(wd) for c, wd in zip(r, widths, strict=True)))
    print()


def _time_jax(f, repeats: int) -> tuple[float, float, object, float]:  # noqa: ANN001
    """(first call, median of ``repeats`` warm calls, output, fastest warm call)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(f())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts)), out, float(np.min(ts))


def per_method(w, arrays, run, noise, repeats: int) -> None:  # noqa: ANN001
    rows = []
    base = None
    for mode in ("sequential", "loop"):
        inputs = filter_inputs(w, arrays, run, mode)
        for method in ("ins", "epipolar", "threeview", "trifocal"):
            if method == "ins" and mode != "sequential":
                continue  # INS only does not depend on the mode (and runs no loop triplets)
            fc = filter_config(method, mode)
            first, med, _, _ = _time_jax(lambda inputs=inputs, fc=fc: run_filter(inputs, fc, noise), repeats)
            base = med if method == "ins" and base is None else base
            rows.append((mode, method, f"{first - med:.2f}", f"{med * 1e3:.0f}", f"{med / base:.1f}"))
    print("1. per method, one 215 s paper-loop run")
    _table(("mode", "method", "compile [s]", f"run [ms] (median of {repeats})", "× INS only"), rows)


def _nav_np(nav: NavState) -> dict[str, np.ndarray]:
    return {k: np.asarray(getattr(nav, k)) for k in ("p", "v", "C", "ba", "bg")}


def default_vs_numpy(w, arrays, run, noise, repeats: int, np_repeats: int, np_duration: float | None) -> None:  # noqa: ANN001
    cfg = w.cfg
    fc = FilterConfig()
    inputs = filter_inputs(w, arrays, run, "sequential")
    jax.clear_caches()  # a real compile even when section 1 compiled this configuration already
    first, med, out, mn = _time_jax(lambda: run_filter(inputs, fc, noise), repeats)
    K = inputs.schedule.do_seq.shape[0]
    feats = np.asarray(out.used)[:, 0]
    n_upd = int(np.sum(np.asarray(out.dof)[:, 0] > 0))

    # NumPy reference on the full run (or a shorter one, extrapolated)
    if np_duration is None or np_duration >= cfg.duration:
        np_inputs, label, scale = inputs, f"NumPy reference, {cfg.duration:.0f} s run", 1.0
    else:
        cs = cfg.replace(duration=np_duration)
        ws = build_world(cs)
        ars = world_arrays(ws)
        rs = jax.jit(simulate_run, static_argnames="cfg")(ars, jax.random.key(0), cfg=cs)
        np_inputs = filter_inputs(ws, ars, rs, "sequential")
        scale = (inputs.dts.shape[0]) / np_inputs.dts.shape[0]
        label = (
            f"NumPy reference, {np_duration:.0f} s run × {scale:.1f} (EXTRAPOLATED linearly to {cfg.duration:.0f} s)"
        )
    ts = []
    ref = None
    for _ in range(np_repeats):
        t0 = time.perf_counter()
        ref = nf.run_filter_numpy(np_inputs, noise, fc)
        ts.append(time.perf_counter() - t0)
    t_np = float(np.median(ts)) * scale
    t_np_min = float(np.min(ts)) * scale
    rows = [
        ("JAX run_filter (default config)", f"{first - med:.2f}", f"{med:.3f}", f"{mn:.3f}", "1.0",
         "≤ 0.3 s run, ≤ 5 s compile"),
        (label, "-", f"{t_np:.3f}", f"{t_np_min:.3f}", f"{t_np / med:.1f} (min/min {t_np_min / mn:.1f})",
         "≥ 10× slower than JAX"),
    ]  # fmt: skip
    print(f"2. default filter vs the NumPy reference (K = {K} keyframes, {n_upd} trifocal updates, "
          f"median {np.median(feats[feats > 0]):.0f} features used per update)")  # fmt: skip
    head = (
        "implementation",
        "compile [s]",
        f"run [s] (median of {repeats}/{np_repeats})",
        "fastest [s]",
        "× JAX",
        "goal",
    )
    _table(head, rows)
    assert ref is not None
    if scale == 1.0:
        jn = _nav_np(out.nav)
        att = np.asarray(nav_error(NavState(*(jnp.asarray(ref[k]) for k in ("p", "v", "C", "ba", "bg"))), out.nav))
        Pd = np.asarray(out.P_diag)
        Pn = np.diagonal(ref["P"], axis1=1, axis2=2)
        dp = np.abs(jn["p"] - ref["p"]).max()
        dp_end = np.abs(jn["p"][-1] - ref["p"][-1]).max()
        dv = np.abs(jn["v"] - ref["v"]).max()
        dphi = np.abs(att[:, 6:9]).max()
        dba = np.abs(jn["ba"] - ref["ba"]).max()
        dbg = np.abs(jn["bg"] - ref["bg"]).max()
        dP = (np.abs(Pd - Pn) / np.abs(Pn)).max()
        n_diff = int(np.sum(feats != ref["used"]))
        print(
            f"   agreement JAX vs NumPy over all keyframes: max |Δp| = {dp:.2e} m (final {dp_end:.2e} m), "
            f"max |Δv| = {dv:.2e} m/s, max |Δφ| = {dphi:.2e} rad, max |Δb_a| = {dba:.2e} m/s², "
            f"max |Δb_g| = {dbg:.2e} rad/s, max rel |ΔP_diag| = {dP:.2e}, "
            f"features used differ at {n_diff} of {K} keyframes\n"
        )


def monte_carlo(cfg, runs: int, chunk: int | None) -> None:  # noqa: ANN001
    seeds = np.arange(runs)
    kw = {} if chunk is None else {"chunk": chunk}
    marks: list[tuple[float, int]] = []
    t0 = time.perf_counter()
    res = monte_carlo_filter(cfg, seeds, ("trifocal",), ("sequential",), workers=2,
                             progress=lambda done, _: marks.append((time.perf_counter() - t0, done)), **kw)  # fmt: skip
    total = time.perf_counter() - t0
    st = res[("sequential", "trifocal")]
    # steady state: from the second finished chunk on (both workers have compiled by then)
    steady = ""
    est = ""
    if len(marks) >= 4:
        (ta, na), (tb, nb) = marks[1], marks[-1]
        rate = (nb - na) / (tb - ta)
        steady = f"{rate:.2f}"
        est = f"{ta + (200 - na) / rate:.1f}" + ("" if runs == 200 else " (EXTRAPOLATED: start-up + steady rate)")
    lin = f"{total * 200 / runs:.1f}" + ("" if runs == 200 else " (EXTRAPOLATED linearly)")
    rows = [(str(runs), "default (5)" if chunk is None else str(chunk), f"{total:.1f}", f"{runs / total:.2f}", steady,
             lin if runs == 200 else f"{lin}; {est}", "≤ 30 s")]  # fmt: skip
    print("3. Monte Carlo, monte_carlo_filter(trifocal, sequential, workers=2), 215 s paper-loop runs "
          "(wall time includes worker start-up, world build per chunk and compile per worker)")  # fmt: skip
    _table(("runs", "chunk", "total [s]", "runs/s", "steady runs/s", "200 runs [s]", "goal"), rows)
    print(f"   {st.runs} runs done, all finite: {st.finite}; first chunk done after {marks[0][0]:.1f} s\n")


def _synthetic_triplet(w, k: int, N: int, rng: np.random.Generator) -> tuple:  # noqa: ANN001
    """True poses at keyframes k-2, k-1, k and ``uv (N, 3, 2)`` pixels (1 px noise) of points seen
    in all three images (sampled in view 3, depth 3-7 m, kept where in front of views 1, 2)."""
    kf = np.asarray(w.schedule.kf_imu)[[k - 2, k - 1, k]]
    p, C = np.asarray(w.p)[kf], np.asarray(w.C)[kf]
    cam, R_cb, lever = w.camera, np.asarray(w.R_cb), np.asarray(w.lever_arm)
    R = C @ R_cb
    c = p + C @ lever
    pts: list[np.ndarray] = []
    while sum(len(x) for x in pts) < N:
        y3 = np.column_stack([rng.uniform(-0.7, 0.7, 4 * N), rng.uniform(-0.5, 0.5, 4 * N)])
        z = rng.uniform(3.0, 7.0, 4 * N)
        X = c[2] + (np.column_stack([y3 * z[:, None], z])) @ R[2].T
        cams = np.einsum("kji,nkj->nki", R, X[:, None, :] - c[None])  # (n, 3 views, 3) in camera frames
        ok = np.all(cams[..., 2] > 0.5, axis=1)
        yy = cams[ok][..., :2] / cams[ok][..., 2:3]
        ok2 = np.all(np.abs(yy[..., 0]) < 0.8, axis=1) & np.all(np.abs(yy[..., 1]) < 0.6, axis=1)
        pts.append(yy[ok2])
    y = np.concatenate(pts)[:N]
    uv = np.stack([float(cam.fx) * y[..., 0] + float(cam.cx), float(cam.fy) * y[..., 1] + float(cam.cy)], -1)
    return p, C, uv + rng.normal(size=uv.shape)


def update_scaling(w, run, noise, sizes: list[int], repeats: int) -> None:  # noqa: ANN001
    inputs = filter_inputs(w, world_arrays(w), run, "sequential")
    out = run_filter(inputs, FilterConfig(), noise)
    k = int(
        np.flatnonzero(np.asarray(inputs.schedule.do_seq))[len(np.flatnonzero(np.asarray(inputs.schedule.do_seq))) // 2]
    )
    P_ll = np.asarray(out.P)[k - 1]
    S = np.zeros((6, 15))
    S[np.arange(6), nf.POSE] = 1.0
    J = np.vstack([np.eye(15), S, S])  # joint [x_k, pose(k-1), pose(k-2)] ≈ copies plus a little noise
    Pj = J @ P_ll @ J.T + np.diag(np.r_[np.zeros(15), np.full(12, 1e-6)])
    cam = inputs.camera
    sig = np.array([float(noise.pixel_sigma) / float(cam.fx), float(noise.pixel_sigma) / float(cam.fy)] * 3)
    gate = 16.550709686664426  # chi2_quantile(0.999, 3), as in the filter
    fc = FilterConfig()
    rng = np.random.default_rng(0)
    rows = []
    prev = None
    for N in sizes:
        p, C, uv = _synthetic_triplet(w, k, N, rng)
        nav = NavState(jnp.asarray(p[2]), jnp.asarray(np.asarray(w.v)[np.asarray(w.schedule.kf_imu)[k]]),
                       jnp.asarray(C[2]), jnp.zeros(3), jnp.zeros(3))  # fmt: skip
        mask = jnp.ones(N, dtype=bool)
        Pjj, pp, CC = jnp.asarray(Pj), jnp.asarray(p[:2]), jnp.asarray(C[:2])
        f = jax.jit(lambda nav, P, pp, CC, uv, m: triplet_update(fc, cam, noise.pixel_sigma, nav, P, pp, CC, uv, m))
        uvj = jnp.asarray(uv)
        first, med, res, mn = _time_jax(lambda f=f, nav=nav, Pjj=Pjj, pp=pp, CC=CC, uvj=uvj, mask=mask:
                                        f(nav, Pjj, pp, CC, uvj, mask), repeats)  # fmt: skip

        # the NumPy reference's update (linearize + gated update + 1 Gauss-Newton iteration)
        def np_update(p=p, C=C, uv=uv) -> np.ndarray:
            y = np.stack(
                [(uv[..., 0] - float(cam.cx)) / float(cam.fx), (uv[..., 1] - float(cam.cy)) / float(cam.fy)], -1
            )
            R_cb, lev = np.asarray(cam.R_cb), np.asarray(cam.lever_arm)
            p0 = np.stack([p[0], p[1], p[2]])

            def lin(d: np.ndarray) -> tuple:
                pos = p0 + np.stack([d[21:24], d[15:18], d[0:3]])
                dphi = np.stack([d[24:27], d[18:21], d[6:9]])
                rot = np.stack([nf.so3_exp(dphi[i]) @ C[i] for i in range(3)])
                r, H1, H2, H3, D = nf.trifocal_rows3_normalized(pos, rot, y, R_cb, lev)
                Ds = D * sig
                return (
                    r,
                    np.concatenate([H3, H2[..., nf.POSE], H1[..., nf.POSE]], -1),
                    np.einsum("fri,fsi->frs", Ds, Ds),
                )

            r, H, R = lin(np.zeros(27))
            dx, Pp, _, used, _ = nf.structured_update(Pj, H, -r, R, gate)
            rj, Hj, Rj = lin(dx)
            zj = -rj + np.einsum("frn,n->fr", Hj, dx)
            return nf.structured_update(Pj, Hj[used], zj[used], Rj[used], None)[0]

        tn = []
        for _ in range(max(3, repeats // 3)):
            t0 = time.perf_counter()
            dx_np = np_update()
            tn.append(time.perf_counter() - t0)
        t_np = statistics.median(tn)
        dp = float(np.abs(np.asarray(res.nav.p) - (p[2] + dx_np[:3])).max())
        slope = "" if prev is None else f"{1e6 * (mn - prev[1]) / (N - prev[0]):.1f}"
        n_used = int(np.sum(np.asarray(res.used)))
        rows.append(
            (str(N), f"{first - med:.2f}", f"{1e3 * med:.3f}", f"{1e3 * mn:.3f}", f"{1e6 * med / N:.1f}", slope,
             f"{1e3 * t_np:.2f}",
             f"{t_np / med:.1f}", str(n_used), f"{dp:.1e}")
        )  # fmt: skip
        prev = (N, mn)
    print("4. one triplet update (triplet_update, jitted: residual + Jacobians, gate, 2 Gauss-Newton iterations, "
          f"n = 27), synthetic triplet at keyframe {k} of paper-loop")  # fmt: skip
    _table(("N", "compile [s]", f"JAX [ms] (median of {repeats})", "fastest [ms]", "µs/feature",
            "Δt/ΔN [µs] (fastest)", "NumPy [ms]", "NumPy/JAX", "used", "|Δp| JAX-NumPy [m]"), rows)  # fmt: skip
    print("   goal: cost linear in N above N = 200 (Δt/ΔN roughly constant)\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="warm JAX calls per timing (median)")
    ap.add_argument("--numpy-repeats", type=int, default=3)
    ap.add_argument(
        "--numpy-duration",
        type=float,
        default=None,
        help="time the NumPy reference on a run this long (s) and extrapolate to 215 s",
    )
    ap.add_argument("--runs", type=int, default=200, help="Monte Carlo runs (< 200: extrapolated)")
    ap.add_argument("--chunk", type=int, default=None, help="monte_carlo_filter chunk (default: its own)")
    ap.add_argument("--sizes", default="10,30,100,300,1000")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: methods,numpy,mc,update")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))

    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, float64, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start\n")  # fmt: skip
    cfg = get_preset("paper-loop")
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(0), cfg=cfg)
    noise = filter_noise(cfg)
    if "methods" not in skip:
        per_method(w, arrays, run, noise, args.repeats)
    if "numpy" not in skip:
        default_vs_numpy(w, arrays, run, noise, args.repeats, args.numpy_repeats, args.numpy_duration)
    if "update" not in skip:
        update_scaling(w, run, noise, [int(s) for s in args.sizes.split(",")], max(args.repeats, 15))
    if "mc" not in skip:
        monte_carlo(cfg, args.runs, args.chunk)
    print(
        f"load average {os.getloadavg()[0]:.2f} at the end (2 shared cores: timings taken under contention are noisy)"
    )


if __name__ == "__main__":
    main()
