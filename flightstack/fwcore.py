"""The firmware step's compiled core: one call per HIL_SENSOR, from the attitude estimate to the
hardware outputs.

:meth:`flightstack.firmware.Firmware.step` runs its stages (estimate, rotor model, observers,
bus intake, setpoint, position law, attitude law, outputs) as Python methods calling the
compiled laws; every call into a compiled function boxes and unboxes its NamedTuples, and the
glue between them (reshapes, small arrays, filterpy's predict) cost ~6 times the laws
themselves (docs/performance.md). Here the same stages after the attitude estimate run in one
compiled function, :func:`firmware_core_step`, on a :class:`CoreState` of preallocated arrays
that it updates in place. Python keeps the I/O, the autopilot's messages between steps, the
attitude source (HIL_STATE_QUATERNION or :class:`flightstack.estimator.AttitudeFilter`), the
GPS measurement update (filterpy), the bus intake (a dict of messages into the known tables)
and the logging.

The Python stages stay the reference: ``tests/test_fwcore.py`` flies both on the same inputs
and holds them equal, and the propagation :func:`kf_predict` equal to filterpy's
``KalmanFilter.predict`` to 1e-12.

Scalars and flags travel in two small arrays, indexed by the ``S_*`` and ``F_*`` constants.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flightstack.distributed import (
    LAW_SOLO,
    VehicleLawConfig,
    vehicle_attitude_step,
    vehicle_position_step,
)
from flightstack.euler import euler_rate_matrix, rotation_matrix, solve3
from flightstack.observers import (
    ForceObserverState,
    TorqueObserverState,
    force_observer_init,
    force_observer_step,
    torque_observer_init,
    torque_observer_step,
)
from flightstack.position_law import LeaderState
from mixers.airframe import PlantState, applied_wrench, tau_p_integrand

# --- CoreState.flags (int64): inputs set by the caller, outputs set by the step -------------
F_FIRST = 0        # first step of the flight: nominal dt, observers started, no propagation
F_GROUNDED = 1     # disarmed or idling in POSCTL: the observers restart instead of integrating
F_POSITION = 2     # the position law (and the bus) runs at this step
F_FORMATION = 3    # setpoint: the leader (1) or the mode's virtual leader, alone (0)
F_VMODE = 4        # virtual leader: VMODE_HOLD, VMODE_TAKEOFF, VMODE_LAND
F_HAS_LEADER = 5   # a FOLLOW_TARGET has been accepted (leader fields of scal hold it)
F_EST_GIVEN = 6    # p, v given by the caller (ground truth): no Kalman propagation
F_PREDICT = 7      # propagate the Kalman filter in this call
F_ARMED = 8
F_POSCTL = 9       # armed and idle on the ground
F_VALID = 10       # out: the rotor command was finite
F_POS_VALID = 11   # out: the position law's output was finite (the bus message's flag)
N_FLAGS = 12

VMODE_HOLD = 0
VMODE_TAKEOFF = 1
VMODE_LAND = 2

# --- CoreState.scal (float64) ---------------------------------------------------------------
S_T = 0            # step time, s
S_DT = 1           # step period, s (clamped by the caller)
S_KF_DT = 2        # the period the Kalman filter's F and Q are built for
S_ACCEL_VAR = 3    # Kalman acceleration noise variance, (m/s^2)^2
S_LPF_WN = 4       # observer output low-pass natural frequency, rad/s (0: none)
S_TAU_MOTOR = 5    # rotor model time constant, s
S_IN_ANY = 6       # position law switches (in / out)
S_IN_OBS = 7
S_SIGMA = 8        # out: sigma of the last position step
S_LAST_E = 9       # out: distance to this vehicle's slot (formation setpoint), m
S_THRUST = 10      # out: commanded thrust, N
S_REF_T = 11       # virtual leader: the mode's start time, s
S_TAKEOFF_ALT = 12  # TAKEOFF's altitude, m
S_LEADER_T = 13    # time of the last accepted FOLLOW_TARGET, s
S_LANDED_Z = 14    # a neighbour below this height and under S_LANDED_VZ rests on the ground
S_LANDED_VZ = 15
S_TAKEOFF_SPEED = 16
S_LAND_SPEED = 17
S_FAR = 18         # "far away" coordinate for a neighbour not avoided
N_SCAL = 19


class CoreState(NamedTuple):
    """The arrays :func:`firmware_core_step` reads and updates in place (one vehicle)."""

    flags: np.ndarray       # (N_FLAGS,) int64
    scal: np.ndarray        # (N_SCAL,)
    Theta: np.ndarray       # (3,) attitude estimate of this step (input)  # noqa: N815
    w_B: np.ndarray         # (3,) gyro, body FLU (input)  # noqa: N815
    f_B: np.ndarray         # (3,) specific force, body FLU (input)  # noqa: N815
    Theta_dot: np.ndarray   # (3,) out: W(Theta)^-1 w_B  # noqa: N815
    f_W: np.ndarray         # (3,) out: R_WB f_B  # noqa: N815
    p: np.ndarray           # (3,) position estimate (out; input when F_EST_GIVEN)
    v: np.ndarray           # (3,) velocity estimate
    omega_est: np.ndarray   # (4,) modelled rotor speeds
    omega_cmd: np.ndarray   # (4,) rotor speeds commanded last step (out: this step's)
    fo_x_a: np.ndarray      # (1, 3) force observer state (ForceObserverState's fields)
    fo_xe_hat: np.ndarray
    fo_xe_tilde: np.ndarray
    to_int33: np.ndarray    # (1, 3) torque observer state (TorqueObserverState's fields)
    to_J_a: np.ndarray  # noqa: N815
    to_theta_e: np.ndarray
    to_theta_e_hat: np.ndarray
    to_theta_e_tilde: np.ndarray
    tau_p_prev: np.ndarray  # (1, 3) the integrand of Eq. (33) at the last step
    d_hat: np.ndarray       # (3,) force disturbance estimate (low-passed when noisy)
    tau_d_hat: np.ndarray   # (3,) torque disturbance estimate
    p_known: np.ndarray     # (N, 3) what this vehicle knows of every vehicle (its row: out)
    v_known: np.ndarray     # (N, 3)
    r_all: np.ndarray       # (N, 3) published formation terms (its row: out)
    x_all: np.ndarray       # (N, 3)
    lost: np.ndarray        # (N,) 1.0 for a lost neighbour (sits on its slot)
    obs: np.ndarray         # (M, 7) sensed obstacles [x, y, z, r, vx, vy, vz]
    leader: np.ndarray      # (9,) last FOLLOW_TARGET: p (3), v (3), a (3)
    ref_p: np.ndarray       # (3,) the slot where the mode started (virtual leader)
    slide: np.ndarray       # (3,) Extension D's axis
    u_ff: np.ndarray        # (3,) the position law's force, held between position steps
    filt_x: np.ndarray      # (3,) attitude command filter
    filt_xd: np.ndarray
    out_state: np.ndarray   # (4,) last normalised output per rotor (paper order)
    controls: np.ndarray    # (4,) out: HIL_ACTUATOR_CONTROLS values
    out_norm: np.ndarray    # (4,) out: normalised outputs, channel order
    pwm_us: np.ndarray      # (4,) out: PWM, channel order
    order: np.ndarray       # (4,) int64: channel j <- paper rotor order[j] (ORDERINGS)
    Theta_d: np.ndarray     # (3,) out: attitude command used  # noqa: N815
    u_W: np.ndarray         # (3,) out: force demanded  # noqa: N815
    tau_B: np.ndarray       # (3,) out: body torque commanded  # noqa: N815
    sat: np.ndarray         # (4,) out: 1.0 where a rotor is at a limit


def kf_predict(x, P, a_W, dt, accel_var):  # noqa: N803 - frame suffix, filter symbol
    """The Kalman propagation of :class:`flightstack.estimator.PositionVelocityKF`, in place.

    ``x = F x + B a``, ``P = F P F^T + Q`` with ``F = [[I, dt I], [0, I]]``,
    ``B = [[dt^2/2 I], [dt I]]``, ``Q = B B^T accel_var``, on ``x`` (6, 1) and ``P`` (6, 6);
    a non-finite ``a_W`` propagates with zero input (the covariance still grows). F's and B's
    zeros and ones are applied exactly instead of multiplied, so the result equals filterpy's
    ``KalmanFilter.predict`` up to the rounding of its BLAS products (tests: 1e-12).
    """
    u0 = a_W[0]
    u1 = a_W[1]
    u2 = a_W[2]
    if not (math.isfinite(u0) and math.isfinite(u1) and math.isfinite(u2)):
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
    b = 0.5 * dt * dt
    u = (u0, u1, u2)
    for r in range(3):
        # x_p = x_p + dt x_v + dt^2/2 a;  x_v = x_v + dt a
        x[r, 0] = (x[r, 0] + dt * x[r + 3, 0]) + b * u[r]
        x[r + 3, 0] = x[r + 3, 0] + dt * u[r]
    # F P: rows 0-2 gain dt times rows 3-5
    for r in range(3):
        for c in range(6):
            P[r, c] = P[r, c] + dt * P[r + 3, c]
    # (F P) F^T: columns 0-2 gain dt times columns 3-5
    for r in range(6):
        for c in range(3):
            P[r, c] = P[r, c] + dt * P[r, c + 3]
    # + Q = B B^T accel_var (per axis: [[b^2, b dt], [b dt, dt^2]])
    for r in range(3):
        P[r, r] = P[r, r] + (b * b) * accel_var
        P[r, r + 3] = P[r, r + 3] + (b * dt) * accel_var
        P[r + 3, r] = P[r + 3, r] + (dt * b) * accel_var
        P[r + 3, r + 3] = P[r + 3, r + 3] + (dt * dt) * accel_var


def output_stage(out_state, omega_cmd, armed, omega_min, omega_max, pwm_min, pwm_max, spin_min,
                 expo, slew_rate, dt, out, pwm):
    """:func:`mixers.output.output_step` (O1-O5) per rotor, in place: the same operations in
    the same order (tests hold them equal), without its parameter checks (the parameter table
    validated the values when they were set)."""
    if not armed:
        for j in range(4):
            out_state[j] = 0.0
            out[j] = 0.0
            pwm[j] = pwm_min
        return
    s_min = omega_min * omega_min
    s_max = omega_max * omega_max
    kb = 1.0 - expo
    for j in range(4):
        w = omega_cmd[j]
        # O1: t = (w^2 - w_min^2) / (w_max^2 - w_min^2), clipped; non-finite -> idle
        t = (w * w - s_min) / (s_max - s_min)
        t = min(max(t, 0.0), 1.0) if math.isfinite(t) else 0.0
        # O2: c = 2 t / ((1-k) + sqrt((1-k)^2 + 4 k t))
        tc = min(max(t, 0.0), 1.0)
        den = kb + math.sqrt(kb * kb + 4.0 * expo * tc)
        c = 2.0 * tc / den if den > 0.0 else 0.0
        c = min(max(c, 0.0), 1.0)
        # O3: out = s_min + (1 - s_min) c
        o = spin_min + (1.0 - spin_min) * c
        o = min(max(o, spin_min), 1.0)
        if slew_rate > 0.0:
            prev = min(max(out_state[j], spin_min), 1.0)
            step = slew_rate * dt
            # O4: |out_k - out_{k-1}| <= r dt
            o = min(max(o, prev - step), prev + step)
        out_state[j] = o
        out[j] = o
        # O5: pwm = pwm_min + out (pwm_max - pwm_min)
        pwm[j] = pwm_min + min(max(o, 0.0), 1.0) * (pwm_max - pwm_min)


def _kinematics(st):
    """The estimate's kinematics: ``Theta_dot = W(Theta)^-1 w_B``, ``f_W = R_WB f_B``."""
    Theta_dot = solve3(euler_rate_matrix(st.Theta), st.w_B)  # noqa: N806
    R = rotation_matrix(st.Theta)  # noqa: N806
    for r in range(3):
        st.Theta_dot[r] = Theta_dot[r]
        st.f_W[r] = R[r, 0] * st.f_B[0] + R[r, 1] * st.f_B[1] + R[r, 2] * st.f_B[2]


def _predict(st, kf_x, kf_P, g):  # noqa: N803
    """:func:`kf_predict` on the kinematic acceleration ``a_W = f_W - g z_I``."""
    a_W = np.array([st.f_W[0], st.f_W[1], st.f_W[2] - g])  # noqa: N806
    kf_predict(kf_x, kf_P, a_W, st.scal[S_KF_DT], st.scal[S_ACCEL_VAR])


def kf_propagate(st, kf_x, kf_P, g):  # noqa: N803
    """The Kalman propagation of a step on its own (a step with a GPS fix: propagate, let
    filterpy correct, then :func:`firmware_core_step` without ``F_PREDICT``)."""
    _kinematics(st)
    _predict(st, kf_x, kf_P, g)


def _mode_setpoint(st, cfg):
    """The position law's setpoint (``Firmware.setpoint``): ``(p_apf, p_form, v_form, lead,
    law config)``. Formation: the leader extrapolated from the last FOLLOW_TARGET (or this
    vehicle's own slot when none came yet), lost neighbours on their slots. Otherwise alone
    behind the mode's virtual leader, neighbours resting on the ground not avoided."""
    i = cfg.i
    n = st.p_known.shape[0]
    sc = st.scal
    h = cfg.h
    if st.flags[F_FORMATION] != 0:
        if st.flags[F_HAS_LEADER] != 0:
            tau = sc[S_T] - sc[S_LEADER_T]
            lp = st.leader[0:3]
            lv = st.leader[3:6]
            la = st.leader[6:9]
            # constant-acceleration extrapolation of the last FOLLOW_TARGET
            p_t = lp + lv * tau + 0.5 * la * tau * tau
            v_t = lv + la * tau
            a_t = la.copy()
        else:
            p_t = st.p_known[i] - h[i]
            v_t = np.zeros(3)
            a_t = np.zeros(3)
        e = st.p - p_t - h[i]
        sc[S_LAST_E] = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        p_form = st.p_known
        v_form = st.v_known
        if st.lost.sum() > 0.0:
            p_form = st.p_known.copy()
            v_form = st.v_known.copy()
            for j in range(n):
                if st.lost[j] > 0.5:
                    p_form[j] = p_t + h[j]
                    v_form[j] = v_t
        return st.p_known, p_form, v_form, LeaderState(p_t, v_t, a_t), cfg
    p_apf = st.p_known.copy()
    for j in range(n):
        if j != i and st.p_known[j, 2] < sc[S_LANDED_Z] and \
                abs(st.v_known[j, 2]) < sc[S_LANDED_VZ]:
            for c in range(3):
                p_apf[j, c] = sc[S_FAR] * (2 + j)
    # the mode's virtual leader (Firmware._virtual_leader)
    ref = st.ref_p
    tau = sc[S_T] - sc[S_REF_T]
    v_t = np.zeros(3)
    p_v = ref.copy()
    vmode = st.flags[F_VMODE]
    if vmode == VMODE_TAKEOFF:
        z = min(sc[S_TAKEOFF_ALT], ref[2] + sc[S_TAKEOFF_SPEED] * tau)
        if ref[2] + sc[S_TAKEOFF_SPEED] * tau < sc[S_TAKEOFF_ALT]:
            v_t[2] = sc[S_TAKEOFF_SPEED]
        p_v[2] = z
    elif vmode == VMODE_LAND:
        z = max(0.0, ref[2] - sc[S_LAND_SPEED] * tau)
        if z > 0.0:
            v_t[2] = -sc[S_LAND_SPEED]
        p_v[2] = z
    p_t = p_v - h[i]
    a_t = np.zeros(3)
    # alone behind the virtual leader: the others on their slots (zero errors)
    p_form = np.empty((n, 3))
    v_form = np.empty((n, 3))
    for j in range(n):
        for c in range(3):
            p_form[j, c] = p_t[c] + h[j, c]
            v_form[j, c] = v_t[c]
    p_form[i] = st.p
    v_form[i] = st.v
    solo = VehicleLawConfig(cfg.i, LAW_SOLO, cfg.h, cfg.H, cfg.Hinv, cfg.mass, cfg.inertia,
                            cfg.g, cfg.psi_d, cfg.thrust_min, cfg.thrust_max, cfg.kf, cfg.ktau,
                            cfg.arm_l, cfg.omega_min, cfg.omega_max)
    return p_apf, p_form, v_form, LeaderState(p_t, v_t, a_t), solo


def firmware_core_step(st, kf_x, kf_P, plant, cfg, apf_p, fobs_p,  # noqa: N803
                       tobs_p, pos_p, att_p, saf_p, out_p):
    """One firmware step after the attitude estimate, in place on ``st`` (:class:`CoreState`).

    The stages of :meth:`flightstack.firmware.Firmware.step` in its order: Euler rates
    ``W(Theta)^-1 w_B`` and ``f_W = R_WB f_B``; the Kalman propagation (:func:`kf_predict` on
    filterpy's ``x`` (6, 1) and ``P`` (6, 6), when ``F_PREDICT``); the rotor model; the
    observers Eq. (27), Eq. (36) (low-passed when ``S_LPF_WN`` > 0; restarted at the first step
    or on the ground); at position steps the setpoint and the position law (Eq. (69) without
    ``-d_hat``, kept in ``u_ff`` and this vehicle's rows of the known tables); the attitude law
    (Eq. (46), (50), mixer); the HIL command as the wire carries it (float32) and the output
    stage. ``plant`` is this vehicle's :class:`~mixers.airframe.PlantParams` (N = 1), ``cfg``
    its :class:`~flightstack.distributed.VehicleLawConfig`, ``out_p`` the output stage's
    :class:`~mixers.output.OutputParams`.
    """
    fl = st.flags
    sc = st.scal
    first = fl[F_FIRST] != 0
    dt = sc[S_DT]
    i = cfg.i
    Theta = st.Theta  # noqa: N806
    _kinematics(st)
    if fl[F_EST_GIVEN] == 0:
        if fl[F_PREDICT] != 0:
            _predict(st, kf_x, kf_P, cfg.g)
        for r in range(3):
            st.p[r] = kf_x[r, 0]
            st.v[r] = kf_x[r + 3, 0]
    # --- rotor model: w_dot = (w_cmd - w) / tau_motor, exact over the period
    if not first:
        decay = math.exp(-dt / sc[S_TAU_MOTOR])
        for j in range(4):
            st.omega_est[j] = st.omega_cmd[j] + (st.omega_est[j] - st.omega_cmd[j]) * decay
    # --- observers, on the applied wrench of the modelled rotor speeds
    p1 = st.p.reshape(1, 3)
    v1 = st.v.reshape(1, 3)
    Th1 = Theta.reshape(1, 3)  # noqa: N806
    Thd1 = st.Theta_dot.reshape(1, 3)  # noqa: N806
    s1 = PlantState(p1, v1, Th1, Thd1, st.omega_est.reshape(1, 4))
    u_app, _thrust, _tau = applied_wrench(s1, plant)
    tau_p = tau_p_integrand(s1, plant)
    if first or fl[F_GROUNDED] != 0:
        z13 = np.zeros((1, 3))
        fo = force_observer_init(v1, z13)
        to = torque_observer_init(Th1, Thd1, plant.inertia, z13)
        for c in range(3):
            st.d_hat[c] = 0.0
            st.tau_d_hat[c] = 0.0
    else:
        # trapezoid of the Eq. (33) integrand over the period
        int_tau_p = 0.5 * dt * (st.tau_p_prev + tau_p)
        fo0 = ForceObserverState(st.fo_x_a, st.fo_xe_hat, st.fo_xe_tilde)
        to0 = TorqueObserverState(st.to_int33, st.to_J_a, st.to_theta_e, st.to_theta_e_hat,
                                  st.to_theta_e_tilde)
        fo, d1 = force_observer_step(fo0, v1, st.f_W.reshape(1, 3), u_app, plant.mass,
                                     plant.g, fobs_p, dt)
        to, q1 = torque_observer_step(to0, Th1, Thd1, int_tau_p, plant.inertia, tobs_p, dt)
        wn = sc[S_LPF_WN]
        if wn > 0.0:
            a = -math.expm1(-wn * dt)
            for c in range(3):
                # first-order low-pass: y += (1 - e^(-wn dt)) (x - y)
                st.d_hat[c] = st.d_hat[c] + a * (d1[0, c] - st.d_hat[c])
                st.tau_d_hat[c] = st.tau_d_hat[c] + a * (q1[0, c] - st.tau_d_hat[c])
        else:
            for c in range(3):
                st.d_hat[c] = d1[0, c]
                st.tau_d_hat[c] = q1[0, c]
    st.fo_x_a[:] = fo.x_a
    st.fo_xe_hat[:] = fo.xe_hat
    st.fo_xe_tilde[:] = fo.xe_tilde
    st.to_int33[:] = to.int33
    st.to_J_a[:] = to.J_a
    st.to_theta_e[:] = to.theta_e
    st.to_theta_e_hat[:] = to.theta_e_hat
    st.to_theta_e_tilde[:] = to.theta_e_tilde
    st.tau_p_prev[:] = tau_p
    # --- position law (position steps): this vehicle's estimate in its rows, the setpoint
    if fl[F_POSITION] != 0:
        st.p_known[i] = st.p
        st.v_known[i] = st.v
        p_apf, p_form, v_form, lead, law_cfg = _mode_setpoint(st, cfg)
        po = vehicle_position_step(p_apf, st.v_known, p_form, v_form, lead, st.obs,
                                   sc[S_IN_ANY], sc[S_IN_OBS], st.slide, st.r_all, st.x_all,
                                   law_cfg, apf_p, pos_p, saf_p)
        st.u_ff[:] = po.u_ff_W
        sc[S_IN_ANY] = float(po.in_any)
        sc[S_IN_OBS] = float(po.in_obs)
        st.slide[:] = po.slide_axis
        sc[S_SIGMA] = float(po.sigma)
        st.r_all[i] = po.r
        st.x_all[i] = po.x
        # NaN / inf anywhere make the sum non-finite
        fl[F_POS_VALID] = 1 if math.isfinite(po.u_ff_W.sum() + po.x.sum()) else 0
    # --- attitude law and mixer (the firmware's own law config)
    out = vehicle_attitude_step(st.u_ff, st.d_hat, Theta, st.Theta_dot, st.tau_d_hat,
                                st.filt_x, st.filt_xd, cfg, att_p, dt)
    st.filt_x[:] = out.filt_x
    st.filt_xd[:] = out.filt_xd
    st.Theta_d[:] = out.Theta_d
    st.u_W[:] = out.u_W
    st.tau_B[:] = out.tau_B
    sc[S_THRUST] = out.thrust
    for j in range(4):
        st.sat[j] = 1.0 if out.sat[j] else 0.0
    # --- outputs: the HIL command as sent (float32) and the speed it means
    om = out.omega_cmd
    valid = math.isfinite(om.sum())
    fl[F_VALID] = 1 if valid else 0
    armed = fl[F_ARMED] != 0
    w_min = cfg.omega_min
    w_max = cfg.omega_max
    for j in range(4):
        if armed and valid and fl[F_POSCTL] == 0:
            # c = (w - w_min) / (w_max - w_min), as float32 on the wire
            c = float(np.float32((om[j] - w_min) / (w_max - w_min)))
            st.controls[j] = c
            st.omega_cmd[j] = w_min + min(max(c, 0.0), 1.0) * (w_max - w_min)
        elif armed and valid:
            st.controls[j] = 0.0
            st.omega_cmd[j] = w_min + 0.0 * (w_max - w_min)
        else:
            st.controls[j] = 0.0
            st.omega_cmd[j] = 0.0
    o4 = np.empty(4)
    pw4 = np.empty(4)
    output_stage(st.out_state, st.omega_cmd, armed and valid, out_p.omega_min, out_p.omega_max,
                 out_p.pwm_min_us, out_p.pwm_max_us, out_p.spin_min, out_p.thrust_expo,
                 out_p.slew_rate, dt, o4, pw4)
    for j in range(4):
        # O6: channel j <- paper rotor order[j]
        st.out_norm[j] = o4[st.order[j]]
        st.pwm_us[j] = pw4[st.order[j]]
