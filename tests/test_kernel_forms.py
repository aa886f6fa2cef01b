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
from mixers import allocation as al
from sitl import dynamics as dyn

angles = st.lists(st.floats(-1.4, 1.4), min_size=3, max_size=3)
rates = st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3)
inertias = st.lists(st.floats(0.005, 0.2), min_size=3, max_size=3)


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
        state = dyn.PlantState(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                             rng.normal(0, 0.5, (n, 3)), rng.normal(0, 2, (n, 3)),
                             rng.uniform(300, 900, (n, 4)))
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
