"""Trajectory metrics: association, Umeyama (SE(3), Sim(3), position+yaw), ATE, RPE, TUM files."""

from __future__ import annotations

import numpy as np
import pytest

from jaxnav import rotations
from jaxnav.datasets import DataError, read_tum
from jaxnav.metrics import Alignment, associate, ate, rpe, umeyama, write_tum
from jaxnav.rotations import quat_wxyz_to_dcm, rot_z, so3_exp, so3_log


def _random_transform(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return so3_exp(rng.normal(size=3) * 1.5), rng.normal(size=3) * 10.0


def _trajectory(rng: np.random.Generator, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    s = np.linspace(0.0, 4.0 * np.pi, n)
    p = np.stack([5 * np.cos(s), 3 * np.sin(s), 0.5 * np.sin(3 * s)], axis=1) + 0.05 * rng.normal(size=(n, 3))
    C = so3_exp(np.cumsum(0.05 * rng.normal(size=(n, 3)), axis=0))
    return p, C


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_se3_and_sim3(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(50, 3)) * 3.0
    R, t = _random_transform(rng)
    s = float(np.exp(rng.normal()))
    al = umeyama(src, src @ R.T + t, mode="se3")
    np.testing.assert_allclose(al.R, R, atol=1e-9)
    np.testing.assert_allclose(al.t, t, atol=1e-9)
    assert al.s == 1.0
    al = umeyama(src, s * src @ R.T + t, mode="sim3")
    np.testing.assert_allclose(al.R, R, atol=1e-9)
    np.testing.assert_allclose(al.t, t, atol=1e-9)
    assert abs(al.s - s) < 1e-9
    np.testing.assert_allclose(al.apply(src), s * src @ R.T + t, atol=1e-9)


def test_umeyama_returns_a_rotation_for_mirrored_points():
    rng = np.random.default_rng(7)
    src = rng.normal(size=(30, 3))
    al = umeyama(src, src * np.array([1.0, 1.0, -1.0]), mode="se3")
    assert abs(np.linalg.det(al.R) - 1.0) < 1e-12 and np.allclose(al.R @ al.R.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("yaw", [0.3, -2.9, 3.1])
def test_umeyama_posyaw(yaw):
    rng = np.random.default_rng(1)
    src = rng.normal(size=(40, 3)) * 4.0
    t = np.array([1.5, -2.0, 0.7])
    al = umeyama(src, src @ rot_z(yaw).T + t, mode="posyaw")
    np.testing.assert_allclose(al.R, rot_z(yaw), atol=1e-12)
    np.testing.assert_allclose(al.t, t, atol=1e-12)
    # with a tilt in the true transform, posyaw keeps R about z only and cannot fit exactly
    tilt = so3_exp(np.array([0.2, 0.0, yaw]))
    al = umeyama(src, src @ tilt.T + t, mode="posyaw")
    assert np.allclose(al.R[2], [0, 0, 1]) and ate(src, src @ tilt.T + t, align="posyaw").rmse > 0.1


def test_umeyama_errors():
    with pytest.raises(ValueError, match="mode"):
        umeyama(np.zeros((5, 3)), np.zeros((5, 3)), mode="affine")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="scale undefined"):
        umeyama(np.ones((5, 3)), np.zeros((5, 3)), mode="sim3")


def test_ate_zero_after_alignment_and_offset_without():
    rng = np.random.default_rng(2)
    ref, _ = _trajectory(rng)
    R, t = _random_transform(rng)
    est = (ref - t) @ R  # ref = R est + t exactly
    for mode in ("se3", "sim3"):
        res = ate(est, ref, align=mode)
        assert res.rmse < 1e-9 and res.errors.shape == (len(ref),) and np.all(res.errors < 1e-9)
    res = ate(0.5 * est, ref, align="sim3")
    assert res.rmse < 1e-9 and abs(res.alignment.s - 2.0) < 1e-9
    assert ate(0.5 * est, ref, align="se3").rmse > 1.0
    d = np.array([0.3, -0.4, 1.2])
    res = ate(ref + d, ref, align="none")
    np.testing.assert_allclose(res.errors, np.linalg.norm(d), atol=1e-12)
    assert abs(res.rmse - 1.3) < 1e-12 and isinstance(res.alignment, Alignment)
    yaw_est = (ref - t) @ rot_z(0.7)  # ref = Rz(0.7) est + t
    assert ate(yaw_est, ref, align="posyaw").rmse < 1e-9


def test_ate_rmse_of_known_errors():
    ref = np.zeros((4, 3))
    est = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 2.0], [0, 0, 0]])
    res = ate(est, ref, align="none")
    np.testing.assert_allclose(res.errors, [1, 2, 2, 0])
    assert abs(res.rmse - np.sqrt(9 / 4)) < 1e-15


def test_associate_tolerance_and_uniqueness():
    t_ref = np.arange(0.0, 1.0, 0.1)  # 0.0 .. 0.9
    t_est = np.array([-0.5, 0.001, 0.098, 0.103, 0.35, 0.505, 2.0])
    i, j = associate(t_est, t_ref, tol=0.01)
    # -0.5, 0.35 and 2.0 have no partner within 10 ms; 0.098 and 0.103 both want 0.1: the closer wins
    assert i.tolist() == [1, 2, 5] and j.tolist() == [0, 1, 5]
    np.testing.assert_array_less(np.abs(t_est[i] - t_ref[j]), 0.01 + 1e-15)
    i, j = associate(t_est, t_ref, tol=0.06)
    assert i.tolist() == [1, 2, 4, 5] and j.tolist() == [0, 1, 3, 5]  # 0.103 loses 0.1; 0.2 is too far
    i, j = associate(t_est, t_ref, tol=0.099)
    assert i.tolist() == [1, 2, 3, 4, 5] and j.tolist() == [0, 1, 2, 3, 5]  # now 0.103 falls back to 0.2
    i2, j2 = associate(t_est - 0.25, t_ref, tol=0.01, offset=0.25)
    assert i2.tolist() == [1, 2, 5] and j2.tolist() == [0, 1, 5]
    assert [len(a) for a in associate(np.array([]), t_ref)] == [0, 0]
    with pytest.raises(ValueError, match="strictly increasing"):
        associate(np.array([0.2, 0.1]), t_ref)


def test_associate_recovers_a_subsampled_stream():
    rng = np.random.default_rng(4)
    t_ref = np.cumsum(rng.uniform(0.004, 0.006, 2000))
    keep = np.sort(rng.choice(2000, 300, replace=False))
    t_est = t_ref[keep] + rng.uniform(-1e-4, 1e-4, 300)
    i, j = associate(t_est, t_ref, tol=1e-3)
    assert i.tolist() == list(range(300)) and j.tolist() == keep.tolist()


def test_rpe_zero_for_rigidly_moved_copy_and_known_errors():
    rng = np.random.default_rng(5)
    p, C = _trajectory(rng, 100)
    R, t = _random_transform(rng)
    res = rpe(p @ R.T + t, R @ C, p, C, delta=3)
    assert res.trans_rmse < 1e-9 and res.rot_rmse < 1e-9 and res.pairs.shape == (97, 2)
    k, d = 40, np.array([0.2, -0.1, 0.4])
    p2 = p.copy()
    p2[k:] += d  # a jump between samples k-1 and k
    res = rpe(p2, C, p, C, delta=1)
    assert abs(res.trans[k - 1] - np.linalg.norm(d)) < 1e-12
    assert np.all(np.delete(res.trans, k - 1) < 1e-12) and np.all(res.rot < 1e-12)
    # the tail after k-1 turned rigidly by 0.05 rad about the point p[k]: only pair (k-1, k) changes
    E = so3_exp(np.array([0.0, 0.05, 0.0]))
    C2, p3 = C.copy(), p.copy()
    C2[k:] = E @ C[k:]
    p3[k:] = (p[k:] - p[k]) @ E.T + p[k]
    res = rpe(p3, C2, p, C, delta=1)
    assert abs(res.rot[k - 1] - 0.05) < 1e-12 and np.all(np.delete(res.rot, k - 1) < 1e-12)
    assert np.all(res.trans < 1e-12)
    assert abs(res.rot_rmse - 0.05 / np.sqrt(99)) < 1e-12
    with pytest.raises(ValueError, match="delta"):
        rpe(p, C, p, C, delta=0)


def test_tum_round_trip_and_quaternion_order(tmp_path):
    rng = np.random.default_rng(6)
    p, C = _trajectory(rng, 50)
    t = 1403715273.2621431 + 0.05 * np.arange(50)
    q_xyzw = np.asarray(rotations.dcm_to_quat_xyzw(C))
    f = tmp_path / "traj.txt"
    write_tum(f, t, p, q_xyzw)
    t2, p2, q2 = read_tum(f)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(p2, p)
    np.testing.assert_allclose(q2, q_xyzw, atol=1e-15)
    np.testing.assert_allclose(quat_wxyz_to_dcm(np.asarray(rotations.quat_xyzw_to_wxyz(q2))), C, atol=1e-12)
    # scalar last on disk: a 90° turn about z is 0 0 sin45 cos45
    write_tum(f, np.array([0.0]), np.zeros((1, 3)), np.asarray(rotations.dcm_to_quat_xyzw(rot_z(np.pi / 2)))[None])
    line = [ln for ln in f.read_text().splitlines() if not ln.startswith("#")][0].split()
    assert len(line) == 8 and abs(float(line[6]) - np.sqrt(0.5)) < 1e-15 and abs(float(line[7]) - np.sqrt(0.5)) < 1e-15
    assert float(line[4]) == 0.0 and float(line[5]) == 0.0


def test_tum_matches_the_openvins_reader(tmp_path):
    from jaxnav.datasets import read_openvins_groundtruth

    rng = np.random.default_rng(8)
    p, C = _trajectory(rng, 20)
    q_xyzw = np.asarray(rotations.dcm_to_quat_xyzw(C))
    f = tmp_path / "traj.txt"
    write_tum(f, np.arange(20.0), p, q_xyzw)
    gt = read_openvins_groundtruth(f)
    assert np.linalg.norm(so3_log(np.swapaxes(quat_wxyz_to_dcm(gt.q_wxyz), 1, 2) @ C), axis=1).max() < 1e-12


def test_tum_malformed(tmp_path):
    f = tmp_path / "bad.txt"
    f.write_text("# t tx ty tz qx qy qz qw\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=rf"{f}:3: expected 8 columns, found 7"):
        read_tum(f)
    f.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 2\n")
    with pytest.raises(DataError, match=rf"{f}:2: quaternion norm 2.0000"):
        read_tum(f)
    f.write_text("1 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=rf"{f}:2: time .* does not increase"):
        read_tum(f)
    with pytest.raises(ValueError, match="write_tum"):
        write_tum(f, np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)))
