"""Tests of flightstack/observers.py: Eqs. (22)-(27) (force) and (32)-(37) (torque).

Oracles are written here independently of the module: a double integrator and a rigid body
(Euler's equation in body axes, not Eq. (3)) integrated finely with RK4, the paper's Section 5
disturbances, a fine RK4 integration of Eq. (26), and forward Euler to show why it is not used.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.observers import (
    ForceObserverParams,
    ForceObserverState,
    force_observer_init,
    force_observer_step,
    force_params_paper,
    observer_error_flow,
    torque_observer_init,
    torque_observer_step,
    torque_params_paper,
)

G = 9.80665
DT = 0.002  # the paper scenario's control period
MASS = np.array([1.2, 0.9])
I_PAPER = np.array([0.015, 0.015, 0.026])  # Section 5


# ---------------------------------------------------------------- force plant (test oracle)
def d_paper(t):
    """Section 5 force disturbance, N, world."""
    return np.array([np.sin(t) + 0.5 * np.cos(0.5 * t) + 0.5 * np.sin(0.7 * t),
                     0.5 * np.sin(0.2 * t) + 0.5 * np.cos(0.4 * t),
                     np.cos(t) + 0.5 * np.sin(0.5 * t)])


def u_test(t):
    """Applied force (N, 3): hover thrust plus smooth manoeuvring terms (|u_dot| <= 6 N/s)."""
    u = np.zeros((2, 3))
    for i in range(2):
        u[i] = [2.0 * np.sin(1.3 * t + i), -1.5 * np.cos(0.7 * t), MASS[i] * G + np.sin(2.0 * t)]
    return u


def accel_true(t):
    """v_dot = (u + d)/m - g z_I for both vehicles."""
    a = (u_test(t) + d_paper(t)[None, :]) / MASS[:, None]
    a[:, 2] -= G
    return a


def fly_force(params, dt, n_steps, xe_hat0, sub=10):
    """Sampled run of the force observer on the double integrator.

    Returns the true d, d_hat, x_tilde (from the state) per sample, and the sampled x_e, plus
    the continuous x_e of Eq. (24) (x_e_dot = d/m - k11 x_e, x_e(0) = 0) at the samples.
    """
    v = np.zeros((2, 3))
    xe_cont = np.zeros((2, 3))
    state = force_observer_init(v, xe_hat0)
    h = dt / sub

    def rhs(t, y):
        v_dot = accel_true(t)
        xe_dot = (d_paper(t)[None, :] / MASS[:, None]) - params.k11 * y[1]
        return np.stack([v_dot, xe_dot])

    y = np.stack([v, xe_cont])
    out = {"d": [], "d_hat": [], "xt": [], "xe": [], "xe_split": [], "xe_cont": []}
    t = 0.0
    for k in range(1, n_steps + 1):
        for _ in range(sub):
            k1 = rhs(t, y)
            k2 = rhs(t + h / 2, y + h / 2 * k1)
            k3 = rhs(t + h / 2, y + h / 2 * k2)
            k4 = rhs(t + h, y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
        t = k * dt
        v_now = y[0]
        f_w = accel_true(t)
        f_w[:, 2] += G  # accelerometer: specific force = v_dot + g z_I (exact)
        state, d_hat = force_observer_step(state, v_now, f_w, u_test(t), MASS, G, params, dt)
        out["d"].append(np.tile(d_paper(t), (2, 1)))
        out["d_hat"].append(d_hat)
        out["xt"].append(state.xe_tilde)
        out["xe"].append(v_now - state.x_a)
        out["xe_split"].append(state.xe_hat + state.xe_tilde)
        out["xe_cont"].append(y[1].copy())
    return {k: np.array(v) for k, v in out.items()}


def settle_time(e0, c, k, alpha):
    """Closed-form arrival time of e_dot = -c e - k sig^alpha(e) (derived in the test, Lemma 1)."""
    return np.log(1.0 + c * np.abs(e0) ** (1.0 - alpha) / k) / (c * (1.0 - alpha))


def rk4_error_ode(e0, c, k, alpha, t, n):
    """Fine RK4 of Eq. (26) on a scalar."""
    def f(e):
        return -c * e - k * np.sign(e) * abs(e) ** alpha

    h = t / n
    e = e0
    for _ in range(n):
        k1 = f(e)
        k2 = f(e + h / 2 * k1)
        k3 = f(e + h / 2 * k2)
        k4 = f(e + h * k3)
        e = e + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return e


XE_HAT0 = np.array([[0.5, -0.3, 0.2], [-1.0, 0.05, 0.8]])


# ---------------------------------------------------------------- force observer
def test_force_observer_finite_time_convergence_paper_gains():
    """GIVEN the paper's gains, the double integrator with Section 5's d(t), exact accelerometer,
    an initial error x_tilde(0) = -xe_hat0 != 0, dt = 2 ms
    WHEN the observer runs for 0.5 s
    THEN x_tilde reaches exactly 0 no later than one step after the closed-form arrival time and
    stays 0; before that d - d_hat = m k11 x_tilde (Eq. (30)); after it |d - d_hat| < 1e-9 N
    (float rounding of m f - u with |u| ~ 12 N is ~1e-14 N)."""
    p = force_params_paper()
    r = fly_force(p, DT, 250, XE_HAT0)
    xt = r["xt"]
    assert np.all(xt[0] != 0.0)
    zero = np.all(xt.reshape(len(xt), -1) == 0.0, axis=1)
    k_star = int(np.argmax(zero))
    assert zero[k_star] and np.all(zero[k_star:])
    t_pred = settle_time(-XE_HAT0, p.k12 * p.k13, p.k14, p.alpha11).max()
    # sample index k (0-based) is time (k+1) dt
    assert (k_star + 1) * DT <= t_pred + DT
    assert (k_star + 1) * DT > t_pred - DT
    err = r["d"] - r["d_hat"]
    np.testing.assert_allclose(err[:k_star], MASS[None, :, None] * p.k11 * xt[:k_star],
                               atol=1e-9)
    assert np.max(np.abs(err[k_star:])) < 1e-9
    # the state splits x_e = v - x_a into xe_hat + xe_tilde (to rounding of |x_e| <= 1 m/s)
    np.testing.assert_allclose(r["xe_split"], r["xe"], rtol=0, atol=1e-14)


def test_force_observer_bookkeeping_tracks_continuous_xe():
    """GIVEN the same run for 5 s
    WHEN the sampled x_e = v - x_a (Eq. (24), exact with v, u held) is compared with the
    continuous x_e (x_e_dot = d/m - k11 x_e)
    THEN they agree within the hold bound n dt^2 max|u_dot| / (2 m) = 0.034 m/s (a crude,
    no-cancellation bound; x_e itself grows to several m/s)."""
    p = force_params_paper()
    n = 2500
    r = fly_force(p, DT, n, np.zeros((2, 3)), sub=4)
    bound = n * DT**2 * 6.0 / (2 * MASS.min())
    assert np.max(np.abs(r["xe_cont"])) > 1.0
    assert np.max(np.abs(r["xe"] - r["xe_cont"])) < bound


@settings(max_examples=60, deadline=None)
@given(e0=st.floats(1e-3, 3.0), neg=st.booleans(), c=st.floats(1.0, 800.0),
       k=st.floats(0.1, 20.0), alpha=st.floats(0.5, 0.95), frac=st.floats(0.05, 0.6))
def test_error_flow_equals_fine_rk4(e0, neg, c, k, alpha, frac):
    """GIVEN Eq. (26) with random gains and initial error
    WHEN the closed form is evaluated at a fraction (<= 0.6) of the arrival time
    THEN it equals a fine RK4 integration to 1e-6 relative (RK4 with h (c + k|e|^(alpha-1))
    <= 0.01 everywhere: relative truncation ~ 1e-10 per step), keeps the sign, and is 0 just
    after the arrival time but not just before."""
    e0 = -e0 if neg else e0
    t_s = settle_time(e0, c, k, alpha)
    t = frac * t_s
    got = observer_error_flow(np.array([[e0]]), c, k, alpha, t)[0, 0]
    # RK4 step from the largest local rate c + k |e|^(alpha-1) (reached at the end): h rate <= 0.01
    rate = c + k * abs(got) ** (alpha - 1.0)
    n = int(max(200, np.ceil(t * rate / 0.01)))
    ref = rk4_error_ode(e0, c, k, alpha, t, n)
    assert np.sign(got) == np.sign(e0)
    assert abs(got - ref) <= 1e-6 * abs(ref) + 1e-15
    assert observer_error_flow(np.array([[e0]]), c, k, alpha, t_s * 1.001)[0, 0] == 0.0
    assert observer_error_flow(np.array([[e0]]), c, k, alpha, t_s * 0.99)[0, 0] != 0.0


@settings(max_examples=60, deadline=None)
@given(e0=st.floats(-3.0, 3.0), t1=st.floats(0.0, 0.05), t2=st.floats(0.0, 0.05))
def test_error_flow_semigroup(e0, t1, t2):
    """GIVEN the paper's force-observer error dynamics
    WHEN the flow is applied for t1 then t2
    THEN it equals the flow for t1 + t2 (an exact solution composes; tolerance 1e-12 relative
    to |e0| for rounding of the power laws), and |e| never grows."""
    p = force_params_paper()
    c = p.k12 * p.k13
    e = np.array([[e0]])
    two = observer_error_flow(observer_error_flow(e, c, p.k14, p.alpha11, t1), c, p.k14,
                              p.alpha11, t2)
    one = observer_error_flow(e, c, p.k14, p.alpha11, t1 + t2)
    assert abs(two[0, 0] - one[0, 0]) <= 1e-12 * max(abs(e0), 1e-300)
    assert abs(one[0, 0]) <= abs(e0) * (1.0 + 1e-12)


def test_force_observer_stable_at_5ms_where_forward_euler_is_not():
    """GIVEN the paper's gains (k12 k13 = 560 1/s: forward Euler needs dt < 2/560 = 3.57 ms)
    WHEN Eq. (26) is stepped at dt = 5 ms by forward Euler and the observer runs at dt = 5 ms
    THEN forward Euler grows |x_tilde| by > 100x in 20 steps (and converges at 3 ms), while the
    observer's |x_tilde| never grows, reaches exactly 0, and d_hat is exact (< 1e-9 N) after."""
    p = force_params_paper()
    c = p.k12 * p.k13

    def euler(e, dt, n):
        for _ in range(n):
            e = e + dt * (-c * e - p.k14 * np.sign(e) * abs(e) ** p.alpha11)
        return e

    assert abs(euler(0.5, 0.005, 20)) > 100 * 0.5
    assert abs(euler(0.5, 0.003, 200)) < 1e-6
    dt = 0.005
    r = fly_force(p, dt, 100, XE_HAT0, sub=20)
    mag = np.abs(r["xt"])
    assert np.all(np.diff(mag, axis=0) <= 0.0)
    assert np.all(mag[-1] == 0.0)
    k_star = int(np.argmax(np.all(mag.reshape(len(mag), -1) == 0.0, axis=1)))
    assert np.max(np.abs(r["d"][k_star:] - r["d_hat"][k_star:])) < 1e-9


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dt=st.floats(1e-4, 0.02))
def test_force_estimate_is_inverse_dynamics(seed, dt):
    """GIVEN an arbitrary state, inputs and gains
    WHEN one step is taken
    THEN Eq. (27) equals m f - u - m k11 x_tilde with x_tilde the new (v - x_a) - xe_hat
    (tolerance 1e-9 relative to the largest term, for rounding)."""
    rng = np.random.default_rng(seed)
    n = 3
    params = ForceObserverParams(*rng.uniform(0.01, 10.0, 4), rng.uniform(0.5, 0.95))
    state = ForceObserverState(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                               rng.normal(size=(n, 3)))
    v, f, u = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 10, rng.normal(size=(n, 3)) * 10
    m = rng.uniform(0.5, 2.0, n)
    new, d_hat = force_observer_step(state, v, f, u, m, G, params, dt)
    xt = new.xe_tilde
    np.testing.assert_allclose(new.xe_hat + new.xe_tilde, v - new.x_a, rtol=0, atol=1e-12)
    expect = m[:, None] * f - u - m[:, None] * params.k11 * xt
    scale = np.max(np.abs(m[:, None] * f)) + np.max(np.abs(u)) + 1.0
    np.testing.assert_allclose(d_hat, expect, rtol=0, atol=1e-9 * scale)


# ---------------------------------------------------------------- rigid-body plant (oracle)
def w_mat(th):
    """W(Theta): w_B = W Theta_dot (ZYX), written independently of flightstack.euler."""
    cp, sp, ct, stt = np.cos(th[0]), np.sin(th[0]), np.cos(th[1]), np.sin(th[1])
    return np.array([[1.0, 0.0, -stt], [0.0, cp, sp * ct], [0.0, -sp, cp * ct]])


def p_lagrange(th, th_dot, i_diag):
    """p = C Theta_dot - J_dot Theta_dot = -d/dTheta (1/2 w^T I w), w = W(Theta) Theta_dot."""
    cp, sp, ct, stt = np.cos(th[0]), np.sin(th[0]), np.cos(th[1]), np.sin(th[1])
    dw_dphi = np.array([[0, 0, 0], [0, -sp, cp * ct], [0, -cp, -sp * ct]]) @ th_dot
    dw_dth = np.array([[0, 0, -ct], [0, 0, -sp * stt], [0, 0, -cp * stt]]) @ th_dot
    iw = i_diag * (w_mat(th) @ th_dot)
    return -np.array([dw_dphi @ iw, dw_dth @ iw, 0.0])


def tau_d_paper(t):
    """Section 5 torque disturbance, N m, Euler-angle coordinates."""
    return np.array([0.1 * np.sin(t), 0.1 * np.cos(t), 0.2 * np.sin(2 * t)])


def tau_applied(t, th, th_dot, i):
    """Applied generalised torque: PD about a moving reference (keeps |theta| well below 90 deg)."""
    ref = np.array([0.3 * np.sin(1.3 * t + i), 0.25 * np.sin(0.9 * t + 0.4), 0.5 * np.sin(0.5 * t)])
    return -0.5 * (th - ref) - 0.1 * th_dot


def body_rhs(t, y, i):
    """Euler's equation: I w_dot = W^-T (tau_Theta + tau_d) - w x I w; Theta_dot = W^-1 w;
    q_dot = tau_Theta - p (the integral the observer needs)."""
    th, w = y[0], y[1]
    wm = w_mat(th)
    th_dot = np.linalg.solve(wm, w)
    tau_th = tau_applied(t, th, th_dot, i)
    tau_b = np.linalg.solve(wm.T, tau_th + tau_d_paper(t))
    w_dot = (tau_b - np.cross(w, I_PAPER * w)) / I_PAPER
    return np.stack([th_dot, w_dot, tau_th - p_lagrange(th, th_dot, I_PAPER)])


def fly_torque(params, dt, n_steps, theta_hat0, sub=8):
    """Sampled run of the torque observer on two rigid bodies; returns per-sample arrays."""
    n = 2
    y = [np.stack([np.array([0.1, -0.2, 0.3]) * (i + 1), np.array([0.5, -0.3, 0.2]),
                   np.zeros(3)]) for i in range(n)]
    inertia = np.tile(I_PAPER, (n, 1))

    def sample(y):
        th = np.array([yi[0] for yi in y])
        th_dot = np.array([np.linalg.solve(w_mat(yi[0]), yi[1]) for yi in y])
        return th, th_dot

    th, th_dot = sample(y)
    state = torque_observer_init(th, th_dot, inertia, theta_hat0)
    theta_e_cont = np.zeros((n, 3))  # Eq. (34) integrated finely, theta_e(0) = 0
    h = dt / sub
    out = {"hat": [], "mid": [], "end": [], "tt": [], "theta_e": [], "theta_e_cont": [],
           "inv": [], "th": []}
    t = 0.0
    for k in range(1, n_steps + 1):
        q0 = np.array([yi[2] for yi in y])
        for _ in range(sub):
            for i in range(n):
                k1 = body_rhs(t, y[i], i)
                k2 = body_rhs(t + h / 2, y[i] + h / 2 * k1, i)
                k3 = body_rhs(t + h / 2, y[i] + h / 2 * k2, i)
                k4 = body_rhs(t + h, y[i] + h * k3, i)
                y[i] = y[i] + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

            def f34(tt, x):
                return -params.k21 * x - params.k21 * tau_d_paper(tt)[None, :]

            a1 = f34(t, theta_e_cont)
            a2 = f34(t + h / 2, theta_e_cont + h / 2 * a1)
            a3 = f34(t + h / 2, theta_e_cont + h / 2 * a2)
            a4 = f34(t + h, theta_e_cont + h * a3)
            theta_e_cont = theta_e_cont + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
            t += h
        t = k * dt
        th, th_dot = sample(y)
        int_tau_p = np.array([yi[2] for yi in y]) - q0
        state, tau_hat = torque_observer_step(state, th, th_dot, int_tau_p, inertia, params, dt)
        out["hat"].append(tau_hat)
        out["mid"].append(np.tile(tau_d_paper(t - dt / 2), (n, 1)))
        out["end"].append(np.tile(tau_d_paper(t), (n, 1)))
        out["tt"].append(state.theta_e_tilde)
        out["theta_e"].append(state.theta_e)
        out["theta_e_cont"].append(theta_e_cont.copy())
        out["inv"].append(state.theta_e - params.k21 * (state.int33 - state.J_a))
        out["inv"].append(state.theta_e - state.theta_e_hat - state.theta_e_tilde)
        out["th"].append(th)
    return {k: np.array(v) for k, v in out.items()}


THETA_HAT0 = np.array([[0.02, -0.01, 0.03], [-0.005, 0.015, -0.02]])


@pytest.fixture(scope="module")
def torque_run():
    return fly_torque(torque_params_paper(), DT, 500, THETA_HAT0)


def test_torque_observer_finite_time_and_half_period_delay(torque_run):
    """GIVEN two rigid bodies with I = diag(0.015, 0.015, 0.026) simulated by Euler's equation
    (tau_B = W^-T (tau_Theta + tau_d)), Section 5's tau_d, the paper's gains, dt = 2 ms,
    theta_tilde(0) = -theta_hat0 != 0
    WHEN the torque observer runs for 1 s
    THEN theta_tilde reaches exactly 0 by one step after the closed-form arrival time and stays;
    before, tau_d_avg - tau_hat = -theta_tilde (Eq. (37), sign fixed); after, tau_hat matches
    tau_d at the period midpoint within 1e-6 N m (midpoint-rule error |tau_d''| dt^2/24 = 1.3e-7)
    and tau_d at the sample within |tau_d'|max dt/2 = 4e-4 N m (the half-period delay)."""
    p = torque_params_paper()
    r = torque_run
    assert np.max(np.abs(r["th"][:, :, :2])) < 1.0  # away from the theta = 90 deg singularity
    tt = r["tt"]
    zero = np.all(tt.reshape(len(tt), -1) == 0.0, axis=1)
    k_star = int(np.argmax(zero))
    assert zero[k_star] and np.all(zero[k_star:]) and not zero[0]
    t_pred = settle_time(-THETA_HAT0, p.k22 * p.k23, p.k24, p.alpha21).max()
    assert t_pred - DT < (k_star + 1) * DT <= t_pred + DT
    np.testing.assert_allclose(r["mid"][:k_star] - r["hat"][:k_star], -tt[:k_star], atol=1e-6)
    assert np.max(np.abs(r["hat"][k_star:] - r["mid"][k_star:])) < 1e-6
    lag = np.max(np.abs(r["hat"][k_star:] - r["end"][k_star:]))
    assert lag < 0.4 * DT / 2 * 1.01
    assert lag > 0.1 * DT / 2  # the delay is real: the sample-time error is not negligible


def test_torque_observer_theta_e_follows_eq34(torque_run):
    """GIVEN the same run
    WHEN the sampled theta_e of Eq. (33) is compared with Eq. (34) integrated finely from 0
    THEN they agree within 1e-9 N m (held-average forcing: error ~ k21 dt^2 |tau_d'| ~ 4e-8 over
    a period, and it does not accumulate since theta_e decays) and the invariant
    theta_e = k21 (int33 - J_a) holds to 1e-12."""
    r = torque_run
    assert np.max(np.abs(r["theta_e_cont"])) > 1e-3
    assert np.max(np.abs(r["theta_e"] - r["theta_e_cont"])) < 1e-9
    assert np.max(np.abs(r["inv"])) < 1e-12


def test_torque_observer_rejects_wrong_sign_reading():
    """GIVEN a constant disturbance on a body at rest whose applied torque cancels nothing
    (tau_Theta = 0, Theta_dot starts at 0, so p = 0 initially) and one short period
    WHEN the observer steps once with no initial error
    THEN tau_hat has the disturbance's sign and size (a sign slip in Eq. (33)/(36) would flip it;
    tolerance 1e-6 relative: Theta_dot grows by tau_d dt / I, p stays second order)."""
    tau_d = np.array([[0.1, -0.2, 0.05]])
    th = np.zeros((1, 3))
    inertia = I_PAPER[None, :]
    state = torque_observer_init(th, np.zeros((1, 3)), inertia, np.zeros((1, 3)))
    dt = 1e-4
    # J Theta_ddot = tau_d at Theta = 0 (J = diag(I)), so Theta_dot(dt) = tau_d dt / I
    th_dot = tau_d * dt / inertia
    th1 = 0.5 * th_dot * dt
    state, tau_hat = torque_observer_step(state, th1, th_dot, np.zeros((1, 3)), inertia,
                                          torque_params_paper(), dt)
    np.testing.assert_allclose(tau_hat, tau_d, rtol=1e-6)


# ---------------------------------------------------------------- compiled twin
def test_compiled_observers_equal_plain():
    """GIVEN the observers compiled with numba by flightstack.accel
    WHEN both observers step a few times from a nonzero error on random inputs
    THEN states and estimates equal the plain-Python results to 1e-12 relative (libm vs numba
    pow/exp may differ in the last bit)."""
    from flightstack.accel import compile_modules

    cf = compile_modules(["flightstack.mathutil", "flightstack.euler", "flightstack.observers"])
    rng = np.random.default_rng(7)
    n = 3
    fp = force_params_paper()
    tp = torque_params_paper()
    inertia = np.tile(I_PAPER, (n, 1))
    v0 = rng.normal(size=(n, 3))
    th0 = rng.uniform(-0.5, 0.5, (n, 3))
    thd0 = rng.normal(size=(n, 3))
    fs_p = force_observer_init(v0, XE_HAT0[[0, 1, 0]])
    fs_c = cf["force_observer_init"](v0, XE_HAT0[[0, 1, 0]])
    ts_p = torque_observer_init(th0, thd0, inertia, THETA_HAT0[[0, 1, 0]])
    ts_c = cf["torque_observer_init"](th0, thd0, inertia, THETA_HAT0[[0, 1, 0]])
    for _ in range(5):
        v, f, u = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        th, thd, itp = (rng.uniform(-0.5, 0.5, (n, 3)), rng.normal(size=(n, 3)),
                        rng.normal(size=(n, 3)) * 1e-3)
        fs_p, d_p = force_observer_step(fs_p, v, f, u, MASS[[0, 1, 0]], G, fp, DT)
        fs_c, d_c = cf["force_observer_step"](fs_c, v, f, u, MASS[[0, 1, 0]], G, fp, DT)
        ts_p, t_p = torque_observer_step(ts_p, th, thd, itp, inertia, tp, DT)
        ts_c, t_c = cf["torque_observer_step"](ts_c, th, thd, itp, inertia, tp, DT)
        np.testing.assert_allclose(d_c, d_p, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(t_c, t_p, rtol=1e-12, atol=1e-12)
        for a, b in zip(fs_c, fs_p, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
        for a, b in zip(ts_c, ts_p, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    # the twins were really compiled (numba dispatchers with a signature each, not the plain
    # functions handed back), and the observers moved off their start (the comparison is of
    # something): both estimates are nonzero after the steps
    for name in ("force_observer_step", "torque_observer_step"):
        assert cf[name] is not globals()[name]
        assert len(cf[name].signatures) == 1, name
    assert np.all(np.abs(d_p) > 1e-6) and np.all(np.abs(t_p) > 1e-9)
