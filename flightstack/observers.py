"""Finite-time disturbance observers of the force (Eqs. (22)-(31)) and torque (Eqs. (32)-(37)).

Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking control with collision
avoidance for quadrotor UAVs", J. Franklin Inst. (2020), doi:10.1016/j.jfranklin.2020.01.014,
Section 3, read as recorded in docs/equations.md §2. numpy only, kernel-compatible
(docs/architecture.md); swarm functions on ``(N, 3)`` arrays; the sample period ``dt`` is an
argument.

What the observers reduce to
============================
Both observers are inverse dynamics plus an *autonomous* finite-time transient:

- force, Eqs. (24)-(27): with ``x_e_dot = f_W - u/m - k11 x_e`` (accelerometer ``f_W``),
  ``d_hat = m f_W - u - m k11 x_tilde``, and ``x_tilde = x_e - x_hat_e`` obeys Eq. (26),
  ``x_tilde_dot = -k12 k13 x_tilde - k14 sig^alpha11(x_tilde)``, whatever the plant does;
- torque, Eqs. (32)-(36): ``tau_hat_d = J_a_dot - (tau - p) + theta_tilde_e``, with
  ``theta_tilde_e`` obeying the same kind of equation (gains k22 k23, k24, alpha21).

Discretisation (all exact, no forward Euler)
============================================
- Eq. (26) / the twin of Eq. (35) have a closed-form solution per component
  (:func:`observer_error_flow`): with ``y = |e|^(1-a)``, ``y_dot = (1-a)(-c y - k)``, so
  ``y(t) = (y0 + k/c) exp(-c (1-a) t) - k/c``, clamped at 0: the error reaches exactly 0 at
  ``T = ln(1 + c y0 / k) / (c (1-a))`` and stays there. Forward Euler of the linear part alone
  is unstable for ``c dt > 2``: with the paper's k12 k13 = 560 1/s that is dt > 3.57 ms.
- Eq. (24) (linear in ``x_a``) is solved exactly over the period with ``v`` and ``u`` held.
  **Hold choice**: the values of the sample that *ends* the period (the arguments of
  :func:`force_observer_step`) are held over it, because the observer is started from a velocity
  alone (no force is known before the first sample). ``x_a``, ``x_e`` and ``x_hat_e`` are
  bookkeeping: ``d_hat`` depends on them only through the autonomous ``x_tilde``, so the hold
  choice does not change ``d_hat`` at all (tests/test_observers.py checks the bookkeeping
  against the continuous ``x_e`` anyway).
- Eq. (33) is kept as its integral ``int33 = int_0^t (tau - p - theta_e) dl`` plus the measured
  ``J_a = J(Theta) Theta_dot``; the caller supplies ``int_tau_p``, the integral of
  ``tau_Theta - p`` over the period. ``theta_e`` is propagated exactly under the assumption that
  the unknown forcing ``tau - p - J_a_dot = -tau_d`` is constant at its period average, and
  ``theta_e_dot`` (hence ``y2_dot``) is the exact period difference. The estimate is therefore
  the **period-average disturbance** over ``(t_{k-1}, t_k]``: it lags ``tau_d(t_k)`` by half a
  period (error ~ ``|tau_d_dot| dt / 2``).

Paper reading (docs/equations.md §2): Eq. (25)'s ``1/k12`` multiplies only ``y1_dot`` (so that
Eq. (26) follows); Eq. (33) reads ``theta_e = k21 (int_0^t (tau - p - theta_e) dl - J_a)``
(only this gives Eq. (34)); Eq. (37) lost a sign: ``tau_tilde_d = -theta_tilde_e``.
``u`` and ``tau`` are the **applied** force and torque (from the actual rotor speeds, after
saturation), not the commanded ones: the observer inverts the dynamics the vehicle really saw.

Symbol table (paper -> code)
============================
==================================  ===============================================
paper                               code
==================================  ===============================================
x_i2 = X_i_dot, Eq. (22)            ``v_W`` (N, 3) m/s, world ENU
x_i2_dot + g z_I                    ``f_W`` (N, 3) m/s^2, accelerometer in world
u_i (applied), Eq. (23)             ``u_W`` (N, 3) N, world
m_i, g, z_I                         ``mass`` (N,) kg, ``g`` m/s^2, [0, 0, 1]
x_ia, Eq. (24)                      ``ForceObserverState.x_a`` (N, 3) m/s
x_ie = x_i2 - x_ia                  ``x_e`` (computed), m/s
x_hat_ie, Eq. (25)                  ``ForceObserverState.xe_hat`` (N, 3) m/s
x_tilde_ie, Eq. (26)                ``ForceObserverState.xe_tilde`` (N, 3) m/s
y_i1 = k12 x_ie, y_i1_dot           ``y1``, ``y1_dot``
d_hat_i, Eq. (27)                   ``d_hat_W`` (N, 3) N, world
k11..k14, alpha11                   ``ForceObserverParams``
Theta_i, Theta_i_dot                ``Theta``, ``Theta_dot`` (N, 3) rad, rad/s
I = diag(I11, I22, I33)             ``inertia`` (N, 3) kg m^2
J_a = J(Theta) Theta_dot, Eq. (32)  ``TorqueObserverState.J_a`` (N, 3) N m s
int_(t_{k-1})^(t_k) (tau - p) dl    ``int_tau_p`` (N, 3) N m s (tau = tau_Theta = W^T tau_B)
int_0^t (tau - p - theta_e) dl      ``TorqueObserverState.int33`` (N, 3) N m s
theta_ie, Eqs. (33), (34)           ``TorqueObserverState.theta_e`` (N, 3) N m
theta_hat_ie, Eq. (35)              ``TorqueObserverState.theta_e_hat`` (N, 3) N m
theta_tilde_ie                      ``TorqueObserverState.theta_e_tilde`` (N, 3) N m
y_i2 = k22 theta_ie, y_i2_dot       ``y2_dot``
tau_hat_di, Eq. (36)                ``tau_d_hat`` (N, 3) N m, Euler-angle coordinates
k21..k24, alpha21                   ``TorqueObserverParams``
==================================  ===============================================
"""

from typing import NamedTuple

import numpy as np

from flightstack.euler import inertia_matrix


class ForceObserverParams(NamedTuple):
    """Gains of Eqs. (24)-(27): all positive, ``0 < alpha11 < 1`` (Theorem 1)."""

    k11: float  # 1/s, Eq. (24)
    k12: float  # Eq. (25), y1 = k12 x_e
    k13: float  # 1/s, Eq. (25)
    k14: float  # (m/s)^(1-alpha11)/s, Eq. (25)
    alpha11: float


class ForceObserverState(NamedTuple):
    """Force observer state at one sample (every field belongs to that same sample).

    ``xe_tilde`` is kept as its own field (not recomputed as ``x_e - xe_hat``) so that the
    closed-form flow of Eq. (26) is not re-seeded by rounding: ``x_e - (x_e - e)`` is not ``e``.
    """

    x_a: np.ndarray  # (N, 3) m/s, Eq. (24)
    xe_hat: np.ndarray  # (N, 3) m/s, Eq. (25)
    xe_tilde: np.ndarray  # (N, 3) m/s, Eq. (26); x_e = v - x_a = xe_hat + xe_tilde


class TorqueObserverParams(NamedTuple):
    """Gains of Eqs. (33)-(36): all positive, ``0 < alpha21 < 1`` (Theorem 2)."""

    k21: float  # 1/s, Eq. (33)
    k22: float  # Eq. (35), y2 = k22 theta_e
    k23: float  # 1/s, Eq. (35)
    k24: float  # (N m)^(1-alpha21)/s, Eq. (35)
    alpha21: float


class TorqueObserverState(NamedTuple):
    """Torque observer state at one sample (every field belongs to that same sample).

    Invariants: ``theta_e = k21 (int33 - J_a)`` (Eq. (33)) and
    ``theta_e_hat = theta_e - theta_e_tilde``; ``theta_e_tilde`` is its own field for the reason
    given in :class:`ForceObserverState`.
    """

    int33: np.ndarray  # (N, 3) N m s, int_0^t (tau - p - theta_e) dl (+ J_a(0), see init)
    J_a: np.ndarray  # (N, 3) N m s, J(Theta) Theta_dot measured at the sample  # noqa: N815
    theta_e: np.ndarray  # (N, 3) N m, Eq. (33)
    theta_e_hat: np.ndarray  # (N, 3) N m, Eq. (35)
    theta_e_tilde: np.ndarray  # (N, 3) N m, theta_e - theta_e_hat


def force_params_paper():
    """Section 5's force observer gains: k11 = 0.025, k12 = 8, k13 = 70, k14 = 10, a11 = 0.9."""
    return ForceObserverParams(0.025, 8.0, 70.0, 10.0, 0.9)


def torque_params_paper():
    """Section 5's torque observer gains: k21 = 0.025, k22 = 1, k23 = 100, k24 = 1, a21 = 0.9."""
    return TorqueObserverParams(0.025, 1.0, 100.0, 1.0, 0.9)


def observer_error_flow(e, c, k, alpha, dt):
    """Exact solution over ``dt`` of ``e_dot = -c e - k sig^alpha(e)``, componentwise.

    This is Eq. (26) (``c = k12 k13``, ``k = k14``, ``alpha = alpha11``) and the torque
    observer's twin from Eq. (35) (``c = k22 k23``, ``k = k24``, ``alpha = alpha21``). Needs
    ``c > 0``, ``k >= 0``, ``0 < alpha < 1``. Each component keeps its sign and reaches exactly
    0 in finite time ``ln(1 + c |e0|^(1-alpha) / k) / (c (1 - alpha))``, then stays 0.
    """
    n = e.shape[0]
    m = e.shape[1]
    out = np.zeros((n, m))
    beta = 1.0 - alpha
    kc = k / c
    # y = |e|^(1-alpha):  y_dot = (1-alpha)(-c y - k)
    #   =>  y(dt) = (y0 + k/c) e^(-c(1-alpha)dt) - k/c = y0 decay - (k/c)(1 - decay)
    # (the second form keeps tiny y0 accurate: no (y0 + k/c) - k/c cancellation)
    decay = np.exp(-c * beta * dt)
    one_minus_decay = -np.expm1(-c * beta * dt)
    for i in range(n):
        for j in range(m):
            a = abs(e[i, j])
            if a > 0.0:
                y = a**beta * decay - kc * one_minus_decay
                if y > 0.0:
                    # e = sign(e0) y^(1/(1-alpha)); y clamped at 0 (finite-time arrival)
                    mag = y ** (1.0 / beta)
                    out[i, j] = mag if e[i, j] > 0.0 else -mag
    return out


def force_observer_init(v_W, xe_hat0):  # noqa: N803 - frame suffix
    """Start the force observer (Eq. (24)) at a velocity sample ``v_W`` (N, 3).

    ``x_a = v`` so that ``x_e = 0``; ``xe_hat0`` (N, 3) is the initial ``x_hat_e`` of Eq. (25)
    (zeros in flight; nonzero lets tests start with ``x_tilde = -xe_hat0``).
    """
    return ForceObserverState(v_W.copy(), xe_hat0.copy(), -xe_hat0)


def force_observer_step(state, v_W, f_W, u_W, mass, g, params, dt):  # noqa: N803
    """Eqs. (24)-(27): propagate from the state's sample to this sample, return ``d_hat_W``.

    Every argument belongs to **this** sample ``t_k = t_{k-1} + dt`` (``state`` holds
    ``t_{k-1}``): ``v_W`` (N, 3) measured velocity, ``f_W`` (N, 3) specific force (accelerometer,
    rotated to world: ``f_W = v_dot + g z_I``), ``u_W`` (N, 3) **applied** force (from the actual
    rotor speeds, post-saturation), ``mass`` (N,), ``g`` m/s^2, ``dt`` s. Over the period
    ``v_W`` and ``u_W`` are held (see the module docstring; ``d_hat`` does not depend on it).

    Returns ``(new_state, d_hat_W)``, ``d_hat_W`` (N, 3) N the estimate at ``t_k``; it equals
    ``m f_W - u_W - m k11 x_tilde`` (Eqs. (27), (30)).
    """
    k11 = params.k11
    k12 = params.k12
    k13 = params.k13
    k14 = params.k14
    n = v_W.shape[0]
    # Eq. (24) over the period with v, u held:
    # x_a(t_k) = x_a + (1 - e^(-k11 dt)) (v - x_a) + (1 - e^(-k11 dt))/k11 (-g z_I + u/m)
    phi = -np.expm1(-k11 * dt)
    phi_k = phi / k11
    x_a = np.empty((n, 3))
    x_e = np.empty((n, 3))
    for i in range(n):
        for j in range(3):
            acc = u_W[i, j] / mass[i]
            if j == 2:
                acc = acc - g
            x_a[i, j] = state.x_a[i, j] + phi * (v_W[i, j] - state.x_a[i, j]) + phi_k * acc
            # x_e = x_i2 - x_a
            x_e[i, j] = v_W[i, j] - x_a[i, j]
    # Eq. (26): x_tilde_dot = -k12 k13 x_tilde - k14 sig^alpha11(x_tilde)   (exact)
    xe_tilde = observer_error_flow(state.xe_tilde, k12 * k13, k14, params.alpha11, dt)
    # Eq. (25) integrated over the period: x_hat_e = x_e - x_tilde
    xe_hat = x_e - xe_tilde
    d_hat_W = np.empty((n, 3))  # noqa: N806
    for i in range(n):
        m = mass[i]
        for j in range(3):
            # y1_dot = k12 x_e_dot,  x_e_dot = v_dot - x_a_dot = f - u/m - k11 x_e  (Eqs. (22)-(24))
            y1_dot = k12 * (f_W[i, j] - u_W[i, j] / m - k11 * x_e[i, j])
            # Eq. (27): d_hat = (m / k12) (k11 k12 x_hat_e + y1_dot)
            d_hat_W[i, j] = (m / k12) * (k11 * k12 * xe_hat[i, j] + y1_dot)
    return ForceObserverState(x_a, xe_hat, xe_tilde), d_hat_W


def observer_euler_momentum(Theta, Theta_dot, inertia):  # noqa: N803 - paper symbol
    """Eq. (32)'s ``J_a = J(Theta) Theta_dot`` for every vehicle, ``(N, 3)`` N m s (Eq. (4) J)."""
    n = Theta.shape[0]
    J_a = np.empty((n, 3))  # noqa: N806
    for i in range(n):
        J = inertia_matrix(Theta[i], inertia[i])  # noqa: N806
        for r in range(3):
            # J_a = J(Theta) Theta_dot
            J_a[i, r] = (J[r, 0] * Theta_dot[i, 0] + J[r, 1] * Theta_dot[i, 1]
                         + J[r, 2] * Theta_dot[i, 2])
    return J_a


def torque_observer_init(Theta, Theta_dot, inertia, theta_hat0):  # noqa: N803
    """Start the torque observer (Eqs. (32)-(35)) at an attitude sample.

    ``J_a = J(Theta) Theta_dot`` measured; the integral of Eq. (33) starts at ``J_a(0)`` (a
    choice of its constant) so that ``theta_e(0) = 0``, the twin of ``x_e(0) = 0``; Eq. (34)
    is unaffected. ``theta_hat0`` (N, 3) is the initial ``theta_hat_e`` (zeros in flight).
    """
    J_a = observer_euler_momentum(Theta, Theta_dot, inertia)  # noqa: N806
    n = Theta.shape[0]
    return TorqueObserverState(J_a.copy(), J_a, np.zeros((n, 3)), theta_hat0.copy(), -theta_hat0)


def torque_observer_step(state, Theta, Theta_dot, int_tau_p, inertia, params, dt):  # noqa: N803
    """Eqs. (32)-(36): propagate to this sample, return the period-average ``tau_d_hat``.

    ``Theta``, ``Theta_dot`` (N, 3) belong to **this** sample ``t_k`` (``state`` holds
    ``t_{k-1}``); ``int_tau_p`` (N, 3) is ``int_(t_{k-1})^(t_k) (tau_Theta - p) dl`` with the
    **applied** generalised torque ``tau_Theta = W^T tau_B`` and ``p = C Theta_dot - J_dot
    Theta_dot`` (Eq. (32)); ``inertia`` (N, 3) the principal inertias; ``dt`` s.

    Returns ``(new_state, tau_d_hat)``, ``tau_d_hat`` (N, 3) N m in Euler-angle coordinates: the
    estimate of the disturbance averaged over ``(t_{k-1}, t_k]`` (half a period behind
    ``tau_d(t_k)``); it equals ``(Delta J_a - int_tau_p)/dt + theta_tilde_e`` (Eqs. (36), (37)).
    """
    k21 = params.k21
    k22 = params.k22
    # Eq. (32): J_a = J(Theta) Theta_dot, measured at the sample
    J_a = observer_euler_momentum(Theta, Theta_dot, inertia)  # noqa: N806
    # int over the period of (tau - p - J_a_dot) = -int tau_d  (Eq. (32))
    w = int_tau_p - (J_a - state.J_a)
    # Eq. (33) as z = int33 - J_a, theta_e = k21 z:  z_dot = -k21 z + (tau - p - J_a_dot),
    # forcing held at w/dt, phi = 1 - e^(-k21 dt):
    #   int_period theta_e = z0 phi + w (1 - phi / (k21 dt))
    phi = -np.expm1(-k21 * dt)
    z0 = state.int33 - state.J_a
    int_theta_e = z0 * phi + w * (1.0 - phi / (k21 * dt))
    # int33(t_k) = int33(t_{k-1}) + int_period (tau - p - theta_e)
    int33 = state.int33 + int_tau_p - int_theta_e
    # Eq. (33): theta_e = k21 (int_0^t (tau - p - theta_e) dl - J_a)
    theta_e = k21 * (int33 - J_a)
    # Eq. (34) over the period: theta_e_dot = -k21 theta_e - k21 tau_d  (exact period difference)
    theta_e_dot = (theta_e - state.theta_e) / dt
    # Eq. (35)'s error, theta_tilde_dot = -k22 k23 theta_tilde - k24 sig^alpha21(theta_tilde)
    theta_tilde = observer_error_flow(state.theta_e_tilde, k22 * params.k23, params.k24,
                                      params.alpha21, dt)
    # Eq. (35) integrated over the period: theta_hat_e = theta_e - theta_tilde
    theta_e_hat = theta_e - theta_tilde
    # y2 = k22 theta_e  =>  y2_dot = k22 theta_e_dot
    y2_dot = k22 * theta_e_dot
    # period average of theta_hat_e (theta_tilde taken at the sample)
    theta_hat_avg = int_theta_e / dt - theta_tilde
    # Eq. (36): tau_hat_d = -(k21 k22 theta_hat_e + y2_dot) / (k21 k22)
    tau_d_hat = -(k21 * k22 * theta_hat_avg + y2_dot) / (k21 * k22)
    return TorqueObserverState(int33, J_a, theta_e, theta_e_hat, theta_tilde), tau_d_hat
