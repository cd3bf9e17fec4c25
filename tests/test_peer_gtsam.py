"""Peer check on real data: jaxnav's mechanization against GTSAM's IMU preintegration.

First 20 s of EuRoC V1_01 (real ADIS16448 IMU, shared data).  Each 1 s window starts from
the OpenVINS re-estimated ground truth (position, velocity, attitude and biases; 20 Hz at the
cam0 times, which are IMU sample times) and integrates the same IMU samples with both.

Derived tolerance.  Both hold each sample over its interval and update attitude by
``Exp(ω̂ dt)``; they differ in velocity: jaxnav rotates ``f̂_j`` with ``½(C_j + C_j+1)``,
GTSAM with ``C_j``.  Per step the velocity increments differ by
``e_j = ½ (C_j+1 − C_j) f̂_j dt``, ``|e_j| ≤ ½ |ω̂_j| |f̂_j| dt²`` (``‖Exp(θ) − I‖ ≤ |θ|``), and a
velocity difference made at step j reaches the window end through ``(T − t_j+1 + dt/2)``.
So ``|Δp| ≤ Σ_j ½ |ω̂_j||f̂_j| dt² (T − t_j+1 + dt/2)`` and ``|Δv| ≤ Σ_j ½ |ω̂_j||f̂_j| dt²``.
GTSAM's tangent-space preintegration updates ``θ`` by ``J_r⁻¹(θ) ω̂ dt``, a first-order BCH
step, so the attitudes differ by at most ``Σ_j ½ |θ_j| |ω̂_j dt|²`` (+ rounding).

Against the ground truth both must stay within 0.10 m and 0.5° after 1 s: the re-estimated
ground truth carries about 0.005 m/s velocity and ~0.2° attitude error (OpenVINS), which
through gravity give ≈ 0.005 m + ½ · 9.8 · 0.0035 · 1² ≈ 0.02 m; white noise and bias
instability of the ADIS16448 add millimetres.  0.10 m leaves a 3-5x margin over that budget.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.datasets import load_shared_euroc
from jaxnav.ins import integrate_ins
from jaxnav.rotations import quat_wxyz_to_dcm, so3_log
from jaxnav.types import NavState
from tests.conftest import require_data

gtsam = pytest.importorskip("gtsam")


def test_mechanization_matches_gtsam_preintegration_on_euroc_v101():
    require_data("euroc_imu_groundtruth")
    seq = load_shared_euroc("V1_01")
    gt, t, g = seq.truth, seq.t, seq.gravity
    assert gt is not None and gt.v is not None and gt.ba is not None and gt.bg is not None
    params = gtsam.PreintegrationParams.MakeSharedU(g)
    params.setAccelerometerCovariance(np.eye(3) * 4e-6)
    params.setGyroscopeCovariance(np.eye(3) * 3e-8)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    windows = 0
    for k in range(20):
        i0 = int(np.argmin(np.abs(gt.t - (gt.t[0] + k))))
        i1 = int(np.argmin(np.abs(gt.t - (gt.t[i0] + 1.0))))
        j0 = int(np.argmin(np.abs(t - gt.t[i0])))
        j1 = int(np.argmin(np.abs(t - gt.t[i1])))
        assert abs(t[j0] - gt.t[i0]) < 1e-4 and abs(t[j1] - gt.t[i1]) < 1e-4
        C0 = np.asarray(quat_wxyz_to_dcm(gt.q_wxyz[i0]))
        nav0 = NavState(*(jnp.asarray(x) for x in (gt.p[i0], gt.v[i0], C0, gt.ba[i0], gt.bg[i0])))
        p, v, C = integrate_ins(nav0, t[j0 : j1 + 1], seq.gyro[j0 : j1 + 1], seq.accel[j0 : j1 + 1],
                                gravity=(0.0, 0.0, -g))  # fmt: skip
        bias = gtsam.imuBias.ConstantBias(gt.ba[i0], gt.bg[i0])
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        for j in range(j0, j1):
            pim.integrateMeasurement(seq.accel[j], seq.gyro[j], t[j + 1] - t[j])
        pred = pim.predict(gtsam.NavState(gtsam.Rot3(C0), gt.p[i0], gt.v[i0]), bias)

        dt = np.diff(t[j0 : j1 + 1])
        w = np.linalg.norm(seq.gyro[j0:j1] - gt.bg[i0], axis=1)
        f = np.linalg.norm(seq.accel[j0:j1] - gt.ba[i0], axis=1)
        remaining = t[j1] - t[j0 + 1 : j1 + 1] + dt / 2
        bound_p = np.sum(0.5 * w * f * dt**2 * remaining) + 1e-9
        bound_v = np.sum(0.5 * w * f * dt**2) + 1e-9
        theta = np.linalg.norm(np.asarray(so3_log(jnp.asarray(C0).T @ C[:-1])), axis=1)
        bound_th = np.sum(0.5 * theta * (w * dt) ** 2) + 1e-9

        dp = np.linalg.norm(np.asarray(p[-1]) - pred.position())
        dv = np.linalg.norm(np.asarray(v[-1]) - pred.velocity())
        dth = np.linalg.norm(np.asarray(so3_log(jnp.asarray(pred.attitude().matrix()).T @ C[-1])))
        assert dp <= bound_p, (k, dp, bound_p)
        assert dv <= bound_v, (k, dv, bound_v)
        assert dth <= bound_th, (k, dth, bound_th)

        C_gt = np.asarray(quat_wxyz_to_dcm(gt.q_wxyz[i1]))
        for p_end, C_end in ((np.asarray(p[-1]), np.asarray(C[-1])), (pred.position(), pred.attitude().matrix())):
            assert np.linalg.norm(p_end - gt.p[i1]) < 0.10
            assert np.degrees(np.linalg.norm(np.asarray(so3_log(jnp.asarray(C_gt.T @ C_end))))) < 0.5
        windows += 1
    assert windows == 20
