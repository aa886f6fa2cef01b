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
        state = dyn.PlantState(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                               rng.normal(0, 0.5, (n, 3)), rng.normal(0, 2, (n, 3)),
                               rng.uniform(300, 900, (n, 4)))
        cmd = rng.uniform(0, 1200, (n, 4))
        dist = [rng.normal(size=(n, 3)) for _ in range(3)] + [
            rng.normal(0, 0.1, (n, 3)) for _ in range(3)]
        h = float(rng.uniform(1e-4, 5e-3))
        want = _rk4_reference(state, cmd, *dist, params, h)
        for f in (dyn.plant_rk4_step, k["plant_rk4_step"]):
            got = f(state, cmd, *dist, params, h)
            for a, b in zip(got, want, strict=True):
                assert np.array_equal(a, b)
