"""The allocation-free hot-loop forms (bench/sim_speed.py, docs/performance.md) are bit-identical
to the array forms they replace, in CPython and compiled with numba.

Tolerance: exact equality (``np.array_equal``). The scalar forms perform the same floating-point
operations in the same order, so any difference at all is a regression of that promise.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack import accel
from flightstack import euler as eu
from flightstack.attitude_law import wrap_pi
from flightstack.euler import coriolis_matrix, inertia_matrix
from flightstack.mathutil import sig
from flightstack.position_law import clip_rows, q_term, q_term_bounded, q_term_rate, remark4_sat
from flightstack.safety import _obstacle_velocity_tuple, barrier_row_tuple
from mixers import allocation as al
from sitl import dynamics as dyn

#: position_law's row functions the pre-optimisation local_formation_terms called (and
#: attitude_law's: inertia_matrix, coriolis_matrix, wrap_pi)
_ROW_FORM_NAMES = ("sig", "clip_rows", "q_term", "q_term_bounded", "q_term_rate", "remark4_sat",
                   "inertia_matrix", "coriolis_matrix", "wrap_pi")

angles = st.lists(st.floats(-1.4, 1.4), min_size=3, max_size=3)
rates = st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3)
inertias = st.lists(st.floats(0.005, 0.2), min_size=3, max_size=3)


def _random_plant_state(rng, n):
    """A random plant state of n vehicles (positions, velocities, attitudes within +-1.5 rad
    mostly, rates, rotor speeds 300-900 rad/s)."""
    return dyn.PlantState(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                          rng.normal(0, 0.5, (n, 3)), rng.normal(0, 2, (n, 3)),
                          rng.uniform(300, 900, (n, 4)))


def _check_euler_forms(f, Th, Td, I_diag, tau_B):  # noqa: N803
    c, s = np.cos(Th), np.sin(Th)
    c_term, p = f("coriolis_terms")(c[0], s[0], c[1], s[1], Td, I_diag)
    assert np.array_equal(np.array(c_term),
                          f("euler_matvec3")(f("coriolis_matrix")(Th, Td, I_diag), Td))
    assert np.array_equal(np.array(p), f("coriolis_p_term")(Th, Td, I_diag))
    t = f("euler_torque_from_body_trig")(c[0], s[0], c[1], s[1], tau_B)
    assert np.array_equal(np.array(t), f("euler_torque_from_body")(Th, tau_B))
    J = f("inertia_matrix")(Th, I_diag)  # noqa: N806
    x = f("solve3_scalar")(*J.ravel(), *tau_B)
    assert np.array_equal(np.array(x), f("solve3")(J, tau_B))


@settings(max_examples=200, deadline=None)
@given(angles, rates, inertias, rates)
def test_scalar_euler_forms_equal_array_forms(Th, Td, I_diag, tau_B):  # noqa: N803
    """GIVEN random attitudes, rates, inertias and torques
    WHEN C Theta_dot, p, W^T tau_B and the J solve are computed by the scalar forms
    THEN they equal the array forms bit for bit (CPython)."""
    _check_euler_forms(lambda n: getattr(eu, n), np.array(Th), np.array(Td), np.array(I_diag),
                       np.array(tau_B))


def test_solve3_scalar_pivots_like_solve3():
    """GIVEN general and singular 3x3 systems (row swaps, floored pivots)
    WHEN solved by solve3_scalar and solve3
    THEN the results are identical."""
    rng = np.random.default_rng(3)
    mats = [rng.normal(size=(3, 3)) for _ in range(200)]
    mats += [np.zeros((3, 3)), np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 1]])]
    for M in mats:  # noqa: N806
        b = rng.normal(size=3)
        assert np.array_equal(np.array(eu.solve3_scalar(*M.ravel(), *b)), eu.solve3(M, b),
                              equal_nan=True)


def _plant_reference(state, omega_cmd, d_W, tau_d, params):  # noqa: N803
    """Eqs. (2)-(7) composed from the array functions (the pre-optimisation plant_derivative)."""
    u_W, _, tau_B = dyn.applied_wrench(state, params)  # noqa: N806
    n = state.p_W.shape[0]
    v_dot = (u_W + d_W) / params.mass[:, None]
    v_dot[:, 2] -= params.g
    tdd = np.zeros((n, 3))
    for i in range(n):
        Th, Td = state.Theta[i], state.Theta_dot[i]  # noqa: N806
        c_term = eu.euler_matvec3(eu.coriolis_matrix(Th, Td, params.inertia[i]), Td)
        tdd[i] = eu.solve3(eu.inertia_matrix(Th, params.inertia[i]),
                          eu.euler_torque_from_body(Th, tau_B[i]) + tau_d[i] - c_term)
    return v_dot, tdd


def test_plant_derivative_and_tau_p_bit_identical_compiled():
    """GIVEN random plant states of 4 vehicles
    WHEN plant_derivative and tau_p_integrand run in CPython and compiled
    THEN v_dot and Theta_ddot equal the array-form composition exactly, and the compiled
    results equal the CPython ones exactly."""
    from mixers.airframe import tau_p_integrand

    k = accel.compile_modules(["flightstack.mathutil", "flightstack.euler", "mixers.allocation",
                               "mixers.airframe", "sitl.dynamics", "flightstack.apf",
                               "flightstack.observers", "flightstack.position_law",
                               "flightstack.attitude_law", "flightstack.chain"])
    rng = np.random.default_rng(7)
    n = 4
    params = dyn.PlantParams(np.full(n, 1.2), np.tile([0.01, 0.012, 0.02], (n, 1)), 9.81,
                           1e-5, 2e-7, 0.2, 0.03, 100.0, 1000.0)
    for _ in range(20):
        state = _random_plant_state(rng, n)
        cmd = rng.uniform(0, 1200, (n, 4))
        d_W, tau_d = rng.normal(size=(n, 3)), rng.normal(0, 0.1, (n, 3))  # noqa: N806
        py = dyn.plant_derivative(state, cmd, d_W, tau_d, params)
        nb = k["plant_derivative"](state, cmd, d_W, tau_d, params)
        v_ref, tdd_ref = _plant_reference(state, cmd, d_W, tau_d, params)
        assert np.array_equal(py.v_W, v_ref)
        assert np.array_equal(py.Theta_dot, tdd_ref)
        for a, b in zip(py, nb, strict=True):
            assert np.array_equal(a, b)
        tp = tau_p_integrand(state, params)
        _, _, tau_B = dyn.applied_wrench(state, params)  # noqa: N806
        for i in range(n):
            ref = (eu.euler_torque_from_body(state.Theta[i], tau_B[i])
                   - eu.coriolis_p_term(state.Theta[i], state.Theta_dot[i], params.inertia[i]))
            assert np.array_equal(tp[i], ref)
        assert np.array_equal(k["tau_p_integrand"](state, params), tp)
        _check_euler_forms(lambda name: k[name], state.Theta[0], state.Theta_dot[0],
                           params.inertia[0], rng.normal(size=3))


@pytest.mark.parametrize("omega", [[400.0, 500.0, 600.0, 700.0], [0.0, 1000.0, 0.0, 1.0]])
def test_wrench_tuple_equals_wrench_array(omega):
    """GIVEN rotor speeds WHEN Eq. (6) is evaluated as a tuple and as an array THEN equal."""
    w = np.array(omega)
    assert np.array_equal(np.array(al.wrench_tuple_from_speeds(w, 1e-5, 2e-7, 0.2)),
                          al.wrench_from_speeds(w, 1e-5, 2e-7, 0.2))


def _rk4_reference(state, omega_cmd, d0, dm, d1, q0, qm, q1, params, h):
    """RK4 composed from plant_derivative and plant_state_axpy (the pre-optimisation form)."""
    k1 = dyn.plant_derivative(state, omega_cmd, d0, q0, params)
    k2 = dyn.plant_derivative(dyn.plant_state_axpy(state, k1, 0.5 * h), omega_cmd, dm, qm, params)
    k3 = dyn.plant_derivative(dyn.plant_state_axpy(state, k2, 0.5 * h), omega_cmd, dm, qm, params)
    k4 = dyn.plant_derivative(dyn.plant_state_axpy(state, k3, h), omega_cmd, d1, q1, params)
    w = h / 6.0
    return [x + w * (a + 2.0 * b + 2.0 * c + d)
            for x, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)]


def test_flat_rk4_step_bit_identical_to_composition():
    """GIVEN random states of 5 vehicles (distinct masses and inertias), commands below idle,
    above the limit and between, and distinct disturbances at t, t + h/2, t + h
    WHEN plant_rk4_step (each vehicle on its flat state) runs in CPython and compiled
    THEN it equals RK4 composed from plant_derivative and plant_state_axpy exactly."""
    k = accel.compile_modules(["flightstack.mathutil", "flightstack.euler", "mixers.allocation",
                               "mixers.airframe", "sitl.dynamics"])
    rng = np.random.default_rng(11)
    n = 5
    params = dyn.PlantParams(rng.uniform(0.8, 1.6, n), rng.uniform(0.008, 0.03, (n, 3)), 9.81,
                             1e-5, 2e-7, 0.2, 0.03, 100.0, 1000.0)
    for _ in range(20):
        state = _random_plant_state(rng, n)
        cmd = rng.uniform(0, 1200, (n, 4))
        dist = [rng.normal(size=(n, 3)) for _ in range(3)] + [
            rng.normal(0, 0.1, (n, 3)) for _ in range(3)]
        h = float(rng.uniform(1e-4, 5e-3))
        want = _rk4_reference(state, cmd, *dist, params, h)
        for f in (dyn.plant_rk4_step, k["plant_rk4_step"]):
            got = f(state, cmd, *dist, params, h)
            for a, b in zip(got, want, strict=True):
                assert np.array_equal(a, b)


def _local_terms_rows(i, p_W, v_W, lead, h, H, fg, in_any_i, in_obs_i, params):  # noqa: N803
    """local_formation_terms as it was written on (1, 3) rows of position_law's functions
    (the pre-optimisation form): (r, l_i, e_w, e_X, sigma)."""
    p_t, v_t, a_t = lead
    n = p_W.shape[0]
    e_X = np.zeros((1, 3))  # noqa: N806
    de_X = np.zeros((1, 3))  # noqa: N806
    for j in range(n):
        if H[i, j] != 0.0:
            e_X[0] = e_X[0] + H[i, j] * (p_W[j] - p_t - h[j])
            de_X[0] = de_X[0] + H[i, j] * (v_W[j] - v_t)
    e_w = p_W[i] - p_t - h[i]
    if params.slot_surface:
        e_X[0] = e_w
        de_X[0] = v_W[i] - v_t
    e_Xb, e_scale = clip_rows(e_X, params.e_max)  # noqa: N806
    g_U = (fg.grad_F + fg.grad_T + fg.grad_O)[None, :]  # noqa: N806
    dg_U = (fg.dgrad_F + fg.dgrad_T + fg.dgrad_O)[None, :]  # noqa: N806
    g_O, dg_O = fg.grad_O[None, :], fg.dgrad_O[None, :]  # noqa: N806
    in_obs = np.array([in_obs_i])
    sigma = 1.0 - in_any_i
    if params.q_norm_ratio:
        Q, dQ = q_term_bounded(g_O, g_U, dg_O, dg_U, v_t, a_t, params.chi, in_obs)  # noqa: N806
    else:
        Q = q_term(g_O, g_U, v_t, params.chi, in_obs)  # noqa: N806
        dQ = q_term_rate(g_O, g_U, dg_O, dg_U, v_t, a_t, params.chi, in_obs)  # noqa: N806
    zgrad, zscale = clip_rows(params.zeta * g_U, params.apf_max)
    zdgrad, _ = clip_rows((params.zeta * zscale[0] * dg_U[0])[None, :], params.apf_rate_max)
    de_Xb = (e_scale[0] * de_X[0])[None, :]  # noqa: N806
    sat_f = remark4_sat(e_Xb, de_Xb, params.k, params.u_s)
    s_form = sigma * (params.beta1 * e_Xb[0] + params.a * sig(e_Xb[0], params.k)) + de_X[0]
    r = (sigma * (params.beta1 * de_Xb[0] + params.a * params.k * sat_f[0])
         + params.eta1 * s_form + params.eta2 * sig(s_form, params.alpha1))
    s_loc = zgrad[0] + Q[0]
    l_i = (zdgrad[0] + dQ[0] - a_t + params.eta1 * s_loc
           + params.eta2 * sig(s_loc, params.alpha1))
    return r, l_i, e_w, e_X[0], sigma


def _compiled_reference(ref, k, *args):
    """The test's reference form ``ref`` compiled with numba, on the compiled kernel functions
    ``k`` (the way flightstack.accel compiles the modules)."""
    import types

    import numba

    key = (ref.__name__, id(k))
    if key not in _ROWS_COMPILED:
        g = dict(ref.__globals__)
        g.update({name: k[name] for name in _ROW_FORM_NAMES})
        _ROWS_COMPILED[key] = numba.njit(types.FunctionType(ref.__code__, g, ref.__name__))
    return _ROWS_COMPILED[key](*args)


def _local_terms_rows_compiled(k, *args):
    """:func:`_local_terms_rows` compiled."""
    return _compiled_reference(_local_terms_rows, k, *args)


_ROWS_COMPILED: dict = {}


def test_local_formation_terms_bit_identical_to_row_form():
    """GIVEN random swarm instants of 4 vehicles (errors and field gradients from small to past
    the clip bounds, the obstacle switch on and off, both Eq. (42) weights, both surfaces)
    WHEN local_formation_terms (scalar components) runs in CPython and compiled
    THEN compiled, r, l_i, e_w, e_X and sigma equal the (1, 3)-row form exactly; in CPython to
    a few ulp (numpy's vectorised power on an array and C's pow on a scalar may differ in the
    last bit: compiled, both are the same pow)."""
    from flightstack.distributed import local_formation_terms
    from flightstack.position_law import FieldGradients, LeaderState, PositionParams

    k = accel.compile_modules(["flightstack.mathutil", "flightstack.euler", "flightstack.apf",
                               "flightstack.position_law", "flightstack.safety",
                               "flightstack.attitude_law", "mixers.allocation",
                               "flightstack.distributed"])
    rng = np.random.default_rng(17)
    n = 4
    H = np.array([[2.0, 0, 0, -1], [-1, 1, 0, 0], [0, -1, 1, 0], [0, 0, -1, 1]])  # noqa: N806
    h = rng.normal(0, 3, (n, 3))
    checked = 0
    for trial in range(120):
        scale = [0.01, 1.0, 30.0][trial % 3]
        params = PositionParams(1.2, 0.8, 0.6, 0.5, 1.1, 0.7, 0.6, 2.0, 0.5,
                                [np.inf, 2.0][trial % 2], [np.inf, 1.5][(trial // 2) % 2],
                                [np.inf, 3.0][(trial // 4) % 2], 0.2, True,
                                q_norm_ratio=bool((trial // 8) % 2),
                                slot_surface=bool((trial // 16) % 2))
        p = rng.normal(0, scale, (n, 3))
        v = rng.normal(0, scale, (n, 3))
        lead = LeaderState(rng.normal(0, scale, 3), rng.normal(0, 1, 3), rng.normal(0, 1, 3))
        fg = FieldGradients(*(rng.normal(0, scale, 3) * (rng.random(3) > 0.3) for _ in range(6)))
        i = trial % n
        in_any, in_obs = float(trial % 2), float((trial // 3) % 2)
        want = _local_terms_rows(i, p, v, lead, h, H, fg, in_any, in_obs, params)
        want_nb = _local_terms_rows_compiled(k, i, p, v, lead, h, H, fg, in_any, in_obs, params)
        got = k["local_formation_terms"](i, p, v, lead, h, H, fg, in_any, in_obs, params)
        for a, b in zip(got, want_nb, strict=True):
            assert np.array_equal(a, b)
        got = local_formation_terms(i, p, v, lead, h, H, fg, in_any, in_obs, params)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
        checked += 1
    assert checked == 120


def _attitude_law_arrays(Theta, Theta_dot, Theta_d, dTheta_d, ddTheta_d, I_diag,  # noqa: N803
                         tau_d_hat, params):
    """attitude_law as it was written on (3,) arrays (the pre-optimisation form)."""
    e = Theta - Theta_d
    e[2] = wrap_pi(e[2])
    de = Theta_dot - dTheta_d
    s = params.beta2 * e + params.b * sig(e, params.lam) + de
    uf = remark4_sat(e.reshape(1, 3), de.reshape(1, 3), params.lam, params.u_s)[0]
    J = inertia_matrix(Theta, I_diag)  # noqa: N806
    C = coriolis_matrix(Theta, Theta_dot, I_diag)  # noqa: N806
    inner = params.beta2 * de + params.b * params.lam * uf + params.eta4 * s \
        + params.eta5 * sig(s, params.alpha2)
    return -J @ inner + J @ ddTheta_d + C @ Theta_dot - tau_d_hat, s


def test_attitude_step_forms_equal_array_forms():
    """GIVEN random attitudes, commands and rates (errors from tiny to past the Remark 4
    saturation, yaw errors across +-pi)
    WHEN attitude_law (scalar components), body_torque_from_euler (solve3_scalar on W^T),
    limit_tilt, desired_attitude and command_filter_step run compiled and in CPython
    THEN compiled they equal the array forms exactly (attitude_law: the (3,) array form);
    in CPython attitude_law to a few ulp (numpy's vectorised power against C's pow)."""
    from flightstack import attitude_law as al_mod
    from flightstack.attitude_law import AttitudeParams

    k = accel.compile_modules(["flightstack.mathutil", "flightstack.euler",
                               "flightstack.position_law", "flightstack.attitude_law"])
    rng = np.random.default_rng(23)
    for trial in range(200):
        sc = [1e-4, 0.1, 1.0, 3.0][trial % 4]
        Th = rng.uniform(-1.2, 1.2, 3)  # noqa: N806
        Th_d = Th + rng.normal(0, sc, 3)  # noqa: N806
        Th_d[2] = rng.uniform(-4, 4)
        args = (Th, rng.normal(0, 2, 3), Th_d, rng.normal(0, sc, 3), rng.normal(0, 5, 3),
                rng.uniform(0.005, 0.05, 3), rng.normal(0, 0.1, 3),
                AttitudeParams(beta2=rng.uniform(0.3, 3.0), b=rng.uniform(0.3, 3.0),
                               lam=0.6 + 0.3 * rng.random(), eta4=rng.uniform(0.3, 3.0),
                               eta5=rng.uniform(0.3, 3.0), alpha2=0.5 + 0.4 * rng.random(),
                               u_s=rng.uniform(0.5, 5.0), wn=12.0, tilt_max=0.6, ua3_min=1.0))
        want = _compiled_reference(_attitude_law_arrays, k, *args)
        got = k["attitude_law"](*args)
        for a, b in zip(got, want, strict=True):
            assert np.array_equal(a, b)
        for a, b in zip(al_mod.attitude_law(*args), _attitude_law_arrays(*args), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        tau = rng.normal(0, 1, 3)
        for f in (eu.body_torque_from_euler, k["body_torque_from_euler"]):
            assert np.array_equal(f(Th, tau), eu.solve3(eu.euler_rate_matrix(Th).T.copy(), tau))
        Ua = rng.normal(0, 5, 3)  # noqa: N806
        for f, g in ((al_mod.limit_tilt, al_mod.limit_tilt_scalar),
                     (k["limit_tilt"], k["limit_tilt_scalar"])):
            assert np.array_equal(f(Ua, 0.6, 1.0), np.array(g(*Ua, 0.6, 1.0)))
        Ua[2] = abs(Ua[2]) + 0.1
        ref = np.array([np.arcsin(min(1.0, max(-1.0, (Ua[0] * np.sin(0.3) - Ua[1] * np.cos(0.3))
                                               / np.sqrt(Ua[0] ** 2 + Ua[1] ** 2 + Ua[2] ** 2)))),
                        np.arctan((Ua[0] * np.cos(0.3) + Ua[1] * np.sin(0.3)) / Ua[2]), 0.3])
        assert np.array_equal(al_mod.desired_attitude(Ua, 0.3), ref)
        x, xd, r = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        wn, dt = 12.0, 0.002
        e0 = x - r
        B = xd + wn * e0  # noqa: N806
        ex = np.exp(-wn * dt)
        e1 = (e0 + B * dt) * ex
        ed1 = (xd - wn * B * dt) * ex
        want_f = (r + e1, ed1, -wn * wn * e1 - 2.0 * wn * ed1)
        for f in (al_mod.command_filter_step, k["command_filter_step"]):
            for a, b in zip(f(x, xd, r, wn, dt), want_f, strict=True):
                assert np.array_equal(a, b)


def test_plant_substeps_equal_rk4_steps():
    """GIVEN a period of 4 RK4 steps with disturbances changing at every half step
    WHEN plant_substeps flies it in one call (CPython and compiled)
    THEN the state equals 4 calls of plant_rk4_step on the same rows exactly."""
    k = accel.compile_modules(["flightstack.mathutil", "flightstack.euler", "mixers.allocation",
                               "mixers.airframe", "sitl.dynamics"])
    rng = np.random.default_rng(29)
    n, s, h = 3, 4, 5e-4
    params = dyn.PlantParams(rng.uniform(0.8, 1.6, n), rng.uniform(0.008, 0.03, (n, 3)), 9.81,
                             1e-5, 2e-7, 0.2, 0.03, 100.0, 1000.0)
    state = _random_plant_state(rng, n)
    cmd = rng.uniform(0, 1200, (n, 4))
    d_half = rng.normal(size=(2 * 3 * s + 1, 3))
    taud_half = rng.normal(0, 0.1, (2 * 3 * s + 1, 3))
    base = 2 * 1 * s   # the second period
    want = state
    for j in range(s):
        b = base + 2 * j
        rows = [np.tile(a[b + o], (n, 1)) for a in (d_half, taud_half) for o in (0, 1, 2)]
        want = dyn.plant_rk4_step(want, cmd, *rows, params, h)
    for f in (dyn.plant_substeps, k["plant_substeps"]):
        got = f(state, cmd, d_half, taud_half, base, s, params, h, np.empty((6, n, 3)))
        for a, b in zip(got, want, strict=True):
            assert np.array_equal(a, b)


# --- the per-pair twins of the APF and the safety filter (O(N^2) per swarm step) -------------

def _bits(x):
    """The bytes of ``x`` as float64: equal bytes = the same values, signed zeros and NaNs."""
    return np.asarray(x, dtype=np.float64).tobytes()


def _kern(compiled):
    from flightstack.kernels import kernel
    return kernel(compiled)


def _offsets(rng, n, scale):
    """``n`` random 3-vectors of random length up to ``scale``, with edge rows: zero,
    sub-coincident, along one axis, signed zeros, NaN and inf components."""
    e = rng.normal(size=(n, 3)) * rng.uniform(0.0, scale, size=(n, 1))
    edge = np.array([[0.0, 0.0, 0.0], [-0.0, 0.0, -0.0], [1e-13, 0.0, 0.0], [0.0, 0.0, 1.0],
                     [-1.0, -0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf, 0.0, 1.0],
                     [1e-10, -1e-10, 0.0], [1.0005, 0.0, 0.0], [2.5, 0.0, 0.0]])
    return np.vstack([e, edge])


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_apf_pair_twins_equal_the_array_forms(compiled):
    """GIVEN random offsets and rates (out of range, inside the clamp at d + EPS_R_APF,
    coincident, on the sensing radius, NaN and inf) and surface offsets r_off
    WHEN Eqs. (12), (14) and their rate are evaluated as tuples and as arrays
    THEN the tuples equal the arrays bit for bit (CPython and compiled)."""
    k = _kern(compiled)
    rng = np.random.default_rng(11)
    e = _offsets(rng, 300, 4.0)
    e_dot = _offsets(rng, 300, 3.0)[::-1]
    inside = clamped = 0
    for r_off in (0.0, 0.7):
        for a, b in zip(e, e_dot, strict=True):
            g = k.apf_pair_gradient(a, r_off, 1.0, 2.5, 6.5)
            assert _bits(k.apf_pair_gradient_tuple(a[0], a[1], a[2], r_off, 1.0, 2.5,
                                                   6.5)) == _bits(g), (a, r_off)
            dg = k.apf_pair_gradient_rate(a, b, r_off, 1.0, 2.5, 6.5)
            assert _bits(k.apf_pair_gradient_rate_tuple(a[0], a[1], a[2], b[0], b[1], b[2],
                                                        r_off, 1.0, 2.5, 6.5)) == _bits(dg)
            s = np.sqrt(a @ a) - r_off
            inside += bool(np.any(g != 0.0))
            clamped += bool(s <= 1.0 + 1e-3 and np.any(g != 0.0))
    assert inside >= 100 and clamped >= 20


def _apf_rows_reference(apf, p_W, v_W, p_t, v_t, obs, v_o, par):
    """Eq. (16)'s three parts and their rates composed from the array pair forms of ``apf``
    (a kernel: compiled and plain differ in libm's last bit) in the order of the swarm
    functions as they were before the tuple twins."""
    n = p_W.shape[0]
    g = [np.zeros((n, 3)) for _ in range(3)]
    dg = [np.zeros((n, 3)) for _ in range(3)]
    for i in range(n):
        for j in range(i + 1, n):
            gij = apf.apf_pair_gradient(p_W[i] - p_W[j], 0.0, par.d_uav, par.delta_uav,
                                        par.kappa_uav)
            rij = apf.apf_pair_gradient_rate(p_W[i] - p_W[j], v_W[i] - v_W[j], 0.0, par.d_uav,
                                             par.delta_uav, par.kappa_uav)
            for c in range(3):
                g[0][i, c] += gij[c]
                g[0][j, c] -= gij[c]
                dg[0][i, c] += rij[c]
                dg[0][j, c] -= rij[c]
        g[1][i] = apf.apf_pair_gradient(p_W[i] - p_t, 0.0, par.d_leader, par.delta_leader,
                                        par.kappa_leader)
        dg[1][i] = apf.apf_pair_gradient_rate(p_W[i] - p_t, v_W[i] - v_t, 0.0, par.d_leader,
                                              par.delta_leader, par.kappa_leader)
        for m in range(obs.shape[0]):
            gio = apf.apf_pair_gradient(p_W[i] - obs[m, :3], obs[m, 3], par.d_obs,
                                        par.delta_obs, par.kappa_obs)
            rio = apf.apf_pair_gradient_rate(p_W[i] - obs[m, :3], v_W[i] - v_o, obs[m, 3],
                                             par.d_obs, par.delta_obs, par.kappa_obs)
            for c in range(3):
                g[2][i, c] += gio[c]
                dg[2][i, c] += rio[c]
    return g, dg


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_apf_swarm_and_row_functions_equal_the_array_pair_composition(compiled):
    """GIVEN swarms of 1-9 vehicles packed inside each other's fields (a coincident pair in
    some), 0-3 obstacles WHEN apf_gradients, apf_gradient_rates and their rows run
    THEN they equal the sums of the array pair forms bit for bit (CPython and compiled)."""
    from flightstack.apf import apf_params_paper
    k = _kern(compiled)
    par = apf_params_paper()
    rng = np.random.default_rng(5)
    for trial in range(40):
        n = 1 + trial % 9
        p = rng.uniform(-3.0, 3.0, size=(n, 3))
        if n > 2 and trial % 3 == 0:
            p[2] = p[1]
        v = rng.normal(size=(n, 3))
        p_t, v_t = rng.uniform(-3.0, 3.0, size=3), rng.normal(size=3)
        obs = np.zeros((trial % 4, 7))
        obs[:, :3] = rng.uniform(-3.0, 3.0, size=(obs.shape[0], 3))
        obs[:, 3] = rng.uniform(0.2, 1.0, size=obs.shape[0])
        v_o = rng.normal(size=3) * (trial % 2)
        g_ref, dg_ref = _apf_rows_reference(k, p, v, p_t, v_t, obs, v_o, par)
        g = k.apf_gradients(p, p_t, obs, par)
        dg = k.apf_gradient_rates(p, v, p_t, v_t, obs, v_o, par)
        for c in range(3):
            assert _bits(g[c]) == _bits(g_ref[c]), (trial, c)
            assert _bits(dg[c]) == _bits(dg_ref[c]), (trial, c)
        for i in range(n):
            gi = k.apf_gradients_row(i, p, p_t, obs, par)
            dgi = k.apf_gradient_rates_row(i, p, v, p_t, v_t, obs, v_o, par)
            for c in range(3):
                assert _bits(gi[c]) == _bits(g_ref[c][i]), (trial, i, c)
                assert _bits(dgi[c]) == _bits(dg_ref[c][i]), (trial, i, c)


# (CPython warns of the NaN and inf rows' invalid operations; those rows are meant)
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_barrier_row_twin_equals_the_array_form(compiled):
    """GIVEN random offsets and relative velocities (coincident, intruded: negative gap,
    NaN and inf), bodies with a radius, closing biases WHEN a barrier row is built as a tuple
    and as arrays THEN n, beta and h are the same bits (CPython and compiled)."""
    k = _kern(compiled)
    rng = np.random.default_rng(13)
    e = _offsets(rng, 200, 5.0)
    vr = _offsets(rng, 200, 4.0)[::-1]
    for r_body, bias in ((0.0, 0.0), (0.8, 0.7)):
        for a, v in zip(e, vr, strict=True):
            n, beta, h = k.barrier_row(a, v, r_body, 1.3, 3.0, 0.3, 2.0, bias)
            t = k.barrier_row_tuple(a[0], a[1], a[2], v[0], v[1], v[2], r_body, 1.3, 3.0, 0.3,
                                    2.0, bias)
            assert _bits(t) == _bits([*n, beta, h]), (a, v, r_body)


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_obstacle_velocity_twin_equals_the_array_form(compiled):
    """GIVEN obstacle rows without velocities, and with velocities inside, beyond and at the
    clip, NaN, inf, signed zeros WHEN read as a tuple and as an array, clipped to a finite bound
    and to inf THEN the same bits (CPython and compiled)."""
    k = _kern(compiled)
    rng = np.random.default_rng(17)
    obs7 = np.zeros((12, 7))
    obs7[:, 4:] = rng.normal(size=(12, 3)) * 0.6
    obs7[0, 4:] = [np.nan, np.inf, -np.inf]
    obs7[1, 4:] = [-0.0, 0.0, 0.4]
    obs4 = rng.normal(size=(3, 4))
    for obs in (obs7, obs4):
        for m in range(obs.shape[0]):
            for v_max in (0.4, np.inf):
                assert (_bits(k._obstacle_velocity_tuple(obs, m, v_max))
                        == _bits(k._obstacle_velocity(obs, m, v_max)))


def _shell_cases(rng, n):
    """Slots, vehicles, motions and shells for _push_out: inside and outside the shell,
    ahead of and behind the look-ahead, with the branch-deciding edges (no relative motion,
    the slot or the vehicle on the line of motion through the centre, both on it, coincident
    slot and centre, no lean, NaN)."""
    cases = []
    for t in range(n):
        c = rng.uniform(-3.0, 3.0, 3)
        big_r = rng.uniform(0.0, 4.0) if t % 7 else 0.0
        s = c + rng.normal(size=3) * rng.uniform(0.0, 1.5) * max(big_r, 1.0)
        p_i = c + rng.normal(size=3) * rng.uniform(0.0, 2.0) * max(big_r, 1.0)
        v = rng.normal(size=3) * rng.choice([0.0, 1e-7, 0.3, 3.0])
        lean = rng.normal(size=3) * (t % 5 != 0)
        kind = t % 11
        if kind == 1:      # slot on the line of motion through the centre
            s = c + v * rng.uniform(-2.0, 2.0)
        elif kind == 2:    # the slot and the vehicle on it
            s = c + v * 0.5
            p_i = c - v * 0.7
        elif kind == 3:    # slot at the centre
            s = c.copy()
        elif kind == 4:    # and the vehicle too, no lean, along z (fixed perpendicular's edge)
            v = np.array([0.0, 0.0, 2.0])
            s = c + np.array([0.0, 0.0, 0.3])
            p_i = c - np.array([0.0, 0.0, 1.0])
            lean = np.zeros(3)
        elif kind == 5:
            s[1] = np.nan
        cases.append((s, p_i, v, c, big_r, lean))
    return cases


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_push_out_twin_equals_the_array_form(compiled):
    """GIVEN random slots, vehicles, relative motions and shells (_shell_cases) and horizons
    WHEN the slot is pushed out as a tuple and as an array THEN the same bits, and the cases
    took both the early exit and the push (CPython and compiled)."""
    k = _kern(compiled)
    rng = np.random.default_rng(19)
    pushed = kept = 0
    for s, p_i, v, c, big_r, lean in _shell_cases(rng, 400):
        for horizon in (0.0, 1.5):
            ref = k._push_out(s, p_i, v, c, big_r, 0.5, lean, horizon)
            t = k._push_out_tuple(s[0], s[1], s[2], p_i, v[0], v[1], v[2], c[0], c[1], c[2],
                                  big_r, 0.5, lean, horizon)
            assert _bits(t) == _bits(ref), (s, p_i, v, c, big_r, lean, horizon)
            same = _bits(ref) == _bits(s)
            kept += same
            pushed += not same
    assert pushed >= 100 and kept >= 100


def _projected_slot_reference(safety, p_i, v_i, p_slot, v_slot, h_i, obs, clear, sp,
                              n_clip=-1):
    """projected_slot composed from the array form _projected of ``safety`` (a kernel), as it
    was before the twin."""
    shift = np.zeros(3)
    rate = np.zeros(3)
    if clear <= 0.0 or obs.shape[0] == 0:
        return shift, rate
    v_max = sp.chi_obs / np.sqrt(3.0)
    if n_clip < 0:
        n_clip = obs.shape[0]
    shift = safety._projected(p_slot, v_slot, p_i, obs, 0.0, clear, sp.p_bias, h_i,
                              sp.p_horizon, v_max, n_clip) - p_slot
    if shift[0] == 0.0 and shift[1] == 0.0 and shift[2] == 0.0:
        return shift, rate
    eps = 0.01
    s2 = p_slot + eps * v_slot
    rate = ((safety._projected(s2, v_slot, p_i + eps * v_i, obs, eps, clear, sp.p_bias, h_i,
                               sp.p_horizon, v_max, n_clip) - s2) - shift) / eps
    r_n = np.sqrt(rate[0] ** 2 + rate[1] ** 2 + rate[2] ** 2)
    if r_n > sp.p_rate_max:
        rate = rate * (sp.p_rate_max / r_n)
    return shift, rate


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_projected_twin_and_projected_slot_equal_the_array_forms(compiled):
    """GIVEN random swarms of 1-8 vehicles (some crossing the formation: shells of every
    size), 0-2 obstacles with velocities beyond chi, slots inside and outside the shells
    WHEN Extension P's bodies are built and the slot projected THEN _projected_tuple equals
    _projected (dt 0 and 0.01, every n_clip) and projected_slot equals its composition from
    _projected, bit for bit (CPython and compiled)."""
    from flightstack.safety import SafetyParams
    k = _kern(compiled)
    sp = SafetyParams(True, 3.0, 0.3, 2.0, 0.3, 0.7, 10.0, 1.0, 0.5, 2.0, 200, 0.1, 0.0, 0.5,
                      0.8, 1.5, 0.0)
    rng = np.random.default_rng(23)
    moved = still = 0
    for trial in range(120):
        n = 1 + trial % 8
        p = rng.uniform(-4.0, 4.0, size=(n, 3))
        v_t = rng.normal(size=3)
        v = v_t + rng.normal(size=(n, 3)) * rng.choice([0.0, 1.5, 3.0], size=(n, 1))
        obs = np.zeros((trial % 3, 7))
        obs[:, :3] = rng.uniform(-4.0, 4.0, size=(obs.shape[0], 3))
        obs[:, 3] = rng.uniform(0.2, 1.5, size=obs.shape[0])
        obs[:, 4:] = rng.normal(size=(obs.shape[0], 3))
        clear = [2.8, 0.0, 1.2][trial % 3] if trial % 10 else -1.0
        i = trial % n
        bodies, m_o = k.transit_bodies(i, p, v, v_t, obs, 1.0, clear)
        slot = p[i] + rng.normal(size=3)
        h_i = rng.normal(size=3) * (trial % 4 != 0)
        for dt in (0.0, 0.01):
            for n_clip in (m_o, 0, bodies.shape[0]):
                ref = k._projected(slot, v_t, p[i], bodies, dt, clear, sp.p_bias, h_i,
                                   sp.p_horizon, 0.5, n_clip)
                t = k._projected_tuple(slot[0], slot[1], slot[2], v_t[0], v_t[1], v_t[2],
                                       p[i], bodies, dt, clear, sp.p_bias, h_i, sp.p_horizon,
                                       0.5, n_clip)
                assert _bits(t) == _bits(ref), (trial, dt, n_clip)
        for n_clip in (m_o, -1):
            got = k.projected_slot(p[i], v[i], slot, v_t, h_i, bodies, clear, sp, n_clip)
            ref = _projected_slot_reference(k, p[i], v[i], slot, v_t, h_i, bodies, clear,
                                            sp, n_clip)
            assert _bits(got[0]) == _bits(ref[0]) and _bits(got[1]) == _bits(ref[1]), trial
            moved += bool(np.any(got[0] != 0.0))
            still += not np.any(got[0] != 0.0)
    assert moved >= 25 and still >= 40


def _q_terms_arrays(grad_O, grad_U, dgrad_O, dgrad_U, v_t, a_t, chi, in_obs):  # noqa: N803
    """q_term and q_term_rate as they were written on (3,) rows with safe_div (the
    pre-optimisation forms)."""
    from flightstack.mathutil import safe_div

    n = grad_O.shape[0]
    Q, dQ = np.zeros((n, 3)), np.zeros((n, 3))  # noqa: N806
    for i in range(n):
        if in_obs[i] > 0.5:
            Q[i] = safe_div(grad_O[i], grad_U[i]) * (v_t + chi * np.sign(grad_O[i]))
            ratio = safe_div(grad_O[i], grad_U[i])
            dratio = safe_div(dgrad_O[i] * grad_U[i] - grad_O[i] * dgrad_U[i],
                              grad_U[i] * grad_U[i])
            dQ[i] = dratio * (v_t + chi * np.sign(grad_O[i])) + ratio * a_t
    return Q, dQ


def test_q_terms_of_components_equal_the_row_forms():
    """GIVEN random field gradients of 5 vehicles (components of either sign, tiny ones below
    the division floor, exact zeros) inside and outside the obstacle field
    WHEN Eq. (42)'s q and its rate are computed from q_component and q_rate_component
    (q_term, q_term_rate; CPython and compiled)
    THEN they equal the (3,)-row forms with safe_div exactly."""
    from flightstack import position_law as pl

    k = accel.compile_modules(["flightstack.mathutil", "flightstack.euler", "flightstack.apf",
                               "flightstack.position_law"])
    rng = np.random.default_rng(37)
    for _ in range(100):
        args = [rng.normal(size=(5, 3)) * rng.choice([1e-12, 1e-3, 1.0, 50.0], (5, 3))
                * (rng.random((5, 3)) > 0.1) for _ in range(4)]
        args += [rng.normal(size=3), rng.normal(size=3), 0.5, (rng.random(5) > 0.4) * 1.0]
        want = _q_terms_arrays(*args)
        for q, q_rate in ((pl.q_term, pl.q_term_rate), (k["q_term"], k["q_term_rate"])):
            got = (q(args[0], args[1], args[4], args[6], args[7]), q_rate(*args))
            for a, b in zip(got, want, strict=True):
                assert a.tobytes() == b.tobytes()


# --- the position step's twins (sim100: 3-vectors as tuples down vehicle_position_step) -------

def _escape_reference(p_i, v_i, p_slot, v_slot, grad_U_i, in_any_i, a_nom, axis_prev, sp):  # noqa: N803
    """escape_acceleration as it was written on (3,) arrays (before its tuple twin)."""
    out = np.zeros(3)
    axis = np.zeros(3)
    if in_any_i < 0.5 or sp.v_slide <= 0.0:
        return out, axis
    e = p_slot - p_i
    e_n = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    g_n = np.sqrt(grad_U_i[0] ** 2 + grad_U_i[1] ** 2 + grad_U_i[2] ** 2)
    if e_n <= sp.e_escape:
        return out, axis
    sh = e / e_n
    gh = np.zeros(3)
    along = 0.0
    if g_n > 1e-12:
        gh = grad_U_i / g_n
        along = sh[0] * gh[0] + sh[1] * gh[1] + sh[2] * gh[2]
    if along < 0.0:
        return out, axis_prev.copy()
    t = sh.copy()
    axis = axis_prev.copy()
    if g_n > 1e-12:
        cr = np.cross(gh, sh)
        a = axis_prev + cr
        a_n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if a_n < 0.5:
            a = cr
            a_n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if a_n < 0.2:
            t[0] = gh[1]
            t[1] = -gh[0]
            t[2] = 0.0
            if t[0] * t[0] + t[1] * t[1] < 0.04:
                t[0] = 0.0
                t[1] = gh[2]
                t[2] = -gh[1]
            a = np.cross(gh, t)
            a_n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        axis = a / a_n
        t = np.cross(axis, gh)
    t_n = np.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
    if t_n < 1e-9:
        return out, axis
    t = t / t_n
    speed = sp.v_slide * min(1.0, e_n / (4.0 * sp.e_escape))
    v_rel = v_i - v_slot
    closing = v_rel[0] * sh[0] + v_rel[1] * sh[1] + v_rel[2] * sh[2]
    w = min(1.0, max(0.0, 1.0 - closing / (2.0 * sp.v_slide)))
    v_t_along = v_rel[0] * gh[0] + v_rel[1] * gh[1] + v_rel[2] * gh[2]
    a_along = a_nom[0] * gh[0] + a_nom[1] * gh[1] + a_nom[2] * gh[2]
    for c in range(3):
        out[c] = w * (sp.k_escape * (speed * t[c] - (v_rel[c] - v_t_along * gh[c]))
                      - (a_nom[c] - a_along * gh[c]))
    return out, axis


def _block_gap_reference(p_i, sh, e_n, c, clear, reach):
    """_block_gap as it was written on (3,) arrays."""
    d = c - p_i
    along = d[0] * sh[0] + d[1] * sh[1] + d[2] * sh[2]
    if along <= 0.0 or along >= e_n + clear:
        return np.inf
    q = d - along * sh
    if q[0] * q[0] + q[1] * q[1] + q[2] * q[2] >= clear * clear:
        return np.inf
    gap = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) - clear
    if gap > reach:
        return np.inf
    return gap


def _blocking_reference(i, p_W, p_slot, p_t, obs, d_uav, d_leader, d_obs, reach, sp):  # noqa: N803
    """blocking_direction as it was written on (3,) arrays."""
    n_out = np.zeros(3)
    p_i = p_W[i]
    e = p_slot - p_i
    e_n = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if e_n <= sp.e_escape:
        return n_out, 0.0
    sh = e / e_n
    best = np.inf
    c_best = np.zeros(3)
    for j in range(p_W.shape[0]):
        if j != i:
            g = _block_gap_reference(p_i, sh, e_n, p_W[j], d_uav + sp.margin, reach)
            if g < best:
                best = g
                c_best = p_W[j].copy()
    g = _block_gap_reference(p_i, sh, e_n, p_t, d_leader + sp.margin, reach)
    if g < best:
        best = g
        c_best = p_t.copy()
    for m in range(obs.shape[0]):
        g = _block_gap_reference(p_i, sh, e_n, obs[m, :3], obs[m, 3] + d_obs + sp.margin, reach)
        if g < best:
            best = g
            c_best = obs[m, :3].copy()
    if best == np.inf:
        return n_out, 0.0
    d = c_best - p_i
    d_n = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    if d_n < 1e-9:
        return n_out, 0.0
    return d / d_n, 1.0


def _qp_reference(a_nom, A, b, n_rows, iters):  # noqa: N803
    """qp_halfspaces as it was written on (3,) arrays."""
    a = a_nom.copy()
    lam = np.zeros(n_rows)
    for _ in range(iters):
        moved = 0.0
        for k in range(n_rows):
            nk2 = A[k, 0] * A[k, 0] + A[k, 1] * A[k, 1] + A[k, 2] * A[k, 2]
            if nk2 <= 0.0:
                continue
            viol = b[k] - (A[k, 0] * a[0] + A[k, 1] * a[1] + A[k, 2] * a[2])
            new = max(0.0, lam[k] + viol / nk2)
            dl = new - lam[k]
            if dl != 0.0:
                for c in range(3):
                    a[c] += dl * A[k, c]
                lam[k] = new
                moved = max(moved, abs(dl))
        if moved < 1e-10:
            break
    n_active = 0
    for k in range(n_rows):
        if lam[k] > 0.0:
            n_active += 1
    return a, n_active


def _safe_acc_reference(i, a_nom, p_W, v_W, p_t, v_t, a_t, obs, d_uav, d_leader,  # noqa: N803
                         d_obs, sp):
    """safe_acceleration as it was written on (3,) arrays (before its tuple twin)."""
    n = p_W.shape[0]
    a0 = a_nom.copy()
    nrm = np.sqrt(a0[0] * a0[0] + a0[1] * a0[1] + a0[2] * a0[2])
    if nrm > sp.a_max:
        for c in range(3):
            a0[c] *= sp.a_max / nrm
    rows = n + obs.shape[0]
    A = np.zeros((rows, 3))
    b = np.zeros(rows)
    h_min = np.inf
    k = 0
    for j in range(n):
        if j == i or not (np.isfinite(p_W[j, 0]) and np.isfinite(p_W[j, 1])
                          and np.isfinite(p_W[j, 2]) and np.isfinite(v_W[j, 0])
                          and np.isfinite(v_W[j, 1]) and np.isfinite(v_W[j, 2])):
            continue
        n0, n1, n2, beta, h = barrier_row_tuple(
            p_W[i, 0] - p_W[j, 0], p_W[i, 1] - p_W[j, 1], p_W[i, 2] - p_W[j, 2],
            v_W[i, 0] - v_W[j, 0], v_W[i, 1] - v_W[j, 1], v_W[i, 2] - v_W[j, 2], 0.0,
            d_uav + sp.margin, 2.0 * sp.a_brake, sp.t_react, sp.gamma, 0.0)
        # each of the pair takes half: n . a_i >= beta / 2 (and n_ji . a_j >= beta / 2)
        A[k, 0] = n0
        A[k, 1] = n1
        A[k, 2] = n2
        b[k] = 0.5 * beta
        h_min = min(h_min, h)
        k += 1
    n0, n1, n2, beta, h = barrier_row_tuple(
        p_W[i, 0] - p_t[0], p_W[i, 1] - p_t[1], p_W[i, 2] - p_t[2], v_W[i, 0] - v_t[0],
        v_W[i, 1] - v_t[1], v_W[i, 2] - v_t[2], 0.0, d_leader + sp.margin, sp.a_brake,
        sp.t_react, sp.gamma, 0.0)
    # n . (a_i - a_t) >= beta
    A[k, 0] = n0
    A[k, 1] = n1
    A[k, 2] = n2
    b[k] = beta + n0 * a_t[0] + n1 * a_t[1] + n2 * a_t[2]
    h_min = min(h_min, h)
    k += 1
    known = obs.shape[1] >= 7
    for m in range(obs.shape[0]):
        vo0, vo1, vo2 = _obstacle_velocity_tuple(obs, m, sp.chi_obs / np.sqrt(3.0))
        # an estimated velocity is trusted to sp.v_obs_margin; an unknown one is taken as
        # closing at its bound
        bias = sp.v_obs_margin if known else sp.chi_obs
        n0, n1, n2, beta, h = barrier_row_tuple(
            p_W[i, 0] - obs[m, 0], p_W[i, 1] - obs[m, 1], p_W[i, 2] - obs[m, 2],
            v_W[i, 0] - vo0, v_W[i, 1] - vo1, v_W[i, 2] - vo2, obs[m, 3], d_obs + sp.margin,
            sp.a_brake, sp.t_react, sp.gamma, bias)
        A[k, 0] = n0
        A[k, 1] = n1
        A[k, 2] = n2
        b[k] = beta
        h_min = min(h_min, h)
        k += 1
    a, n_active = _qp_reference(a0, A, b, k, sp.iters)
    # an infeasible set (boxed in from opposite sides) leaves Hildreth's last iterate: bound it
    nrm = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    if nrm > 2.0 * sp.a_max:
        for c in range(3):
            a[c] *= 2.0 * sp.a_max / nrm
    return a, n_active, h_min


def _reference_kernel(compiled):
    """The references above, plain or compiled with numba (each on the others compiled)."""
    if not compiled:
        return {f.__name__: f for f in (_escape_reference, _blocking_reference, _qp_reference,
                                        _safe_acc_reference)}
    import types

    import numba

    if "pos_refs" not in _ROWS_COMPILED:
        g = dict(globals())
        kern = _kern(True)
        g["barrier_row_tuple"] = kern.barrier_row_tuple
        g["_obstacle_velocity_tuple"] = kern._obstacle_velocity_tuple
        out = {}
        for f in (_block_gap_reference, _blocking_reference, _escape_reference, _qp_reference,
                  _safe_acc_reference):
            out[f.__name__] = g[f.__name__] = numba.njit(
                types.FunctionType(f.__code__, g, f.__name__))
        _ROWS_COMPILED["pos_refs"] = out
    return _ROWS_COMPILED["pos_refs"]


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_position_step_safety_twins_equal_the_array_forms(compiled):
    """GIVEN random vehicles, slots, gradients (zero, along and against the slot, straight
    behind it), previous axes (none, random, opposite), nominal accelerations past a_max and
    random half-spaces (zero rows, infeasible boxes)
    WHEN Extension D's escape, the blocking test and Extension S's QP run as tuple twins and
    through their array forms THEN both equal the (3,) array forms they replace, bit for bit
    (CPython and compiled)."""
    from flightstack.safety import SafetyParams
    k = _kern(compiled)
    ref = _reference_kernel(compiled)
    sp = SafetyParams(True, 3.0, 0.3, 2.0, 0.3, 0.7, 10.0, 1.0, 0.5, 2.0, 60, 0.1, 0.0, 0.5,
                      0.8, 1.5, 0.0)
    rng = np.random.default_rng(29)
    acting = blocked = active = 0
    for trial in range(300):
        p_i = rng.uniform(-3.0, 3.0, 3)
        v_i = rng.normal(size=3)
        slot = p_i + rng.normal(size=3) * [0.2, 1.0, 4.0][trial % 3]
        v_slot = rng.normal(size=3) * (trial % 2)
        kind = trial % 5
        grad = rng.normal(size=3)
        if kind == 1:
            grad = np.zeros(3)
        elif kind == 2:
            grad = -(slot - p_i) * rng.uniform(0.1, 2.0)   # straight behind the body
        elif kind == 3:
            grad = (slot - p_i) * rng.uniform(0.1, 2.0)
        axis_prev = [np.zeros(3), rng.normal(size=3), -np.cross(grad, slot - p_i)][trial % 3]
        a_nom = rng.normal(size=3) * 8.0
        engaged = float(trial % 7 != 0)
        want = ref["_escape_reference"](p_i, v_i, slot, v_slot, grad, engaged, a_nom,
                                        axis_prev, sp)
        got = k.escape_acceleration(p_i, v_i, slot, v_slot, grad, engaged, a_nom, axis_prev,
                                    sp)
        tup = k.escape_acceleration_tuple(tuple(p_i), tuple(v_i), tuple(slot), tuple(v_slot),
                                          tuple(grad), engaged, tuple(a_nom),
                                          tuple(axis_prev), sp)
        for w, g, t in zip(want, got, tup, strict=True):
            assert _bits(g) == _bits(w) and _bits(t) == _bits(w), trial
        acting += bool(np.any(want[0] != 0.0))
        # the blocking test: bodies on and off the path, the leader, obstacles
        n = 1 + trial % 6
        p_W = rng.uniform(-3.0, 3.0, size=(n, 3))  # noqa: N806
        p_W[trial % n] = p_i
        if n > 1:
            p_W[(trial + 1) % n] = p_i + 0.5 * (slot - p_i) + rng.normal(size=3) * 0.3
        p_t = p_i + (slot - p_i) * rng.uniform(0.2, 0.9) * (trial % 3 == 0)
        obs = np.zeros((trial % 3, 4))
        obs[:, :3] = p_i + (slot - p_i) * rng.uniform(0.1, 1.0, size=(obs.shape[0], 1))
        obs[:, 3] = rng.uniform(0.1, 0.6, size=obs.shape[0])
        args = (trial % n, p_W, slot, p_t, obs, 0.6, 0.8, 0.5, 2.5, sp)
        want = ref["_blocking_reference"](*args)
        got = k.blocking_direction(*args)
        tup = k.blocking_direction_tuple(trial % n, p_W, slot[0], slot[1], slot[2], p_t, obs,
                                         0.6, 0.8, 0.5, 2.5, sp)
        assert _bits(got[0]) == _bits(want[0]) and got[1] == want[1], trial
        assert _bits(tup[:3]) == _bits(want[0]) and tup[3] == want[1], trial
        blocked += want[1] > 0.5
        # the QP, its tuple twin and safe_acceleration's bound before it
        rows = trial % 6
        A = rng.normal(size=(rows, 3)) * (rng.random((rows, 1)) > 0.2)  # noqa: N806
        b = rng.normal(size=rows) * 5.0
        if rows >= 2 and trial % 4 == 0:
            A[1] = -A[0]   # an infeasible box
            b[1] = abs(b[0]) + 1.0
            b[0] = abs(b[0]) + 1.0
        want = ref["_qp_reference"](a_nom, A, b, rows, sp.iters)
        got = k.qp_halfspaces(a_nom, A, b, rows, sp.iters)
        tup = k.qp_halfspaces_tuple(a_nom[0], a_nom[1], a_nom[2], A, b, rows, sp.iters)
        assert _bits(got[0]) == _bits(want[0]) and got[1] == want[1], trial
        assert _bits(tup[:3]) == _bits(want[0]) and tup[3] == want[1], trial
        active += want[1] > 0
        v_W = rng.normal(size=(n, 3))  # noqa: N806
        a_t = rng.normal(size=3)
        want = ref["_safe_acc_reference"](trial % n, a_nom, p_W, v_W, p_t, v_i, a_t, obs, 0.6,
                                          0.8, 0.5, sp)
        got = k.safe_acceleration(trial % n, a_nom, p_W, v_W, p_t, v_i, a_t, obs, 0.6, 0.8,
                                  0.5, sp)
        tup = k.safe_acceleration_tuple(trial % n, a_nom[0], a_nom[1], a_nom[2], p_W, v_W,
                                        tuple(p_t), tuple(v_i), tuple(a_t), obs, 0.6, 0.8,
                                        0.5, sp)
        assert _bits(got[0]) == _bits(want[0]) and got[1:] == want[1:], trial
        assert _bits(tup[:3]) == _bits(want[0]) and tup[3:] == want[1:], trial
    assert acting >= 30 and blocked >= 20 and active >= 30


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_apf_row_twins_equal_the_row_arrays(compiled):
    """GIVEN random swarms of 1-7 vehicles inside each other's fields, 0-2 obstacles
    WHEN vehicle i's APF row and its rate are computed as flat 9-tuples
    THEN they equal the (3,) arrays of apf_gradients_row / apf_gradient_rates_row (whose
    equality to the swarm functions tests/test_apf.py and the test above check) bit for bit,
    with the obstacle velocity as an array or a 3-tuple."""
    from flightstack.apf import apf_params_paper
    k = _kern(compiled)
    par = apf_params_paper()
    rng = np.random.default_rng(31)
    for trial in range(100):
        n = 1 + trial % 7
        p_W = rng.uniform(-2.0, 2.0, size=(n, 3))  # noqa: N806
        v_W = rng.normal(size=(n, 3))  # noqa: N806
        p_t = rng.uniform(-2.0, 2.0, 3)
        v_t = rng.normal(size=3)
        obs = np.zeros((trial % 3, 4))
        obs[:, :3] = rng.uniform(-2.0, 2.0, size=(obs.shape[0], 3))
        obs[:, 3] = 0.5
        v_o = rng.normal(size=3) * (trial % 2)
        i = trial % n
        g = k.apf_gradients_row(i, p_W, p_t, obs, par)
        assert _bits(k.apf_gradients_row_tuple(i, p_W, p_t, obs, par)) == _bits(np.hstack(g))
        dg = k.apf_gradient_rates_row(i, p_W, v_W, p_t, v_t, obs, v_o, par)
        for vo in (v_o, tuple(v_o)):
            t = k.apf_gradient_rates_row_tuple(i, p_W, v_W, p_t, v_t, obs, vo, par)
            assert _bits(t) == _bits(np.hstack(dg)), trial


# --- the attitude step's twins (sim100: the chain writes the outputs into its rows) -----------

def _squared_speeds_reference(wrench, kf, ktau, arm_l):
    """squared_speeds_from_wrench as it was written on arrays (before its twin)."""
    a = wrench[0] / kf
    b = wrench[3] / ktau
    c = wrench[1] / (kf * arm_l)
    d = wrench[2] / (kf * arm_l)
    s = np.zeros(4)
    # w1^2 = (a + b)/4 + c/2,  w3^2 = (a + b)/4 - c/2
    s[0] = 0.25 * (a + b) + 0.5 * c
    s[2] = 0.25 * (a + b) - 0.5 * c
    # w2^2 = (a - b)/4 + d/2,  w4^2 = (a - b)/4 - d/2
    s[1] = 0.25 * (a - b) + 0.5 * d
    s[3] = 0.25 * (a - b) - 0.5 * d
    return s


def _speeds_reference(wrench, kf, ktau, arm_l, omega_min, omega_max):
    """speeds_from_wrench as it was written on arrays (before its tuple twin)."""
    s_min = omega_min * omega_min
    s_max = omega_max * omega_max
    # unconstrained solution, for the saturation flags
    s_free = _squared_speeds_reference(wrench, kf, ktau, arm_l)
    saturated = np.zeros(4, dtype=np.bool_)
    for j in range(4):
        saturated[j] = s_free[j] < s_min or s_free[j] > s_max

    # 1. thrust: a = T / kf clamped to [4 s_min, 4 s_max]; mean = a / 4
    a = wrench[0] / kf
    a = min(max(a, 4.0 * s_min), 4.0 * s_max)
    mean = 0.25 * a
    lo_room = max(mean - s_min, 0.0)  # room below the mean
    hi_room = max(s_max - mean, 0.0)  # room above the mean

    # demanded yaw offset y_d = tau_B3 / (4 ktau) and the segment [seg_lo, seg_hi] it spans with 0
    y_d = 0.25 * wrench[3] / ktau
    seg_lo = min(y_d, 0.0)
    seg_hi = max(y_d, 0.0)

    # 2. roll/pitch: largest alpha in [0, 1] with a feasible y in the segment. With
    #    kc = |c|/2, kd = |d|/2 the conditions are (each alpha k <= R, k >= 0, R >= 0):
    #    rotors 1, 3 alone: 2 kc <= s_max - s_min;  rotors 2, 4 alone: 2 kd <= s_max - s_min;
    #    1, 3 against 2, 4: kc + kd <= 2 lo_room and kc + kd <= 2 hi_room;
    #    against the segment: kc <= seg_hi + lo_room, kd <= seg_hi + hi_room,
    #                         kc <= hi_room - seg_lo, kd <= lo_room - seg_lo.
    kc = 0.5 * abs(wrench[1] / (kf * arm_l))
    kd = 0.5 * abs(wrench[2] / (kf * arm_l))
    span = s_max - s_min
    alpha = 1.0
    if 2.0 * kc > span:
        alpha = min(alpha, span / (2.0 * kc))
    if 2.0 * kd > span:
        alpha = min(alpha, span / (2.0 * kd))
    if kc + kd > 2.0 * lo_room:
        alpha = min(alpha, 2.0 * lo_room / (kc + kd))
    if kc + kd > 2.0 * hi_room:
        alpha = min(alpha, 2.0 * hi_room / (kc + kd))
    if kc > seg_hi + lo_room:
        alpha = min(alpha, (seg_hi + lo_room) / kc)
    if kd > seg_hi + hi_room:
        alpha = min(alpha, (seg_hi + hi_room) / kd)
    if kc > hi_room - seg_lo:
        alpha = min(alpha, (hi_room - seg_lo) / kc)
    if kd > lo_room - seg_lo:
        alpha = min(alpha, (lo_room - seg_lo) / kd)
    c = alpha * wrench[1] / (kf * arm_l)
    d = alpha * wrench[2] / (kf * arm_l)

    # 3. yaw: rotors 1, 3 need s_min <= mean + y +- c/2 <= s_max, rotors 2, 4 need
    #    s_min <= mean - y +- d/2 <= s_max; take the feasible y closest to y_d in the segment
    y_lo = max(s_min - mean + 0.5 * abs(c), -(s_max - mean - 0.5 * abs(d)))
    y_hi = min(s_max - mean - 0.5 * abs(c), -(s_min - mean + 0.5 * abs(d)))
    y_lo = max(y_lo, seg_lo)
    y_hi = min(y_hi, seg_hi)
    y = min(max(y_d, y_lo), y_hi)

    s = np.zeros(4)
    # w1^2 = a/4 + y + c/2, w3^2 = a/4 + y - c/2, w2^2 = a/4 - y + d/2, w4^2 = a/4 - y - d/2
    s[0] = mean + y + 0.5 * c
    s[2] = mean + y - 0.5 * c
    s[1] = mean - y + 0.5 * d
    s[3] = mean - y - 0.5 * d
    omega = np.zeros(4)
    for j in range(4):
        # rounding only: the construction keeps s_j inside [s_min, s_max]
        sj = min(max(s[j], s_min), s_max)
        omega[j] = np.sqrt(sj)
    achieved = al.wrench_from_speeds(omega, kf, ktau, arm_l)
    return omega, saturated, achieved


def test_attitude_step_tuple_twins_equal_the_array_forms():
    """GIVEN random wrenches (feasible, past every rotor limit, negative thrust, huge yaw) and
    random attitude-step inputs (tilts past the limit, yaw across +-pi)
    WHEN the mixer, W^-T and the whole attitude step run as tuple twins (compiled and CPython)
    THEN the mixer equals its array form as it was written (before the twin), and the attitude
    step's tuples equal vehicle_attitude_step's arrays, bit for bit."""
    from flightstack.attitude_law import AttitudeParams
    from flightstack.distributed import VehicleLawConfig
    rng = np.random.default_rng(37)
    kf, ktau, arm_l, w_min, w_max = 8.5e-6, 1.4e-7, 0.17, 100.0, 1100.0
    for k in (_kern(False), _kern(True)):
        for trial in range(300):
            scale = [0.1, 1.0, 10.0][trial % 3]
            w = np.array([rng.uniform(-5.0, 40.0), *(rng.normal(size=3) * scale)])
            want = _speeds_reference(w, kf, ktau, arm_l, w_min, w_max)
            got = k.speeds_from_wrench(w, kf, ktau, arm_l, w_min, w_max)
            tup = k.speeds_tuple_from_wrench(w[0], w[1], w[2], w[3], kf, ktau, arm_l, w_min,
                                             w_max)
            for a, b, t in zip(got, want, tup, strict=True):
                assert _bits(a) == _bits(b) and _bits(t) == _bits(b), (trial, w)
            th = rng.uniform(-1.2, 1.2, 3)
            tau = rng.normal(size=3)
            assert _bits(k.body_torque_tuple_from_euler(th, tau)) == _bits(
                k.body_torque_from_euler(th, tau))
        att = AttitudeParams(1.5, 1.2, 0.8, 2.0, 1.0, 0.7, 2.0, 12.0, 0.6, 1.0)
        for trial in range(100):
            n = 3
            cfg = VehicleLawConfig(trial % n, 0, rng.normal(size=(n, 3)), np.eye(n), np.eye(n),
                                   1.2, rng.uniform(0.01, 0.03, 3), 9.81, 0.1, 1.0, 30.0, kf,
                                   ktau, arm_l, w_min, w_max)
            args = (rng.normal(size=3) * 8.0 + [0.0, 0.0, 11.0], rng.normal(size=3),
                    rng.uniform(-0.8, 0.8, 3), rng.normal(size=3), rng.normal(size=3) * 0.1,
                    rng.uniform(-0.5, 0.5, 3) + [0.0, 0.0, rng.uniform(-4.0, 4.0)],
                    rng.normal(size=3), cfg, att, 0.002)
            arr = k.vehicle_attitude_step(*args)
            om, sat, u_w, thrust, tau_b, fx, fxd = k.vehicle_attitude_step_tuple(*args)
            assert _bits(om) == _bits(arr.omega_cmd) and tuple(sat) == tuple(arr.sat)
            assert _bits(u_w) == _bits(arr.u_W) and thrust == arr.thrust
            assert _bits(tau_b) == _bits(arr.tau_B) and _bits(args[5]) == _bits(arr.Theta_d)
            assert _bits(fx) == _bits(arr.filt_x) and _bits(fxd) == _bits(arr.filt_xd)
