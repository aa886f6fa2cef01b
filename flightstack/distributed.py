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
    apf_gradient_rates_row_tuple,
    apf_gradients_row_tuple,
)
from flightstack.attitude_law import (
    attitude_law,
    command_filter_axis,
    desired_attitude_scalar,
    limit_tilt_scalar,
    wrap_pi,
)
from flightstack.euler import body_torque_tuple_from_euler
from flightstack.mathutil import sig
from flightstack.position_law import (
    clip_norm3,
    field_membership_row,
    q_component,
    q_rate_component,
    q_weight,
    remark4_sat_scalar,
)
from flightstack.safety import (
    blocking_direction_tuple,
    escape_acceleration_tuple,
    projected_slot_tuple,
    safe_acceleration_tuple,
    transit_bodies,
)
from mixers.allocation import speeds_tuple_from_wrench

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
    return local_formation_terms_own(i, p_W, v_W, lead, h, H, fg, in_any_i, in_obs_i, params,
                                     (h[i, 0], h[i, 1], h[i, 2]),
                                     (v_W[i, 0], v_W[i, 1], v_W[i, 2]))


def local_formation_terms_own(i, p_W, v_W, lead, h, H, fg, in_any_i, in_obs_i, params, h_i,
                              v_i):  # noqa: N803
    """:func:`local_formation_terms` with vehicle i's own offset ``h_i`` and velocity ``v_i``
    (3-tuples) in place of rows i of ``h`` and ``v_W`` (which are not read): Extension P's
    moved slot without copying the (N, 3) arrays to change one row.
    """
    gF, gT, gO = fg.grad_F, fg.grad_T, fg.grad_O  # noqa: N806
    dgF, dgT, dgO = fg.dgrad_F, fg.dgrad_T, fg.dgrad_O  # noqa: N806
    r, l_i, e_w, e_X, sigma = local_formation_terms_tuple(  # noqa: N806
        i, p_W, v_W, lead, h, H, (gF[0], gF[1], gF[2]), (gT[0], gT[1], gT[2]),
        (gO[0], gO[1], gO[2]), (dgF[0], dgF[1], dgF[2]), (dgT[0], dgT[1], dgT[2]),
        (dgO[0], dgO[1], dgO[2]), in_any_i, in_obs_i, params, h_i, v_i)
    return LocalTerms(np.array(r), np.array(l_i), np.array(e_w), np.array(e_X), sigma)


def local_formation_terms_tuple(i, p_W, v_W, lead, h, H, gF, gT, gO, dgF, dgT, dgO,  # noqa: N803
                                in_any_i, in_obs_i, params, h_i, v_i):
    """:func:`local_formation_terms_own` with the APF parts and rates as 3-tuples (``gF`` ..
    ``dgO``: the fields of :class:`~flightstack.position_law.FieldGradients`), returning
    ``(r, l_i, e_w, e_X, sigma)`` with 3-tuples for the (3,) arrays of :class:`LocalTerms`.

    Hot-loop twin of the array form, kept because the position step calls it once per vehicle
    and step and its five (3,) temporaries and four returned arrays cost an allocation each
    (docs/performance.md); the same operations in the same order, equal to the array form
    (tests/test_kernel_forms.py).
    """
    p_t, v_t, a_t = lead.p, lead.v, lead.a
    n = p_W.shape[0]
    # Component by component in scalars, each the operations of the row form (position_law's
    # functions on the (1, 3) row) in their order: bit-identical to it
    # (tests/test_kernel_forms.py).
    ex0 = 0.0
    ex1 = 0.0
    ex2 = 0.0
    dx0 = 0.0
    dx1 = 0.0
    dx2 = 0.0
    for j in range(n):
        hij = H[i, j]
        if hij != 0.0:
            h_j = h_i if j == i else (h[j, 0], h[j, 1], h[j, 2])
            v_j = v_i if j == i else (v_W[j, 0], v_W[j, 1], v_W[j, 2])
            # e_X,i = sum_j H_ij (X_j - X_t - h_j) ;  e_dot_X,i = sum_j H_ij (X_dot_j - X_dot_t)
            ex0 = ex0 + hij * (p_W[j, 0] - p_t[0] - h_j[0])
            dx0 = dx0 + hij * (v_j[0] - v_t[0])
            ex1 = ex1 + hij * (p_W[j, 1] - p_t[1] - h_j[1])
            dx1 = dx1 + hij * (v_j[1] - v_t[1])
            ex2 = ex2 + hij * (p_W[j, 2] - p_t[2] - h_j[2])
            dx2 = dx2 + hij * (v_j[2] - v_t[2])
    e_w = (p_W[i, 0] - p_t[0] - h_i[0], p_W[i, 1] - p_t[1] - h_i[1], p_W[i, 2] - p_t[2] - h_i[2])
    if params.slot_surface:
        # Extension F: the surface on the own slot error, e_w,i = X_i - X_t - h_i and
        # e_dot_w,i = X_dot_i - X_dot_t, in place of e_X,i and e_dot_X,i
        ex0, ex1, ex2 = e_w
        dx0 = v_i[0] - v_t[0]
        dx1 = v_i[1] - v_t[1]
        dx2 = v_i[2] - v_t[2]
    eb0, eb1, eb2, e_scale = clip_norm3(ex0, ex1, ex2, params.e_max)
    # grad U = grad_F + grad_T + grad_O and its rate
    gU = (gF[0] + gT[0] + gO[0], gF[1] + gT[1] + gO[1], gF[2] + gT[2] + gO[2])  # noqa: N806
    dgU = (dgF[0] + dgT[0] + dgO[0], dgF[1] + dgT[1] + dgO[1],  # noqa: N806
           dgF[2] + dgT[2] + dgO[2])
    # sigma_i = 0 if nabla_Xi U != 0, 1 otherwise  (Eq. (42))
    sigma = 1.0 - in_any_i
    Q = (0.0, 0.0, 0.0)  # noqa: N806
    dQ = (0.0, 0.0, 0.0)  # noqa: N806
    if params.q_norm_ratio:
        if in_obs_i > 0.5:
            w, dw = q_weight(gO, gU, dgO, dgU)
            s0 = np.sign(gO[0])
            s1 = np.sign(gO[1])
            s2 = np.sign(gO[2])
            # q_i = w (X_dot_t + chi sign(g_o))
            Q = (w * (v_t[0] + params.chi * s0), w * (v_t[1] + params.chi * s1),  # noqa: N806
                 w * (v_t[2] + params.chi * s2))
            # q_dot_i = w_dot (X_dot_t + chi sign(g_o)) + w X_ddot_t
            dQ = (dw * (v_t[0] + params.chi * s0) + w * a_t[0],  # noqa: N806
                  dw * (v_t[1] + params.chi * s1) + w * a_t[1],
                  dw * (v_t[2] + params.chi * s2) + w * a_t[2])
    elif in_obs_i > 0.5:
        # the paper's componentwise ratio (Eq. (42): q_term, q_term_rate's components)
        Q = (q_component(gO[0], gU[0], v_t[0], params.chi),  # noqa: N806
             q_component(gO[1], gU[1], v_t[1], params.chi),
             q_component(gO[2], gU[2], v_t[2], params.chi))
        dQ = (q_rate_component(gO[0], gU[0], dgO[0], dgU[0], v_t[0], a_t[0],  # noqa: N806
                               params.chi),
              q_rate_component(gO[1], gU[1], dgO[1], dgU[1], v_t[1], a_t[1], params.chi),
              q_rate_component(gO[2], gU[2], dgO[2], dgU[2], v_t[2], a_t[2], params.chi))
    z0, z1, z2, zscale = clip_norm3(params.zeta * gU[0], params.zeta * gU[1],
                                    params.zeta * gU[2], params.apf_max)
    zs = params.zeta * zscale
    zd0, zd1, zd2, _ = clip_norm3(zs * dgU[0], zs * dgU[1], zs * dgU[2], params.apf_rate_max)
    r0, l0 = _formation_component(eb0, dx0, e_scale, z0, Q[0], zd0, dQ[0], a_t[0], sigma,
                                  params)
    r1, l1 = _formation_component(eb1, dx1, e_scale, z1, Q[1], zd1, dQ[1], a_t[1], sigma,
                                  params)
    r2, l2 = _formation_component(eb2, dx2, e_scale, z2, Q[2], zd2, dQ[2], a_t[2], sigma,
                                  params)
    return (r0, r1, r2), (l0, l1, l2), e_w, (ex0, ex1, ex2), sigma


def _formation_component(eb, de_X, e_scale, zg, q, zd, dq, a_t, sigma, params):  # noqa: N803
    """One component of :func:`local_formation_terms_tuple`'s ``r_i`` and ``l_i`` (Eq. (41),
    (69)) from the clipped error ``eb``, the error rate ``de_X`` and the APF terms."""
    deb = e_scale * de_X
    sat_f = remark4_sat_scalar(eb, deb, params.k, params.u_s)
    # s_form = sigma (beta1 e_X + a sig^k(e_X)) + e_dot_X        (Eq. (41), formation part)
    s_form = sigma * (params.beta1 * eb + params.a * sig(eb, params.k)) + de_X
    # r_i = sigma (beta1 e_dot_X + a k sat(u_f, u_s)) + eta1 s + eta2 sig^alpha1(s)  (Eq. (69))
    r = (sigma * (params.beta1 * deb + params.a * params.k * sat_f)
         + params.eta1 * s_form + params.eta2 * sig(s_form, params.alpha1))
    s_loc = zg + q
    # l_i = zeta d(grad U)/dt + q_dot - X_ddot_t + eta1 (zeta grad U + q) + eta2 sig^alpha1(.)
    l_c = (zd + dq - a_t + params.eta1 * s_loc + params.eta2 * sig(s_loc, params.alpha1))
    return r, l_c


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
    """Vehicle ``cfg.i``'s position step as :class:`PositionStepOutput` (its arrays made from
    :func:`vehicle_position_step_tuple`'s 3-tuples; the arguments are that function's)."""
    u, in_any_i, in_obs_i, r, x_i, e_w, sigma, n_active, h_min, slide_axis = (
        vehicle_position_step_tuple(p_W, v_W, p_form, v_form, lead, obs, in_any_prev,
                                    in_obs_prev, slide_prev, r_all, x_all, cfg, apf_p, pos_p,
                                    saf_p))
    return PositionStepOutput(np.array([u[0], u[1], u[2]]), in_any_i, in_obs_i,
                              np.array([r[0], r[1], r[2]]),
                              np.array([x_i[0], x_i[1], x_i[2]]),
                              np.array([e_w[0], e_w[1], e_w[2]]), sigma, n_active, h_min,
                              np.array([slide_axis[0], slide_axis[1], slide_axis[2]]))


def vehicle_position_step_tuple(p_W, v_W, p_form, v_form, lead, obs, in_any_prev,  # noqa: N803
                                in_obs_prev, slide_prev, r_all, x_all, cfg, apf_p, pos_p,
                                saf_p):
    """Vehicle ``cfg.i``'s position step, the fields of :class:`PositionStepOutput` in its
    order with 3-tuples for its (3,) arrays.

    Hot-loop twin of :func:`vehicle_position_step` (made of it), kept because the chain runs
    it for every vehicle at every position step and writes the outputs into its rows: five
    arrays per call fewer (docs/performance.md).

    The step: APF (Eq. (16)), switches (Eq. (42)) and the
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
    projected = saf_p.enabled and pos_p.slot_surface and saf_p.p_slack > 0.0
    if projected and saf_p.p_band > 0.0 and apf_p.d_obs + saf_p.p_band < apf_p.delta_obs:
        # Extension P: the obstacle field reaches p_band beyond its danger radius
        apf_p = APFParams(apf_p.d_uav, apf_p.delta_uav, apf_p.kappa_uav, apf_p.d_leader,
                          apf_p.delta_leader, apf_p.kappa_leader, apf_p.d_obs,
                          apf_p.d_obs + saf_p.p_band, apf_p.kappa_obs)
    # vehicle i's rows only, O(N) (the swarm functions' rows, bit for bit); 3-vectors as
    # tuples down the call tree (the hot-loop twins: no (3,) array per term, only the outputs)
    gF0, gF1, gF2, gT0, gT1, gT2, gO0, gO1, gO2 = apf_gradients_row_tuple(  # noqa: N806
        i, p_W, p_t, obs, apf_p)
    dgF0, dgF1, dgF2, dgT0, dgT1, dgT2, dgO0, dgO1, dgO2 = (  # noqa: N806
        apf_gradient_rates_row_tuple(i, p_W, v_W, p_t, v_t, obs, (0.0, 0.0, 0.0), apf_p))
    d_uav_i, d_lead_i, d_obs_i = apf_distances_row(i, p_W, p_t, obs)
    in_any_i, in_obs_i = field_membership_row(i, d_uav_i, d_lead_i, d_obs_i, apf_p.delta_uav,
                                              apf_p.delta_leader, apf_p.delta_obs,
                                              in_any_prev, in_obs_prev, pos_p.hysteresis)
    # vehicle i's own slot offset and velocity for its formation terms (moved by Extension P)
    h_own = (cfg.h[i, 0], cfg.h[i, 1], cfg.h[i, 2])
    v_own = (v_form[i, 0], v_form[i, 1], v_form[i, 2])
    p_slot = (p_t[0] + cfg.h[i, 0], p_t[1] + cfg.h[i, 1], p_t[2] + cfg.h[i, 2])
    v_slot = (v_t[0], v_t[1], v_t[2])
    if projected:
        # Extension P: the slot moved out of the obstacles' fields and the switch's
        # hysteresis, s' = s + shift; the own-slot surface (Extension F) then reads
        # e = X_i - s', e_dot = X_dot_i - s'_dot
        clear = apf_p.delta_obs + pos_p.hysteresis + saf_p.p_slack
        # ... and off the paths of neighbours crossing the formation
        bodies, m_o = transit_bodies(i, p_W, v_W, v_t, obs, apf_p.d_uav, clear)
        shift, shift_rate = projected_slot_tuple(p_W[i], v_W[i], p_slot[0], p_slot[1],
                                                 p_slot[2], v_t[0], v_t[1], v_t[2], cfg.h[i],
                                                 bodies, clear, saf_p, m_o)
        h_own = (cfg.h[i, 0] + shift[0], cfg.h[i, 1] + shift[1], cfg.h[i, 2] + shift[2])
        v_own = (v_form[i, 0] - shift_rate[0], v_form[i, 1] - shift_rate[1],
                 v_form[i, 2] - shift_rate[2])
        # s' = s + shift (added even when zero, as the array sums did: -0.0 + 0.0 = +0.0)
        p_slot = (p_slot[0] + shift[0], p_slot[1] + shift[1], p_slot[2] + shift[2])
        v_slot = (v_slot[0] + shift_rate[0], v_slot[1] + shift_rate[1],
                  v_slot[2] + shift_rate[2])
    r, loc, _e_w, _e_X, sigma = local_formation_terms_tuple(  # noqa: N806
        i, p_form, v_form, lead, cfg.h, cfg.H, (gF0, gF1, gF2), (gT0, gT1, gT2),
        (gO0, gO1, gO2), (dgF0, dgF1, dgF2), (dgT0, dgT1, dgT2), (dgO0, dgO1, dgO2), in_any_i,
        in_obs_i, pos_p, h_own, v_own)
    if pos_p.slot_surface:
        # Extension F: the term is (H (x) I3) f(e_w) for the swarm, so [H^-1 (H f)]_i = f_i
        # exactly, for every law: no exchange and no sweep
        x_i = r
    elif cfg.law == LAW_JACOBI:
        xa = jacobi_row(i, np.array([r[0], r[1], r[2]]), x_all, cfg.H)
        x_i = (xa[0], xa[1], xa[2])
    elif cfg.law == LAW_SOLO:
        # H_ii x_i = r_i: the vehicle's own row, neighbours' terms taken as zero
        x_i = (r[0] / cfg.H[i, i], r[1] / cfg.H[i, i], r[2] / cfg.H[i, i])
    else:
        xa = exchange_row(i, np.array([r[0], r[1], r[2]]), r_all, cfg.Hinv)
        x_i = (xa[0], xa[1], xa[2])
    # u_i + d_hat_i = -m_i ([H^-1 r]_i + l_i) + m_i g z_I      (Eq. (69))
    m_neg = -cfg.mass
    u0 = m_neg * (x_i[0] + loc[0])
    u1 = m_neg * (x_i[1] + loc[1])
    u2 = m_neg * (x_i[2] + loc[2])
    u2 += cfg.mass * cfg.g
    n_active = 0
    h_min = np.inf
    slide_axis = (0.0, 0.0, 0.0)
    if saf_p.enabled:
        # the acceleration the law asks for: m X_ddot = (u_ff - d_hat) + d - m g z, d_hat ~ d
        a_nom = (u0 / cfg.mass, u1 / cfg.mass, u2 / cfg.mass - cfg.g)
        # Extension D: slide round a blocking body towards the slot
        grad_i = (gF0 + gT0 + gO0, gF1 + gT1 + gO1, gF2 + gT2 + gO2)
        engaged = in_any_i
        if engaged < 0.5:
            # outside every field, but a body across the path to the slot within the safety
            # filter's reach holds the vehicle off: slide round that body
            nb0, nb1, nb2, engaged = blocking_direction_tuple(
                i, p_W, p_slot[0], p_slot[1], p_slot[2], p_t, obs, apf_p.d_uav,
                apf_p.d_leader, apf_p.d_obs, apf_p.delta_uav, saf_p)
            grad_i = (nb0, nb1, nb2)
        a_esc, slide_axis = escape_acceleration_tuple(
            (p_W[i, 0], p_W[i, 1], p_W[i, 2]), (v_W[i, 0], v_W[i, 1], v_W[i, 2]), p_slot,
            v_slot, grad_i, engaged, a_nom, (slide_prev[0], slide_prev[1], slide_prev[2]),
            saf_p)
        # Extension S: the closest acceleration whose closing speeds can still be braked
        as0, as1, as2, n_active, h_min = safe_acceleration_tuple(
            i, a_nom[0] + a_esc[0], a_nom[1] + a_esc[1], a_nom[2] + a_esc[2], p_W, v_W, p_t,
            v_t, a_t, obs, apf_p.d_uav, apf_p.d_leader, apf_p.d_obs, saf_p)
        u0 = cfg.mass * as0
        u1 = cfg.mass * as1
        u2 = cfg.mass * as2
        u2 += cfg.mass * cfg.g
    # the formation error as flown is to the slot itself (not the projected one)
    e_w = (p_W[i, 0] - p_t[0] - cfg.h[i, 0], p_W[i, 1] - p_t[1] - cfg.h[i, 1],
           p_W[i, 2] - p_t[2] - cfg.h[i, 2])
    return ((u0, u1, u2), in_any_i, in_obs_i, (r[0], r[1], r[2]), (x_i[0], x_i[1], x_i[2]),
            e_w, sigma, n_active, h_min, (slide_axis[0], slide_axis[1], slide_axis[2]))


def vehicle_attitude_step(u_ff_W, d_hat, Theta, Theta_dot, tau_d_hat, filt_x, filt_xd, cfg,
                          att_p, dt):
    """Vehicle ``cfg.i``'s attitude step: ``u = u_ff - d_hat`` (Eq. (69)), tilt limit and
    Eq. (46), command filter, Eq. (50), ``tau_B = W^-T tau_Theta`` and the Eq. (6) mixer."""
    om, sat, u_W, T_i, tau_B, fx, fxd = vehicle_attitude_step_tuple(  # noqa: N806
        u_ff_W, d_hat, Theta, Theta_dot, tau_d_hat, filt_x, filt_xd, cfg, att_p, dt)
    return AttitudeStepOutput(np.array([om[0], om[1], om[2], om[3]]),
                              np.array([sat[0], sat[1], sat[2], sat[3]]),
                              np.array([u_W[0], u_W[1], u_W[2]]), T_i,
                              np.array([tau_B[0], tau_B[1], tau_B[2]]), filt_x.copy(),
                              np.array([fx[0], fx[1], fx[2]]), np.array([fxd[0], fxd[1], fxd[2]]))


def vehicle_attitude_step_tuple(u_ff_W, d_hat, Theta, Theta_dot, tau_d_hat, filt_x, filt_xd,  # noqa: N803
                                cfg, att_p, dt):
    """:func:`vehicle_attitude_step` with its outputs as tuples: ``(omega_cmd (4), sat (4),
    u_W (3), thrust, tau_B (3), filt_x (3), filt_xd (3))`` (the next filter state; the
    command used this step, ``Theta_d``, is the ``filt_x`` passed in).

    Hot-loop twin of the array form, kept because the chain runs it for every vehicle in every
    control step and the array form allocated its seven outputs and a dozen temporaries (the
    filter's rows, the wrench, the mixer's arrays) per call (docs/performance.md); the same
    operations in the same order (tests/test_kernel_forms.py). Eq. (50) keeps its arrays (its
    products go through BLAS, whose last bit a written-out product does not reproduce).
    """
    # u_i = (u_i + d_hat_i) - d_hat_i      (Eq. (69)'s last term, at the loop rate)
    u_W = (u_ff_W[0] - d_hat[0], u_ff_W[1] - d_hat[1], u_ff_W[2] - d_hat[2])  # noqa: N806
    # Eq. (46) with the tilt limit, command filter; thrust T = ||u|| (Eq. (7)); on scalars,
    # the operations of limit_tilt, desired_attitude and command_filter_step
    m = cfg.mass
    U0, U1, U2 = limit_tilt_scalar(u_W[0] / m, u_W[1] / m, u_W[2] / m,  # noqa: N806
                                   att_p.tilt_max, att_p.ua3_min)
    r0, r1, r2 = desired_attitude_scalar(U0, U1, U2, cfg.psi_d)
    # unwrap the yaw command next to the filter state
    r2 = filt_x[2] + wrap_pi(r2 - filt_x[2])
    ex = np.exp(-att_p.wn * dt)
    fx0, fxd0, fxdd0 = command_filter_axis(filt_x[0], filt_xd[0], r0, att_p.wn, dt, ex)
    fx1, fxd1, fxdd1 = command_filter_axis(filt_x[1], filt_xd[1], r1, att_p.wn, dt, ex)
    fx2, fxd2, fxdd2 = command_filter_axis(filt_x[2], filt_xd[2], r2, att_p.wn, dt, ex)
    T_i = cfg.mass * np.sqrt(U0 ** 2 + U1 ** 2 + U2 ** 2)
    T_i = min(max(T_i, cfg.thrust_min), cfg.thrust_max)
    # Eq. (50), then tau_B = W^-T tau_Theta
    tau_Th, _ = attitude_law(Theta, Theta_dot, filt_x, filt_xd, np.array([fxdd0, fxdd1, fxdd2]),
                             cfg.inertia, tau_d_hat, att_p)
    tau_B = body_torque_tuple_from_euler(Theta, tau_Th)
    # Eq. (6) mixer with the rotor limits
    om, sat, _ = speeds_tuple_from_wrench(T_i, tau_B[0], tau_B[1], tau_B[2], cfg.kf, cfg.ktau,
                                          cfg.arm_l, cfg.omega_min, cfg.omega_max)
    return om, sat, u_W, T_i, tau_B, (fx0, fx1, fx2), (fxd0, fxd1, fxd2)
