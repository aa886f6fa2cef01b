"""The coupled chain of ``flightstack sim``: laws -> Eq. (46) -> Eq. (50) -> mixer -> plant.

Kernel-compatible (docs/architecture.md): numpy only, no clocks or I/O; compiled with numba by
:mod:`flightstack.sim`. One control step per ``dt_control``, the plant integrated with RK4 at
``dt_plant`` in between, the rotor commands held (zero-order hold), as firmware would do.

Per control step k, at time t_k with the plant in state x_k:

1. measurements (ideal sensors): position, velocity, attitude, Euler rates, specific force,
   rotor speeds (ESC telemetry) and the applied force and torque they produce;
2. observers Eq. (27) and Eq. (36) -> ``d_hat``, ``tau_d_hat``;
3. APF gradients and rates Eq. (16) from the vehicles', the leader's and the obstacle's positions;
4. sigma / q switches (Eq. (42), hysteresis in the engineered variant);
5. position law Eq. (69) -> ``u``;
6. per vehicle: tilt limit, Eq. (46) -> raw ``Theta_d``; command filter -> ``Theta_d``,
   its rate and acceleration; thrust ``T = ||u||`` (Eq. (7));
7. attitude law Eq. (50) -> ``tau_Theta``; ``tau_B = W^-T tau_Theta``;
8. mixer Eq. (6) with rotor limits -> rotor speed commands;
9. plant RK4 substeps to t_{k+1}; the integral of ``tau_Theta - p`` over the period is kept
   for the torque observer.
"""

from typing import NamedTuple

import numpy as np

from flightstack.apf import apf_distances, apf_gradient_rates, apf_gradients, apf_potential
from flightstack.attitude_law import (
    attitude_law,
    command_filter_step,
    desired_attitude,
    limit_tilt,
    wrap_pi,
)
from flightstack.distributed import (
    VehicleLawConfig,
    vehicle_attitude_step_tuple,
    vehicle_position_step_tuple,
)
from flightstack.euler import body_torque_from_euler
from flightstack.observers import (
    ForceObserverState,
    TorqueObserverState,
    force_observer_init,
    force_observer_step,
    torque_observer_init,
    torque_observer_step,
)
from flightstack.position_law import (
    FieldGradients,
    LeaderState,
    PositionOutput,
    field_membership,
    position_law,
)
from mixers.airframe import (  # noqa: F401 (initial_state, tau_p_integrand re-exported)
    PlantState,
    applied_wrench,
    initial_state,
    tau_p_integrand,
)
from mixers.allocation import speeds_from_wrench
from sitl.dynamics import plant_rk4_step, rk4_disturbance_rows, specific_force_W


class ChainConfig(NamedTuple):
    """Everything constant over a flight (arrays are per vehicle where the name says so)."""

    n_steps: int
    substeps: int
    log_every: int
    dt_control: float
    g: float
    h: np.ndarray          # (N, 3) formation offsets
    H: np.ndarray          # (N, N)
    Hinv: np.ndarray       # (N, N)
    mass: np.ndarray       # (N,)
    inertia: np.ndarray    # (N, 3)
    psi_d: float
    thrust_min: float      # N, per vehicle
    thrust_max: float      # N, per vehicle
    #: -1: the swarm-wide Eq. (69) with every state of this step (position_law, literal);
    #: 0 / 1: the distributed law (LAW_EXCHANGE / LAW_JACOBI of flightstack.distributed), each
    #: vehicle using the others' states and terms of the previous step, as the firmware does.
    law: int
    #: the position law (and the bus) run every ``pos_div`` control steps (distributed law only)
    pos_div: int
    kf: float
    ktau: float
    arm_l: float
    omega_min: float
    omega_max: float


class Trajectories(NamedTuple):
    """World signals precomputed on the time grids (by the caller, from scenario expressions)."""

    p_t: np.ndarray        # (K+1, 3) leader position at control instants
    v_t: np.ndarray        # (K+1, 3)
    a_t: np.ndarray        # (K+1, 3)
    obs: np.ndarray        # (K+1, M, 4) obstacle centres and radii at control instants
    d_half: np.ndarray     # (2 K S + 1, 3) disturbance force at half plant steps
    taud_half: np.ndarray  # (2 K S + 1, 3) disturbance torque at half plant steps


class Telemetry(NamedTuple):
    """Output buffers, one row per logged sample (filled in place by :func:`fly`)."""

    t: np.ndarray
    p_W: np.ndarray
    v_W: np.ndarray
    Theta: np.ndarray
    Theta_d: np.ndarray
    u_W: np.ndarray
    u_applied_W: np.ndarray
    thrust: np.ndarray
    tau_B: np.ndarray
    tau_applied_B: np.ndarray
    omega: np.ndarray
    omega_cmd: np.ndarray
    rotor_sat: np.ndarray
    d_W: np.ndarray
    d_hat_W: np.ndarray
    tau_d: np.ndarray
    tau_d_hat: np.ndarray
    U: np.ndarray
    p_t: np.ndarray
    v_t: np.ndarray
    p_o: np.ndarray
    e_form_W: np.ndarray
    e_form: np.ndarray
    e_psi: np.ndarray
    dist_uav: np.ndarray
    dist_leader: np.ndarray
    dist_obstacle: np.ndarray
    sigma: np.ndarray


class FlightCarry(NamedTuple):
    """What a flight carries from one control step to the next (the loop state of
    :func:`fly_steps`): a flight flown in pieces is the flight flown at once, bit for bit."""

    k: int                   # the next control step
    n_log: int               # samples logged so far
    state: PlantState
    fobs: ForceObserverState
    tobs: TorqueObserverState
    filt_x: np.ndarray       # (N, 3) command filter state
    filt_xd: np.ndarray      # (N, 3)
    in_any: np.ndarray       # (N,) field switches
    in_obs: np.ndarray       # (N,)
    slide: np.ndarray        # (N, 3)
    int_tau_p: np.ndarray    # (N, 3) integral of tau_Theta - p over the last period
    omega_cmd: np.ndarray    # (N, 4) rotor commands, held over the period
    sat: np.ndarray          # (N, 4)
    Theta_d: np.ndarray      # (N, 3)
    tau_B: np.ndarray        # (N, 3)
    thrust: np.ndarray       # (N,)
    p_prev: np.ndarray       # (N, 3) what the bus carried at the last position step
    v_prev: np.ndarray       # (N, 3)
    r_prev: np.ndarray       # (N, 3)
    x_prev: np.ndarray       # (N, 3)
    u_ff: np.ndarray         # (N, 3) position-step outputs, held between position steps
    u_W: np.ndarray          # (N, 3)
    sigma: np.ndarray        # (N,)
    e_w: np.ndarray          # (N, 3)
    r_new: np.ndarray        # (N, 3)
    x_new: np.ndarray        # (N, 3)


def fly(state, cfg, traj, plant, apf_p, fobs_p, tobs_p, pos_p, att_p, saf_p, kf, ktau, arm_l,
        tel):
    """Fly the whole scenario from plant ``state``; fill ``tel``; return the final plant state.

    Returns ``(state, n_logged, ok)``; ``ok`` is False when a non-finite value appeared (the
    flight stops there, everything logged so far is kept).
    """
    carry, ok = fly_steps(fly_start(state, cfg), cfg.n_steps + 1, cfg, traj, plant, apf_p,
                          fobs_p, tobs_p, pos_p, att_p, saf_p, kf, ktau, arm_l, tel)
    return carry.state, carry.n_log, ok


def fly_start(state, cfg):
    """The :class:`FlightCarry` of a flight from plant ``state``, before its first step."""
    n = state.p_W.shape[0]
    fobs = force_observer_init(state.v_W, np.zeros((n, 3)))
    tobs = torque_observer_init(state.Theta, state.Theta_dot, cfg.inertia, np.zeros((n, 3)))
    filt_x = np.zeros((n, 3))
    for i in range(n):
        filt_x[i] = state.Theta[i]
        filt_x[i, 2] = cfg.psi_d
    # what the bus carried at step k-1 (before the first step: the start, at rest)
    return FlightCarry(0, 0, state, fobs, tobs, filt_x, np.zeros((n, 3)), np.zeros(n),
                       np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3)), state.omega.copy(),
                       np.zeros((n, 4), dtype=np.bool_), np.zeros((n, 3)), np.zeros((n, 3)),
                       np.zeros(n), state.p_W.copy(), np.zeros((n, 3)), np.zeros((n, 3)),
                       np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.ones(n),
                       np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)))


def fly_steps(carry, k_end, cfg, traj, plant, apf_p, fobs_p, tobs_p, pos_p, att_p, saf_p, kf,
              ktau, arm_l, tel):
    """Fly the control steps ``carry.k .. k_end - 1`` (at most to the flight's last step
    ``cfg.n_steps``); fill ``tel``; return ``(carry, ok)``.

    The returned carry's ``k`` is where the next call goes on; the flight is over when it
    exceeds ``cfg.n_steps`` or when ``ok`` is False (a non-finite value appeared: the flight
    stops there, everything logged so far is kept).
    """
    n = carry.state.p_W.shape[0]
    npairs = n * (n - 1) // 2
    dt = cfg.dt_control
    hp = dt / cfg.substeps
    state = carry.state
    fobs = carry.fobs
    tobs = carry.tobs
    filt_x = carry.filt_x
    filt_xd = carry.filt_xd
    in_any = carry.in_any
    in_obs = carry.in_obs
    slide = carry.slide
    int_tau_p = carry.int_tau_p
    omega_cmd = carry.omega_cmd
    sat = carry.sat
    Theta_d_all = carry.Theta_d
    tau_B_cmd = carry.tau_B
    thrust_cmd = carry.thrust
    n_log = carry.n_log
    ok = True
    p_prev = carry.p_prev
    v_prev = carry.v_prev
    r_prev = carry.r_prev
    x_prev = carry.x_prev
    u_ff = carry.u_ff
    u_all = carry.u_W
    sig_all = carry.sigma
    e_all = carry.e_w
    r_new = carry.r_new
    x_new = carry.x_new
    # disturbance work buffers of the plant substeps (filled per substep, read-only downstream)
    work = np.empty((6, n, 3))
    d0, dm, d1, q0, qm, q1 = work[0], work[1], work[2], work[3], work[4], work[5]
    p_known = np.empty((n, 3))
    v_known = np.empty((n, 3))
    d_W = np.empty((n, 3))
    k_stop = min(k_end, cfg.n_steps + 1)
    for k in range(carry.k, k_stop):
        t = k * dt
        base = 2 * k * cfg.substeps
        d_now = traj.d_half[base]
        taud_now = traj.taud_half[base]
        for i in range(n):   # (d_W: one buffer, refilled; the log copies it)
            d_W[i] = d_now
        # 1. measurements
        u_app, T_app, tauB_app = applied_wrench(state, plant)
        f_W = specific_force_W(state, d_W, plant)
        # 2. observers
        if k == 0:
            d_hat = np.zeros((n, 3))
            tau_d_hat = np.zeros((n, 3))
        else:
            fobs, d_hat = force_observer_step(fobs, state.v_W, f_W, u_app, cfg.mass, cfg.g,
                                              fobs_p, dt)
            tobs, tau_d_hat = torque_observer_step(tobs, state.Theta, state.Theta_dot,
                                                   int_tau_p, cfg.inertia, tobs_p, dt)
        # 3. APF
        p_t = traj.p_t[k]
        v_t = traj.v_t[k]
        a_t = traj.a_t[k]
        obs = traj.obs[k]
        if cfg.law >= 0:
            # (each vehicle's position step computes its own rows of the fields)
            # 4.-8. per vehicle, from the others' states and terms of the previous bus step
            new_pos = k % cfg.pos_div == 0
            for i in range(n):
                vcfg = VehicleLawConfig(i, cfg.law, cfg.h, cfg.H, cfg.Hinv, cfg.mass[i],
                                        cfg.inertia[i], cfg.g, cfg.psi_d, cfg.thrust_min,
                                        cfg.thrust_max, cfg.kf, cfg.ktau, cfg.arm_l,
                                        cfg.omega_min, cfg.omega_max)
                if new_pos:
                    # what vehicle i knows: the bus's states, its own fresh (the position
                    # step only reads them: one buffer refilled per vehicle)
                    p_known[:] = p_prev
                    v_known[:] = v_prev
                    p_known[i] = state.p_W[i]
                    v_known[i] = state.v_W[i]
                    # (the position step's tuple twin: its outputs written into the rows)
                    u_i, ia_i, io_i, r_i, x_i, ew_i, sg_i, _, _, sl_i = (
                        vehicle_position_step_tuple(p_known, v_known, p_known, v_known,
                                                    LeaderState(p_t, v_t, a_t), obs, in_any[i],
                                                    in_obs[i], slide[i], r_prev, x_prev, vcfg,
                                                    apf_p, pos_p, saf_p))
                    for c in range(3):
                        u_ff[i, c] = u_i[c]
                        slide[i, c] = sl_i[c]
                        e_all[i, c] = ew_i[c]
                        r_new[i, c] = r_i[c]
                        x_new[i, c] = x_i[c]
                    in_any[i] = ia_i
                    in_obs[i] = io_i
                    sig_all[i] = sg_i
                # (the attitude step's tuple twin: its outputs written into the rows, no
                # array per output; Theta_d is the filter state it was given)
                om, sat_i, u_i, T_i, tau_i, fx, fxd = vehicle_attitude_step_tuple(
                    u_ff[i], d_hat[i], state.Theta[i], state.Theta_dot[i], tau_d_hat[i],
                    filt_x[i], filt_xd[i], vcfg, att_p, dt)
                for c in range(4):
                    omega_cmd[i, c] = om[c]
                    sat[i, c] = sat_i[c]
                for c in range(3):
                    Theta_d_all[i, c] = filt_x[i, c]
                    tau_B_cmd[i, c] = tau_i[c]
                    filt_x[i, c] = fx[c]
                    filt_xd[i, c] = fxd[c]
                    u_all[i, c] = u_i[c]
                thrust_cmd[i] = T_i
            if new_pos:
                # the bus step's states and terms, refilled (the carry's own buffers)
                p_prev[:] = state.p_W
                v_prev[:] = state.v_W
                r_prev[:] = r_new
                x_prev[:] = x_new
            pos = PositionOutput(u_all, u_all, e_all, e_all, sig_all, in_obs, u_all)
        else:
            # the swarm's fields, Eq. (16)
            zero3 = np.zeros(3)
            gF, gT, gO = apf_gradients(state.p_W, p_t, obs, apf_p)
            dgF, dgT, dgO = apf_gradient_rates(state.p_W, state.v_W, p_t, v_t, obs, zero3,
                                               apf_p)
            d_uav, d_lead, d_obs = apf_distances(state.p_W, p_t, obs)
            # 4. switches
            in_any, in_obs = field_membership(d_uav, d_lead, d_obs, apf_p.delta_uav,
                                              apf_p.delta_leader, apf_p.delta_obs,
                                              in_any, in_obs, pos_p.hysteresis)
            # 5. position law
            pos = position_law(state.p_W, state.v_W, LeaderState(p_t, v_t, a_t), cfg.h, cfg.H,
                               cfg.Hinv, cfg.mass, cfg.g, d_hat,
                               FieldGradients(gF, gT, gO, dgF, dgT, dgO), in_any, in_obs,
                               pos_p)
            for i in range(n):
                # 6. Eq. (46) with the tilt limit, command filter, thrust (Eq. (7): u = R [0 0 T])
                Ua = limit_tilt(pos.u_W[i] / cfg.mass[i], att_p.tilt_max, att_p.ua3_min)
                Th_raw = desired_attitude(Ua, cfg.psi_d)
                # unwrap the yaw command next to the filter state
                Th_raw[2] = filt_x[i, 2] + wrap_pi(Th_raw[2] - filt_x[i, 2])
                fx, fxd, fxdd = command_filter_step(filt_x[i], filt_xd[i], Th_raw, att_p.wn, dt)
                T_i = cfg.mass[i] * np.sqrt(Ua[0] ** 2 + Ua[1] ** 2 + Ua[2] ** 2)
                T_i = min(max(T_i, cfg.thrust_min), cfg.thrust_max)
                # 7. attitude law, generalised -> body torque
                tau_Th, _ = attitude_law(state.Theta[i], state.Theta_dot[i], filt_x[i], filt_xd[i],
                                         fxdd, cfg.inertia[i], tau_d_hat[i], att_p)
                tau_B = body_torque_from_euler(state.Theta[i], tau_Th)
                # 8. mixer Eq. (6)
                wrench = np.array([T_i, tau_B[0], tau_B[1], tau_B[2]])
                om, sat_i, _ = speeds_from_wrench(wrench, kf, ktau, arm_l,
                                                  plant.omega_min, plant.omega_max)
                omega_cmd[i] = om
                sat[i] = sat_i
                Theta_d_all[i] = filt_x[i]
                tau_B_cmd[i] = tau_B
                thrust_cmd[i] = T_i
                filt_x[i] = fx
                filt_xd[i] = fxd
        # log (state at t_k and the commands computed from it)
        if k % cfg.log_every == 0 and n_log < tel.t.shape[0]:
            if cfg.law >= 0:
                # the distances only the log reads on the distributed law's path
                d_uav, d_lead, d_obs = apf_distances(state.p_W, p_t, obs)
            j = n_log
            tel.t[j] = t
            tel.p_W[j] = state.p_W
            tel.v_W[j] = state.v_W
            tel.Theta[j] = state.Theta
            tel.Theta_d[j] = Theta_d_all
            tel.u_W[j] = pos.u_W
            tel.u_applied_W[j] = u_app
            tel.thrust[j] = T_app
            tel.tau_B[j] = tau_B_cmd
            tel.tau_applied_B[j] = tauB_app
            tel.omega[j] = state.omega
            tel.omega_cmd[j] = omega_cmd
            tel.rotor_sat[j] = sat
            tel.d_W[j] = d_W
            tel.d_hat_W[j] = d_hat
            for i in range(n):
                tel.tau_d[j, i] = taud_now
                tel.e_psi[j, i] = wrap_pi(state.Theta[i, 2] - cfg.psi_d)
                tel.e_form_W[j, i] = pos.e_w[i]
                tel.e_form[j, i] = np.sqrt(pos.e_w[i, 0] ** 2 + pos.e_w[i, 1] ** 2
                                           + pos.e_w[i, 2] ** 2)
                tel.dist_leader[j, i] = d_lead[i]
                tel.dist_obstacle[j, i] = d_obs[i]
                tel.sigma[j, i] = pos.sigma[i]
            tel.tau_d_hat[j] = tau_d_hat
            tel.U[j] = apf_potential(state.p_W, p_t, obs, apf_p)
            tel.p_t[j] = p_t
            tel.v_t[j] = v_t
            for m in range(obs.shape[0]):
                tel.p_o[j, m] = obs[m, :3]
            c = 0
            for i in range(n):
                for m in range(i + 1, n):
                    if c < npairs:
                        tel.dist_uav[j, c] = d_uav[i, m]
                    c += 1
            n_log += 1
        if not np.all(np.isfinite(state.p_W)) or not np.all(np.isfinite(omega_cmd)):
            ok = False
            break
        if k == cfg.n_steps:
            break
        # 9. plant substeps, rotor commands held; integral of tau_Theta - p (trapezoid)
        int_tau_p = np.zeros((n, 3))
        f_prev = tau_p_integrand(state, plant)
        for sstep in range(cfg.substeps):
            # d0 .. q1: rows of the work buffer allocated once before the loop, refilled here
            # (plant_rk4_step only reads them)
            rk4_disturbance_rows(work, traj.d_half, traj.taud_half, base + 2 * sstep)
            state = plant_rk4_step(state, omega_cmd, d0, dm, d1, q0, qm, q1, plant, hp)
            f_next = tau_p_integrand(state, plant)
            for i in range(n):
                for a in range(3):
                    # int += h/2 (f_prev + f_next)   (in place: int_tau_p is this step's own)
                    int_tau_p[i, a] = int_tau_p[i, a] + 0.5 * hp * (f_prev[i, a] + f_next[i, a])
            f_prev = f_next
    after = FlightCarry(k_stop, n_log, state, fobs, tobs, filt_x, filt_xd, in_any, in_obs,
                        slide, int_tau_p, omega_cmd, sat, Theta_d_all, tau_B_cmd, thrust_cmd,
                        p_prev, v_prev, r_prev, x_prev, u_ff, u_all, sig_all, e_all, r_new,
                        x_new)
    return after, ok
