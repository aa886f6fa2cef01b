"""The distributed position law and the per-vehicle control step of the firmware.

Huang et al. 2020, doi:10.1016/j.jfranklin.2020.01.014, Eq. (39)-(46), (50), (69) and Eq. (6),
evaluated for ONE vehicle ``i`` from what that vehicle knows: its own estimate, the neighbours'
states of the previous bus step, the leader and the obstacle it senses. Kernel-compatible
(docs/architecture.md); compiled with the other math modules by the vehicle process.

Eq. (45)/(69) apply ``[H (x) I3]^-1`` to the stacked terms of every vehicle (docs/equations.md §2:
``H^-1`` is dense). With the engineered split of :func:`flightstack.position_law.position_law`
(``local_apf``) the command of vehicle i is

    a_i = [H^-1 r]_i + l_i,    u_i = -m_i a_i + m_i g z_I - d_hat_i,

where ``r_j`` (the formation part, :func:`local_formation_terms`) depends on vehicle j's and its
in-neighbours' states only, and ``l_i`` (APF and obstacle terms) on vehicle i's own sensing.
Two ways to get ``[H^-1 r]_i`` (docs/distributed.md):

- ``exchange`` (the paper's law): every vehicle publishes ``r_j``; vehicle i forms
  ``sum_j (H^-1)_ij r_j`` from all of them (its own of this step, the others' of the previous
  bus step). Needs every vehicle's term, not only the neighbours'.
- ``jacobi`` (neighbour-only): vehicle i keeps ``x_i``, the i-th block of the solution of
  ``H x = r``, and updates it once per step from its in-neighbours' published ``x_j``:
  ``x_i <- (r_i - sum_{j != i} H_ij x_j) / H_ii`` (a Jacobi sweep distributed over the swarm;
  H = L + B is a nonsingular M-matrix when the leader reaches every vehicle, so it converges).

Symbols (paper -> code) as in :mod:`flightstack.position_law`; ``r_all``/``x_all`` rows are the
exchanged terms (N, 3).
"""

from typing import NamedTuple

import numpy as np

from flightstack.apf import (
    APFParams,
    apf_distances_row,
    apf_gradient_rates_row,
    apf_gradients_row,
)
from flightstack.attitude_law import (
    attitude_law,
    command_filter_step,
    desired_attitude,
    limit_tilt,
    wrap_pi,
)
from flightstack.euler import body_torque_from_euler
from flightstack.mathutil import sig
from flightstack.position_law import (
    FieldGradients,
    clip_rows,
    field_membership_row,
    q_term,
    q_term_bounded,
    q_term_rate,
    remark4_sat,
)
from flightstack.safety import (
    blocking_direction,
    escape_acceleration,
    projected_slot,
    safe_acceleration,
    transit_bodies,
)
from mixers.allocation import speeds_from_wrench

#: Codes of the two distributed laws (kernel functions take ints, not strings).
LAW_EXCHANGE = 0
LAW_JACOBI = 1
#: A vehicle flying alone behind a virtual leader (HOLD / TAKEOFF / LAND): its row of H only,
#: ``x_i = r_i / H_ii`` with the others' formation errors taken as zero.
LAW_SOLO = 2


class LocalTerms(NamedTuple):
    """What vehicle i computes of Eq. (39)-(45) from its own knowledge (all (3,) but sigma)."""

    r: np.ndarray       # formation part, goes through [H (x) I3]^-1
    loc: np.ndarray     # APF / obstacle part l_i, applied locally
    e_w: np.ndarray     # X_i - X_t - h_i
    e_X: np.ndarray     # row i of (H (x) I3) e_w
    sigma: float


def local_formation_terms(i, p_W, v_W, lead, h, H, fg, in_any_i, in_obs_i, params):
    """Row i of Eq. (39)-(45) with the engineered split (``params.local_apf``).

    ``p_W``, ``v_W`` (N, 3): the states vehicle i knows (its own estimate in row i, the
    neighbours' last bus messages elsewhere; rows j with ``H[i, j] == 0`` are not read).
    ``lead``: the leader (:class:`~flightstack.position_law.LeaderState`); ``fg``: vehicle i's
    APF gradient parts and rates (:class:`~flightstack.position_law.FieldGradients`, (3,)).
    Returns :class:`LocalTerms` such that, for the whole swarm at one instant,
    ``-m_i ([H^-1 r]_i + l_i) + m_i g z - d_hat_i`` is row i of ``position_law``'s u.
    """
    p_t, v_t, a_t = lead.p, lead.v, lead.a
    grad_F, grad_T, grad_O = fg.grad_F, fg.grad_T, fg.grad_O
    dgrad_F, dgrad_T, dgrad_O = fg.dgrad_F, fg.dgrad_T, fg.dgrad_O
    n = p_W.shape[0]
    e_X = np.zeros((1, 3))
    de_X = np.zeros((1, 3))
    for j in range(n):
        if H[i, j] != 0.0:
            # e_X,i = sum_j H_ij (X_j - X_t - h_j) ;  e_dot_X,i = sum_j H_ij (X_dot_j - X_dot_t)
            e_X[0] = e_X[0] + H[i, j] * (p_W[j] - p_t - h[j])
            de_X[0] = de_X[0] + H[i, j] * (v_W[j] - v_t)
    e_w = p_W[i] - p_t - h[i]
    if params.slot_surface:
        # Extension F: the surface on the own slot error, e_w,i = X_i - X_t - h_i and
        # e_dot_w,i = X_dot_i - X_dot_t, in place of e_X,i and e_dot_X,i
        e_X[0] = e_w
        de_X[0] = v_W[i] - v_t
    e_Xb, e_scale = clip_rows(e_X, params.e_max)
    g_U = np.zeros((1, 3))
    dg_U = np.zeros((1, 3))
    g_O = np.zeros((1, 3))
    dg_O = np.zeros((1, 3))
    g_U[0] = grad_F + grad_T + grad_O
    dg_U[0] = dgrad_F + dgrad_T + dgrad_O
    g_O[0] = grad_O
    dg_O[0] = dgrad_O
    in_obs = np.array([in_obs_i])
    # sigma_i = 0 if nabla_Xi U != 0, 1 otherwise  (Eq. (42))
    sigma = 1.0 - in_any_i
    if params.q_norm_ratio:
        Q, dQ = q_term_bounded(g_O, g_U, dg_O, dg_U, v_t, a_t, params.chi, in_obs)
    else:
        Q = q_term(g_O, g_U, v_t, params.chi, in_obs)
        dQ = q_term_rate(g_O, g_U, dg_O, dg_U, v_t, a_t, params.chi, in_obs)
    zgrad, zscale = clip_rows(params.zeta * g_U, params.apf_max)
    zdgrad = np.zeros((1, 3))
    zdgrad[0] = params.zeta * zscale[0] * dg_U[0]
    zdgrad, _ = clip_rows(zdgrad, params.apf_rate_max)
    de_Xb = np.zeros((1, 3))
    de_Xb[0] = e_scale[0] * de_X[0]
    sat_f = remark4_sat(e_Xb, de_Xb, params.k, params.u_s)
    # s_form = sigma (beta1 e_X + a sig^k(e_X)) + e_dot_X          (Eq. (41), formation part)
    s_form = sigma * (params.beta1 * e_Xb[0] + params.a * sig(e_Xb[0], params.k)) + de_X[0]
    # r_i = sigma (beta1 e_dot_X + a k sat(u_f, u_s)) + eta1 s + eta2 sig^alpha1(s)   (Eq. (69))
    r = (sigma * (params.beta1 * de_Xb[0] + params.a * params.k * sat_f[0])
         + params.eta1 * s_form + params.eta2 * sig(s_form, params.alpha1))
    s_loc = zgrad[0] + Q[0]
    # l_i = zeta d(grad U)/dt + q_dot - X_ddot_t + eta1 (zeta grad U + q) + eta2 sig^alpha1(.)
    l_i = (zdgrad[0] + dQ[0] - a_t + params.eta1 * s_loc
           + params.eta2 * sig(s_loc, params.alpha1))
    return LocalTerms(r, l_i, e_w, e_X[0], sigma)


def exchange_row(i, r_i, r_all, Hinv):
    """The paper's Eq. (45) row i: ``[H^-1 r]_i = sum_j (H^-1)_ij r_j`` (own ``r_i`` in row i)."""
    n = r_all.shape[0]
    out = np.zeros(3)
    for j in range(n):
        # [H^-1 r]_i = sum_j (H^-1)_ij r_j
        if j == i:
            out = out + Hinv[i, j] * r_i
        else:
            out = out + Hinv[i, j] * r_all[j]
    return out


def jacobi_row(i, r_i, x_all, H):
    """One distributed Jacobi sweep of ``H x = r``, row i.

    ``x_i = (r_i - sum_{j != i} H_ij x_j) / H_ii``.

    ``x_all`` holds the in-neighbours' latest published ``x_j`` (rows with ``H[i, j] == 0`` are
    not read).
    """
    n = x_all.shape[0]
    acc = r_i.copy()
    for j in range(n):
        if j != i and H[i, j] != 0.0:
            acc = acc - H[i, j] * x_all[j]
    # x_i = (r_i - sum_{j != i} H_ij x_j) / H_ii
    return acc / H[i, i]


class VehicleLawConfig(NamedTuple):
    """Constants of one vehicle's control step."""

    i: int
    law: int            # LAW_EXCHANGE or LAW_JACOBI
    h: np.ndarray       # (N, 3)
    H: np.ndarray       # (N, N)
    Hinv: np.ndarray    # (N, N)
    mass: float
    inertia: np.ndarray  # (3,)
    g: float
    psi_d: float
    thrust_min: float
    thrust_max: float
    kf: float
    ktau: float
    arm_l: float
    omega_min: float
    omega_max: float


class PositionStepOutput(NamedTuple):
    """The position part of vehicle i's step (run at the position rate, held in between)."""

    u_ff_W: np.ndarray      # (3,) Eq. (69) without the -d_hat term: -m (x + l) + m g z_I
    in_any: float
    in_obs: float
    r: np.ndarray           # this step's formation term (published)
    x: np.ndarray           # [H^-1 r]_i as used (published; the Jacobi state)
    e_w: np.ndarray
    sigma: float
    n_active: int           # barriers of the safety filter that bind (Extension S)
    h_min: float            # smallest barrier value, m/s (inf: filter off)
    slide_axis: np.ndarray  # (3,) Extension D's committed axis (zeros: not sliding)


class AttitudeStepOutput(NamedTuple):
    """The attitude part of vehicle i's step (run at the loop rate)."""

    omega_cmd: np.ndarray   # (4,) rotor speed commands, rad/s
    sat: np.ndarray         # (4,) bool, rotors at a limit
    u_W: np.ndarray         # (3,) the force demanded this step, u_ff - d_hat
    thrust: float
    tau_B: np.ndarray       # (3,) commanded body torque
    Theta_d: np.ndarray     # (3,) filtered attitude command used this step
    filt_x: np.ndarray      # command filter state for the next step
    filt_xd: np.ndarray


def vehicle_position_step(p_W, v_W, p_form, v_form, lead, obs, in_any_prev, in_obs_prev,
                          slide_prev, r_all, x_all, cfg, apf_p, pos_p, saf_p):
    """Vehicle ``cfg.i``'s position step: APF (Eq. (16)), switches (Eq. (42)) and the
    distributed Eq. (69) without its ``-d_hat`` term, which the attitude step subtracts at the
    loop rate (so the observer's estimate is applied as fresh as it is); then, when
    ``saf_p.enabled``, the deadlock escape and the braking-aware safety filter
    (:mod:`flightstack.safety`, Extensions D and S) on the acceleration it asks for.

    ``p_W``/``v_W`` (N, 3): the states vehicle i knows, for the APF (every vehicle it may sense);
    ``p_form``/``v_form`` (N, 3): the states its formation terms use (the same arrays in
    formation flight; under ``LAW_SOLO`` the others sit on their slots, so their errors are 0);
    ``r_all``, ``x_all`` (N, 3) the others' published terms of the previous bus step;
    ``lead`` the leader (:class:`~flightstack.position_law.LeaderState`); ``obs`` (M, 4) the
    obstacles it senses (centre, radius; (M, 7) with the velocities it estimates);
    ``in_any_prev``/``in_obs_prev`` the switches' previous states and ``slide_prev`` (3,)
    Extension D's previous axis (the outputs ``in_any``, ``in_obs``, ``slide_axis`` of the last
    step).
    """
    p_t, v_t, a_t = lead.p, lead.v, lead.a
    i = cfg.i
    zero3 = np.zeros(3)
    projected = saf_p.enabled and pos_p.slot_surface and saf_p.p_slack > 0.0
    if projected and saf_p.p_band > 0.0 and apf_p.d_obs + saf_p.p_band < apf_p.delta_obs:
        # Extension P: the obstacle field reaches p_band beyond its danger radius
        apf_p = APFParams(apf_p.d_uav, apf_p.delta_uav, apf_p.kappa_uav, apf_p.d_leader,
                          apf_p.delta_leader, apf_p.kappa_leader, apf_p.d_obs,
                          apf_p.d_obs + saf_p.p_band, apf_p.kappa_obs)
    # vehicle i's rows only, O(N) (the swarm functions' rows, bit for bit)
    gF_i, gT_i, gO_i = apf_gradients_row(i, p_W, p_t, obs, apf_p)  # noqa: N806
    dgF_i, dgT_i, dgO_i = apf_gradient_rates_row(i, p_W, v_W, p_t, v_t, obs, zero3,  # noqa: N806
                                                 apf_p)
    d_uav_i, d_lead_i, d_obs_i = apf_distances_row(i, p_W, p_t, obs)
    in_any_i, in_obs_i = field_membership_row(i, d_uav_i, d_lead_i, d_obs_i, apf_p.delta_uav,
                                              apf_p.delta_leader, apf_p.delta_obs,
                                              in_any_prev, in_obs_prev, pos_p.hysteresis)
    h_form = cfg.h
    p_slot = p_t + cfg.h[i]
    v_slot = v_t.copy()
    if projected:
        # Extension P: the slot moved out of the obstacles' fields and the switch's
        # hysteresis, s' = s + shift; the own-slot surface (Extension F) then reads
        # e = X_i - s', e_dot = X_dot_i - s'_dot
        clear = apf_p.delta_obs + pos_p.hysteresis + saf_p.p_slack
        # ... and off the paths of neighbours crossing the formation
        bodies, m_o = transit_bodies(i, p_W, v_W, v_t, obs, apf_p.d_uav, clear)
        shift, shift_rate = projected_slot(p_W[i], v_W[i], p_slot, v_t, cfg.h[i], bodies,
                                           clear, saf_p, m_o)
        h_form = cfg.h.copy()
        h_form[i] = cfg.h[i] + shift
        v_form = v_form.copy()
        v_form[i] = v_form[i] - shift_rate
        p_slot = p_slot + shift
        v_slot = v_slot + shift_rate
    fg_i = FieldGradients(gF_i, gT_i, gO_i, dgF_i, dgT_i, dgO_i)
    terms = local_formation_terms(i, p_form, v_form, lead, h_form, cfg.H, fg_i, in_any_i,
                                  in_obs_i, pos_p)
    if pos_p.slot_surface:
        # Extension F: the term is (H (x) I3) f(e_w) for the swarm, so [H^-1 (H f)]_i = f_i
        # exactly, for every law: no exchange and no sweep
        x_i = terms.r.copy()
    elif cfg.law == LAW_JACOBI:
        x_i = jacobi_row(i, terms.r, x_all, cfg.H)
    elif cfg.law == LAW_SOLO:
        # H_ii x_i = r_i: the vehicle's own row, neighbours' terms taken as zero
        x_i = terms.r / cfg.H[i, i]
    else:
        x_i = exchange_row(i, terms.r, r_all, cfg.Hinv)
    # u_i + d_hat_i = -m_i ([H^-1 r]_i + l_i) + m_i g z_I      (Eq. (69))
    u_ff = -cfg.mass * (x_i + terms.loc)
    u_ff[2] += cfg.mass * cfg.g
    n_active = 0
    h_min = np.inf
    slide_axis = np.zeros(3)
    if saf_p.enabled:
        # the acceleration the law asks for: m X_ddot = (u_ff - d_hat) + d - m g z, d_hat ~ d
        a_nom = u_ff / cfg.mass
        a_nom[2] -= cfg.g
        # Extension D: slide round a blocking body towards the slot
        grad_i = gF_i + gT_i + gO_i
        engaged = in_any_i
        if engaged < 0.5:
            # outside every field, but a body across the path to the slot within the safety
            # filter's reach holds the vehicle off: slide round that body
            n_b, engaged = blocking_direction(i, p_W, p_slot, p_t, obs, apf_p.d_uav,
                                              apf_p.d_leader, apf_p.d_obs,
                                              apf_p.delta_uav, saf_p)
            grad_i = n_b
        a_esc, slide_axis = escape_acceleration(p_W[i], v_W[i], p_slot, v_slot, grad_i,
                                                engaged, a_nom, slide_prev, saf_p)
        a_nom = a_nom + a_esc
        # Extension S: the closest acceleration whose closing speeds can still be braked
        a_s, n_active, h_min = safe_acceleration(i, a_nom, p_W, v_W, p_t, v_t, a_t, obs,
                                                 apf_p.d_uav, apf_p.d_leader, apf_p.d_obs,
                                                 saf_p)
        u_ff = cfg.mass * a_s
        u_ff[2] += cfg.mass * cfg.g
    # the formation error as flown is to the slot itself (not the projected one)
    e_w = p_W[i] - p_t - cfg.h[i]
    return PositionStepOutput(u_ff, in_any_i, in_obs_i, terms.r, x_i, e_w,
                              terms.sigma, n_active, h_min, slide_axis)


def vehicle_attitude_step(u_ff_W, d_hat, Theta, Theta_dot, tau_d_hat, filt_x, filt_xd, cfg,
                          att_p, dt):
    """Vehicle ``cfg.i``'s attitude step: ``u = u_ff - d_hat`` (Eq. (69)), tilt limit and
    Eq. (46), command filter, Eq. (50), ``tau_B = W^-T tau_Theta`` and the Eq. (6) mixer."""
    # u_i = (u_i + d_hat_i) - d_hat_i      (Eq. (69)'s last term, at the loop rate)
    u_W = u_ff_W - d_hat
    # Eq. (46) with the tilt limit, command filter; thrust T = ||u|| (Eq. (7))
    Ua = limit_tilt(u_W / cfg.mass, att_p.tilt_max, att_p.ua3_min)
    Th_raw = desired_attitude(Ua, cfg.psi_d)
    Th_raw[2] = filt_x[2] + wrap_pi(Th_raw[2] - filt_x[2])
    fx, fxd, fxdd = command_filter_step(filt_x, filt_xd, Th_raw, att_p.wn, dt)
    T_i = cfg.mass * np.sqrt(Ua[0] ** 2 + Ua[1] ** 2 + Ua[2] ** 2)
    T_i = min(max(T_i, cfg.thrust_min), cfg.thrust_max)
    # Eq. (50), then tau_B = W^-T tau_Theta
    tau_Th, _ = attitude_law(Theta, Theta_dot, filt_x, filt_xd, fxdd, cfg.inertia, tau_d_hat,
                             att_p)
    tau_B = body_torque_from_euler(Theta, tau_Th)
    # Eq. (6) mixer with the rotor limits
    wrench = np.array([T_i, tau_B[0], tau_B[1], tau_B[2]])
    om, sat, _ = speeds_from_wrench(wrench, cfg.kf, cfg.ktau, cfg.arm_l, cfg.omega_min,
                                    cfg.omega_max)
    return AttitudeStepOutput(om, sat, u_W, T_i, tau_B, filt_x.copy(), fx, fxd)
