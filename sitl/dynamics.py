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


#: The flat per-vehicle state of the RK4 hot loop: ``[p_W, v_W, Theta, Theta_dot, omega]``
#: (16,), the rows of :class:`PlantState` one after the other.
FLAT_STATE = 16


def pack_vehicle_state(state, i, x):
    """Row ``i`` of :class:`PlantState` ``state`` into the flat (16,) ``x`` (:data:`FLAT_STATE`)."""
    for a in range(3):
        x[a] = state.p_W[i, a]
        x[3 + a] = state.v_W[i, a]
        x[6 + a] = state.Theta[i, a]
        x[9 + a] = state.Theta_dot[i, a]
    for j in range(4):
        x[12 + j] = state.omega[i, j]


def unpack_vehicle_state(x, state, i):
    """The flat (16,) ``x`` into row ``i`` of :class:`PlantState` ``state`` (in place)."""
    for a in range(3):
        state.p_W[i, a] = x[a]
        state.v_W[i, a] = x[3 + a]
        state.Theta[i, a] = x[6 + a]
        state.Theta_dot[i, a] = x[9 + a]
    for j in range(4):
        state.omega[i, j] = x[12 + j]


def vehicle_derivative(x, omega_cmd, d_W, tau_d, params, i, out):  # noqa: N803
    """Vehicle ``i``'s time derivative under Eqs. (2)-(7) and the rotor lag, on the flat state.

    ``x`` (16,) the vehicle's state (:data:`FLAT_STATE`); ``omega_cmd`` (4,) rad/s, clipped to
    ``omega_max`` (below ``omega_min``: stop); ``d_W`` (3,) N world frame; ``tau_d`` (3,) N m in
    Euler-angle coordinates (Eq. (3)); the mass and inertia are row ``i`` of ``params``. Writes
    the derivative, in the same layout, into ``out`` (16,).

    Written with scalars (no small-array temporaries: they dominate the compiled cost); the
    operations and their order are those of :func:`applied_wrench`,
    :func:`flightstack.euler.euler_torque_from_body`, :func:`flightstack.euler.inertia_matrix`,
    :func:`flightstack.euler.coriolis_matrix` and :func:`flightstack.euler.solve3`, so the
    result is bit-identical to composing them.
    """
    m = params.mass[i]
    c_phi = np.cos(x[6])
    s_phi = np.sin(x[6])
    c_th = np.cos(x[7])
    s_th = np.sin(x[7])
    # [T, tau_B] = A(kf, ktau, l) [w1^2 .. w4^2]   (Eq. (6))
    T, tau1, tau2, tau3 = wrench_tuple_from_speeds(  # noqa: N806 - paper symbol
        (x[12], x[13], x[14], x[15]), params.kf, params.ktau, params.arm_l)
    r02, r12, r22 = thrust_direction_W((x[6], x[7], x[8]))
    for a in range(3):
        # X_dot = v
        out[a] = x[3 + a]
    # m v_dot = u + d - m g z_I   (Eq. (2)), u = R_WB [0, 0, T]   (Eq. (7))
    out[3] = (r02 * T + d_W[0]) / m
    out[4] = (r12 * T + d_W[1]) / m
    out[5] = (r22 * T + d_W[2]) / m
    out[5] -= params.g
    # tau_Theta = W^T tau_B   (Eq. (3)'s torque)
    tT0, tT1, tT2 = euler_torque_from_body_trig(c_phi, s_phi, c_th, s_th,  # noqa: N806
                                                (tau1, tau2, tau3))
    # J(Theta) = W^T I W   (Eq. (4)); C(Theta, Theta_dot) Theta_dot   (Eq. (5))
    i11 = params.inertia[i, 0]
    i22 = params.inertia[i, 1]
    i33 = params.inertia[i, 2]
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
    out[6] = x[9]
    out[7] = x[10]
    out[8] = x[11]
    out[9] = acc0
    out[10] = acc1
    out[11] = acc2
    for j in range(4):
        cmd = min(omega_cmd[j], params.omega_max)
        if cmd < params.omega_min:
            cmd = 0.0   # below idle: the ESC stops the motor
        # omega_dot = (target - omega) / tau_motor
        out[12 + j] = (cmd - x[12 + j]) / params.tau_motor


def plant_derivative(state, omega_cmd, d_W, tau_d, params):  # noqa: N803
    """Time derivative of :class:`PlantState` under Eqs. (2)-(7) and the rotor lag.

    ``omega_cmd`` (N, 4) rad/s is clipped to ``omega_max`` (below ``omega_min``: stop);
    ``d_W`` (N, 3) N world frame; ``tau_d`` (N, 3) N m in Euler-angle coordinates (Eq. (3)).
    :func:`vehicle_derivative` per vehicle.
    """
    n = state.p_W.shape[0]
    out = PlantState(np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)),
                     np.empty((n, 4)))
    x = np.empty(FLAT_STATE)
    dx = np.empty(FLAT_STATE)
    for i in range(n):
        pack_vehicle_state(state, i, x)
        vehicle_derivative(x, omega_cmd[i], d_W[i], tau_d[i], params, i, dx)
        unpack_vehicle_state(dx, out, i)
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

    Each vehicle is integrated on its flat (16,) state in a work buffer allocated once per call:
    the same operations, element by element and in the same order, as the stage states
    ``x + (h/2) k1`` ... of :func:`plant_state_axpy` and the weighted sum below (so the result
    is bit-identical to composing them), without the ~90 small arrays per step those
    temporaries cost (docs/performance.md).
    """
    n = state.p_W.shape[0]
    out = PlantState(np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)),
                     np.empty((n, 4)))
    # x, the stage state, k1 .. k4: rows of one work buffer
    work = np.empty((6, FLAT_STATE))
    x = work[0]
    xs = work[1]
    k1 = work[2]
    k2 = work[3]
    k3 = work[4]
    k4 = work[5]
    hh = 0.5 * h
    w = h / 6.0
    for i in range(n):
        cmd = omega_cmd[i]
        pack_vehicle_state(state, i, x)
        # k1 = f(t, x)
        vehicle_derivative(x, cmd, d0[i], taud0[i], params, i, k1)
        for j in range(FLAT_STATE):
            xs[j] = x[j] + hh * k1[j]
        # k2 = f(t + h/2, x + h/2 k1)
        vehicle_derivative(xs, cmd, dm[i], taudm[i], params, i, k2)
        for j in range(FLAT_STATE):
            xs[j] = x[j] + hh * k2[j]
        # k3 = f(t + h/2, x + h/2 k2)
        vehicle_derivative(xs, cmd, dm[i], taudm[i], params, i, k3)
        for j in range(FLAT_STATE):
            xs[j] = x[j] + h * k3[j]
        # k4 = f(t + h, x + h k3)
        vehicle_derivative(xs, cmd, d1[i], taud1[i], params, i, k4)
        for j in range(FLAT_STATE):
            # x(t + h) = x + h/6 (k1 + 2 k2 + 2 k3 + k4)
            xs[j] = x[j] + w * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        unpack_vehicle_state(xs, out, i)
    return out


def plant_substeps(state, omega_cmd, d_half, taud_half, base, substeps, params, h, work):
    """``substeps`` RK4 steps of ``h`` seconds from ``state`` with ``omega_cmd`` held: one
    control period of the SITL in one compiled call (a new state).

    ``d_half``/``taud_half`` (2 K S + 1, 3) are the disturbances at half plant steps (the same
    for every vehicle), ``base`` the row of the period's start; ``work`` (6, N, 3) is refilled
    with the rows each RK4 step reads (:func:`plant_rk4_step`'s ``d0 .. taud1``).
    """
    n = state.p_W.shape[0]
    d0, dm, d1, q0, qm, q1 = work[0], work[1], work[2], work[3], work[4], work[5]
    for sstep in range(substeps):
        b = base + 2 * sstep
        for i in range(n):
            for a in range(3):
                d0[i, a] = d_half[b, a]
                dm[i, a] = d_half[b + 1, a]
                d1[i, a] = d_half[b + 2, a]
                q0[i, a] = taud_half[b, a]
                qm[i, a] = taud_half[b + 1, a]
                q1[i, a] = taud_half[b + 2, a]
        state = plant_rk4_step(state, omega_cmd, d0, dm, d1, q0, qm, q1, params, h)
    return state
