"""Tests of flightstack.euler: Eqs. (1), (3), (4), (5) of Huang et al. 2020."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.euler import (
    body_torque_from_euler,
    coriolis_matrix,
    coriolis_p_term,
    euler_rate_matrix,
    euler_torque_from_body,
    inertia_matrix,
    inertia_matrix_dot,
    inertia_matrix_partial,
    rotation_matrix,
    solve3,
)

PAPER_I = np.array([0.015, 0.015, 0.026])  # Section 5, kg m^2

angle = st.floats(-np.pi, np.pi)
# pitch kept 0.17 rad away from the Remark 1 singularity so that J is well conditioned
pitch = st.floats(-1.4, 1.4)
rate = st.floats(-6.0, 6.0)
inertia = st.floats(0.005, 0.05)
torque = st.floats(-2.0, 2.0)


def vec3(elem):
    return st.tuples(elem, elem, elem).map(np.array)


attitudes = st.tuples(angle, pitch, angle).map(np.array)
rates = vec3(rate)
inertias = vec3(inertia)
torques = vec3(torque)


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def w_dot_matrix(Theta, Theta_dot):  # noqa: N803
    """Analytic dW/dt, written independently of the module (differentiating W by hand)."""
    phi, th, _ = Theta
    dphi, dth, _ = Theta_dot
    return np.array([
        [0.0, 0.0, -np.cos(th) * dth],
        [0.0, -np.sin(phi) * dphi,
         np.cos(phi) * np.cos(th) * dphi - np.sin(phi) * np.sin(th) * dth],
        [0.0, -np.cos(phi) * dphi,
         -np.sin(phi) * np.cos(th) * dphi - np.cos(phi) * np.sin(th) * dth],
    ])


@given(attitudes)
def test_rotation_matrix_is_proper_orthonormal(Theta):  # noqa: N803
    """GIVEN any ZYX angles WHEN R_WB is built by Eq. (1) THEN R^T R = I and det R = 1.

    Tolerance 1e-12: a handful of products of unit-size trig values, float64 rounding.
    """
    R = rotation_matrix(Theta)  # noqa: N806
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


@given(attitudes)
def test_rotation_matrix_is_rz_ry_rx(Theta):  # noqa: N803
    """GIVEN angles WHEN Eq. (1)'s entries are compared with Rz(psi) Ry(theta) Rx(phi)
    built from elementary rotations THEN they agree (1e-12, rounding)."""
    phi, th, psi = Theta
    assert np.allclose(rotation_matrix(Theta), rz(psi) @ ry(th) @ rx(phi), atol=1e-12)


def test_rotation_matrix_maps_body_thrust_axis():
    """GIVEN a pure roll of +90 deg WHEN body z is mapped to world THEN it points to -y_W
    (right-handed rotation about x takes +z to -y)."""
    R = rotation_matrix(np.array([np.pi / 2, 0.0, 0.0]))  # noqa: N806
    assert np.allclose(R @ np.array([0.0, 0.0, 1.0]), [0.0, -1.0, 0.0], atol=1e-15)


@given(attitudes, rates)
def test_euler_rate_matrix_gives_body_rates(Theta, Theta_dot):  # noqa: N803
    """GIVEN Theta, Theta_dot WHEN skew(w_B) = R^T dR/dt is formed with a central difference
    of Eq. (1) THEN w_B = W(Theta) Theta_dot.

    Tolerance 1e-6: central difference with h = 1e-6 s has O(h^2 |Theta_dot|^3) ~ 1e-10
    truncation and ~1e-10 rounding (eps / h).
    """
    h = 1e-6
    R_dot = (rotation_matrix(Theta + h * Theta_dot)  # noqa: N806
             - rotation_matrix(Theta - h * Theta_dot)) / (2 * h)
    S = rotation_matrix(Theta).T @ R_dot  # noqa: N806
    w_fd = np.array([S[2, 1], S[0, 2], S[1, 0]])
    assert np.allclose(euler_rate_matrix(Theta) @ Theta_dot, w_fd, atol=1e-6)


@given(attitudes, inertias)
def test_inertia_matrix_symmetric_positive_definite(Theta, I_diag):  # noqa: N803
    """GIVEN |theta| <= 1.4 WHEN J is built by Eq. (4) THEN J = J^T = W^T I W, J is positive
    definite and det J = I11 I22 I33 cos^2 theta (Remark 1, with J33 read as in
    docs/equations.md §2).

    Tolerances: relative 1e-9 (det of a matrix with entries ~1e-2, float64 rounding).
    """
    J = inertia_matrix(Theta, I_diag)  # noqa: N806
    W = euler_rate_matrix(Theta)  # noqa: N806
    assert np.array_equal(J, J.T)
    assert np.allclose(J, W.T @ np.diag(I_diag) @ W, rtol=1e-12, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(J) > 0.0)
    expected = I_diag[0] * I_diag[1] * I_diag[2] * np.cos(Theta[1]) ** 2
    assert np.linalg.det(J) == pytest.approx(expected, rel=1e-9)


def test_inertia_matrix_paper_entries():
    """GIVEN the paper's I and phi = 0.3, theta = 0.2 WHEN J is built THEN each entry is the
    printed formula (J33 with the C^2 phi C^2 theta factor on I33)."""
    phi, th = 0.3, 0.2
    i1, i2, i3 = PAPER_I
    J = inertia_matrix(np.array([phi, th, 0.7]), PAPER_I)  # noqa: N806
    cp, sp, ct, s_t = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th)
    assert J[0, 0] == pytest.approx(i1)
    assert J[0, 1] == 0.0
    assert J[0, 2] == pytest.approx(-i1 * s_t)
    assert J[1, 1] == pytest.approx(i2 * cp**2 + i3 * sp**2)
    assert J[1, 2] == pytest.approx((i2 - i3) * cp * sp * ct)
    assert J[2, 2] == pytest.approx(i1 * s_t**2 + i2 * sp**2 * ct**2 + i3 * cp**2 * ct**2)


@given(attitudes, rates, inertias)
def test_inertia_matrix_dot_matches_finite_difference(Theta, Theta_dot, I_diag):  # noqa: N803
    """GIVEN a trajectory Theta(t) = Theta + t Theta_dot WHEN dJ/dt is taken by central
    difference THEN it equals inertia_matrix_dot.

    Tolerance 1e-8 absolute (J entries <= 0.05, |Theta_dot| <= 6*sqrt(3): truncation
    ~h^2 * 0.05 * 10^3 = 5e-11, rounding ~1e-17 / 1e-6 = 1e-11).
    """
    h = 1e-6
    J_fd = (inertia_matrix(Theta + h * Theta_dot, I_diag)  # noqa: N806
            - inertia_matrix(Theta - h * Theta_dot, I_diag)) / (2 * h)
    assert np.allclose(inertia_matrix_dot(Theta, Theta_dot, I_diag), J_fd, atol=1e-8)


def kinetic_gradient_fd(Theta, Theta_dot, I_diag):  # noqa: N803
    """grad_Theta (Theta_dot^T J(Theta) Theta_dot) by central differences."""
    h = 1e-6
    g = np.zeros(3)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        qp = Theta_dot @ inertia_matrix(Theta + e, I_diag) @ Theta_dot
        qm = Theta_dot @ inertia_matrix(Theta - e, I_diag) @ Theta_dot
        g[k] = (qp - qm) / (2 * h)
    return g


@given(attitudes, rates, inertias)
def test_coriolis_matrix_identities(Theta, Theta_dot, I_diag):  # noqa: N803
    """GIVEN Theta, Theta_dot, I WHEN C is built by Eq. (5) THEN
    Theta_dot^T (J_dot - 2C) Theta_dot = 0 and
    C Theta_dot = J_dot Theta_dot - 1/2 grad(Theta_dot^T J Theta_dot) (gradient by finite
    differences) and p = C Theta_dot - J_dot Theta_dot.

    Tolerances: quadratic form 1e-12 (sums of ~1e-1 terms, rounding); gradient 1e-7
    (central difference, |Theta_dot|^2 <= 108 scaling the ~1e-10 FD error).
    """
    C = coriolis_matrix(Theta, Theta_dot, I_diag)  # noqa: N806
    J_dot = inertia_matrix_dot(Theta, Theta_dot, I_diag)  # noqa: N806
    assert Theta_dot @ (J_dot - 2 * C) @ Theta_dot == pytest.approx(0.0, abs=1e-12)
    grad = kinetic_gradient_fd(Theta, Theta_dot, I_diag)
    assert np.allclose(C @ Theta_dot, J_dot @ Theta_dot - 0.5 * grad, atol=1e-7)
    assert np.allclose(coriolis_p_term(Theta, Theta_dot, I_diag),
                       C @ Theta_dot - J_dot @ Theta_dot, atol=1e-14)


@given(attitudes, rates, inertias)
def test_coriolis_matrix_makes_jdot_minus_2c_skew(Theta, Theta_dot, I_diag):  # noqa: N803
    """GIVEN Theta, Theta_dot, I WHEN C is the Christoffel form of Eq. (5) THEN J_dot - 2C is
    skew-symmetric (every entry, not only the quadratic form), and C Theta_dot equals the
    printed reading sum_i dJ_kj/dTheta_i Theta_dot_i - 1/2 sum_i Theta_dot_i dJ_ij/dTheta_k.

    Tolerance 1e-12: sums of a few products of O(1) terms, rounding only.
    """
    C = coriolis_matrix(Theta, Theta_dot, I_diag)  # noqa: N806
    J_dot = inertia_matrix_dot(Theta, Theta_dot, I_diag)  # noqa: N806
    M = J_dot - 2 * C  # noqa: N806
    assert np.allclose(M, -M.T, atol=1e-12)
    printed = J_dot.copy()
    for k in range(2):
        dJ = inertia_matrix_partial(Theta, I_diag, k)  # noqa: N806
        printed[k] -= 0.5 * (Theta_dot @ dJ)
    assert np.allclose(C @ Theta_dot, printed @ Theta_dot, atol=1e-12)


def test_coriolis_matrix_zero_at_rest():
    """GIVEN zero Euler rates WHEN C is built THEN C = 0 (it is linear in Theta_dot)."""
    C = coriolis_matrix(np.array([0.4, -0.3, 1.0]), np.zeros(3), PAPER_I)  # noqa: N806
    assert np.array_equal(C, np.zeros((3, 3)))


@given(attitudes, torques)
def test_torque_round_trip(Theta, tau_B):  # noqa: N803
    """GIVEN tau_B WHEN mapped to tau_Theta = W^T tau_B and back THEN tau_B is recovered.

    Tolerance 1e-9: W^T has condition number <~ 1/cos(1.4) ~ 6 squared, float64 rounding.
    """
    tau_Theta = euler_torque_from_body(Theta, tau_B)  # noqa: N806
    assert np.allclose(tau_Theta, euler_rate_matrix(Theta).T @ tau_B, atol=1e-15)
    assert np.allclose(body_torque_from_euler(Theta, tau_Theta), tau_B, atol=1e-9)


@settings(max_examples=200)
@given(attitudes, rates, inertias, torques)
def test_eq3_equals_euler_rigid_body_equation(Theta, Theta_dot, I_diag, tau_B):  # noqa: N803
    """GIVEN a state and a body torque WHEN Theta_ddot is solved from Eq. (3)
    (J Theta_ddot + C Theta_dot = W^T tau_B) and mapped to w_dot = W Theta_ddot + W_dot Theta_dot
    (W_dot written independently, by hand) THEN I w_dot + w x I w = tau_B (Euler).

    Tolerance 1e-9 N m absolute: torques <= 3.5 N m, solve with cond(J) <~ 1e3 at |theta|<=1.4.
    """
    J = inertia_matrix(Theta, I_diag)  # noqa: N806
    C = coriolis_matrix(Theta, Theta_dot, I_diag)  # noqa: N806
    Theta_ddot = np.linalg.solve(J, euler_torque_from_body(Theta, tau_B) - C @ Theta_dot)  # noqa: N806
    W = euler_rate_matrix(Theta)  # noqa: N806
    w_B = W @ Theta_dot  # noqa: N806
    w_dot_B = W @ Theta_ddot + w_dot_matrix(Theta, Theta_dot) @ Theta_dot  # noqa: N806
    Iw = I_diag * w_B  # noqa: N806
    lhs = I_diag * w_dot_B + np.cross(w_B, Iw)
    assert np.allclose(lhs, tau_B, atol=1e-9)


def test_w_dot_matrix_helper_matches_finite_difference():
    """GIVEN the hand-written dW/dt used above WHEN compared with a central difference of W
    THEN they agree (1e-8), so the Euler-equation test rests on a correct helper."""
    Theta = np.array([0.7, -0.5, 0.2])  # noqa: N806
    Theta_dot = np.array([1.3, -2.0, 0.8])  # noqa: N806
    h = 1e-6
    fd = (euler_rate_matrix(Theta + h * Theta_dot)
          - euler_rate_matrix(Theta - h * Theta_dot)) / (2 * h)
    assert np.allclose(w_dot_matrix(Theta, Theta_dot), fd, atol=1e-8)


matrix_entry = st.floats(-10.0, 10.0)


@given(st.lists(matrix_entry, min_size=9, max_size=9), vec3(matrix_entry))
def test_solve3_matches_numpy(entries, b):
    """GIVEN a well-conditioned 3x3 A (cond < 1e6) WHEN A x = b is solved THEN x matches
    numpy.linalg.solve within cond(A) * 1e-13 relative (partial pivoting is backward stable)."""
    A = np.array(entries).reshape(3, 3)  # noqa: N806
    cond = np.linalg.cond(A)
    if not np.isfinite(cond) or cond > 1e6:
        A = A + 25.0 * np.eye(3)  # noqa: N806 - shift into a well-conditioned case
        cond = np.linalg.cond(A)
    x = solve3(A, b)
    x_ref = np.linalg.solve(A, b)
    scale = max(1.0, np.max(np.abs(x_ref)))
    assert np.allclose(x, x_ref, atol=cond * 1e-13 * scale)


def test_solve3_needs_pivoting():
    """GIVEN A with a zero (1,1) entry WHEN solved THEN the row swap gives the exact answer."""
    A = np.array([[0.0, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 4.0]])  # noqa: N806
    assert np.array_equal(solve3(A, np.array([2.0, 3.0, 8.0])), [3.0, 1.0, 2.0])


def test_solve3_singular_is_finite_or_inf_not_raised():
    """GIVEN a singular A WHEN solved THEN no exception is raised (pivot floored)."""
    x = solve3(np.zeros((3, 3)), np.array([1.0, 0.0, 0.0]))
    assert x.shape == (3,)


def test_compiled_euler_equals_python():
    """GIVEN the module compiled by flightstack.accel WHEN each function is evaluated on a few
    inputs THEN the compiled result equals the CPython result (1e-13, op-order rounding)."""
    from flightstack.accel import compile_modules

    fns = compile_modules(["flightstack.euler"])
    import flightstack.euler as ref

    rng = np.random.default_rng(7)
    for _ in range(3):
        Theta = rng.uniform(-1.2, 1.2, 3)  # noqa: N806
        Td = rng.normal(size=3)  # noqa: N806
        tau = rng.normal(size=3)
        cases = {
            "rotation_matrix": (Theta,),
            "euler_rate_matrix": (Theta,),
            "inertia_matrix": (Theta, PAPER_I),
            "inertia_matrix_dot": (Theta, Td, PAPER_I),
            "coriolis_matrix": (Theta, Td, PAPER_I),
            "coriolis_p_term": (Theta, Td, PAPER_I),
            "euler_torque_from_body": (Theta, tau),
            "body_torque_from_euler": (Theta, tau),
            "solve3": (inertia_matrix(Theta, PAPER_I), tau),
        }
        for name, args in cases.items():
            got = fns[name](*args)
            want = getattr(ref, name)(*args)
            assert np.allclose(got, want, rtol=1e-13, atol=1e-15), name
