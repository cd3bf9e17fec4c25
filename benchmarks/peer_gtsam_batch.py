"""Peer comparison on the real MH_05 part-1 images (issue 33 item 6): GTSAM's full batch on
the very triplets jaxnav's filter and smoother use, with the same prior and the same ATE.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/peer_gtsam_batch.py [--noise noise.json]
[--pixel-sigma PX] [--imu-noise-scale S]`` (about a minute here).

Same data for both (:func:`jaxnav.episodes.real.prepare`, ``--features images``, the KLT front end,
keyframes every second image): the keyframe IMU intervals, the scheduled sequential triplets
(each matched point of a triplet, undistorted pixels), the IMU densities and pixel σ of the
run (datasheet, or ``--noise``), the first state and its covariance from the ground truth.

* **jaxnav**: trifocal filter (``FilterConfig()``) and its RTS smoother (:mod:`jaxnav.smooth`).
* **GTSAM** (the library's standard visual-inertial batch): one ``CombinedImuFactor`` per
  keyframe interval (``PreintegratedCombinedMeasurements``, the same densities), a
  ``SmartProjectionPoseFactorCal3_S2`` for every point of every triplet (its three
  observations, the camera's ``body_P_sensor``; dynamic outlier rejection at 5 σ), priors on
  the first pose, velocity and bias with jaxnav's ``P0``; Levenberg-Marquardt from jaxnav's
  filter estimate (the issue: start only from what the filter gives).

ATE: RMSE of the keyframe IMU positions against the truth, no alignment (as ``jaxnav run``),
and SE(3)-aligned beside it (:func:`jaxnav.metrics.ate`).  Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()

from jaxnav.jax_setup import configure_jax

configure_jax()

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from jaxnav.datasets.paths import data_root
from jaxnav.episodes.episode import Episode
from jaxnav.episodes.load import load_dataset
from jaxnav.episodes.real import prepare
from jaxnav.evaluate import run_method
from jaxnav.metrics import ate
from jaxnav.noise_file import read_noise_file
from jaxnav.types import ImuNoise, NavState


def gtsam_batch(ep: Episode, nav: NavState, sigma_px: float, imu: ImuNoise) -> tuple[np.ndarray, int, float]:
    """GTSAM's batch over the episode's keyframes, started from ``nav`` (the filter's
    keyframe estimates); returns the optimized keyframe positions ``(K, 3)``, the number of
    smart factors and the wall time."""
    inp = ep.inputs
    K = len(ep.kf_t)
    L = int(np.asarray(inp.dts).shape[0]) // (K - 1)
    dts = np.asarray(inp.dts).reshape(K - 1, L)
    gyro, accel = (np.asarray(a).reshape(K - 1, L, 3) for a in (inp.gyro, inp.accel))
    g = float(np.linalg.norm(np.asarray(inp.g_n)))
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(g)
    params.setAccelerometerCovariance(np.eye(3) * float(imu.sigma_a) ** 2)
    params.setGyroscopeCovariance(np.eye(3) * float(imu.sigma_g) ** 2)
    params.setBiasAccCovariance(np.eye(3) * float(imu.sigma_ba) ** 2)
    params.setBiasOmegaCovariance(np.eye(3) * float(imu.sigma_bg) ** 2)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    p, v, C = np.asarray(nav.p), np.asarray(nav.v), np.asarray(nav.C)
    ba, bg = np.asarray(nav.ba), np.asarray(nav.bg)
    for k in range(K):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(C[k]), p[k]))
        values.insert(V(k), v[k])
        values.insert(B(k), gtsam.imuBias.ConstantBias(ba[k], bg[k]))
    # the first state's prior: jaxnav's P0 (δp, δv, φ in n, δba, δbg) in GTSAM's body-frame
    # tangent order (rotation, translation)
    P0 = np.asarray(inp.P0)
    C0 = np.asarray(inp.nav0.C)
    rot = C0.T @ P0[6:9, 6:9] @ C0
    trans = C0.T @ P0[0:3, 0:3] @ C0
    pose_cov = np.zeros((6, 6))
    pose_cov[:3, :3], pose_cov[3:, 3:] = rot, trans
    n0 = inp.nav0
    x0 = gtsam.Pose3(gtsam.Rot3(C0), np.asarray(n0.p))
    graph.add(gtsam.PriorFactorPose3(X(0), x0, gtsam.noiseModel.Gaussian.Covariance(pose_cov)))
    graph.add(gtsam.PriorFactorVector(V(0), np.asarray(n0.v), gtsam.noiseModel.Gaussian.Covariance(P0[3:6, 3:6])))
    bias_cov = P0[9:15, 9:15]
    graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(np.asarray(n0.ba), np.asarray(n0.bg)),
                                            gtsam.noiseModel.Gaussian.Covariance(bias_cov)))  # fmt: skip
    for k in range(K - 1):
        pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias(ba[k], bg[k]))
        for j in range(L):
            if dts[k, j] > 0:
                pim.integrateMeasurement(accel[k, j], gyro[k, j], float(dts[k, j]))
        graph.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))

    cam = inp.camera
    Kc = gtsam.Cal3_S2(float(cam.fx), float(cam.fy), 0.0, float(cam.cx), float(cam.cy))
    body_P_cam = gtsam.Pose3(gtsam.Rot3(np.asarray(cam.R_cb)), np.asarray(cam.lever_arm))
    sp = gtsam.SmartProjectionParams()
    sp.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
    sp.setDynamicOutlierRejectionThreshold(5.0 * sigma_px)
    px = gtsam.noiseModel.Isotropic.Sigma(2, sigma_px)
    sch = inp.schedule
    do, idx = np.asarray(sch.do_seq), np.asarray(sch.seq_idx)
    uv, mask = np.asarray(sch.seq_uv), np.asarray(sch.seq_mask)
    n_smart = 0
    for k in np.flatnonzero(do):
        views = (int(idx[k, 0]), int(idx[k, 1]), int(k))
        for f in np.flatnonzero(mask[k]):
            s = gtsam.SmartProjectionPoseFactorCal3_S2(px, Kc, body_P_cam, sp)
            for j, view in enumerate(views):
                s.add(gtsam.Point2(*uv[k, f, j]), X(view))
            graph.add(s)
            n_smart += 1
    t0 = time.perf_counter()
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
    result = opt.optimize()
    wall = time.perf_counter() - t0
    e0, e1 = graph.error(values), graph.error(result)
    print(f"GTSAM LM: {opt.iterations()} iterations, graph error {e0:.4g} -> {e1:.4g}", flush=True)
    return np.array([result.atPose3(X(k)).translation() for k in range(K)]), n_smart, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", default=None, help="noise file (default: the dataset's sensor.yaml)")
    ap.add_argument("--pixel-sigma", type=float, default=None)
    ap.add_argument("--imu-noise-scale", type=float, default=1.0)
    a = ap.parse_args()
    path = data_root() / "euroc_MH05_images_part1"
    seq, tracks = load_dataset("euroc", str(path))
    model = read_noise_file(a.noise) if a.noise else None
    ep = prepare("euroc", seq, features="images", tracks=tracks, keyframe_every=2, noise_model=model,
                    pixel_sigma=a.pixel_sigma, imu_noise_scale=a.imu_noise_scale)  # fmt: skip
    res = run_method(ep, "trifocal", timing=False, smooth=True)
    assert res.smoothed is not None
    ok = ep.truth_valid
    rows = {"jaxnav filter": res.p, "jaxnav RTS smoother": np.asarray(res.smoothed.nav.p)}
    sigma = float(ep.noise.pixel_sigma)
    p_gt, n_smart, wall = gtsam_batch(ep, res.out.nav, sigma, ep.noise.imu)
    rows["GTSAM batch (LM), same triplets"] = p_gt
    print(f"{len(ep.kf_t)} keyframes, {int(np.asarray(ep.inputs.schedule.do_seq).sum())} triplets, {n_smart} "
          f"smart factors, pixel σ {sigma:g} px; GTSAM LM {wall:.1f} s")  # fmt: skip
    print("\n| estimate | ATE, no alignment (m) | ATE, SE(3)-aligned (m) |\n|---|---|---|")
    for name, pos in rows.items():
        e0 = ate(pos[ok], ep.truth_p[ok], align="none").rmse
        e1 = ate(pos[ok], ep.truth_p[ok], align="se3").rmse
        print(f"| {name} | {e0:.3f} | {e1:.3f} |")


if __name__ == "__main__":
    main()
