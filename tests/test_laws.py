"""Position law Eq. (39)-(45), (68)-(69) and attitude law Eq. (46)-(50), against independent
computations (Kronecker products, the printed unsimplified q-bar, closed-loop finite differences,
fine RK4 integrations)."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.attitude_law import (
    AttitudeParams,
    attitude_law,
    command_filter_step,
    desired_attitude,
    limit_tilt,
)
from flightstack.euler import coriolis_matrix, inertia_matrix, rotation_matrix
from flightstack.mathutil import sig
from flightstack.position_law import (
    FieldGradients,
    LeaderState,
    PositionParams,
    formation_errors,
    position_law,
    q_term,
    remark4_sat,
)

H_PAPER = np.array([[2, 0, 0, -1], [-1, 1, 0, 0], [-1, -1, 2, 0], [0, -1, -1, 2]], float)
OFFSETS = np.array([[-3, 3, 0], [3, 3, 0], [3, -3, 0], [-3, -3, 0]], float)
INF = math.inf
PAPER_POS = PositionParams(10.5, 4.1, 0.6, 50.0, 1.0, 0.1, 0.7, 1e9, 0.4, INF, INF, INF, 0.0, False)
PAPER_ATT = AttitudeParams(4.0, 1.0, 0.6, 10.0, 0.1, 0.7, 1e9, 10.0, math.radians(89), 0.1)
I_PAPER = np.array([0.015, 0.015, 0.026])

vec3 = st.lists(st.floats(-5, 5), min_size=3, max_size=3).map(np.array)


def test_formation_errors_equal_kronecker_form():
    """GIVEN random positions WHEN Eq. (40) is formed
    THEN it equals (H (x) I3)(X - 1 (x) Xt - h)."""
    rng = np.random.default_rng(1)
    p, v = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    p_t, v_t = rng.normal(size=3), rng.normal(size=3)
    e_w, de_w, e_X, de_X = formation_errors(p, v, p_t, v_t, OFFSETS, H_PAPER)
    HI = np.kron(H_PAPER, np.eye(3))
    ref = HI @ (p.ravel() - np.tile(p_t, 4) - OFFSETS.ravel())
    np.testing.assert_allclose(e_X.ravel(), ref, atol=1e-12)
    np.testing.assert_allclose(de_X.ravel(), HI @ (v.ravel() - np.tile(v_t, 4)), atol=1e-12)
    # Eq. (39): e_Xi = sum_j a_ij (X_i - X_j - h_ij) + a_i0 (X_i - X_t - h_it)
    A = np.diag(np.diag(H_PAPER)) - H_PAPER
    A[0, 0] = 0.0
    b0 = H_PAPER.sum(axis=1)
    for i in range(4):
        acc = b0[i] * (p[i] - p_t - OFFSETS[i])
        for j in range(4):
            acc += A[i, j] * (p[i] - p[j] - (OFFSETS[i] - OFFSETS[j]))
        np.testing.assert_allclose(e_X[i], acc, atol=1e-12)


def test_q_term_equals_printed_q_bar():
    """GIVEN gradient parts WHEN q is formed THEN it equals Eq. (42)'s printed q-bar,
    diag(K_T grad_Xt U_it - K_F sum grad_Xi U_ij) X_dot_t + K_o chi diag(grad_Xo U_io)
    sign(grad_Xo U_io), divided by grad_Xi U, plus X_dot_t."""
    rng = np.random.default_rng(2)
    gF, gT, gO = rng.normal(size=(3, 4, 3))
    v_t = rng.normal(size=3)
    chi = 0.4
    g = gF + gT + gO
    Q = q_term(gO, g, v_t, chi, np.ones(4))
    grad_Xt_Uit = -gT          # Eq. (13)
    grad_Xo_Uio = -gO
    qbar = (grad_Xt_Uit - gF) * v_t + chi * grad_Xo_Uio * np.sign(grad_Xo_Uio)
    qbar = qbar / g + v_t
    np.testing.assert_allclose(Q, qbar, rtol=1e-9, atol=1e-9)
    # outside the obstacle field q = 0
    assert np.all(q_term(gO, g, v_t, chi, np.zeros(4)) == 0.0)


def test_remark4_saturation_cases():
    """GIVEN |e|^(k-1)|e_dot| below/above u_s, and e = 0 WHEN Eq. (68)
    THEN u_f, u_s sign, u_s sign."""
    k, us = 0.6, 5.0
    e = np.array([[0.5, 1e-6, 0.0]])
    de = np.array([[1.0, -1.0, 2.0]])
    out = remark4_sat(e, de, k, us)
    assert out[0, 0] == 0.5 ** (k - 1) * 1.0        # 1.32 <= 5: unsaturated
    assert out[0, 1] == -us                           # 1e-6^-0.4 = 251 > 5: saturated
    assert out[0, 2] == us                            # singular point: saturated
    assert remark4_sat(np.zeros((1, 3)), np.zeros((1, 3)), k, us).tolist() == [[0.0, 0.0, 0.0]]


def test_position_law_gives_the_reaching_law_in_closed_loop():
    """GIVEN no APF field, exact d_hat and a double-integrator swarm WHEN Eq. (69) is applied
    THEN s_X obeys s_dot = -eta1 s - eta2 sig^alpha1(s) (checked by a small finite step)."""
    rng = np.random.default_rng(3)
    n, m, g = 4, np.full(4, 1.2), 9.81
    Hinv = np.linalg.inv(H_PAPER)
    p = rng.normal(size=(n, 3)) * 2 + 20 * np.arange(4)[:, None]   # far apart: no field
    v = rng.normal(size=(n, 3))
    p_t, v_t, a_t = np.array([0.0, 0, 0]), np.array([0.3, 0, 2]), np.array([0.1, 0, 0])
    d = rng.normal(size=(n, 3))
    z = np.zeros((n, 3))
    params = PAPER_POS._replace(u_s=1e12)

    def s_of(p, v, p_t, v_t):
        _, _, e_X, de_X = formation_errors(p, v, p_t, v_t, OFFSETS, H_PAPER)
        return params.beta1 * e_X + params.a * sig(e_X, params.k) + de_X

    out = position_law(p, v, LeaderState(p_t, v_t, a_t), OFFSETS, H_PAPER, Hinv, m, g, d,
                       FieldGradients(z, z, z, z, z, z), np.zeros(n), np.zeros(n), params)
    s0 = s_of(p, v, p_t, v_t)
    np.testing.assert_allclose(out.s_X, s0, atol=1e-12)
    acc = (out.u_W + d) / m[:, None] - g * np.array([0, 0, 1.0])
    dt = 1e-5

    def s_at(h):
        return s_of(p + v * h + 0.5 * acc * h**2, v + acc * h,
                    p_t + v_t * h + 0.5 * a_t * h**2, v_t + a_t * h)

    sdot = (s_at(dt) - s_at(-dt)) / (2 * dt)
    expected = -params.eta1 * s0 - params.eta2 * sig(s0, params.alpha1)
    # central difference: error O(dt^2 |s'''|) ~ 1e-6 relative here; |s| ~ 1e3
    np.testing.assert_allclose(sdot, expected, rtol=1e-7, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(vec3, st.floats(-math.pi, math.pi))
def test_desired_attitude_reproduces_direction_of_u(u, psi_d):
    """GIVEN a force demand with positive vertical part WHEN Eq. (46) gives Theta_d THEN the
    thrust axis R(Theta_d) z_B is parallel to u and the yaw is psi_d."""
    u = u.copy()
    u[2] = abs(u[2]) + 0.5
    Th = desired_attitude(u, psi_d)
    b3 = rotation_matrix(Th) @ np.array([0.0, 0, 1])
    np.testing.assert_allclose(b3, u / np.linalg.norm(u), atol=1e-9)
    assert Th[2] == psi_d


def test_limit_tilt_bounds_the_angle_and_keeps_heading():
    """GIVEN a steep or downward demand WHEN limited
    THEN tilt <= max, Ua3 >= min, xy direction kept."""
    out = limit_tilt(np.array([30.0, 40.0, 1.0]), math.radians(30), 3.0)
    assert out[2] == 3.0
    assert math.isclose(math.atan2(math.hypot(out[0], out[1]), out[2]), math.radians(30))
    assert math.isclose(math.atan2(out[1], out[0]), math.atan2(40, 30))
    same = limit_tilt(np.array([1.0, 0.0, 9.8]), math.radians(30), 3.0)
    np.testing.assert_array_equal(same, [1.0, 0.0, 9.8])


def test_command_filter_matches_fine_rk4():
    """GIVEN the critically damped filter WHEN stepped exactly THEN it equals fine RK4."""
    wn, dt = 10.0, 0.02
    x, xd, r = np.array([0.1, -0.2, 0.3]), np.array([1.0, 0.0, -0.5]), np.array([0.5, 0.5, 0.0])
    x1, xd1, xdd1 = command_filter_step(x, xd, r, wn, dt)
    y = np.concatenate([x, xd])
    f = lambda y: np.concatenate([y[3:], wn**2 * (r - y[:3]) - 2 * wn * y[3:]])  # noqa: E731
    h = dt / 2000
    for _ in range(2000):
        k1 = f(y)
        k2 = f(y + h / 2 * k1)
        k3 = f(y + h / 2 * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(x1, y[:3], atol=1e-12)
    np.testing.assert_allclose(xd1, y[3:], atol=1e-10)
    np.testing.assert_allclose(xdd1, f(y)[3:], atol=1e-8)


def test_attitude_law_gives_the_reaching_law_on_eq3():
    """GIVEN Eq. (3) with a known tau_d and tau_hat_d = tau_d WHEN Eq. (50) is applied THEN
    s_Theta obeys s_dot = -eta4 s - eta5 sig^alpha2(s) (one small exact step of Eq. (3))."""
    Th = np.array([0.2, -0.3, 0.5])
    dTh = np.array([0.4, 0.1, -0.2])
    Thd, dThd, ddThd = np.array([0.1, 0.1, 0.1]), np.array([0.0, 0.2, 0.0]), np.array([1, 0, -1.0])
    tau_d = np.array([0.1, -0.05, 0.02])
    p = PAPER_ATT._replace(u_s=1e12)
    tau, s0 = attitude_law(Th, dTh, Thd, dThd, ddThd, I_PAPER, tau_d, p)
    J = inertia_matrix(Th, I_PAPER)
    C = coriolis_matrix(Th, dTh, I_PAPER)
    ddTh = np.linalg.solve(J, tau + tau_d - C @ dTh)   # Eq. (3)
    dt = 1e-6

    def s_of(Th, dTh, Thd, dThd):
        e = Th - Thd
        return p.beta2 * e + p.b * sig(e, p.lam) + (dTh - dThd)


    def s_at(h):
        return s_of(Th + dTh * h + 0.5 * ddTh * h**2, dTh + ddTh * h,
                    Thd + dThd * h + 0.5 * ddThd * h**2, dThd + ddThd * h)

    np.testing.assert_allclose(s_of(Th, dTh, Thd, dThd), s0, atol=1e-12)
    expected = -p.eta4 * s0 - p.eta5 * sig(s0, p.alpha2)
    # central difference, error O(dt^2)
    np.testing.assert_allclose((s_at(dt) - s_at(-dt)) / (2 * dt), expected, rtol=1e-7,
                               atol=1e-7)
