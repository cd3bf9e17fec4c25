"""SO(3) Exp/Log, quaternion/DCM/Euler conversions (checked against OpenCV where possible)."""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from jaxnav import rotations as R

vec3 = arrays(np.float64, 3, elements=st.floats(-3.0, 3.0, allow_nan=False))
exp_j = jax.jit(R.so3_exp)
log_j = jax.jit(R.so3_log)


@settings(max_examples=60, deadline=None)
@given(vec3)
def test_exp_matches_opencv_rodrigues(phi):
    ref, _ = cv2.Rodrigues(phi.reshape(3, 1))
    np.testing.assert_allclose(np.asarray(exp_j(phi)), ref, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(vec3)
def test_log_inverts_exp(phi):
    theta = np.linalg.norm(phi)
    if theta >= math.pi - 1e-3:  # Log returns the angle in [0, π): keep inside it
        phi = phi * (math.pi - 1e-3) / theta
    C = exp_j(phi)
    np.testing.assert_allclose(np.asarray(log_j(C)), phi, atol=1e-10)


@pytest.mark.parametrize("theta", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 1.0, math.pi - 1e-6, math.pi - 1e-9, math.pi])
def test_exp_log_values_and_gradients_finite(theta):
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    phi = jnp.asarray(theta * axis)
    C = R.so3_exp(phi)
    assert np.allclose(np.asarray(C @ C.T), np.eye(3), atol=1e-14)
    back = R.so3_log(C)
    # at exactly π the axis sign is ambiguous; compare the rotations
    np.testing.assert_allclose(np.asarray(R.so3_exp(back)), np.asarray(C), atol=1e-12)
    if theta < math.pi - 1e-7:
        np.testing.assert_allclose(np.asarray(back), np.asarray(phi), atol=1e-9)
    g_exp = jax.grad(lambda p: jnp.sum(R.so3_exp(p) * jnp.arange(9.0).reshape(3, 3)))(phi)
    g_log = jax.grad(lambda c: jnp.sum(R.so3_log(c) * jnp.array([1.0, 2.0, 3.0])))(C)
    assert np.all(np.isfinite(np.asarray(g_exp)))
    assert np.all(np.isfinite(np.asarray(g_log)))


def test_exp_jacobian_at_zero_is_skew_generators():
    J = jax.jacfwd(R.so3_exp)(jnp.zeros(3))  # (3, 3, 3): dC/dphi_k = [e_k]x
    for k in range(3):
        np.testing.assert_allclose(np.asarray(J[..., k]), np.asarray(R.skew(jnp.eye(3)[k])), atol=1e-15)


def test_log_gradient_matches_finite_differences_near_pi():
    axis = jnp.array([0.0, 0.6, 0.8])
    phi0 = (math.pi - 1e-3) * axis
    f = lambda p: R.so3_log(R.so3_exp(p))  # noqa: E731  identity below π
    J = np.asarray(jax.jacfwd(f)(phi0))
    np.testing.assert_allclose(J, np.eye(3), atol=1e-6)


def test_right_jacobian_matches_finite_differences():
    phi = jnp.array([0.4, -0.2, 0.9])
    Jr = np.asarray(R.so3_right_jacobian(phi))
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        lhs = np.asarray(R.so3_log(R.so3_exp(phi).T @ R.so3_exp(phi + d))) / eps
        np.testing.assert_allclose(lhs, Jr[:, k], atol=1e-6)


def test_quaternion_orders_and_conventions():
    th = 0.7
    q_wxyz = jnp.array([math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)])
    Rz = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    np.testing.assert_allclose(np.asarray(R.quat_wxyz_to_dcm(q_wxyz)), Rz, atol=1e-15)
    q_xyzw = R.quat_wxyz_to_xyzw(q_wxyz)
    np.testing.assert_allclose(np.asarray(q_xyzw), [0, 0, math.sin(th / 2), math.cos(th / 2)])
    np.testing.assert_allclose(np.asarray(R.quat_xyzw_to_dcm(q_xyzw)), Rz, atol=1e-15)
    np.testing.assert_allclose(np.asarray(R.dcm_to_quat_xyzw(Rz)), np.asarray(q_xyzw), atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(vec3, vec3)
def test_quaternion_roundtrip_and_product(a, b):
    Ca, Cb = R.so3_exp(a), R.so3_exp(b)
    qa, qb = R.dcm_to_quat_wxyz(Ca), R.dcm_to_quat_wxyz(Cb)
    assert float(qa[0]) >= 0.0
    np.testing.assert_allclose(np.asarray(R.quat_wxyz_to_dcm(qa)), np.asarray(Ca), atol=1e-12)
    prod = R.quat_wxyz_to_dcm(R.quat_wxyz_multiply(qa, qb))
    np.testing.assert_allclose(np.asarray(prod), np.asarray(Ca @ Cb), atol=1e-12)


def test_dcm_to_quat_all_shepperd_branches():
    # rotations by ~π about each axis exercise the three diagonal branches
    for axis in np.eye(3):
        C = R.so3_exp(jnp.asarray((math.pi - 0.01) * axis))
        q = R.dcm_to_quat_wxyz(C)
        np.testing.assert_allclose(np.asarray(R.quat_wxyz_to_dcm(q)), np.asarray(C), atol=1e-12)
        g = jax.grad(lambda c: jnp.sum(R.dcm_to_quat_wxyz(c)))(C)
        assert np.all(np.isfinite(np.asarray(g)))


@settings(max_examples=40, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_roundtrip(roll, pitch, yaw):
    C = R.euler_zyx_to_dcm(roll, pitch, yaw)
    np.testing.assert_allclose(np.asarray(R.dcm_to_euler_zyx(C)), [roll, pitch, yaw], atol=1e-9)


def test_euler_is_z_y_x_sequence():
    r, p, y = 0.1, -0.2, 0.3
    Rx, _ = cv2.Rodrigues(np.array([[r], [0.0], [0.0]]))
    Ry, _ = cv2.Rodrigues(np.array([[0.0], [p], [0.0]]))
    Rz, _ = cv2.Rodrigues(np.array([[0.0], [0.0], [y]]))
    np.testing.assert_allclose(np.asarray(R.euler_zyx_to_dcm(r, p, y)), Rz @ Ry @ Rx, atol=1e-15)


def test_orthonormalize_projects_onto_so3():
    C = np.asarray(R.so3_exp(jnp.array([0.2, 0.1, -0.4]))) + 1e-6 * np.arange(9).reshape(3, 3)
    Q = np.asarray(R.orthonormalize(C))
    np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(Q) > 0
    assert np.abs(Q - C).max() < 1e-5


def test_one_formula_for_both_namespaces():
    """Each function computes in its inputs' namespace (module docstring): NumPy inputs give
    NumPy float64, a JAX input gives a JAX array, and the two agree to rounding: exactly where
    the function only moves or negates entries, within 1e-14 (about 50 ulp of a unit-sized
    entry: XLA fuses and reorders the few floating-point operations) for the formulas, looser
    only for the log near π (1e-10: ∂Log/∂C grows like 1/sin θ there)."""
    rng = np.random.default_rng(3)
    phi = rng.normal(size=(200, 3)) * 1.5
    phi[:3] *= 1e-9
    phi[3] = [np.pi - 1e-7, 0.0, 0.0]
    rpy = rng.uniform(-1, 1, size=(50, 3))
    a, b = rng.normal(size=(2, 20, 3))
    C = R.so3_exp(phi)
    q = R.dcm_to_quat_wxyz(C)
    qa, qb = q[:20], q[20:40]
    cases = [
        (R.so3_exp, (phi,), 1e-14), (R.dcm_to_quat_wxyz, (C,), 1e-14), (R.so3_log, (C[4:],), 1e-10),
        (R.euler_zyx_to_dcm, tuple(rpy.T), 1e-14), (R.dcm_to_euler_zyx, (C[:50],), 1e-14),
        (R.quat_wxyz_to_xyzw, (q,), 0.0), (R.quat_xyzw_to_wxyz, (q,), 0.0), (R.skew, (a,), 0.0),
        (R.vee, (R.skew(a),), 0.0), (R.quat_wxyz_multiply, (qa, qb), 1e-14), (R.quat_wxyz_to_dcm, (q,), 1e-14),
        (R.so3_right_jacobian, (phi[5],), 1e-14), (R.orthonormalize, (C[:10] + 1e-6,), 1e-14),
        (lambda x: R.rot_axis(1, x), (0.7,), 1e-14), (R.quat_wxyz_slerp, (qa, qb, np.linspace(0, 1, 20)), 1e-14),
    ]  # fmt: skip
    for f, args, tol in cases:
        out_np = f(*args)
        out_jax = f(*(jnp.asarray(x) for x in args))
        assert type(out_np) is np.ndarray and out_np.dtype == np.float64, f
        assert isinstance(out_jax, jax.Array), f
        np.testing.assert_allclose(out_np, np.asarray(out_jax), atol=tol, rtol=0, err_msg=str(f))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R.skew(a), b), np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(R.quat_wxyz_to_dcm(R.quat_wxyz_multiply(qa, qb)), C[:20] @ C[20:40], atol=1e-13)
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = 0.7
        np.testing.assert_allclose(R.rot_axis(axis, 0.7), R.so3_exp(e), atol=1e-15)
    Q = R.orthonormalize(np.diag([1.0, 1.0, -1.0]) @ C[7])  # an improper input: the nearest rotation
    assert np.linalg.det(Q) > 0


def test_slerp_is_the_geodesic():
    """``quat_wxyz_slerp(q0, q1, s)`` lies on the geodesic: ``Log(C0ᵀ C(s)) = s Log(C0ᵀ C1)``
    (for arcs below π), takes the shorter arc when ``q1`` has the other sign, and returns the
    ends at ``s = 0, 1``."""
    rng = np.random.default_rng(5)
    C0 = R.so3_exp(rng.normal(size=(30, 3)))
    d = rng.normal(size=(30, 3))
    d *= (rng.uniform(1e-10, 3.0, size=30) / np.linalg.norm(d, axis=1))[:, None]
    C1 = C0 @ R.so3_exp(d)
    q0, q1 = R.dcm_to_quat_wxyz(C0), -R.dcm_to_quat_wxyz(C1)  # the other sign: still one rotation
    s = rng.uniform(0.0, 1.0, size=30)
    Cs = R.quat_wxyz_to_dcm(R.quat_wxyz_slerp(q0, q1, s))
    np.testing.assert_allclose(R.so3_log(np.swapaxes(C0, 1, 2) @ Cs), s[:, None] * d, atol=1e-10)
    np.testing.assert_allclose(R.quat_wxyz_to_dcm(R.quat_wxyz_slerp(q0, q1, np.ones(30))), C1, atol=1e-12)
    np.testing.assert_allclose(R.quat_wxyz_to_dcm(R.quat_wxyz_slerp(q0, q1, np.zeros(30))), C0, atol=1e-12)
