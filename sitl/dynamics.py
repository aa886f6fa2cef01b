"""Rigid-body plant of N quadrotors: Eqs. (2)-(7), rotor lag, RK4 (numpy only, kernel-compatible).

Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking control with
collision avoidance for quadrotor UAVs", J. Franklin Inst. (2020),
doi:10.1016/j.jfranklin.2020.01.014:

- Eq. (2): ``m X_ddot + m g z_I = u + d`` with Eq. (7) ``u = R_WB(Theta) [0, 0, T]``;
- Eq. (3): ``J(Theta) Theta_ddot + C(Theta, Theta_dot) Theta_dot = tau_Theta + tau_d`` with
  ``tau_Theta = W(Theta)^T tau_B`` (``flightstack.euler``), ``J`` Eq. (4), ``C`` Eq. (5);
- Eq. (6): ``T`` and ``tau_B`` from the *actual* rotor speeds (``mixers.allocation``);
- rotors (not in the paper): first-order lag
  ``omega_dot = (clip(omega_cmd, omega_min, omega_max) - omega) / tau_motor``.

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

from typing import NamedTuple

import numpy as np

from flightstack.euler import (
    coriolis_matrix,
    euler_matvec3,
    euler_torque_from_body,
    inertia_matrix,
    rotation_matrix,
    solve3,
)
from mixers.allocation import wrench_from_speeds


class PlantParams(NamedTuple):
    """Physical parameters of N vehicles sharing one airframe (SI)."""

    mass: np.ndarray  # (N,) kg
    inertia: np.ndarray  # (N, 3) kg m^2, diagonal of the body inertia I
    g: float  # m/s^2
    kf: float  # N/(rad/s)^2
    ktau: float  # N m/(rad/s)^2
    arm_l: float  # m
    tau_motor: float  # s
    omega_min: float  # rad/s
    omega_max: float  # rad/s


class PlantState(NamedTuple):
    """State of N vehicles (or, returned by :func:`plant_derivative`, its time derivative)."""

    p_W: np.ndarray  # (N, 3) m, world ENU  # noqa: N815 - frame suffix
    v_W: np.ndarray  # (N, 3) m/s, world ENU  # noqa: N815
    Theta: np.ndarray  # (N, 3) rad, [phi, theta, psi] ZYX  # noqa: N815 - paper symbol
    Theta_dot: np.ndarray  # (N, 3) rad/s  # noqa: N815
    omega: np.ndarray  # (N, 4) rad/s, rotor speeds


def applied_wrench(state, params):
    """Eqs. (6), (7): ``u_W = R_WB [0, 0, T]``, ``T``, ``tau_B`` from the actual rotor speeds.

    Returns ``(u_W (N, 3), thrust (N,), tau_B (N, 3))``.
    """
    n = state.p_W.shape[0]
    u_W = np.zeros((n, 3))  # noqa: N806
    thrust = np.zeros(n)
    tau_B = np.zeros((n, 3))  # noqa: N806
    for i in range(n):
        # [T, tau_B] = A(kf, ktau, l) [w1^2 .. w4^2]   (Eq. (6))
        wrench = wrench_from_speeds(state.omega[i], params.kf, params.ktau, params.arm_l)
        R_WB = rotation_matrix(state.Theta[i])  # noqa: N806
        thrust[i] = wrench[0]
        for a in range(3):
            # u = R_WB [0, 0, T]   (Eq. (7))
            u_W[i, a] = R_WB[a, 2] * wrench[0]
            tau_B[i, a] = wrench[1 + a]
    return u_W, thrust, tau_B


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


def plant_derivative(state, omega_cmd, d_W, tau_d, params):  # noqa: N803
    """Time derivative of :class:`PlantState` under Eqs. (2)-(7) and the rotor lag.

    ``omega_cmd`` (N, 4) rad/s is clipped to the rotor limits; ``d_W`` (N, 3) N world frame;
    ``tau_d`` (N, 3) N m in Euler-angle coordinates (Eq. (3)).
    """
    n = state.p_W.shape[0]
    p_dot = np.zeros((n, 3))
    v_dot = np.zeros((n, 3))
    Theta_dot = np.zeros((n, 3))  # noqa: N806
    Theta_ddot = np.zeros((n, 3))  # noqa: N806
    omega_dot = np.zeros((n, 4))
    u_W, _thrust, tau_B = applied_wrench(state, params)  # noqa: N806
    for i in range(n):
        m = params.mass[i]
        Theta = state.Theta[i].copy()  # noqa: N806
        Td = state.Theta_dot[i].copy()  # noqa: N806
        for a in range(3):
            # X_dot = v
            p_dot[i, a] = state.v_W[i, a]
            # m v_dot = u + d - m g z_I   (Eq. (2))
            v_dot[i, a] = (u_W[i, a] + d_W[i, a]) / m
        v_dot[i, 2] -= params.g
        # tau_Theta = W^T tau_B   (Eq. (3)'s torque)
        tau_Theta = euler_torque_from_body(Theta, tau_B[i].copy())  # noqa: N806
        J = inertia_matrix(Theta, params.inertia[i])  # noqa: N806
        C = coriolis_matrix(Theta, Td, params.inertia[i])  # noqa: N806
        c_term = euler_matvec3(C, Td)
        rhs = np.zeros(3)
        for a in range(3):
            rhs[a] = tau_Theta[a] + tau_d[i, a] - c_term[a]
        # J Theta_ddot = tau_Theta + tau_d - C Theta_dot   (Eq. (3))
        acc = solve3(J, rhs)
        for a in range(3):
            Theta_dot[i, a] = Td[a]
            Theta_ddot[i, a] = acc[a]
        for j in range(4):
            cmd = min(max(omega_cmd[i, j], params.omega_min), params.omega_max)
            # omega_dot = (clip(omega_cmd, omega_min, omega_max) - omega) / tau_motor
            omega_dot[i, j] = (cmd - state.omega[i, j]) / params.tau_motor
    return PlantState(p_dot, v_dot, Theta_dot, Theta_ddot, omega_dot)


def plant_state_axpy(state, deriv, h):
    """``state + h * deriv`` field by field (a new :class:`PlantState`)."""
    return PlantState(state.p_W + h * deriv.p_W,
                      state.v_W + h * deriv.v_W,
                      state.Theta + h * deriv.Theta,
                      state.Theta_dot + h * deriv.Theta_dot,
                      state.omega + h * deriv.omega)


def plant_rk4_step(state, omega_cmd, d0, dm, d1, taud0, taudm, taud1, params, h):
    """One classical RK4 step of :func:`plant_derivative` over ``h`` seconds.

    Disturbances are given at ``t`` (``d0``, ``taud0``), ``t + h/2`` (``dm``, ``taudm``) and
    ``t + h`` (``d1``, ``taud1``); ``omega_cmd`` is held over the step.
    """
    # k1 = f(t, x)
    k1 = plant_derivative(state, omega_cmd, d0, taud0, params)
    # k2 = f(t + h/2, x + h/2 k1)
    k2 = plant_derivative(plant_state_axpy(state, k1, 0.5 * h), omega_cmd, dm, taudm, params)
    # k3 = f(t + h/2, x + h/2 k2)
    k3 = plant_derivative(plant_state_axpy(state, k2, 0.5 * h), omega_cmd, dm, taudm, params)
    # k4 = f(t + h, x + h k3)
    k4 = plant_derivative(plant_state_axpy(state, k3, h), omega_cmd, d1, taud1, params)
    # x(t + h) = x + h/6 (k1 + 2 k2 + 2 k3 + k4)
    w = h / 6.0
    return PlantState(
        state.p_W + w * (k1.p_W + 2.0 * k2.p_W + 2.0 * k3.p_W + k4.p_W),
        state.v_W + w * (k1.v_W + 2.0 * k2.v_W + 2.0 * k3.v_W + k4.v_W),
        state.Theta + w * (k1.Theta + 2.0 * k2.Theta + 2.0 * k3.Theta + k4.Theta),
        state.Theta_dot + w * (k1.Theta_dot + 2.0 * k2.Theta_dot + 2.0 * k3.Theta_dot
                               + k4.Theta_dot),
        state.omega + w * (k1.omega + 2.0 * k2.omega + 2.0 * k3.omega + k4.omega),
    )
