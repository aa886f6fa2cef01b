"""The vehicle model both sides share: rigid-body state, airframe, rotor speeds -> wrench.

Kernel-compatible (numpy only). The firmware evaluates it on its estimate (observer inputs),
the plant (:mod:`sitl.dynamics`) on the truth; one definition, so the two cannot drift apart.

- Eq. (6): ``T`` and ``tau_B`` from rotor speeds (:mod:`mixers.allocation`);
- Eq. (7): ``u_W = R_WB(Theta) [0, 0, T]``;
- Eq. (32)'s known part ``tau_Theta - p`` (the torque observer's integrand), with
  ``tau_Theta = W(Theta)^T tau_B`` and ``p = (C - J_dot) Theta_dot`` (:mod:`flightstack.euler`).

``PlantState`` / ``PlantParams`` are the names the plant has always used (re-exported by
:mod:`sitl.dynamics`); the symbol table is in that module's docstring.
"""

from typing import NamedTuple

import numpy as np

from flightstack.euler import coriolis_terms, euler_torque_from_body_trig
from mixers.allocation import wrench_tuple_from_speeds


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
        w = state.omega
        th = state.Theta
        # [T, tau_B] = A(kf, ktau, l) [w1^2 .. w4^2]   (Eq. (6))
        T, tau1, tau2, tau3 = wrench_tuple_from_speeds(  # noqa: N806 - paper symbol
            (w[i, 0], w[i, 1], w[i, 2], w[i, 3]), params.kf, params.ktau, params.arm_l)
        r02, r12, r22 = thrust_direction_W((th[i, 0], th[i, 1], th[i, 2]))
        thrust[i] = T
        # u = R_WB [0, 0, T]   (Eq. (7))
        u_W[i, 0] = r02 * T
        u_W[i, 1] = r12 * T
        u_W[i, 2] = r22 * T
        tau_B[i, 0] = tau1
        tau_B[i, 1] = tau2
        tau_B[i, 2] = tau3
    return u_W, thrust, tau_B


def thrust_direction_W(Theta):  # noqa: N802 N803 - frame suffix, paper symbol
    """Third column of Eq. (1)'s ``R_WB`` (the body z axis in the world), as a 3-tuple.

    Same expressions as :func:`flightstack.euler.rotation_matrix` (``r13, r23, r33``).
    """
    c_phi = np.cos(Theta[0])
    s_phi = np.sin(Theta[0])
    c_th = np.cos(Theta[1])
    s_th = np.sin(Theta[1])
    c_psi = np.cos(Theta[2])
    s_psi = np.sin(Theta[2])
    # r13 = C psi S theta C phi + S psi S phi, r23 = S psi S theta C phi - C psi S phi,
    # r33 = C theta C phi
    return (c_psi * s_th * c_phi + s_psi * s_phi, s_psi * s_th * c_phi - c_psi * s_phi,
            c_th * c_phi)


def tau_p_integrand(state, params):
    """``tau_Theta - p`` of every vehicle (Eq. (32)'s known part), from the actual rotor speeds.

    Scalar per vehicle (no small-array temporaries); same operations and order as
    ``euler_torque_from_body(Theta, tau_B) - coriolis_p_term(Theta, Theta_dot, I)`` with
    ``tau_B`` from :func:`applied_wrench`, so bit-identical to that composition.
    """
    n = state.p_W.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        # (the rows as tuples: no array view per vehicle)
        w = state.omega
        td = state.Theta_dot
        # [T, tau_B] = A(kf, ktau, l) [w1^2 .. w4^2]   (Eq. (6))
        _thrust, tau1, tau2, tau3 = wrench_tuple_from_speeds(
            (w[i, 0], w[i, 1], w[i, 2], w[i, 3]), params.kf, params.ktau, params.arm_l)
        c_phi = np.cos(state.Theta[i, 0])
        s_phi = np.sin(state.Theta[i, 0])
        c_th = np.cos(state.Theta[i, 1])
        s_th = np.sin(state.Theta[i, 1])
        # tau_Theta = W^T tau_B
        t0, t1, t2 = euler_torque_from_body_trig(c_phi, s_phi, c_th, s_th, (tau1, tau2, tau3))
        # p = (C - J_dot) Theta_dot   (Eqs. (5), (32))
        _c, p = coriolis_terms(c_phi, s_phi, c_th, s_th, (td[i, 0], td[i, 1], td[i, 2]),
                               (params.inertia[i, 0], params.inertia[i, 1],
                                params.inertia[i, 2]))
        # integrand = tau_Theta - p
        out[i, 0] = t0 - p[0]
        out[i, 1] = t1 - p[1]
        out[i, 2] = t2 - p[2]
    return out


def initial_state(p0, omega_hover, n):
    """Plant state at rest at ``p0`` (N, 3), level, rotors spinning at ``omega_hover``."""
    return PlantState(p0.copy(), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
                      np.full((n, 4), omega_hover))
