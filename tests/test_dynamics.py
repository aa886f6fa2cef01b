"""Tests of sitl.dynamics: the Eq. (2)-(7) plant of Huang et al. 2020, rotor lag and RK4."""

from pathlib import Path

import numpy as np
import pytest

from flightstack.euler import euler_rate_matrix, inertia_matrix, rotation_matrix
from mixers.allocation import allocation_matrix, wrench_from_speeds
from mixers.vehicle import load_vehicle
from sitl.dynamics import (
    PlantParams,
    PlantState,
    applied_wrench,
    plant_derivative,
    plant_rk4_step,
    specific_force_W,
)

AF = load_vehicle(Path(__file__).resolve().parents[1] / "scenarios" / "quad_1200g.toml")
G = 9.80665
MASS = 1.2  # Section 5
PAPER_I = np.array([0.015, 0.015, 0.026])  # Section 5, kg m^2
ASYM_I = np.array([0.015, 0.020, 0.026])  # three distinct moments: a harder test of C


def params(n=1, inertia=PAPER_I, omega_min=None, tau_motor=None):
    return PlantParams(
        mass=np.full(n, MASS), inertia=np.tile(inertia, (n, 1)), g=G, kf=AF.kf, ktau=AF.ktau,
        arm_l=AF.arm_l, tau_motor=AF.tau_motor if tau_motor is None else tau_motor,
        omega_min=AF.omega_min if omega_min is None else omega_min, omega_max=AF.omega_max)


def state(p=None, v=None, Theta=None, Theta_dot=None, omega=None, n=1):  # noqa: N803
    z3 = np.zeros((n, 3))
    return PlantState(
        z3.copy() if p is None else np.atleast_2d(np.asarray(p, float)),
        z3.copy() if v is None else np.atleast_2d(np.asarray(v, float)),
        z3.copy() if Theta is None else np.atleast_2d(np.asarray(Theta, float)),
        z3.copy() if Theta_dot is None else np.atleast_2d(np.asarray(Theta_dot, float)),
        np.zeros((n, 4)) if omega is None else np.atleast_2d(np.asarray(omega, float)))


def run(s, cmd, prm, h, t_end, d_fn=None, td_fn=None):
    """Integrate with plant_rk4_step; disturbances (functions of t) evaluated at t, t+h/2, t+h."""
    n = s.p_W.shape[0]
    zero = np.zeros((n, 3))
    d_fn = d_fn or (lambda t: zero)
    td_fn = td_fn or (lambda t: zero)
    steps = int(round(t_end / h))
    t = 0.0
    for _ in range(steps):
        s = plant_rk4_step(s, cmd, d_fn(t), d_fn(t + h / 2), d_fn(t + h),
                           td_fn(t), td_fn(t + h / 2), td_fn(t + h), prm, h)
        t += h
    return s


def speeds_for(s_sq):
    return np.sqrt(np.asarray(s_sq, float))[None, :]


HOVER = np.sqrt(MASS * G / (4 * AF.kf))


def test_hover_is_an_equilibrium():
    """GIVEN level attitude, all rotors at the speed giving T = m g, commanded the same, no
    disturbance WHEN the derivative is taken and 1 s is integrated THEN the derivative is zero
    and the vehicle stays put (1e-12 m/s^2: rounding of m g / (4 kf) through sqrt and back)."""
    prm = params()
    w = np.full((1, 4), HOVER)
    s0 = state(p=[1.0, 2.0, 3.0], Theta=[0.0, 0.0, 0.7], omega=w)
    ds = plant_derivative(s0, w, np.zeros((1, 3)), np.zeros((1, 3)), prm)
    for f in ds:
        assert np.allclose(f, 0.0, atol=1e-12)
    s1 = run(s0, w, prm, 0.002, 1.0)
    assert np.allclose(s1.p_W, s0.p_W, atol=1e-11)
    assert np.allclose(s1.Theta, s0.Theta, atol=1e-12)
    assert np.allclose(specific_force_W(s0, np.zeros((1, 3)), prm), [[0, 0, G]], atol=1e-12)


def test_free_fall():
    """GIVEN rotors stopped (omega_min = 0) and an initial velocity WHEN 1.5 s are integrated
    THEN p = p0 + v0 t - g t^2 / 2 (RK4 is exact on a quadratic: 1e-12), the accelerometer
    reads zero and the attitude is untouched."""
    prm = params(omega_min=0.0)
    s0 = state(v=[1.0, -2.0, 3.0], Theta=[0.2, -0.1, 0.5])
    s1 = run(s0, np.zeros((1, 4)), prm, 0.01, 1.5)
    t = 1.5
    expected = np.array([[1.0 * t, -2.0 * t, 3.0 * t - 0.5 * G * t * t]])
    assert np.allclose(s1.p_W, expected, atol=1e-12)
    assert np.allclose(s1.v_W, [[1.0, -2.0, 3.0 - G * t]], atol=1e-12)
    assert np.allclose(s1.Theta, s0.Theta, atol=0.0)
    assert np.array_equal(specific_force_W(s0, np.zeros((1, 3)), prm), np.zeros((1, 3)))


def test_disturbance_force_and_specific_force():
    """GIVEN hover plus a world disturbance d WHEN the derivative is taken THEN m v_dot = d
    (Eq. (2)) and the specific force is (u + d)/m = v_dot + g z_I (1e-12)."""
    prm = params()
    w = np.full((1, 4), HOVER)
    s0 = state(omega=w)
    d = np.array([[0.6, -1.2, 2.4]])
    ds = plant_derivative(s0, w, d, np.zeros((1, 3)), prm)
    assert np.allclose(ds.v_W, d / MASS, atol=1e-12)
    f = specific_force_W(s0, d, prm)
    assert np.allclose(f, ds.v_W + np.array([[0, 0, G]]), atol=1e-12)


def test_applied_wrench_thrust_along_body_z():
    """GIVEN a rolled and yawed vehicle WHEN the applied force is taken THEN u = R_WB [0,0,T]
    (Eq. (7)) with T, tau_B from Eq. (6) of the actual speeds (not the command)."""
    prm = params()
    w = np.array([[500.0, 450.0, 420.0, 470.0]])
    Theta = np.array([[0.3, -0.2, 1.1]])  # noqa: N806
    u_W, thrust, tau_B = applied_wrench(state(Theta=Theta, omega=w), prm)  # noqa: N806
    wr = allocation_matrix(AF.kf, AF.ktau, AF.arm_l) @ (w[0] ** 2)
    assert thrust[0] == pytest.approx(wr[0], rel=1e-12)
    assert np.allclose(tau_B[0], wr[1:], rtol=1e-12)
    assert np.allclose(u_W[0], rotation_matrix(Theta[0])[:, 2] * wr[0], rtol=1e-12)


def test_constant_roll_torque_from_rest_is_euler_response():
    """GIVEN rest, level, and rotor speeds with w1^2 - w3^2 = 2 delta, w2 = w4 (tau_B = [tau1,
    0, 0]) WHEN 0.3 s are integrated THEN phi = tau1 t^2 / (2 I11), theta = psi = 0: Euler's
    equation I11 w_dot_x = tau1 with w parallel to x (no gyroscopic term).

    RK4 is exact on this quadratic; 1e-10 rad allows rounding over 300 steps.
    """
    prm = params()
    delta = 50_000.0
    s_mid = HOVER**2
    w = speeds_for([s_mid + delta, s_mid, s_mid - delta, s_mid])
    tau1 = 2 * AF.kf * AF.arm_l * delta
    s1 = run(state(omega=w), w, prm, 0.001, 0.3)
    assert s1.Theta[0, 0] == pytest.approx(tau1 * 0.3**2 / (2 * PAPER_I[0]), abs=1e-10)
    assert np.allclose(s1.Theta[0, 1:], 0.0, atol=1e-12)
    assert s1.Theta_dot[0, 0] == pytest.approx(tau1 * 0.3 / PAPER_I[0], abs=1e-10)
    assert s1.Theta[0, 0] > 0.9  # the test covers a large angle, not a small perturbation


def quat_reference(R0, w0, I_diag, tau_B, t_end, h):  # noqa: N803
    """Independent integration of Euler's equations on (q, w_B): q_dot = 1/2 q (x) [0, w],
    I w_dot = tau_B - w x I w, classical RK4, q renormalised each step. Returns R_WB(t_end)."""
    def q_from_r(R):  # noqa: N803 - Shepperd-free version, fine away from 180 deg
        qw = 0.5 * np.sqrt(1.0 + np.trace(R))
        return np.array([qw, (R[2, 1] - R[1, 2]) / (4 * qw), (R[0, 2] - R[2, 0]) / (4 * qw),
                         (R[1, 0] - R[0, 1]) / (4 * qw)])

    def r_from_q(q):
        w, x, y, z = q
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])

    def f(x):
        q, w = x[:4], x[4:]
        qw, qv = q[0], q[1:]
        q_dot = 0.5 * np.concatenate([[-qv @ w], qw * w + np.cross(qv, w)])
        w_dot = (tau_B - np.cross(w, I_diag * w)) / I_diag
        return np.concatenate([q_dot, w_dot])

    x = np.concatenate([q_from_r(R0), w0])
    for _ in range(int(round(t_end / h))):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[:4] /= np.linalg.norm(x[:4])
    return r_from_q(x[:4]), x[4:]


@pytest.mark.parametrize("I_diag", [PAPER_I, ASYM_I])
def test_attitude_matches_quaternion_integration_of_euler_equations(I_diag):  # noqa: N803
    """GIVEN a tumbling start (w_B = [1.5, -1, 2] rad/s) and a constant body torque from
    unequal rotor speeds (all three axes) WHEN the Euler-angle plant (Eq. (3), tau = W^T tau_B)
    runs 1 s at h = 1 ms THEN R_WB(Theta) and w_B = W Theta_dot match an independent
    quaternion integration of I w_dot + w x I w = tau_B (h = 0.25 ms) and R_WB stays
    orthonormal.

    Tolerance 1e-7: both RK4 global errors are ~h^4 |w|^5 ~ 1e-10..1e-9 over 1 s; the margin
    covers the 1/cos(theta) growth of the Euler-rate map at the reached attitudes.
    """
    prm = params(inertia=I_diag)
    s_mid = HOVER**2
    w = speeds_for([s_mid + 30_000, s_mid - 15_000, s_mid - 10_000, s_mid + 20_000])
    tau_B = wrench_from_speeds(w[0], AF.kf, AF.ktau, AF.arm_l)[1:]  # noqa: N806
    assert np.all(np.abs(tau_B) > 1e-3)
    Theta0 = np.array([0.2, -0.3, 0.4])  # noqa: N806
    w0_B = np.array([1.5, -1.0, 2.0])  # noqa: N806
    Theta_dot0 = np.linalg.solve(euler_rate_matrix(Theta0), w0_B)  # noqa: N806
    s1 = run(state(Theta=Theta0, Theta_dot=Theta_dot0, omega=w), w, prm, 0.001, 1.0)
    R_ref, w_ref = quat_reference(rotation_matrix(Theta0), w0_B, I_diag, tau_B, 1.0, 0.00025)  # noqa: N806
    R1 = rotation_matrix(s1.Theta[0])  # noqa: N806
    assert abs(s1.Theta[0, 1]) < 1.3  # stayed clear of the Remark 1 singularity
    assert np.allclose(R1, R_ref, atol=1e-7)
    assert np.allclose(euler_rate_matrix(s1.Theta[0]) @ s1.Theta_dot[0], w_ref, atol=1e-7)
    assert np.allclose(R1.T @ R1, np.eye(3), atol=1e-12)
    assert np.max(np.abs(R1 - rotation_matrix(Theta0))) > 0.5  # it really moved


def test_torque_free_energy_and_angular_momentum_conserved():
    """GIVEN rotors stopped and a spin w_B = [0.8, 0.5, 6] rad/s with three distinct moments
    WHEN 3 s are integrated (h = 1 ms) THEN rotational energy 1/2 w^T I w = 1/2 Theta_dot^T J
    Theta_dot and world angular momentum R_WB I w_B are conserved (1e-9 relative: RK4 drift
    ~h^4 |w|^5 t = 2e-8 absolute on quantities ~0.1-0.5) and the centre of mass just falls."""
    prm = params(inertia=ASYM_I, omega_min=0.0)
    Theta0 = np.array([0.1, 0.2, 0.0])  # noqa: N806
    w0 = np.array([0.8, 0.5, 6.0])
    Theta_dot0 = np.linalg.solve(euler_rate_matrix(Theta0), w0)  # noqa: N806

    def invariants(s):
        Th, Td = s.Theta[0], s.Theta_dot[0]  # noqa: N806
        w_B = euler_rate_matrix(Th) @ Td  # noqa: N806
        e = 0.5 * Td @ inertia_matrix(Th, ASYM_I) @ Td
        return e, 0.5 * w_B @ (ASYM_I * w_B), rotation_matrix(Th) @ (ASYM_I * w_B)

    s0 = state(Theta=Theta0, Theta_dot=Theta_dot0)
    e0, e0_body, h0 = invariants(s0)
    assert e0 == pytest.approx(e0_body, rel=1e-12)
    s1 = run(s0, np.zeros((1, 4)), prm, 0.001, 3.0)
    e1, e1_body, h1 = invariants(s1)
    assert e1 == pytest.approx(e0, rel=1e-9)
    assert e1_body == pytest.approx(e0, rel=1e-9)
    assert np.allclose(h1, h0, rtol=0.0, atol=1e-9 * np.linalg.norm(h0))
    assert abs(s1.Theta[0, 1]) < 1.2
    assert s1.Theta[0, 2] > 10.0  # about three turns of yaw: a non-trivial motion
    assert s1.p_W[0, 2] == pytest.approx(-0.5 * G * 9.0, abs=1e-10)


def test_rotor_lag_step_response():
    """GIVEN a rotor at 200 rad/s and a step command to 600 rad/s (one to 2000 rad/s, beyond
    omega_max, and one to 0, below omega_min: the ESC's stop) WHEN integrated for tau_motor
    THEN the rotor covered 1 - 1/e = 63.2 % of the step (to the clipped target); 1e-9
    relative: RK4 with h = tau/100 on an exponential."""
    prm = params()
    w0 = np.full((1, 4), 200.0)
    cmd = np.array([[600.0, 600.0, 2000.0, 0.0]])
    s1 = run(state(omega=w0), cmd, prm, AF.tau_motor / 100, AF.tau_motor)
    # above omega_max: clipped; below omega_min: the ESC stops the rotor (target 0)
    target = np.array([600.0, 600.0, AF.omega_max, 0.0])
    frac = (s1.omega[0] - 200.0) / (target - 200.0)
    assert np.allclose(frac, 1 - np.exp(-1.0), rtol=1e-9)


def forced_case(n=1, seed=3):
    rng = np.random.default_rng(seed)
    s0 = state(p=rng.normal(size=(n, 3)), v=rng.normal(size=(n, 3)),
               Theta=rng.uniform(-0.5, 0.5, (n, 3)), Theta_dot=rng.normal(size=(n, 3)),
               omega=rng.uniform(300, 600, (n, 4)), n=n)
    cmd = rng.uniform(250, 700, (n, 4))
    amp = rng.normal(size=(n, 3))

    def d_fn(t):
        return amp * np.sin(2.0 * t) + 0.5

    def td_fn(t):
        return 0.02 * amp * np.cos(3.0 * t)

    return s0, cmd, d_fn, td_fn


def flat(s):
    return np.concatenate([f.ravel() for f in s])


def test_rk4_convergence_order_four():
    """GIVEN a forced, tumbling case with active rotor lag and time-varying disturbances WHEN
    0.4 s are integrated with h = 8, 4, 2 ms against h = 0.25 ms THEN the error shrinks ~16x
    per halving (accepted 12-20: the asymptotic constant is not yet reached at h = 8 ms,
    where h / tau_motor = 0.32)."""
    s0, cmd, d_fn, td_fn = forced_case()
    prm = params(inertia=ASYM_I)
    ref = flat(run(s0, cmd, prm, 0.00025, 0.4, d_fn, td_fn))
    errs = [np.linalg.norm(flat(run(s0, cmd, prm, h, 0.4, d_fn, td_fn)) - ref)
            for h in (0.008, 0.004, 0.002)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert errs[2] > 1e-10  # the errors are truncation, not rounding
    for r in ratios:
        assert 12.0 < r < 20.0, (errs, ratios)


def test_vectorised_equals_per_vehicle():
    """GIVEN 5 vehicles with different masses and inertias WHEN the derivative, an RK4 step,
    the applied wrench and the specific force are computed for all at once THEN each row equals
    the N = 1 call for that vehicle exactly (same arithmetic)."""
    n = 5
    s0, cmd, d_fn, td_fn = forced_case(n=n, seed=11)
    rng = np.random.default_rng(5)
    prm = params(n=n)._replace(mass=rng.uniform(0.8, 1.6, n),
                               inertia=rng.uniform(0.01, 0.03, (n, 3)))
    d0, dm, d1 = d_fn(0.0), d_fn(0.005), d_fn(0.01)
    t0, tm, t1 = td_fn(0.0), td_fn(0.005), td_fn(0.01)
    all_d = plant_derivative(s0, cmd, d0, t0, prm)
    all_s = plant_rk4_step(s0, cmd, d0, dm, d1, t0, tm, t1, prm, 0.01)
    all_w = applied_wrench(s0, prm)
    all_f = specific_force_W(s0, d0, prm)
    for i in range(n):
        sl = slice(i, i + 1)
        si = PlantState(*(f[sl] for f in s0))
        pi = prm._replace(mass=prm.mass[sl], inertia=prm.inertia[sl])
        one_d = plant_derivative(si, cmd[sl], d0[sl], t0[sl], pi)
        one_s = plant_rk4_step(si, cmd[sl], d0[sl], dm[sl], d1[sl], t0[sl], tm[sl], t1[sl],
                               pi, 0.01)
        for a, b in zip(all_d, one_d, strict=True):
            assert np.array_equal(a[sl], b)
        for a, b in zip(all_s, one_s, strict=True):
            assert np.array_equal(a[sl], b)
        for a, b in zip(all_w, applied_wrench(si, pi), strict=True):
            assert np.array_equal(a[sl], b)
        assert np.array_equal(all_f[sl], specific_force_W(si, d0[sl], pi))


def test_euler_disturbance_torque_enters_eq3():
    """GIVEN rest, level, hover speeds and tau_d = [0.1, 0, 0] in Euler coordinates WHEN the
    derivative is taken THEN J Theta_ddot = tau_d (Eq. (3); 1e-12)."""
    prm = params()
    w = np.full((1, 4), HOVER)
    Theta = np.array([0.3, 0.4, 0.0])  # noqa: N806
    tau_d = np.array([[0.1, -0.05, 0.02]])
    ds = plant_derivative(state(Theta=Theta, omega=w), w, np.zeros((1, 3)), tau_d, prm)
    assert np.allclose(inertia_matrix(Theta, PAPER_I) @ ds.Theta_dot[0], tau_d[0], atol=1e-12)


def test_compiled_plant_equals_python():
    """GIVEN the plant compiled with the math modules it calls WHEN one RK4 step of a forced
    3-vehicle case is taken THEN the compiled state equals the CPython one (1e-12 relative:
    only the order of floating-point operations may differ)."""
    from flightstack.accel import compile_modules

    fns = compile_modules(["flightstack.euler", "mixers.allocation", "mixers.airframe",
                           "sitl.dynamics"])
    s0, cmd, d_fn, td_fn = forced_case(n=3, seed=2)
    prm = params(n=3)
    args = (s0, cmd, d_fn(0.0), d_fn(0.001), d_fn(0.002), td_fn(0.0), td_fn(0.001),
            td_fn(0.002), prm, 0.002)
    got = fns["plant_rk4_step"](*args)
    want = plant_rk4_step(*args)
    for a, b in zip(got, want, strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-14)
    got_f = fns["specific_force_W"](s0, d_fn(0.0), prm)
    assert np.allclose(got_f, specific_force_W(s0, d_fn(0.0), prm), rtol=1e-12)
