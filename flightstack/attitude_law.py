"""Desired attitude Eq. (46), attitude-command filter, and the FTSM attitude law Eq. (47)-(50).

Huang et al. 2020, doi:10.1016/j.jfranklin.2020.01.014, Section 4. numpy only,
kernel-compatible (docs/architecture.md). Per-vehicle functions on ``(3,)`` arrays.

Symbols (paper -> code):

=====================  ======================  ==============================================
paper                  code                    meaning
=====================  ======================  ==============================================
U_ia = R_i U_i / m_i   Ua                      u_i / m_i, the specific force demand (world)
phi_id, theta_id       Theta_d[0], Theta_d[1]  Eq. (46)
psi_id                 psi_d                   desired yaw (Section 5: 0.1 rad)
e_iTheta               e                       Eq. (47) ``Theta - Theta_d`` (yaw wrapped)
s_iTheta               s                       Eq. (48)
beta2, b, lambda       beta2, b, lam           surface gains
eta4, eta5, alpha2     eta4, eta5, alpha2      reaching law
J, C                   flightstack.euler       Eq. (4), (5)
tau_i, tau_hat_di      tau_Theta, tau_d_hat    generalised torque (Euler coordinates), estimate
=====================  ======================  ==============================================

Eq. (50) needs ``Theta_dot_d`` and ``Theta_ddot_d``, which the paper does not give: a
critically damped second-order command filter of natural frequency ``wn`` supplies them
(:func:`command_filter_step`, exact discretisation). docs/equations.md §3: ~50 rad/s drove theta
through 90 deg, ~10 rad/s did not.
"""

from typing import NamedTuple

import numpy as np

from flightstack.euler import coriolis_matrix, inertia_matrix
from flightstack.mathutil import sig
from flightstack.position_law import remark4_sat_scalar


class AttitudeParams(NamedTuple):
    """Gains of Eq. (48)-(50), Remark 4's attitude twin, and the engineered limits."""

    beta2: float
    b: float
    lam: float
    eta4: float
    eta5: float
    alpha2: float
    #: Remark 4's saturation applied to ``|e|^(lambda-1) e_dot`` (the paper: "similar solution").
    u_s: float
    #: Command-filter natural frequency, rad/s.
    wn: float
    #: Largest commanded tilt, rad (pi/2 = literal, Eq. (46) unclamped but for the flip).
    tilt_max: float
    #: Smallest vertical specific-force demand kept by Eq. (46), m/s^2 (0 = literal).
    ua3_min: float


def wrap_pi(x):
    """Wrap an angle to [-pi, pi)."""
    return (x + np.pi) % (2.0 * np.pi) - np.pi


def limit_tilt(Ua, tilt_max, ua3_min):
    """Engineered limit on the specific-force demand before Eq. (46).

    Keeps ``Ua[2] >= ua3_min`` (Eq. (46) flips the thrust when the vertical demand is <= 0)
    and scales the horizontal part so that the tilt ``atan(|Ua_xy| / Ua3) <= tilt_max``.
    """
    out = np.empty(3)
    out[0], out[1], out[2] = limit_tilt_scalar(Ua[0], Ua[1], Ua[2], tilt_max, ua3_min)
    return out


def limit_tilt_scalar(u0, u1, u2, tilt_max, ua3_min):
    """:func:`limit_tilt` on scalars: a 3-tuple (hot-loop form; limit_tilt is made of it)."""
    if u2 < ua3_min:
        u2 = ua3_min
    hx = np.sqrt(u0 * u0 + u1 * u1)
    hmax = u2 * np.tan(tilt_max)
    if hx > hmax and hx > 0.0:
        u0 *= hmax / hx
        u1 *= hmax / hx
    return u0, u1, u2


def desired_attitude(Ua, psi_d):
    """Eq. (46): desired roll and pitch that point the thrust along ``Ua``.

    ``phi_d = asin((Ua1 S(psi_d) - Ua2 C(psi_d)) / ||Ua||)``,
    ``theta_d = atan((Ua1 C(psi_d) + Ua2 S(psi_d)) / Ua3)``. ``Ua3`` must be > 0.
    Returns ``Theta_d (3,)``.
    """
    Theta_d = np.zeros(3)
    Theta_d[0], Theta_d[1], Theta_d[2] = desired_attitude_scalar(Ua[0], Ua[1], Ua[2], psi_d)
    return Theta_d


def desired_attitude_scalar(u0, u1, u2, psi_d):
    """Eq. (46) on scalars: ``(phi_d, theta_d, psi_d)`` (hot-loop form of
    :func:`desired_attitude`, which is made of it)."""
    nrm = np.sqrt(u0 ** 2 + u1 ** 2 + u2 ** 2)
    sp = np.sin(psi_d)
    cp = np.cos(psi_d)
    # phi_d = arcsin((U1 S psi_d - U2 C psi_d) / ||U||)
    arg = (u0 * sp - u1 * cp) / nrm
    phi_d = np.arcsin(min(1.0, max(-1.0, arg)))
    # theta_d = arctan((U1 C psi_d + U2 S psi_d) / U3)
    theta_d = np.arctan((u0 * cp + u1 * sp) / u2)
    return phi_d, theta_d, psi_d


class FilterState(NamedTuple):
    """Attitude-command filter state: filtered command and its rate, ``(N, 3)`` each."""

    x: np.ndarray
    xd: np.ndarray


def command_filter_step(x, xd, r, wn, dt):
    """Exact step of ``x_ddot = wn^2 (r - x) - 2 wn x_dot`` with ``r`` held over ``dt``.

    Critically damped; with ``e = x - r``: ``e(t) = (e0 + (e0_dot + wn e0) t) exp(-wn t)``.
    Returns ``(x, x_dot, x_ddot)`` at the end of the step, each ``(3,)``.
    """
    ex = np.exp(-wn * dt)
    x1 = np.empty(3)
    xd1 = np.empty(3)
    xdd1 = np.empty(3)
    for c in range(3):
        x1[c], xd1[c], xdd1[c] = command_filter_axis(x[c], xd[c], r[c], wn, dt, ex)
    return x1, xd1, xdd1


def command_filter_axis(x, xd, r, wn, dt, ex):
    """One axis of :func:`command_filter_step` on scalars, ``ex = exp(-wn dt)``:
    ``(x, x_dot, x_ddot)`` at the end of the step."""
    e0 = x - r
    B = xd + wn * e0  # noqa: N806
    # e(t) = (e0 + B t) exp(-wn t)
    e1 = (e0 + B * dt) * ex
    # e_dot(t) = (e0_dot - wn B t) exp(-wn t)
    ed1 = (xd - wn * B * dt) * ex
    # x_ddot = -wn^2 e - 2 wn e_dot
    edd1 = -wn * wn * e1 - 2.0 * wn * ed1
    return r + e1, ed1, edd1


def attitude_law(Theta, Theta_dot, Theta_d, dTheta_d, ddTheta_d, I_diag, tau_d_hat, params):
    """Eq. (47)-(50): FTSM attitude law, the generalised torque ``tau_Theta`` of Eq. (3).

    ``e = Theta - Theta_d`` (47); ``s = beta2 e + b sig^lambda(e) + e_dot`` (48);
    ``tau = -J [(beta2 I + b lambda diag(|e|^(lambda-1))) e_dot + eta4 s + eta5 sig^alpha2(s)]
            + J Theta_ddot_d + C Theta_dot - tau_hat_d`` (50), with ``|e|^(lambda-1) e_dot``
    saturated as Remark 4 prescribes. Returns ``(tau_Theta (3,), s (3,))``.
    """
    # component by component on scalars (the array expressions' operations in their order)
    s = np.empty(3)
    inner = np.empty(3)
    for c in range(3):
        # e = Theta - Theta_d (yaw wrapped), e_dot = Theta_dot - Theta_dot_d          (47)
        e = Theta[c] - Theta_d[c]
        if c == 2:
            e = wrap_pi(e)
        de = Theta_dot[c] - dTheta_d[c]
        # s = beta2 e + b sig^lambda(e) + e_dot                                     (48)
        s[c] = params.beta2 * e + params.b * sig(e, params.lam) + de
        # |e|^(lambda-1) e_dot, saturated (Remark 4's twin)
        uf = remark4_sat_scalar(e, de, params.lam, params.u_s)
        # (beta2 I + b lambda diag(|e|^(lambda-1))) e_dot + eta4 s + eta5 sig^alpha2(s)
        inner[c] = (params.beta2 * de + params.b * params.lam * uf + params.eta4 * s[c]
                    + params.eta5 * sig(s[c], params.alpha2))
    J = inertia_matrix(Theta, I_diag)
    C = coriolis_matrix(Theta, Theta_dot, I_diag)
    # (the three products through BLAS as before; their sum component by component, in the
    # array expression's order, into one array instead of three temporaries)
    t_in = -J @ inner
    t_dd = J @ ddTheta_d
    t_c = C @ Theta_dot
    tau_Theta = np.empty(3)
    for c in range(3):
        # tau = -J inner + J Theta_ddot_d + C Theta_dot - tau_hat_d                 (50)
        tau_Theta[c] = t_in[c] + t_dd[c] + t_c[c] - tau_d_hat[c]
    return tau_Theta, s
