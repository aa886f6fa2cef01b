"""Distributed position law: sliding-mode-surface-like variable and Eq. (45)/(69).

Huang et al. 2020, doi:10.1016/j.jfranklin.2020.01.014, Section 4, Eq. (39)-(45), Remark 4
Eq. (68)-(69). numpy only, kernel-compatible (docs/architecture.md).

Symbols (paper -> code), N vehicles, rows of ``(N, 3)`` arrays are vehicles:

=====================  ==========================  =========================================
paper                  code                        meaning
=====================  ==========================  =========================================
X_i, X_dot_i           p_W[i], v_W[i]              position, velocity (world, ENU)
X_t, X_dot_t, X_ddot_t p_t, v_t, a_t               leader position, velocity, acceleration
h_it                   h[i]                        formation offset of UAV i from the leader
H = L + B              H, Hinv = H^-1              interaction matrix (Section 2.2)
e_w, e_X, e_dot_X      e_w, e_X, de_X              Eq. (39)-(40)
nabla_X U              grad_U (= grad_F+grad_T+grad_O)  APF gradient Eq. (16), flightstack.apf
sigma_i                sigma[i]                    formation switch of Eq. (42), 1 = tracking
q_i, Q                 Q[i]                        obstacle term of Eq. (42)
s_X                    s_X                         Eq. (41)
P_dot                  P_dot                       d/dt(zeta nabla U + H K), K = Q - 1 (x) X_dot_t
u_f, u_s               u_f, params.u_s             Remark 4, Eq. (68)
M, d_hat               mass, d_hat_W               masses, observed disturbance Eq. (27)
=====================  ==========================  =========================================

Readings and choices (see docs/equations.md):

- Eq. (41): sigma multiplies only ``beta1 e_X + a sig^k(e_X)`` (Eqs. (44), (60), (62)).
- Eq. (42): with ``nabla_Xt U_it = -nabla_Xi U_it`` and ``nabla_Xo U_io = -nabla_Xi U_io`` the
  printed q-bar simplifies to ``q_i = (K_o nabla_Xi U_io / nabla_Xi U) (.) (X_dot_t + chi
  sign(nabla_Xi U_io))`` componentwise; the division is made safe (:func:`safe_div`).
- Eq. (45) lacks the leader feed-forward that Eq. (63) has; it enters through P_dot, whose
  ``-H (1 (x) X_ddot_t)`` part gives ``+M (1 (x) X_ddot_t)`` in u. P_dot is analytic.
- The obstacle's velocity is unknown to the vehicles (Eq. (38) only bounds it by chi): the
  APF rates use the obstacle as momentarily still.
"""

from typing import NamedTuple

import numpy as np

from flightstack.mathutil import safe_div_scalar, sig


class PositionParams(NamedTuple):
    """Gains of Eq. (41)-(45), (68)-(69) and the engineered bounds (inf/0 = paper-literal)."""

    beta1: float
    a: float
    k: float
    zeta: float
    eta1: float
    eta2: float
    alpha1: float
    #: Remark 4 saturation level of ``|e_X|^(k-1) e_dot_X`` (Eq. (68)).
    u_s: float
    #: Eq. (38) bound on every component of the obstacle velocity, m/s.
    chi: float
    #: Engineered: row-norm bound of e_X fed to the surface, m (inf = literal).
    e_max: float
    #: Engineered: row-norm bound of zeta * nabla_Xi U (the APF part of s_X), m/s (inf = literal).
    apf_max: float
    #: Engineered: row-norm bound of the APF part of P_dot, m/s^2 (inf = literal).
    apf_rate_max: float
    #: Engineered: hysteresis of the sigma / q switches beyond the sensing radius, m (0 = literal).
    hysteresis: float
    #: Engineered: True applies the APF and q terms per vehicle, not through [H (x) I3]^-1
    #: (False = literal: everything through [H (x) I3]^-1, which spreads one UAV's repulsion to
    #: every UAV, column 1 of H^-1 being all ones for the paper's H).
    local_apf: bool
    #: Engineered: Eq. (42)'s weight K_o grad U_io / grad U as the bounded norm ratio
    #: |grad U_io| / (|grad U_io| + |grad U - grad U_io|) in [0, 1] (False = the paper's
    #: componentwise ratio, unbounded where a component of grad U crosses zero).
    q_norm_ratio: bool = False
    #: Engineered (Extension F): the formation surface of Eq. (41)/(69) on each vehicle's own
    #: slot error e_w,i = X_i - X_t - h_i instead of e_X,i = [(H (x) I3) e_w]_i, applied
    #: without [H (x) I3]^-1 (False = the paper's surface on e_X through H^-1).
    slot_surface: bool = False


def formation_errors(p_W, v_W, p_t, v_t, h, H):
    """Eq. (39)-(40): ``e_w``, ``e_dot_w`` and ``e_X = (H (x) I3) e_w``, ``e_dot_X``.

    Returns ``(e_w, de_w, e_X, de_X)``, each ``(N, 3)``.
    """
    n = p_W.shape[0]
    e_w = np.empty((n, 3))
    de_w = np.empty((n, 3))
    for i in range(n):
        # e_wi = X_i - X_t - h_it ;  e_dot_wi = X_dot_i - X_dot_t
        e_w[i] = p_W[i] - p_t - h[i]
        de_w[i] = v_W[i] - v_t
    # e_X = (H (x) I3) e_w ;  e_dot_X = (H (x) I3)(X_dot - 1 (x) X_dot_t)
    e_X = H @ e_w
    de_X = H @ de_w
    return e_w, de_w, e_X, de_X


def field_membership(d_uav, d_leader, d_obs, sensing_uav, sensing_leader, sensing_obs,
                     in_any_prev, in_obs_prev, hysteresis):
    """Which vehicles are inside an APF sensing field (the condition of Eq. (42)).

    ``nabla_Xi U != 0`` exactly when some distance is below its sensing radius (Eq. (12)).
    With ``hysteresis > 0`` a vehicle that was inside counts as inside until every distance
    exceeds its radius by ``hysteresis`` (engineered; 0 gives the paper's switch).
    Returns ``(in_any (N,), in_obs (N,))`` as float 0/1 arrays.
    """
    n = d_leader.shape[0]
    in_any = np.zeros(n)
    in_obs = np.zeros(n)
    for i in range(n):
        m_any = hysteresis if in_any_prev[i] > 0.5 else 0.0
        m_obs = hysteresis if in_obs_prev[i] > 0.5 else 0.0
        inside = d_leader[i] < sensing_leader + m_any
        for j in range(n):
            if j != i and d_uav[i, j] < sensing_uav + m_any:
                inside = True
        obs_in = d_obs[i] < sensing_obs + m_obs
        if obs_in or d_obs[i] < sensing_obs + m_any:
            inside = True
        in_any[i] = 1.0 if inside else 0.0
        in_obs[i] = 1.0 if obs_in else 0.0
    return in_any, in_obs


def field_membership_row(i, d_uav_i, d_leader_i, d_obs_i, sensing_uav, sensing_leader,
                         sensing_obs, in_any_prev_i, in_obs_prev_i, hysteresis):
    """Row ``i`` of :func:`field_membership` from vehicle i's distances (``d_uav_i`` (N,), its
    own entry ignored) and its previous switches: ``(in_any_i, in_obs_i)`` as float 0/1."""
    m_any = hysteresis if in_any_prev_i > 0.5 else 0.0
    m_obs = hysteresis if in_obs_prev_i > 0.5 else 0.0
    inside = d_leader_i < sensing_leader + m_any
    for j in range(d_uav_i.shape[0]):
        if j != i and d_uav_i[j] < sensing_uav + m_any:
            inside = True
    obs_in = d_obs_i < sensing_obs + m_obs
    if obs_in or d_obs_i < sensing_obs + m_any:
        inside = True
    return (1.0 if inside else 0.0), (1.0 if obs_in else 0.0)


def q_term(grad_O, grad_U, v_t, chi, in_obs):
    """Eq. (42): ``q_i = (K_o nabla_Xi U_io / nabla_Xi U) (.) (X_dot_t + chi sign(nabla_Xi U_io))``.

    Zero for vehicles outside the obstacle field (``in_obs[i] == 0``). Returns ``Q (N, 3)``.
    """
    n = grad_O.shape[0]
    Q = np.zeros((n, 3))
    for i in range(n):
        if in_obs[i] > 0.5:
            for c in range(3):
                Q[i, c] = q_component(grad_O[i, c], grad_U[i, c], v_t[c], chi)
    return Q


def q_component(g_o, g_u, v_t, chi):
    """One component of Eq. (42)'s ``q_i`` (:func:`q_term`) for a vehicle in the obstacle field."""
    # q_i = (K_o grad_io ./ grad_i) .* (X_dot_t + chi sign(grad_io))
    return safe_div_scalar(g_o, g_u) * (v_t + chi * np.sign(g_o))


def q_rate_component(g_o, g_u, dg_o, dg_u, v_t, a_t, chi):
    """One component of :func:`q_term_rate` for a vehicle in the obstacle field."""
    ratio = safe_div_scalar(g_o, g_u)
    # d/dt (g_o / g) = (g_o' g - g_o g') / g^2
    dratio = safe_div_scalar(dg_o * g_u - g_o * dg_u, g_u * g_u)
    # q_dot = (g_o/g)' (.) (X_dot_t + chi sign(g_o)) + (g_o/g) (.) X_ddot_t
    return dratio * (v_t + chi * np.sign(g_o)) + ratio * a_t


#: Bound on the rate of the bounded q weight, 1/s (its analytic rate has no bound where both
#: fields vanish together).
Q_WEIGHT_RATE_MAX = 10.0


def q_weight(grad_O_i, grad_U_i, dgrad_O_i, dgrad_U_i):
    """Engineered Eq. (42) weight and its rate: ``w = a / (a + b)`` in [0, 1].

    ``a = |grad U_io|``, ``b = |grad U - grad U_io|`` (the other fields); ``w = 1`` when the
    obstacle's field is alone (there the paper's componentwise ratio is 1 too), 0 when it is
    absent. ``w_dot = (a_dot b - a b_dot) / (a + b)^2``, clipped to +-Q_WEIGHT_RATE_MAX.
    Returns ``(w, w_dot)``.
    """
    # (component by component: the arguments may be (3,) arrays or 3-tuples)
    rest = (grad_U_i[0] - grad_O_i[0], grad_U_i[1] - grad_O_i[1], grad_U_i[2] - grad_O_i[2])
    drest = (dgrad_U_i[0] - dgrad_O_i[0], dgrad_U_i[1] - dgrad_O_i[1],
             dgrad_U_i[2] - dgrad_O_i[2])
    a = np.sqrt(grad_O_i[0] ** 2 + grad_O_i[1] ** 2 + grad_O_i[2] ** 2)
    b = np.sqrt(rest[0] ** 2 + rest[1] ** 2 + rest[2] ** 2)
    if a + b <= 1e-12:
        return 0.0, 0.0
    # a_dot = (g_o . g_o') / |g_o|,  b_dot likewise
    da = 0.0
    if a > 1e-12:
        da = (grad_O_i[0] * dgrad_O_i[0] + grad_O_i[1] * dgrad_O_i[1]
              + grad_O_i[2] * dgrad_O_i[2]) / a
    db = 0.0
    if b > 1e-12:
        db = (rest[0] * drest[0] + rest[1] * drest[1] + rest[2] * drest[2]) / b
    # w = a / (a + b),  w_dot = (a_dot b - a b_dot) / (a + b)^2
    w = a / (a + b)
    dw = (da * b - a * db) / ((a + b) * (a + b))
    dw = min(max(dw, -Q_WEIGHT_RATE_MAX), Q_WEIGHT_RATE_MAX)
    return w, dw


def q_term_bounded(grad_O, grad_U, dgrad_O, dgrad_U, v_t, a_t, chi, in_obs):
    """Engineered Eq. (42) q and its rate with the bounded weight of :func:`q_weight`.

    ``q_i = w_i (X_dot_t + chi sign(grad_io))``,
    ``q_dot_i = w_dot_i (X_dot_t + chi sign(grad_io)) + w_i X_ddot_t``: both bounded by the
    leader's speed and acceleration and chi. Returns ``(Q, dQ)``, each (N, 3).
    """
    n = grad_O.shape[0]
    Q = np.zeros((n, 3))
    dQ = np.zeros((n, 3))
    for i in range(n):
        if in_obs[i] > 0.5:
            w, dw = q_weight(grad_O[i], grad_U[i], dgrad_O[i], dgrad_U[i])
            # q_i = w (X_dot_t + chi sign(g_o))
            Q[i] = w * (v_t + chi * np.sign(grad_O[i]))
            # q_dot_i = w_dot (X_dot_t + chi sign(g_o)) + w X_ddot_t
            dQ[i] = dw * (v_t + chi * np.sign(grad_O[i])) + w * a_t
    return Q, dQ


def q_term_rate(grad_O, grad_U, dgrad_O, dgrad_U, v_t, a_t, chi, in_obs):
    """Analytic time derivative of :func:`q_term` (quotient rule), for P_dot of Eq. (44).

    ``sign(grad_io)`` is piecewise constant, so its derivative is dropped.
    """
    n = grad_O.shape[0]
    dQ = np.zeros((n, 3))
    for i in range(n):
        if in_obs[i] > 0.5:
            for c in range(3):
                dQ[i, c] = q_rate_component(grad_O[i, c], grad_U[i, c], dgrad_O[i, c],
                                            dgrad_U[i, c], v_t[c], a_t[c], chi)
    return dQ


def clip_rows(x, xmax):
    """Scale each row of ``x`` (N, 3) down to Euclidean norm ``xmax``; also returns the factors."""
    n = x.shape[0]
    out = np.empty((n, 3))
    scale = np.ones(n)
    for i in range(n):
        out[i, 0], out[i, 1], out[i, 2], scale[i] = clip_norm3(x[i, 0], x[i, 1], x[i, 2], xmax)
    return out, scale


def clip_norm3(x0, x1, x2, xmax):
    """One row of :func:`clip_rows` on scalars: ``(y0, y1, y2, scale)``.

    Hot-loop form (no array): the vehicle's own row of the distributed law
    (:func:`flightstack.distributed.local_formation_terms`); :func:`clip_rows` is made of it.
    """
    nrm = np.sqrt(x0 ** 2 + x1 ** 2 + x2 ** 2)
    scale = 1.0
    if nrm > xmax:
        scale = xmax / nrm
    return x0 * scale, x1 * scale, x2 * scale, scale


def remark4_sat(e_X, de_X, k, u_s):
    """Eq. (68): ``sat(u_f, u_s)`` with ``u_f = diag(|e_X|^(k-1)) e_dot_X`` componentwise.

    ``u_f`` if ``|e_X|^(k-1) |e_dot_X| <= u_s``, else ``u_s sign(e_dot_X)``. ``|e_X| = 0`` with
    ``e_dot_X != 0`` is the singularity of Remark 4; it saturates.
    """
    n = e_X.shape[0]
    out = np.zeros((n, 3))
    for i in range(n):
        for c in range(3):
            out[i, c] = remark4_sat_scalar(e_X[i, c], de_X[i, c], k, u_s)
    return out


def remark4_sat_scalar(e, de, k, u_s):
    """One component of :func:`remark4_sat` (Eq. (68)): ``sat(|e|^(k-1) e_dot, u_s)``."""
    ae = abs(e)
    ad = abs(de)
    # |e|^(k-1) |e_dot| <= u_s  <=>  |e_dot| <= u_s |e|^(1-k)  (no division by |e| = 0)
    if ad <= u_s * ae ** (1.0 - k):
        if ad > 0.0:
            return ae ** (k - 1.0) * de
        return 0.0
    return u_s * np.sign(de)


def sliding_variable(e_X, de_X, zeta_grad_U, HQ, sigma, params):
    """Eq. (41): the sliding-mode-surface-like variable.

    ``s_X = sigma (beta1 e_X + a sig^k(e_X)) + e_dot_X + zeta nabla_X U + (H (x) I3) Q``.

    sigma multiplies only ``beta1 e_X + a sig^k(e_X)`` (docs/equations.md §2): Eq. (44) keeps
    ``(H (x) I3) X_ddot`` outside sigma, so ``e_dot_X`` is outside it, and Eq. (60) keeps it in
    the sigma = 0 case. Inside a field the surface is then ``e_dot_X + zeta nabla U + HQ``: a
    velocity-level repulsion. ``zeta_grad_U`` is ``zeta nabla_X U`` (bounded in the engineered
    variant), ``HQ`` is ``(H (x) I3) Q``, ``sigma`` is ``(N,)``, 1 = formation tracking.
    """
    n = e_X.shape[0]
    s_X = np.empty((n, 3))
    ftsm = params.beta1 * e_X + params.a * sig(e_X, params.k)
    for i in range(n):
        # s_X = sigma (beta1 e_X + a sig^k(e_X)) + e_dot_X + zeta grad U + (H (x) I3) Q
        s_X[i] = sigma[i] * ftsm[i] + de_X[i] + zeta_grad_U[i] + HQ[i]
    return s_X


class LeaderState(NamedTuple):
    """The virtual leader at one instant (world W): X_t, X_t-dot, X_t-ddot, each (3,)."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray


class FieldGradients(NamedTuple):
    """The weighted parts of Eq. (16)'s gradient (UAV-UAV F, leader T, obstacle O) and their
    rates along the motion, from :mod:`flightstack.apf`: (N, 3) for the swarm, (3,) for one
    vehicle's row."""

    grad_F: np.ndarray
    grad_T: np.ndarray
    grad_O: np.ndarray
    dgrad_F: np.ndarray
    dgrad_T: np.ndarray
    dgrad_O: np.ndarray


class PositionOutput(NamedTuple):
    """What Eq. (69) computes, kept for telemetry and for the next step's switches."""

    u_W: np.ndarray
    s_X: np.ndarray
    e_w: np.ndarray
    e_X: np.ndarray
    sigma: np.ndarray
    in_obs: np.ndarray
    Q: np.ndarray


def position_law(p_W, v_W, lead, h, H, Hinv, mass, g, d_hat_W, fg, in_any, in_obs, params):
    """Eq. (69) (Eq. (45) with Remark 4): the translational control force ``u`` of every UAV.

    ``u = -M [H (x) I3]^-1 [sigma (beta1 e_dot_X + a k sat(u_f, u_s)) + P_dot]
          - M [H (x) I3]^-1 (eta1 s_X + eta2 sig^alpha1(s_X)) + M g (1 (x) z_I) - d_hat``

    ``lead``: the leader (:class:`LeaderState`); ``fg``: the APF gradients and their rates
    (:class:`FieldGradients`, (N, 3) each, weighted parts of Eq. (16)); ``in_any`` /
    ``in_obs`` from :func:`field_membership` decide sigma and q. Engineered bounds
    (``params.e_max``, ``apf_max``, ``apf_rate_max``) are inactive at inf.
    """
    p_t, v_t, a_t = lead.p, lead.v, lead.a
    grad_F, grad_T, grad_O = fg.grad_F, fg.grad_T, fg.grad_O
    dgrad_F, dgrad_T, dgrad_O = fg.dgrad_F, fg.dgrad_T, fg.dgrad_O
    n = p_W.shape[0]
    e_w, de_w, e_X, de_X = formation_errors(p_W, v_W, p_t, v_t, h, H)
    # Engineered: bound the error the surface sees (caps the formation approach speed).
    e_Xb, e_scale = clip_rows(e_X, params.e_max)
    grad_U = grad_F + grad_T + grad_O
    dgrad_U = dgrad_F + dgrad_T + dgrad_O
    # sigma_i = 0 if nabla_Xi U != 0, 1 otherwise  (Eq. (42))
    sigma = 1.0 - in_any
    if params.q_norm_ratio:
        Q, dQ = q_term_bounded(grad_O, grad_U, dgrad_O, dgrad_U, v_t, a_t, params.chi, in_obs)
    else:
        Q = q_term(grad_O, grad_U, v_t, params.chi, in_obs)
        dQ = q_term_rate(grad_O, grad_U, dgrad_O, dgrad_U, v_t, a_t, params.chi, in_obs)
    # Engineered: bound zeta nabla U and its rate (the field's pole makes both unbounded).
    zgrad, zscale = clip_rows(params.zeta * grad_U, params.apf_max)
    zdgrad = np.empty((n, 3))
    for i in range(n):
        zdgrad[i] = params.zeta * zscale[i] * dgrad_U[i]
    zdgrad, _ = clip_rows(zdgrad, params.apf_rate_max)
    HQ = H @ Q
    s_X = sliding_variable(e_Xb, de_X, zgrad, HQ, sigma, params)
    # P_dot = d/dt(zeta nabla U + (H (x) I3) K),  K = Q - 1 (x) X_dot_t
    #       = zeta d(nabla U)/dt + (H (x) I3)(Q_dot - 1 (x) X_ddot_t)
    dK = np.empty((n, 3))
    for i in range(n):
        dK[i] = dQ[i] - a_t
    P_dot = zdgrad + H @ dK
    # The bounded error moves at e_scale * e_dot_X (its direction change is neglected).
    de_Xb = np.empty((n, 3))
    for i in range(n):
        de_Xb[i] = e_scale[i] * de_X[i]
    sat_f = remark4_sat(e_Xb, de_Xb, params.k, params.u_s)
    u_W = np.empty((n, 3))
    if not params.local_apf:
        inner = np.empty((n, 3))
        for i in range(n):
            # sigma (beta1 e_dot_X + a k sat(u_f, u_s)) + P_dot + eta1 s_X + eta2 sig^alpha1(s_X)
            inner[i] = (sigma[i] * (params.beta1 * de_Xb[i] + params.a * params.k * sat_f[i])
                        + P_dot[i] + params.eta1 * s_X[i]
                        + params.eta2 * sig(s_X[i], params.alpha1))
        acc = Hinv @ inner
    else:
        # Engineered split of the same terms: the formation part of s_X goes through
        # [H (x) I3]^-1; the APF and q parts act per vehicle ([H (x) I3]^-1 (H (x) I3) Q = Q,
        # so only the APF part and the split of the sig^alpha1 term change).
        zero = np.zeros((n, 3))
        s_form = sliding_variable(e_Xb, de_X, zero, zero, sigma, params)
        inner_f = np.empty((n, 3))
        for i in range(n):
            inner_f[i] = (sigma[i] * (params.beta1 * de_Xb[i] + params.a * params.k * sat_f[i])
                          + params.eta1 * s_form[i] + params.eta2 * sig(s_form[i], params.alpha1))
        acc_f = Hinv @ inner_f
        acc = np.empty((n, 3))
        for i in range(n):
            s_loc = zgrad[i] + Q[i]
            # a_i = [H^-1 formation]_i + zeta d(grad U)/dt + Q_dot - X_ddot_t
            #       + eta1 (zeta grad U + q) + eta2 sig^alpha1(zeta grad U + q)
            acc[i] = (acc_f[i] + zdgrad[i] + dQ[i] - a_t
                      + params.eta1 * s_loc + params.eta2 * sig(s_loc, params.alpha1))
    for i in range(n):
        # u_i = -m_i [H^-1 (...)]_i + m_i g z_I - d_hat_i
        u_W[i] = -mass[i] * acc[i] - d_hat_W[i]
        u_W[i, 2] += mass[i] * g
    return PositionOutput(u_W, s_X, e_w, e_X, sigma, in_obs, Q)
