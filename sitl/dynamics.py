"""Rigid-body plant of N quadrotors: Eqs. (2)-(7), rotor lag, RK4 (numpy only, kernel-compatible).

Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking control with
collision avoidance for quadrotor UAVs", J. Franklin Inst. (2020),
doi:10.1016/j.jfranklin.2020.01.014:

- Eq. (2): ``m X_ddot + m g z_I = u + d`` with Eq. (7) ``u = R_WB(Theta) [0, 0, T]``;
- Eq. (3): ``J(Theta) Theta_ddot + C(Theta, Theta_dot) Theta_dot = tau_Theta + tau_d`` with
  ``tau_Theta = W(Theta)^T tau_B`` (``flightstack.euler``), ``J`` Eq. (4), ``C`` Eq. (5);
- Eq. (6): ``T`` and ``tau_B`` from the *actual* rotor speeds (``mixers.allocation``);
- rotors (not in the paper): first-order lag
  ``omega_dot = (target - omega) / tau_motor`` with ``target = min(omega_cmd, omega_max)``, and
  ``target = 0`` for a command below ``omega_min`` (the ESC's stop: a disarmed vehicle's rotors
  spin down; the mixer never commands less than ``omega_min`` in flight).

The disturbance force ``d_W`` is in the world frame (N) and ``tau_d`` in the Euler-angle
coordinates of Eq. (3) (N m), as the paper's Section 5 states them. Arrays are over N vehicles:
``(N, 3)``, ``(N, 4)``; the functions loop over vehicles and call the per-vehicle math.

Symbol table (paper -> code)
============================
======================  ====================================================
paper                   code
======================  ====================================================
X_i, X_dot_i            ``PlantState.p_W``, ``PlantState.v_W`` (N, 3) m, m/s (ENU)
Theta_i, Theta_dot_i    ``PlantState.Theta``, ``PlantState.Theta_dot`` (N, 3) rad, rad/s
w_i1..w_i4              ``PlantState.omega`` (N, 4) rad/s (actual rotor speeds)
m_i                     ``PlantParams.mass`` (N,) kg
I = diag(I11,I22,I33)   ``PlantParams.inertia`` (N, 3) kg m^2
g, z_I                  ``PlantParams.g`` m/s^2, [0, 0, 1]
k_if, k_itau, l_i       ``PlantParams.kf``, ``.ktau``, ``.arm_l``
u_i, T_i, tau_i         ``u_W`` (N, 3), ``thrust`` (N,), ``tau_B`` (N, 3) / ``tau_Theta``
d_i, tau_di             ``d_W`` (N, 3) N, ``tau_d`` (N, 3) N m (Euler coordinates)
======================  ====================================================
"""

import numpy as np

from flightstack.euler import (
    coriolis_terms,
    euler_torque_from_body_trig,
    solve3_scalar,
)
from mixers.airframe import (  # noqa: F401 (re-exported: the plant's names)
    PlantParams,
    PlantState,
    applied_wrench,
    thrust_direction_W,
)
from mixers.allocation import wrench_tuple_from_speeds


def specific_force_W(state, d_W, params):  # noqa: N802 N803 - frame suffix
    """What an ideal accelerometer measures, in the world frame: ``(u + d) / m`` (Eq. (2)).

    Equals ``v_dot_W + g z_I``.
    """
    u_W, _thrust, _tau_B = applied_wrench(state, params)  # noqa: N806
    n = state.p_W.shape[0]
    f_W = np.zeros((n, 3))  # noqa: N806
    for i in range(n):
        for a in range(3):
            # f = (u + d) / m
            f_W[i, a] = (u_W[i, a] + d_W[i, a]) / params.mass[i]
    return f_W


# The flat per-vehicle state of the RK4 hot loop, a 16-tuple:
# ``(p_W, v_W, Theta, Theta_dot, omega)``, the rows of :class:`PlantState` one after the other.


def vehicle_state(state, i):
    """Row ``i`` of :class:`PlantState` ``state`` as the flat 16-tuple."""
    p, v, th, td, w = state.p_W, state.v_W, state.Theta, state.Theta_dot, state.omega
    return (p[i, 0], p[i, 1], p[i, 2], v[i, 0], v[i, 1], v[i, 2], th[i, 0], th[i, 1], th[i, 2],
            td[i, 0], td[i, 1], td[i, 2], w[i, 0], w[i, 1], w[i, 2], w[i, 3])


def store_vehicle_state(x, state, i):
    """The flat 16-tuple ``x`` into row ``i`` of :class:`PlantState` ``state`` (in place)."""
    for a in range(3):
        state.p_W[i, a] = x[a]
        state.v_W[i, a] = x[3 + a]
        state.Theta[i, a] = x[6 + a]
        state.Theta_dot[i, a] = x[9 + a]
    for j in range(4):
        state.omega[i, j] = x[12 + j]


def vehicle_constants(params, i):
    """Vehicle ``i``'s plant constants as scalars: ``(m, I11, I22, I33, g, kf, ktau, l,
    tau_motor, omega_min, omega_max)`` (what :func:`vehicle_derivative` reads)."""
    return (params.mass[i], params.inertia[i, 0], params.inertia[i, 1], params.inertia[i, 2],
            params.g, params.kf, params.ktau, params.arm_l, params.tau_motor, params.omega_min,
            params.omega_max)


def row3(a, i):
    """Row ``i`` of an (N, 3) array as a 3-tuple."""
    return a[i, 0], a[i, 1], a[i, 2]


def vehicle_derivative(x, cmd, d_W, tau_d, vc):  # noqa: N803
    """One vehicle's time derivative under Eqs. (2)-(7) and the rotor lag, on tuples.

    ``x`` the flat 16-tuple state (:func:`vehicle_state`); ``cmd`` the 4 rotor speed commands,
    rad/s, clipped to ``omega_max`` (below ``omega_min``: stop); ``d_W`` (3) N world frame;
    ``tau_d`` (3) N m in Euler-angle coordinates (Eq. (3)); ``vc`` :func:`vehicle_constants`.
    Returns the derivative as a 16-tuple in the same layout.

    Written with scalars and tuples (no array: small-array temporaries, and array arguments'
    reference counts, dominate the compiled cost); the operations and their order are those of
    :func:`applied_wrench`, :func:`flightstack.euler.euler_torque_from_body`,
    :func:`flightstack.euler.inertia_matrix`, :func:`flightstack.euler.coriolis_matrix` and
    :func:`flightstack.euler.solve3`, so the result is bit-identical to composing them.
    """
    m, i11, i22, i33, g, kf, ktau, arm_l, tau_motor, omega_min, omega_max = vc
    c_phi = np.cos(x[6])
    s_phi = np.sin(x[6])
    c_th = np.cos(x[7])
    s_th = np.sin(x[7])
    # [T, tau_B] = A(kf, ktau, l) [w1^2 .. w4^2]   (Eq. (6))
    T, tau1, tau2, tau3 = wrench_tuple_from_speeds(  # noqa: N806 - paper symbol
        (x[12], x[13], x[14], x[15]), kf, ktau, arm_l)
    r02, r12, r22 = thrust_direction_W((x[6], x[7], x[8]))
    # m v_dot = u + d - m g z_I   (Eq. (2)), u = R_WB [0, 0, T]   (Eq. (7))
    a0 = (r02 * T + d_W[0]) / m
    a1 = (r12 * T + d_W[1]) / m
    a2 = (r22 * T + d_W[2]) / m
    a2 -= g
    # tau_Theta = W^T tau_B   (Eq. (3)'s torque)
    tT0, tT1, tT2 = euler_torque_from_body_trig(c_phi, s_phi, c_th, s_th,  # noqa: N806
                                                (tau1, tau2, tau3))
    # J(Theta) = W^T I W   (Eq. (4)); C(Theta, Theta_dot) Theta_dot   (Eq. (5))
    # J11 = I11, J12 = J21 = 0, J13 = J31 = -I11 S theta
    j02 = -i11 * s_th
    # J22 = I22 C^2 phi + I33 S^2 phi
    j11 = i22 * c_phi * c_phi + i33 * s_phi * s_phi
    # J23 = J32 = (I22 - I33) C phi S phi C theta
    j12 = (i22 - i33) * c_phi * s_phi * c_th
    # J33 = I11 S^2 theta + I22 S^2 phi C^2 theta + I33 C^2 phi C^2 theta
    j22 = i11 * s_th * s_th + (i22 * s_phi * s_phi + i33 * c_phi * c_phi) * c_th * c_th
    c_term, _p = coriolis_terms(c_phi, s_phi, c_th, s_th, (x[9], x[10], x[11]),
                                (i11, i22, i33))
    # J Theta_ddot = tau_Theta + tau_d - C Theta_dot   (Eq. (3))
    acc0, acc1, acc2 = solve3_scalar(i11, 0.0, j02, 0.0, j11, j12, j02, j12, j22,
                                     tT0 + tau_d[0] - c_term[0],
                                     tT1 + tau_d[1] - c_term[1],
                                     tT2 + tau_d[2] - c_term[2])
    # omega_dot = (target - omega) / tau_motor
    w0 = (rotor_target(cmd[0], omega_min, omega_max) - x[12]) / tau_motor
    w1 = (rotor_target(cmd[1], omega_min, omega_max) - x[13]) / tau_motor
    w2 = (rotor_target(cmd[2], omega_min, omega_max) - x[14]) / tau_motor
    w3 = (rotor_target(cmd[3], omega_min, omega_max) - x[15]) / tau_motor
    # X_dot = v, v_dot, Theta_dot, Theta_ddot, omega_dot
    return (x[3], x[4], x[5], a0, a1, a2, x[9], x[10], x[11], acc0, acc1, acc2, w0, w1, w2, w3)


def rotor_target(cmd, omega_min, omega_max):
    """The speed a rotor lags towards: ``min(cmd, omega_max)``, 0 below ``omega_min``."""
    cmd = min(cmd, omega_max)
    if cmd < omega_min:
        cmd = 0.0   # below idle: the ESC stops the motor
    return cmd


def stage_state(x, k, h):
    """``x + h k`` on flat 16-tuples (an RK4 stage state, element by element)."""
    return (x[0] + h * k[0], x[1] + h * k[1], x[2] + h * k[2], x[3] + h * k[3],
            x[4] + h * k[4], x[5] + h * k[5], x[6] + h * k[6], x[7] + h * k[7],
            x[8] + h * k[8], x[9] + h * k[9], x[10] + h * k[10], x[11] + h * k[11],
            x[12] + h * k[12], x[13] + h * k[13], x[14] + h * k[14], x[15] + h * k[15])


def rk4_combine(x, k1, k2, k3, k4, w):
    """``x + w (k1 + 2 k2 + 2 k3 + k4)`` on flat 16-tuples, element by element."""
    return (x[0] + w * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            x[1] + w * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            x[2] + w * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
            x[3] + w * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
            x[4] + w * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]),
            x[5] + w * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5]),
            x[6] + w * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6]),
            x[7] + w * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7]),
            x[8] + w * (k1[8] + 2.0 * k2[8] + 2.0 * k3[8] + k4[8]),
            x[9] + w * (k1[9] + 2.0 * k2[9] + 2.0 * k3[9] + k4[9]),
            x[10] + w * (k1[10] + 2.0 * k2[10] + 2.0 * k3[10] + k4[10]),
            x[11] + w * (k1[11] + 2.0 * k2[11] + 2.0 * k3[11] + k4[11]),
            x[12] + w * (k1[12] + 2.0 * k2[12] + 2.0 * k3[12] + k4[12]),
            x[13] + w * (k1[13] + 2.0 * k2[13] + 2.0 * k3[13] + k4[13]),
            x[14] + w * (k1[14] + 2.0 * k2[14] + 2.0 * k3[14] + k4[14]),
            x[15] + w * (k1[15] + 2.0 * k2[15] + 2.0 * k3[15] + k4[15]))


def plant_derivative(state, omega_cmd, d_W, tau_d, params):  # noqa: N803
    """Time derivative of :class:`PlantState` under Eqs. (2)-(7) and the rotor lag.

    ``omega_cmd`` (N, 4) rad/s is clipped to ``omega_max`` (below ``omega_min``: stop);
    ``d_W`` (N, 3) N world frame; ``tau_d`` (N, 3) N m in Euler-angle coordinates (Eq. (3)).
    :func:`vehicle_derivative` per vehicle.
    """
    n = state.p_W.shape[0]
    out = PlantState(np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)),
                     np.empty((n, 4)))
    for i in range(n):
        cmd = (omega_cmd[i, 0], omega_cmd[i, 1], omega_cmd[i, 2], omega_cmd[i, 3])
        dx = vehicle_derivative(vehicle_state(state, i), cmd, row3(d_W, i), row3(tau_d, i),
                                vehicle_constants(params, i))
        store_vehicle_state(dx, out, i)
    return out


def plant_state_axpy(state, deriv, h):
    """``state + h * deriv`` field by field (a new :class:`PlantState`)."""
    return PlantState(state.p_W + h * deriv.p_W,
                      state.v_W + h * deriv.v_W,
                      state.Theta + h * deriv.Theta,
                      state.Theta_dot + h * deriv.Theta_dot,
                      state.omega + h * deriv.omega)


def plant_rk4_step(state, omega_cmd, d0, dm, d1, taud0, taudm, taud1, params, h):
    """One classical RK4 step of :func:`plant_derivative` over ``h`` seconds (a new state).

    Disturbances are given at ``t`` (``d0``, ``taud0``), ``t + h/2`` (``dm``, ``taudm``) and
    ``t + h`` (``d1``, ``taud1``); ``omega_cmd`` is held over the step.

    Each vehicle is integrated on its flat 16-tuple state: the same operations, element by
    element and in the same order, as the stage states ``x + (h/2) k1`` ... of
    :func:`plant_state_axpy` and the weighted sum (so the result is bit-identical to composing
    them), without the ~90 small arrays per step those temporaries cost (docs/performance.md).
    """
    n = state.p_W.shape[0]
    out = PlantState(np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)),
                     np.empty((n, 4)))
    hh = 0.5 * h
    w = h / 6.0
    for i in range(n):
        vc = vehicle_constants(params, i)
        cmd = (omega_cmd[i, 0], omega_cmd[i, 1], omega_cmd[i, 2], omega_cmd[i, 3])
        dm_i = row3(dm, i)
        qm_i = row3(taudm, i)
        x = vehicle_state(state, i)
        # k1 = f(t, x)
        k1 = vehicle_derivative(x, cmd, row3(d0, i), row3(taud0, i), vc)
        # k2 = f(t + h/2, x + h/2 k1)
        k2 = vehicle_derivative(stage_state(x, k1, hh), cmd, dm_i, qm_i, vc)
        # k3 = f(t + h/2, x + h/2 k2)
        k3 = vehicle_derivative(stage_state(x, k2, hh), cmd, dm_i, qm_i, vc)
        # k4 = f(t + h, x + h k3)
        k4 = vehicle_derivative(stage_state(x, k3, h), cmd, row3(d1, i), row3(taud1, i), vc)
        # x(t + h) = x + h/6 (k1 + 2 k2 + 2 k3 + k4)
        store_vehicle_state(rk4_combine(x, k1, k2, k3, k4, w), out, i)
    return out


def plant_substeps(state, omega_cmd, d_half, taud_half, base, substeps, params, h, work):
    """``substeps`` RK4 steps of ``h`` seconds from ``state`` with ``omega_cmd`` held: one
    control period of the SITL in one compiled call (a new state).

    ``d_half``/``taud_half`` (2 K S + 1, 3) are the disturbances at half plant steps (the same
    for every vehicle), ``base`` the row of the period's start; ``work`` (6, N, 3) is refilled
    with the rows each RK4 step reads (:func:`plant_rk4_step`'s ``d0 .. taud1``).
    """
    d0, dm, d1, q0, qm, q1 = work[0], work[1], work[2], work[3], work[4], work[5]
    for sstep in range(substeps):
        rk4_disturbance_rows(work, d_half, taud_half, base + 2 * sstep)
        state = plant_rk4_step(state, omega_cmd, d0, dm, d1, q0, qm, q1, params, h)
    return state


def rk4_disturbance_rows(work, d_half, taud_half, b):
    """Fill ``work`` (6, N, 3) with what one RK4 step from half-step row ``b`` reads
    (:func:`plant_rk4_step`'s ``d0, dm, d1, taud0, taudm, taud1``: rows b, b + 1, b + 2 of
    ``d_half`` and ``taud_half``, the same for every vehicle)."""
    for i in range(work.shape[1]):
        for a in range(3):
            for o in range(3):
                work[o, i, a] = d_half[b + o, a]
                work[3 + o, i, a] = taud_half[b + o, a]
