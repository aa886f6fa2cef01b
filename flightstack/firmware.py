"""One vehicle's firmware step: estimator -> observers -> distributed law -> mixer -> actuators.

No I/O and no clock (STYLE.md 1, 10): :class:`VehicleCore` takes the HIL link's bytes and the
neighbours' bus messages and returns the bytes to send and the message to publish.
:mod:`flightstack.vehicle` moves them over TCP and Zenoh; :mod:`flightstack.replay` in memory.
Both run this code, so ``run`` and the replay agree sample for sample.

Per HIL_SENSOR (time ``t_k`` from its ``time_usec``; ``dt`` from consecutive stamps, clamped to
[0.2, 20] ms as PX4 does), :meth:`Firmware.step` runs these stages, each a method that can be
driven alone:

1. ``estimate`` -> :class:`Estimate`: attitude from HIL_STATE_QUATERNION's quaternion
   (``firmware.attitude = "truth"``) or the gyro/accelerometer/magnetometer filter; Euler rates
   from the gyro, ``W(Theta)^-1 w_B``; position/velocity from the filterpy KF (accelerometer
   predict, GPS update) or ground truth;
2. ``rotor_model``: a first-order model of the commanded speeds (the vehicle file's motor time
   constant) -- the applied force and torque the observers need (no ESC telemetry in HIL);
3. ``observe`` -> :class:`Disturbance`: observers Eq. (27), Eq. (36) (low-passed when the
   sensors are noisy; restarted on the ground);
4. every ``firmware.position_divider`` steps: ``take_neighbours`` (neighbour states and terms
   of the previous bus step, link states), ``setpoint`` -> :class:`Setpoint` (the mode's:
   the leader in FORMATION, a virtual leader in HOLD, TAKEOFF, LAND), ``position_control``
   (:func:`flightstack.distributed.vehicle_position_step`, pure) and ``commit_position`` (the
   law's state kept, the bus message built);
5. every step ``attitude_control`` (:func:`flightstack.distributed.vehicle_attitude_step`:
   Eq. (46), (50), mixer; pure);
6. ``outputs``: rotor speeds -> normalised HIL_ACTUATOR_CONTROLS and the output stage (PWM);
   ``update_status`` (what the autopilot reports, landing); ``log_sample``.

In flight the stages after the attitude estimate run as one compiled call,
:func:`flightstack.fwcore.firmware_core_step`, on preallocated arrays (``Firmware.core``) that
the stages' attributes share: Python keeps the attitude source, the GPS update (filterpy), the
bus intake, the mode's inputs, the bus message, the status and the log (`Firmware._step_core`).
``Firmware(..., stages=True)`` runs the stage methods instead: the reference the core is tested
against (tests/test_fwcore.py: equal to rounding). The compiled call is numba's (``kern``
compiled) or the same function built ahead of time (:mod:`flightstack.aot`, ``core_module``,
or with ``kern=None`` the one cached for the core's argument types): bit for bit the same
(tests/test_aot.py), and loaded without numba.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from comms.busframe import FLAG_IN_FIELD, FLAG_VALID, NeighbourState
from comms.frames import LocalTangent
from comms.hil import (
    ActuatorEncoder,
    GpsMsg,
    HilDecoder,
    ImuMsg,
    LeaderMsg,
    ObstacleMsg,
    TruthMsg,
    hil_command_as_sent,
    speed_from_hil_command,
)
from flightstack import aot
from flightstack import fwcore as fc
from flightstack.autopilot import ON_GROUND_VZ_M_S, ON_GROUND_Z_M, Autopilot, Mode, Snapshot
from flightstack.chunklog import BoundedEvents, ChunkedLog
from flightstack.distributed import (
    LAW_EXCHANGE,
    LAW_JACOBI,
    LAW_SOLO,
    AttitudeStepOutput,
    PositionStepOutput,
    VehicleLawConfig,
)
from flightstack.errors import ConfigError
from flightstack.estimator import AttitudeFilter, PositionVelocityKF
from flightstack.kernels import Kernel, entry_point, firmware_kernel
from flightstack.observers import ForceObserverState, TorqueObserverState
from flightstack.params import param_specs
from flightstack.paramtable import ParamTable
from flightstack.position_law import LeaderState
from flightstack.setup import vehicle_setup
from mixers.airframe import PlantParams, PlantState
from mixers.output import (
    ORDERINGS,
    OutputParams,
    OutputState,
    initial_output_state,
    output_step,
    reorder,
)
from mixers.vehicle import MAG_FIELD_W, load_sensors

#: dt clamp from sensor timestamps, s (PX4 clamps its controllers' dt to 0.2-20 ms).
DT_MIN_S = 0.0002
DT_MAX_S = 0.02
#: Obstacle position used when none is sensed: far beyond every sensing radius.
NO_OBSTACLE_W = np.array([1.0e6, 1.0e6, 1.0e6])
#: Baseline of the differenced obstacle velocity, s; a gap in the fixes longer than the stale
#: time restarts it
OBSTACLE_VEL_BASE_S = 0.1
OBSTACLE_VEL_STALE_S = 0.5

#: Per-vehicle channels the firmware records at every telemetry sample.
FIRMWARE_FIELDS = ("t", "Theta_d", "u_W", "thrust_cmd", "tau_B", "omega_cmd", "rotor_sat",
                   "d_hat_W", "tau_d_hat", "sigma", "p_hat_W", "v_hat_W", "Theta_hat", "x_term",
                   "pwm_us", "out_norm", "armed", "mode")
#: Attributes the stages use that are the compiled core's arrays (see `Firmware._make_core`).
_CORE_SHARED = ("omega_est", "omega_cmd", "d_hat", "tau_d_hat", "p_known", "v_known", "r_all",
                "x_all", "obs", "slide", "u_ff", "filt_x", "filt_xd", "out_norm", "pwm_us")
#: Mode speeds: LAND descent and TAKEOFF climb of the virtual leader, m/s.
LAND_SPEED = 0.5
TAKEOFF_SPEED = 1.0
#: LAND ends (disarm) below this height above z = 0 (m) and under this climb rate (m/s).
LANDED_Z = ON_GROUND_Z_M
LANDED_VZ = ON_GROUND_VZ_M_S
MOTOR_FRAMES = ("paper", "px4_plus", "ardupilot_plus")
#: A neighbour whose newest bus message is more than this many bus periods old (the normal
#: lockstep lag is 1) is **stale**: its last position is extrapolated with its last velocity.
STALE_PERIODS = 3
#: Extrapolation bound [s]: a neighbour stale for longer is **lost**: its position is frozen
#: where the extrapolation ended (velocity 0) for the APF, and the formation term puts it on its
#: slot behind the leader with its published terms taken as zero (as LAW_SOLO does).
EXTRAPOLATE_S = 0.5
#: ``Firmware.link_events`` keeps the first and the last this many link transitions (a link
#: flapping all flight must not grow the vehicle's memory; the counts stay exact)
LINK_EVENTS_KEPT = 100


def link_state(age_periods: int, period_s: float) -> str:
    """How the firmware treats a neighbour whose newest message is ``age_periods`` bus periods
    old (1 = the previous step, the lockstep normal): "fresh" up to `STALE_PERIODS`, then
    "stale" while the extrapolation span ``(age - 1) * period_s`` is within `EXTRAPOLATE_S`,
    then "lost"."""
    if age_periods <= STALE_PERIODS:
        return "fresh"
    if age_periods - 1 <= int(round(EXTRAPOLATE_S / period_s)):
        return "stale"
    return "lost"


@dataclass
class StepOut:
    """What one firmware step produces."""

    actuator_bytes: bytes
    publish: NeighbourState | None
    controls: np.ndarray    # HIL_ACTUATOR_CONTROLS motors 0..3 (speed-linear, [0, 1])


class Estimate(NamedTuple):
    """The estimation stage's result: one step's frozen input to the stages after it (a
    NamedTuple, not a frozen dataclass: built every step, and a frozen dataclass's __init__
    costs a few microseconds more)."""

    t: float                # s, the HIL_SENSOR stamp
    dt: float               # s, the step's period (clamped to [DT_MIN_S, DT_MAX_S])
    first: bool             # the first step (no earlier stamp)
    Theta: np.ndarray       # (3,) Euler angles, rad
    Theta_dot: np.ndarray   # (3,) Euler rates W(Theta)^-1 w_B, rad/s
    w_B: np.ndarray         # (3,) the gyro's body rate, rad/s
    f_W: np.ndarray         # (3,) specific force in the world frame, m/s^2
    p_W: np.ndarray         # (3,) position, m
    v_W: np.ndarray         # (3,) velocity, m/s


class Disturbance(NamedTuple):
    """The observers' estimates: force Eq. (27) (world) and torque Eq. (36)."""

    d_hat: np.ndarray       # (3,) N
    tau_d_hat: np.ndarray   # (3,) N m


class Setpoint(NamedTuple):
    """The position law's inputs of one position step, as the mode sets them."""

    p_apf: np.ndarray       # (N, 3) the positions the potential field avoids
    v_apf: np.ndarray       # (N, 3) the velocities known
    p_form: np.ndarray      # (N, 3) the states of the formation term
    v_form: np.ndarray
    p_t: np.ndarray         # (3,) target (the leader or the mode's virtual leader)
    v_t: np.ndarray
    a_t: np.ndarray
    vcfg: VehicleLawConfig  # the law (LAW_SOLO in the solo modes)


@dataclass
class LoopCounters:
    """Link and bus health counters of one vehicle (reported in its log and metrics)."""

    steps: int = 0
    neighbour_missing: int = 0
    leader_missing: int = 0
    neighbour_stale: int = 0    # neighbour-steps flown on extrapolated data
    neighbour_lost: int = 0     # neighbour-steps flown with the neighbour on its slot


def _is_compiled(kern: Kernel) -> bool:
    """True when ``kern``'s functions are numba dispatchers (not the plain Python ones)."""
    return hasattr(kern.firmware_core_step, "overloads")


class Firmware(ChunkedLog):
    """Controller state of vehicle ``vehicle_id`` and its step (see the module docstring)."""

    def __init__(self, scn, vehicle_id: int, kern: Kernel | None, *, noise: bool,
                 duration_s: float | None = None, stages: bool = False,
                 core_module: aot.CoreModule | None = None) -> None:
        built = vehicle_setup(scn, duration_s=duration_s)
        cfg = built   # the vehicle and grid fields (mass, inertia, g, dt_control, ...)
        state0, plant, apf, afr, n_log = (built.state0, built.plant, built.apf, built.airframe,
                                          built.n_log)
        fobs_p, tobs_p, pos_p, att_p = built.fobs, built.tobs, built.pos, built.att
        self.saf_p = built.saf
        if built.info["variant"] != "engineered":
            raise ConfigError(scn.path, "scenario.variant", built.info["variant"],
                              "the firmware flies the engineered variant only (the literal "
                              "variant is `flightstack sim --variant literal`)")
        i = vehicle_id
        n = state0.p_W.shape[0]
        if not 0 <= i < n:
            raise ConfigError("--id", "id", i, f"must be in 0..{n - 1} for this scenario")
        fw = scn.firmware
        self.i, self.n, self._kern = i, n, kern
        # noisy sensors (the caller knows what feeds this vehicle): observers low-passed
        self.noise = bool(noise)
        self.fw = fw
        self.g = cfg.g
        self.g_W = np.array([0.0, 0.0, cfg.g])   # gravity, world (z up)
        self.mass = float(cfg.mass[i])
        self.dt_nominal = cfg.dt_control
        self.log_every = cfg.log_every
        self.n_log = n_log
        self.tau_motor = plant.tau_motor
        self.omega_min, self.omega_max = plant.omega_min, plant.omega_max
        law = LAW_JACOBI if fw.law == "jacobi" else LAW_EXCHANGE
        self.vcfg = VehicleLawConfig(i, law, cfg.h, cfg.H, cfg.Hinv, self.mass,
                                     cfg.inertia[i].copy(), cfg.g, cfg.psi_d, cfg.thrust_min,
                                     cfg.thrust_max, afr[0], afr[1], afr[2], plant.omega_min,
                                     plant.omega_max)
        self.plant1 = PlantParams(cfg.mass[i:i + 1].copy(), cfg.inertia[i:i + 1].copy(),
                                  plant.g, plant.kf, plant.ktau, plant.arm_l, plant.tau_motor,
                                  plant.omega_min, plant.omega_max)
        self.apf, self.fobs_p, self.tobs_p, self.pos_p, self.att_p = (apf, fobs_p, tobs_p,
                                                                      pos_p, att_p)
        # What the vehicle knows before any bus message: the scenario's start (at rest).
        self.p_known = state0.p_W.copy()
        self.v_known = np.zeros((n, 3))
        self.r_all = np.zeros((n, 3))
        self.x_all = np.zeros((n, 3))
        sens = load_sensors(scn.vehicle_file)
        self.kf = PositionVelocityKF(state0.p_W[i], np.zeros(3),
                                     max(sens.accel_noise_std, 1e-3),
                                     max(sens.gps_pos_std, 1e-3), max(sens.gps_vel_std, 1e-3))
        self.att_filter = AttitudeFilter(state0.Theta[i], mag_ref_W=MAG_FIELD_W, g=cfg.g)
        self.filt_x = state0.Theta[i].copy()
        self.filt_x[2] = cfg.psi_d
        self.filt_xd = np.zeros(3)
        self.in_any = 0.0
        self.in_obs = 0.0
        self.slide = np.zeros(3)
        self.omega_est = state0.omega[i].copy()
        self.omega_cmd = state0.omega[i].copy()
        self.fobs = None
        self.tobs = None
        self.tau_p_prev = None
        self.d_hat = np.zeros(3)
        self.tau_d_hat = np.zeros(3)
        self.t_prev_usec: int | None = None
        self.k = 0
        self.truth: TruthMsg | None = None
        self.leader: LeaderMsg | None = None
        # the obstacles the vehicle has sensed (rows [x, y, z, radius, vx, vy, vz]; the scenario
        # gives the radius of each obstacle id, OBSTACLE_DISTANCE_3D its centre, the velocity
        # is differenced over fixes >= OBSTACLE_VEL_BASE_S apart); unseen ones far away, at rest
        self.obs = np.zeros((len(scn.obstacles), 7))
        for m, ob in enumerate(scn.obstacles):
            self.obs[m, :3] = NO_OBSTACLE_W
            self.obs[m, 3] = ob.radius_m
        self.obstacle_t = np.full(len(scn.obstacles), -1.0)
        #: per obstacle, the fix its velocity is differenced from (time, centre)
        self.obstacle_ref_t = np.full(len(scn.obstacles), -1.0)
        self.obstacle_ref_p = np.zeros((len(scn.obstacles), 3))
        self.gps_pending: GpsMsg | None = None
        self.counters = LoopCounters()
        #: per neighbour: "fresh" | "stale" | "lost", and the transitions as events (bounded:
        #: the first and last `LINK_EVENTS_KEPT`, counted per new state)
        self.link_state: dict[int, str] = {}
        self.link_events = BoundedEvents(LINK_EVENTS_KEPT)
        shapes = {"t": (n_log,), "thrust_cmd": (n_log,), "sigma": (n_log,),
                  "omega_cmd": (n_log, 4), "rotor_sat": (n_log, 4), "pwm_us": (n_log, 4),
                  "out_norm": (n_log, 4), "armed": (n_log,), "mode": (n_log,)}
        self.log = {k: np.zeros(shapes.get(k, (n_log, 3))) for k in FIRMWARE_FIELDS}
        self.n_logged = 0      # samples in self.log (since the last flush to the record sink)
        self.n_recorded = 0    # samples recorded in all
        self.sink = None
        lpf = fw.observer_lpf_wn if self.noise else 0.0
        self.lpf_wn = lpf
        self.pos_div = fw.position_divider
        self.u_ff = np.zeros(3)
        self.sigma = 1.0
        # parameters (one table: MAVLink, docs, and what the laws use)
        self.params = ParamTable(param_specs(scn))
        self._params_version = -1
        self.thrust_max_rotors = 4.0 * plant.kf * plant.omega_max ** 2
        self.pwm_min = float(scn.airframe.pwm_min_us)
        self.out_state = initial_output_state()
        self.out_p: OutputParams | None = None
        self.motor_frame = "paper"
        self._apply_params()
        # arming and modes (the autopilot sets them; see flightstack.autopilot)
        self.armed = bool(fw.arm_at_start)
        self.mode = Mode.FORMATION
        self.ref_p: np.ndarray | None = None
        self.ref_t = 0.0
        self.takeoff_alt = 2.0
        self.landed = False
        self.out_norm = np.zeros(4)
        self.pwm_us = np.full(4, self.pwm_min)
        self.last_gps_s = -1e9
        self.last_gps: GpsMsg | None = None
        self.last_missing = 0
        self.last_p = state0.p_W[i].copy()
        self.last_v = np.zeros(3)
        self.last_Theta = state0.Theta[i].copy()
        self.last_w = np.zeros(3)
        self.last_valid = True
        self.last_sat = False
        self.last_e = float("inf")
        #: True: `step` runs the stage methods (the reference); False: the compiled core
        self.stages = bool(stages)
        self.core = self._make_core()
        self._leader_in_core: LeaderMsg | None = None
        #: the ahead-of-time core (flightstack.aot) the core entries come from when its
        #: fingerprint is the arguments' (else numba's JIT: ``core_source`` says which)
        self.core_module = core_module
        self.core_source = ""
        self.core_module_refused = ""
        self._core_entry = None
        self._core_entry_version = -1
        if not self.stages:
            self._core_entries()   # compiled or loaded now, not at the first HIL_SENSOR

    # ---------------------------------------------------------------------------------------
    def _apply_params(self) -> None:
        """Rebuild what the laws use from the parameter table (at the start of a step)."""
        t = self.params
        if t.version == self._params_version:
            return
        self.pos_p, self.att_p, self.apf, self.fobs_p, self.tobs_p = t.apply(
            self.pos_p, self.att_p, self.apf, self.fobs_p, self.tobs_p)
        if self.noise:
            self.lpf_wn = t.value_of("fw.observer_lpf_wn")
        self.vcfg = self.vcfg._replace(
            thrust_max=t.value_of("mot.thrust_max_frac") * self.thrust_max_rotors)
        self.out_p = OutputParams(self.omega_min, self.omega_max, t.value_of("mot.pwm_min_us"),
                                  t.value_of("mot.pwm_max_us"), t.value_of("mot.spin_min"),
                                  t.value_of("mot.thrust_expo"), t.value_of("mot.slew_rate"))
        self.motor_frame = MOTOR_FRAMES[int(t.value_of("mot.order"))]
        self.bus_timeout_s = t.value_of("fw.bus_timeout_s")
        self._params_version = t.version

    def set_mode(self, mode: Mode, t: float) -> None:
        """Enter ``mode`` at time ``t``: HOLD, LAND and TAKEOFF start from the current slot."""
        if mode == self.mode:
            return
        self.mode = mode
        self.ref_p = self.last_p.copy()
        self.ref_t = t
        self.landed = False

    def _virtual_leader(self, t: float):
        """Leader position, velocity, acceleration that put this vehicle's slot where the mode
        wants it (HOLD: still; TAKEOFF: climbing to the altitude; LAND: descending)."""
        h = self.vcfg.h[self.i]
        ref = self.ref_p
        tau = t - self.ref_t
        v = np.zeros(3)
        p = ref.copy()
        if self.mode == Mode.TAKEOFF:
            z = min(self.takeoff_alt, ref[2] + TAKEOFF_SPEED * tau)
            if ref[2] + TAKEOFF_SPEED * tau < self.takeoff_alt:
                v[2] = TAKEOFF_SPEED
            p[2] = z
        elif self.mode == Mode.LAND:
            z = max(0.0, ref[2] - LAND_SPEED * tau)
            if z > 0.0:
                v[2] = -LAND_SPEED
            p[2] = z
        return p - h, v, np.zeros(3)

    def _degraded(self, j: int, nb: NeighbourState, age: int, lost: list) -> str:
        """Neighbour j's newest message is ``age`` > `STALE_PERIODS` bus periods old: its last
        position extrapolated with its last velocity for at most `EXTRAPOLATE_S` (stale), then
        frozen there with velocity 0 and its terms zero (lost; appended to ``lost``)."""
        period = self.dt_nominal * self.pos_div
        bound = int(round(EXTRAPOLATE_S / period))   # in bus periods
        # the normal use is 1 period behind: extrapolate to that instant, bounded
        span = min(age - 1, bound) * period
        self.p_known[j] = np.asarray(nb.p_W) + np.asarray(nb.v_W) * span
        if link_state(age, period) == "stale":
            self.v_known[j] = nb.v_W
            self.r_all[j] = nb.r
            self.x_all[j] = nb.a
            self.counters.neighbour_stale += 1
            return "stale"
        self.v_known[j] = 0.0
        self.r_all[j] = 0.0
        self.x_all[j] = 0.0
        self.counters.neighbour_lost += 1
        lost.append(j)
        return "lost"

    def on_message(self, m) -> None:
        """Take a non-IMU message of the HIL link (applied at the next IMU step)."""
        if isinstance(m, TruthMsg):
            self.truth = m
        elif isinstance(m, GpsMsg):
            self.gps_pending = m
        elif isinstance(m, LeaderMsg):
            self.leader = m
        elif isinstance(m, ObstacleMsg):
            if 0 <= m.obstacle_id < self.obs.shape[0]:
                self._obstacle_fix(m.obstacle_id, m.t_s, m.p_W)

    def _obstacle_fix(self, j: int, t_s: float, p_W: np.ndarray) -> None:
        """Obstacle ``j`` seen at ``p_W`` at ``t_s``: its centre, and its velocity as the
        difference from the fix at least ``OBSTACLE_VEL_BASE_S`` older (the 1 ms stamps of
        OBSTACLE_DISTANCE_3D would make a difference of consecutive fixes ~25 % wrong)."""
        self.obs[j, :3] = p_W
        self.obstacle_t[j] = t_s
        t_ref = self.obstacle_ref_t[j]
        if t_ref < 0.0 or t_s - t_ref > OBSTACLE_VEL_STALE_S:
            # first fix, or out of sight for a while: no velocity yet
            self.obs[j, 4:] = 0.0
            self.obstacle_ref_t[j] = t_s
            self.obstacle_ref_p[j] = p_W
        elif t_s - t_ref >= OBSTACLE_VEL_BASE_S:
            self.obs[j, 4:] = (p_W - self.obstacle_ref_p[j]) / (t_s - t_ref)
            self.obstacle_ref_t[j] = t_s
            self.obstacle_ref_p[j] = p_W

    def _leader_at(self, t: float):
        ld = self.leader
        if ld is None:
            self.counters.leader_missing += 1
            return self.p_known[self.i] - self.vcfg.h[self.i], np.zeros(3), np.zeros(3)
        tau = t - ld.t_s
        # constant-acceleration extrapolation from the last FOLLOW_TARGET
        return (ld.p_W + ld.v_W * tau + 0.5 * ld.a_W * tau * tau, ld.v_W + ld.a_W * tau,
                ld.a_W.copy())

    @property
    def is_position_step(self) -> bool:
        """True when the coming step runs the position law (and uses / feeds the bus)."""
        return self.k % self.pos_div == 0

    @property
    def bus_seq(self) -> int:
        """Bus sequence number of the coming position step (its neighbours send seq - 1)."""
        return self.k // self.pos_div

    def step(self, imu: ImuMsg, neighbours: dict[int, NeighbourState]):
        """One control step at ``imu.t_usec``; ``neighbours`` = bus messages of step k-1.

        Returns ``(normalised commands (4,), message to publish or None)``; a message is
        published at position steps only (every ``firmware.position_divider`` steps).
        The stages in order: estimation, rotor model, observers, at position steps the bus
        intake, the mode's setpoint and the position law, then the attitude law, the outputs,
        the status and the log.
        """
        if not self.stages:
            return self._step_core(imu, neighbours)
        self._apply_params()   # a PARAM_SET of the last step takes effect now
        est = self.estimate(imu)
        self.rotor_model(est)
        # on the ground (disarmed, or idling in POSCTL) the observers do not integrate: the
        # ground's reaction is not a disturbance to carry into the takeoff
        dist = self.observe(est, grounded=not self.armed or self.mode == Mode.POSCTL)
        msg = None
        if self.is_position_step:
            lost = self.take_neighbours(neighbours, est)
            po = self.position_control(self.setpoint(est, lost))
            msg = self.commit_position(po, est)
        out = self.attitude_control(est, dist)
        self.filt_x, self.filt_xd = out.filt_x, out.filt_xd
        controls, valid = self.outputs(out.omega_cmd, est.dt)
        self.update_status(est, out, valid)
        self.log_sample(est, dist, out)
        self.k += 1
        self.counters.steps += 1
        return controls, msg

    # --- the compiled core (`step` unless ``stages``) -----------------------------------------
    def _make_core(self) -> fc.CoreState:
        """The compiled core's arrays. The Python attributes the stages use (known tables,
        rotor speeds, disturbance estimates, law and filter states, outputs) are the same
        arrays, so both paths read one state (`_core_in` re-joins any a stage rebound)."""
        z = np.zeros
        st = fc.CoreState(
            flags=z(fc.N_FLAGS, dtype=np.int64), scal=z(fc.N_SCAL), Theta=z(3), w_B=z(3), f_B=z(3),
            Theta_dot=z(3), f_W=z(3), p=self.last_p.copy(), v=z(3), omega_est=self.omega_est,
            omega_cmd=self.omega_cmd, fo_x_a=z((1, 3)), fo_xe_hat=z((1, 3)),
            fo_xe_tilde=z((1, 3)), to_int33=z((1, 3)), to_J_a=z((1, 3)), to_theta_e=z((1, 3)),
            to_theta_e_hat=z((1, 3)), to_theta_e_tilde=z((1, 3)), tau_p_prev=z((1, 3)),
            d_hat=self.d_hat, tau_d_hat=self.tau_d_hat, p_known=self.p_known,
            v_known=self.v_known, r_all=self.r_all, x_all=self.x_all, lost=z(self.n),
            obs=self.obs, leader=z(9), ref_p=z(3), slide=self.slide, u_ff=self.u_ff,
            filt_x=self.filt_x, filt_xd=self.filt_xd,
            out_state=np.array(self.out_state.out, dtype=float), controls=z(4),
            out_norm=self.out_norm, pwm_us=self.pwm_us,
            order=np.array(ORDERINGS[self.motor_frame], dtype=np.int64), Theta_d=z(3),
            u_W=z(3), tau_B=z(3), sat=z(4))
        sc = st.scal
        sc[fc.S_ACCEL_VAR] = self.kf.accel_var
        sc[fc.S_TAU_MOTOR] = self.tau_motor
        sc[fc.S_LANDED_Z], sc[fc.S_LANDED_VZ] = LANDED_Z, LANDED_VZ
        sc[fc.S_TAKEOFF_SPEED], sc[fc.S_LAND_SPEED] = TAKEOFF_SPEED, LAND_SPEED
        sc[fc.S_FAR] = NO_OBSTACLE_W[0]
        #: (name, core array) of `_CORE_SHARED` (the core's arrays are never rebound), and the
        #: motor frame ``st.order`` holds
        self._core_shared = tuple((name, getattr(st, name)) for name in _CORE_SHARED)
        self._order_frame = self.motor_frame
        self._fobs_view = ForceObserverState(st.fo_x_a, st.fo_xe_hat, st.fo_xe_tilde)
        self._tobs_view = TorqueObserverState(st.to_int33, st.to_J_a, st.to_theta_e,
                                              st.to_theta_e_hat, st.to_theta_e_tilde)
        self._out_view = OutputState(out=st.out_state)
        return st

    def _core_in(self) -> None:
        """Before a core step: state a stage method rebound (tests drive stages alone) is
        copied into the core's arrays, and the attributes point at them again."""
        st = self.core
        for name, b in self._core_shared:
            a = getattr(self, name)
            if a is not b:
                b[...] = a
                setattr(self, name, b)
        if self.fobs is not None and self.fobs is not self._fobs_view:
            for a, b in zip(self.fobs, self._fobs_view, strict=True):
                b[...] = a
        if self.tobs is not None and self.tobs is not self._tobs_view:
            for a, b in zip(self.tobs, self._tobs_view, strict=True):
                b[...] = a
        if self.tau_p_prev is not None and self.tau_p_prev is not st.tau_p_prev:
            st.tau_p_prev[...] = self.tau_p_prev
        if self.out_state is not self._out_view:
            st.out_state[...] = self.out_state.out
        sc = st.scal
        sc[fc.S_IN_ANY], sc[fc.S_IN_OBS], sc[fc.S_LAST_E] = self.in_any, self.in_obs, self.last_e
        sc[fc.S_SIGMA] = self.sigma
        sc[fc.S_LPF_WN] = self.lpf_wn
        if self.motor_frame != self._order_frame:   # mot.order has changed
            st.order[:] = ORDERINGS[self.motor_frame]
            self._order_frame = self.motor_frame

    def _clock(self, imu: ImuMsg) -> tuple[bool, float, float]:
        """The step's ``(first, dt, t)`` from the HIL_SENSOR stamp: ``dt`` from consecutive
        stamps clamped to [`DT_MIN_S`, `DT_MAX_S`] (the nominal period at the first step)."""
        first = self.t_prev_usec is None
        if first:
            dt = self.dt_nominal
        else:
            dt = min(max((imu.t_usec - self.t_prev_usec) * 1e-6, DT_MIN_S), DT_MAX_S)
        self.t_prev_usec = imu.t_usec
        return first, dt, imu.t_usec * 1e-6

    def _take_gps(self) -> None:
        """The pending GPS fix into the KF (filterpy's update) and the autopilot's report."""
        gps = self.gps_pending
        self.kf.update_gps(gps.p_W, gps.v_W)
        self.last_gps_s = gps.t_usec * 1e-6
        self.last_gps = gps
        self.gps_pending = None

    def _step_core(self, imu: ImuMsg, neighbours: dict[int, NeighbourState]):
        """`step` through :func:`flightstack.fwcore.firmware_core_step`: in Python only the
        attitude source, the GPS update (filterpy), the bus intake, the mode's inputs, the bus
        message, the status and the log."""
        self._apply_params()   # a PARAM_SET of the last step takes effect now
        self._core_in()
        st = self.core
        fl, sc = st.flags, st.scal
        first, dt, t = self._clock(imu)
        sc[fc.S_T], sc[fc.S_DT] = t, dt
        truth = self.truth
        if self.fw.attitude == "truth" and truth is not None:
            st.Theta[:] = truth.Theta
        else:
            self.att_filter.update(imu.w_B, imu.f_B, imu.m_B, dt)
            st.Theta[:] = self.att_filter.Theta
        st.w_B[:] = imu.w_B
        st.f_B[:] = imu.f_B
        kf_x, kf_P = self.kf.arrays()  # noqa: N806
        given = self.fw.estimator == "truth" and truth is not None
        predict = not (given or first)
        if given:
            st.p[:] = truth.p_W
            st.v[:] = truth.v_W
        else:
            if predict:
                sc[fc.S_KF_DT] = self.kf.propagation_dt(dt)
            gps = self.gps_pending
            if gps is not None:
                # propagate, correct (filterpy), then the rest of the step
                if predict:
                    self._core_entries()[1](st, kf_x, kf_P, self.g)
                    predict = False
                self._take_gps()
                kf_x, kf_P = self.kf.arrays()  # noqa: N806
        fl[fc.F_FIRST], fl[fc.F_EST_GIVEN], fl[fc.F_PREDICT] = first, given, predict
        pos = self.is_position_step
        fl[fc.F_POSITION] = pos
        if pos:
            self._core_setpoint_inputs(self._intake(neighbours, t))
        fl[fc.F_GROUNDED] = not self.armed or self.mode == Mode.POSCTL
        fl[fc.F_ARMED] = self.armed
        fl[fc.F_POSCTL] = self.mode == Mode.POSCTL
        self._core_entries()[0](st, kf_x, kf_P, self.plant1, self.vcfg, self.apf, self.fobs_p,
                                self.tobs_p, self.pos_p, self.att_p, self.saf_p, self.out_p)
        # the core's scalars and observer states back on the attributes
        self.in_any, self.in_obs = float(sc[fc.S_IN_ANY]), float(sc[fc.S_IN_OBS])
        self.sigma, self.last_e = float(sc[fc.S_SIGMA]), float(sc[fc.S_LAST_E])
        self.fobs, self.tobs, self.tau_p_prev = self._fobs_view, self._tobs_view, st.tau_p_prev
        self.out_state = self._out_view
        msg = None
        if pos:
            flags = (FLAG_VALID if fl[fc.F_POS_VALID] else 0) | \
                (FLAG_IN_FIELD if self.in_any > 0.5 else 0)
            # the vectors as tuples of Python floats (tolist: the same values as tuple(array)'s
            # numpy scalars, a few microseconds cheaper; encode_state packs either alike)
            msg = NeighbourState(self.i, self.bus_seq, t, tuple(st.p.tolist()),
                                 tuple(st.v.tolist()), tuple(st.r_all[self.i].tolist()),
                                 tuple(st.x_all[self.i].tolist()), flags)
        p_W, v_W = st.p.copy(), st.v.copy()  # noqa: N806
        self._status(p_W, v_W, st.Theta.copy(), imu.w_B, bool(fl[fc.F_VALID]),
                     any(st.sat.tolist()))
        if self.k % self.log_every == 0 and self.n_recorded < self.n_log:
            self._log_row(t, st.Theta_d, st.u_W, sc[fc.S_THRUST], st.tau_B, st.sat, st.d_hat,
                          st.tau_d_hat, p_W, v_W, st.Theta)
        self.k += 1
        self.counters.steps += 1
        return st.controls.copy(), msg

    @property
    def kern(self) -> Kernel:
        """The kernel set: the one given, else (None: the ahead-of-time core when one is given
        or cached for the core's argument types) the compiled firmware kernels, imported
        (numba) when first asked for."""
        if self._kern is None:
            self._kern = firmware_kernel(True)
        return self._kern

    def core_arguments(self) -> tuple[tuple, tuple]:
        """The arguments of the core step and of the Kalman propagation (this step's arrays)."""
        st = self.core
        kf_x, kf_P = self.kf.arrays()  # noqa: N806
        return ((st, kf_x, kf_P, self.plant1, self.vcfg, self.apf, self.fobs_p, self.tobs_p,
                 self.pos_p, self.att_p, self.saf_p, self.out_p), (st, kf_x, kf_P, self.g))

    def _core_entries(self) -> tuple:
        """The compiled entries of the core step and of the Kalman propagation, for the
        arguments' types: the ahead-of-time module's when it was built for them, else numba's
        (compiled at the first step: a ``run`` compiles in its warm-up flight, before the
        vehicles start: a kernel compiled later, at the first GPS fix, stalled the lockstep).
        Taken again when the parameters' NamedTuples are rebuilt (their types may differ)."""
        if self._core_entry_version != self._params_version:
            core_args, kf_args = self.core_arguments()
            mod = self.core_module
            if mod is not None and self._kern is not None and not _is_compiled(self._kern):
                mod = None   # a plain kernel set asks for the Python core (the reference)
            if mod is None and self._kern is None:   # the cached module for these types, if
                mod = aot.find(core_args, kf_args)  # one is built (numba-free)
            fp = aot.core_fingerprint(core_args, kf_args) if mod is not None else ""
            if mod is not None and mod.fingerprint == fp:
                self._core_entry = (mod.firmware_core_step, mod.kf_propagate)
                self.core_source = f"ahead of time ({mod.path.name})"
            else:
                if mod is not None:
                    self.core_module_refused = (f"{mod.path.name} was built for other argument "
                                                "types; numba's JIT compiles the core instead")
                kern = self.kern
                self._core_entry = (entry_point(kern.firmware_core_step, core_args),
                                    entry_point(kern.kf_propagate, kf_args))
                self.core_source = "jit" if _is_compiled(kern) else "python"
            self._core_entry_version = self._params_version
        return self._core_entry

    def _core_setpoint_inputs(self, lost: list[int]) -> None:
        """The mode's inputs of the core's setpoint (position steps): the lost neighbours,
        the leader's last FOLLOW_TARGET (counted when missing) or the virtual leader's mode."""
        st = self.core
        fl, sc = st.flags, st.scal
        st.lost[:] = 0.0
        for j in lost:
            st.lost[j] = 1.0
        formation = self.mode == Mode.FORMATION or self.ref_p is None
        fl[fc.F_FORMATION] = formation
        if formation:
            ld = self.leader
            fl[fc.F_HAS_LEADER] = ld is not None
            if ld is None:
                self.counters.leader_missing += 1
            elif ld is not self._leader_in_core:
                sc[fc.S_LEADER_T] = ld.t_s
                st.leader[0:3], st.leader[3:6], st.leader[6:9] = ld.p_W, ld.v_W, ld.a_W
                self._leader_in_core = ld
        else:
            fl[fc.F_VMODE] = (fc.VMODE_TAKEOFF if self.mode == Mode.TAKEOFF else
                              fc.VMODE_LAND if self.mode == Mode.LAND else fc.VMODE_HOLD)
            st.ref_p[:] = self.ref_p
            sc[fc.S_REF_T], sc[fc.S_TAKEOFF_ALT] = self.ref_t, self.takeoff_alt

    # --- stages (in the order `step` runs them) ----------------------------------------------
    def estimate(self, imu: ImuMsg) -> Estimate:
        """Estimation: the step's time and ``dt``, the attitude and Euler rates (truth or the
        attitude filter), position and velocity (truth or the KF, with the pending GPS fix)."""
        kern = self.kern
        first, dt, t = self._clock(imu)
        if self.fw.attitude == "truth" and self.truth is not None:
            Theta = self.truth.Theta.copy()
        else:
            self.att_filter.update(imu.w_B, imu.f_B, imu.m_B, dt)
            Theta = self.att_filter.Theta
        # Theta_dot = W(Theta)^-1 w_B  (compiled twins of flightstack.estimator's helper)
        Theta_dot = kern.solve3(kern.euler_rate_matrix(Theta), imu.w_B)
        R_WB = kern.rotation_matrix(Theta)
        f_W = R_WB @ imu.f_B
        if self.fw.estimator == "truth" and self.truth is not None:
            p_W, v_W = self.truth.p_W.copy(), self.truth.v_W.copy()
        else:
            if not first:
                self.kf.predict(f_W - self.g_W, dt)
            if self.gps_pending is not None:
                self._take_gps()
            p_W, v_W = self.kf.p_W, self.kf.v_W
        return Estimate(t, dt, first, Theta, Theta_dot, imu.w_B, f_W, p_W, v_W)

    def rotor_model(self, est: Estimate) -> None:
        """Rotor speeds: ``w_dot = (w_cmd - w) / tau_motor``, exact over the period (the
        observers' applied wrench; HIL has no ESC telemetry)."""
        if not est.first:
            decay = math.exp(-est.dt / self.tau_motor)
            self.omega_est = self.omega_cmd + (self.omega_est - self.omega_cmd) * decay

    def observe(self, est: Estimate, grounded: bool) -> Disturbance:
        """Observers Eq. (27), Eq. (36) on the applied wrench of the modelled rotor speeds,
        low-passed when the sensors are noisy; at the first step or ``grounded``: restarted
        from the estimate, with zero disturbances."""
        kern, dt = self.kern, est.dt
        st1 = PlantState(est.p_W.reshape(1, 3), est.v_W.reshape(1, 3), est.Theta.reshape(1, 3),
                         est.Theta_dot.reshape(1, 3), self.omega_est.reshape(1, 4))
        u_app, _T, _tauB = kern.applied_wrench(st1, self.plant1)
        tau_p = kern.tau_p_integrand(st1, self.plant1)
        if est.first or grounded:
            self.fobs = kern.force_observer_init(est.v_W.reshape(1, 3), np.zeros((1, 3)))
            self.tobs = kern.torque_observer_init(est.Theta.reshape(1, 3),
                                                  est.Theta_dot.reshape(1, 3),
                                                  self.plant1.inertia, np.zeros((1, 3)))
            d_hat = np.zeros(3)
            tau_d_hat = np.zeros(3)
        else:
            int_tau_p = 0.5 * dt * (self.tau_p_prev + tau_p)
            self.fobs, d1 = kern.force_observer_step(self.fobs, est.v_W.reshape(1, 3),
                                                     est.f_W.reshape(1, 3), u_app,
                                                     self.plant1.mass, self.g,
                                                     self.fobs_p, dt)
            self.tobs, q1 = kern.torque_observer_step(self.tobs, est.Theta.reshape(1, 3),
                                                      est.Theta_dot.reshape(1, 3), int_tau_p,
                                                      self.plant1.inertia, self.tobs_p, dt)
            d_hat, tau_d_hat = d1[0], q1[0]
            if self.lpf_wn > 0.0:
                a = -math.expm1(-self.lpf_wn * dt)
                # first-order low-pass: y += (1 - e^(-wn dt)) (x - y)
                d_hat = self.d_hat + a * (d_hat - self.d_hat)
                tau_d_hat = self.tau_d_hat + a * (tau_d_hat - self.tau_d_hat)
        self.tau_p_prev = tau_p
        self.d_hat, self.tau_d_hat = d_hat, tau_d_hat
        return Disturbance(d_hat, tau_d_hat)

    def take_neighbours(self, neighbours: dict[int, NeighbourState], est: Estimate) -> list[int]:
        """Bus intake (position steps): the neighbours' states and terms of the previous bus
        step into the known tables (fresh, or degraded: see `_degraded`), link transitions as
        events, missing neighbours counted, this vehicle's estimate in its own row. Returns the
        lost neighbours."""
        lost = self._intake(neighbours, est.t)
        self.p_known[self.i] = est.p_W
        self.v_known[self.i] = est.v_W
        return lost

    def _intake(self, neighbours: dict[int, NeighbourState], t: float) -> list[int]:
        """`take_neighbours` but this vehicle's own row (which needs the step's estimate)."""
        i = self.i
        lost: list[int] = []
        fresh: list[int] = []
        events = self.link_events
        states = self.link_state
        seq = self.bus_seq
        period = self.dt_nominal * self.pos_div
        for j, nb in neighbours.items():
            age = seq - nb.seq    # bus periods; 1 in lockstep
            # link_state's first case inline (the lockstep normal)
            if age <= STALE_PERIODS or link_state(age, period) == "fresh":
                fresh.append(j)
                state = "fresh"
            else:
                state = self._degraded(j, nb, age, lost)
            if states.get(j, "fresh") != state:
                events.append({"t_s": t, "seq": seq, "vehicle": j, "state": state,
                               "age_periods": age}, state)
            states[j] = state
        if fresh:
            # the fresh neighbours' rows in one assignment per table (the same values as row
            # by row: each row is written once, no other row of these tables changes above)
            nbs = [neighbours[j] for j in fresh]
            self.p_known[fresh] = [nb.p_W for nb in nbs]
            self.v_known[fresh] = [nb.v_W for nb in nbs]
            self.r_all[fresh] = [nb.r for nb in nbs]
            self.x_all[fresh] = [nb.a for nb in nbs]
        missing = (self.n - 1) - sum(1 for j in neighbours if j != i)
        if self.k > 0 and missing > 0:
            self.counters.neighbour_missing += missing
        self.last_missing = missing if self.k > 0 else 0
        return lost

    def setpoint(self, est: Estimate, lost: list[int]) -> Setpoint:
        """The mode's setpoint for the position law. FORMATION: the leader (extrapolated), the
        known states, the ``lost`` neighbours on their slots (and the distance to this
        vehicle's slot as ``last_e``). HOLD, TAKEOFF, LAND: alone behind the virtual leader
        (`_virtual_leader`), the others on their slots, grounded neighbours not avoided."""
        i, p_W, v_W = self.i, est.p_W, est.v_W
        p_apf = self.p_known
        if self.mode == Mode.FORMATION or self.ref_p is None:
            p_t, v_t, a_t = self._leader_at(est.t)
            e = p_W - p_t - self.vcfg.h[i]
            self.last_e = math.sqrt(float(e @ e))
            p_form, v_form, vcfg = self.p_known, self.v_known, self.vcfg
            if lost:   # lost neighbours sit on their slots for the formation term
                p_form, v_form = self.p_known.copy(), self.v_known.copy()
                for j in lost:
                    p_form[j] = p_t + self.vcfg.h[j]
                    v_form[j] = v_t
        else:
            # a neighbour resting on the ground is not avoided in the solo modes: its spot
            # is not this vehicle's, and its field would keep a lander hovering beside it
            p_apf = self.p_known.copy()
            for j in range(self.n):
                if j != i and self.p_known[j, 2] < LANDED_Z and \
                        abs(self.v_known[j, 2]) < LANDED_VZ:
                    p_apf[j] = NO_OBSTACLE_W * (2 + j)
            # alone behind a virtual leader: the others on their slots (zero errors)
            p_t, v_t, a_t = self._virtual_leader(est.t)
            p_form = p_t[None, :] + self.vcfg.h
            p_form[i] = p_W
            v_form = np.tile(v_t, (self.n, 1))
            v_form[i] = v_W
            vcfg = self.vcfg._replace(law=LAW_SOLO)
        return Setpoint(p_apf, self.v_known, p_form, v_form, p_t, v_t, a_t, vcfg)

    def position_control(self, sp: Setpoint) -> PositionStepOutput:
        """The position law (Eq. (69) without -d_hat) on the setpoint, the sensed obstacles and
        the law's state of the last position step; changes nothing (`commit_position` does)."""
        return self.kern.vehicle_position_step(sp.p_apf, sp.v_apf, sp.p_form, sp.v_form,
                                               LeaderState(sp.p_t, sp.v_t, sp.a_t), self.obs,
                                               self.in_any, self.in_obs, self.slide,
                                               self.r_all, self.x_all, sp.vcfg, self.apf,
                                               self.pos_p, self.saf_p)

    def commit_position(self, po: PositionStepOutput, est: Estimate) -> NeighbourState:
        """Keep the position law's result (``u_ff`` held until the next position step, the law's
        state, this vehicle's terms) and return the bus message to publish."""
        i = self.i
        self.u_ff = po.u_ff_W
        self.in_any, self.in_obs = float(po.in_any), float(po.in_obs)
        self.slide = po.slide_axis
        self.sigma = float(po.sigma)
        self.r_all[i] = po.r
        self.x_all[i] = po.x
        # NaN / inf anywhere make the sum non-finite
        valid = math.isfinite(float(po.u_ff_W.sum() + po.x.sum()))
        flags = (FLAG_VALID if valid else 0) | (FLAG_IN_FIELD if po.in_any > 0.5 else 0)
        return NeighbourState(i, self.bus_seq, est.t, tuple(est.p_W), tuple(est.v_W),
                              tuple(po.r), tuple(po.x), flags)

    def attitude_control(self, est: Estimate, dist: Disturbance) -> AttitudeStepOutput:
        """The attitude law (Eq. (46), (50), mixer) on the held ``u_ff``, the disturbance
        estimates and the command filter's state; changes nothing (the caller keeps the
        filter state of the result)."""
        return self.kern.vehicle_attitude_step(self.u_ff, dist.d_hat, est.Theta, est.Theta_dot,
                                               dist.tau_d_hat, self.filt_x, self.filt_xd,
                                               self.vcfg, self.att_p, est.dt)

    def outputs(self, omega_cmd: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        """Output stage: the commanded rotor speeds as the wire carries them (float32) and the
        rotor model's input; disarmed: zero (the ESCs stop the rotors); armed in POSCTL: zero
        too (idle); then the hardware outputs (normalised and PWM, in the chosen motor order).
        Returns ``(HIL controls (4,), whether the command was finite)``."""
        valid = math.isfinite(float(omega_cmd.sum()))
        if self.armed and valid and self.mode != Mode.POSCTL:
            controls, self.omega_cmd = hil_command_as_sent(omega_cmd, self.omega_min,
                                                           self.omega_max)
        elif self.armed and valid:
            controls = np.zeros(4)
            self.omega_cmd = speed_from_hil_command(controls, self.omega_min, self.omega_max)
        else:
            controls = np.zeros(4)
            self.omega_cmd = np.zeros(4)
        self.out_state, out_norm, pwm = output_step(self.out_state, self.omega_cmd,
                                                    self.armed and valid, self.out_p, dt)
        if self.motor_frame == "paper":
            self.out_norm, self.pwm_us = out_norm, pwm
        else:
            self.out_norm = reorder(out_norm, self.motor_frame)
            self.pwm_us = reorder(pwm, self.motor_frame)
        return controls, valid

    def update_status(self, est: Estimate, out: AttitudeStepOutput, valid: bool) -> None:
        """What the autopilot reports (`VehicleCore.snapshot`) and whether LAND has landed."""
        self._status(est.p_W, est.v_W, est.Theta, est.w_B, valid, bool(out.sat.any()))

    def _status(self, p_W, v_W, Theta, w_B, valid: bool, sat: bool) -> None:  # noqa: N803
        """`update_status` from the step's values (both paths)."""
        if self.mode == Mode.LAND and p_W[2] < LANDED_Z and abs(v_W[2]) < LANDED_VZ:
            self.landed = True
        self.last_p, self.last_v, self.last_Theta, self.last_w = p_W, v_W, Theta, w_B
        self.last_valid, self.last_sat = valid, sat

    def log_sample(self, est: Estimate, dist: Disturbance, out: AttitudeStepOutput) -> None:
        """Logging: every ``log_every`` steps one sample of `FIRMWARE_FIELDS` (flushed to the
        record sink when the chunk is full)."""
        if self.k % self.log_every == 0 and self.n_recorded < self.n_log:
            self._log_row(est.t, out.Theta_d, out.u_W, out.thrust, out.tau_B, out.sat,
                          dist.d_hat, dist.tau_d_hat, est.p_W, est.v_W, est.Theta)

    def _log_row(self, t, Theta_d, u_W, thrust, tau_B, sat, d_hat,  # noqa: N803
                 tau_d_hat, p_W, v_W, Theta) -> None:  # noqa: N803
        """One sample of `FIRMWARE_FIELDS` into the log (flushed when the chunk is full)."""
        self.make_room()
        j = self.n_logged
        lg = self.log
        lg["t"][j] = t
        lg["Theta_d"][j] = Theta_d
        lg["u_W"][j] = u_W
        lg["thrust_cmd"][j] = thrust
        lg["tau_B"][j] = tau_B
        lg["omega_cmd"][j] = self.omega_cmd
        lg["rotor_sat"][j] = sat
        lg["d_hat_W"][j] = d_hat
        lg["tau_d_hat"][j] = tau_d_hat
        lg["sigma"][j] = self.sigma
        lg["p_hat_W"][j] = p_W
        lg["v_hat_W"][j] = v_W
        lg["Theta_hat"][j] = Theta
        lg["x_term"][j] = self.x_all[self.i]
        lg["pwm_us"][j] = self.pwm_us
        lg["out_norm"][j] = self.out_norm
        lg["armed"][j] = float(self.armed)
        lg["mode"][j] = float(self.mode)
        self.n_recorded += 1
        self.row_logged()

    def firmware_log(self) -> dict[str, np.ndarray]:
        """The recorded channels, trimmed to the samples logged so far."""
        return {k: v[: self.n_logged].copy() for k, v in self.log.items()}


class VehicleCore:
    """The firmware behind its HIL codec and its autopilot: bytes in, bytes and bus messages out."""

    def __init__(self, scn, vehicle_id: int, kern: Kernel | None, *, noise: bool,
                 duration_s: float | None = None, wait_gcs: bool = False,
                 stages: bool = False, core_module: aot.CoreModule | None = None) -> None:
        sp = scn.sitl
        tangent = LocalTangent(sp.home_lat_deg, sp.home_lon_deg, sp.home_alt_m)
        self.firmware = Firmware(scn, vehicle_id, kern, duration_s=duration_s, noise=noise,
                                 stages=stages, core_module=core_module)
        self.decoder = HilDecoder(tangent)
        self.encoder = ActuatorEncoder(vehicle_id)
        armed = bool(scn.firmware.arm_at_start) and not wait_gcs
        self.autopilot = Autopilot(vehicle_id, self.firmware.params, tangent)
        if armed:
            self.autopilot.set_armed(0.0, True, "scenario")
        else:   # waits on the ground; arming alone keeps it there (idle) until commanded
            self.autopilot.mode = Mode.POSCTL
        self.firmware.armed = self.autopilot.armed

    @property
    def armed(self) -> bool:
        return self.autopilot.armed

    def heartbeat(self) -> bytes:
        return self.encoder.heartbeat(self.armed)

    def feed(self, data: bytes) -> list[ImuMsg]:
        """Decode HIL bytes; apply every non-IMU message; return the IMU samples (step triggers)."""
        imus = []
        for m in self.decoder.feed(data):
            if isinstance(m, ImuMsg):
                imus.append(m)
            else:
                self.firmware.on_message(m)
        return imus

    def step(self, imu: ImuMsg, neighbours: dict[int, NeighbourState]) -> StepOut:
        ap, fw = self.autopilot, self.firmware
        t = imu.t_usec * 1e-6
        if ap.mode != fw.mode:
            fw.takeoff_alt = ap.takeoff_alt_m
            fw.set_mode(ap.mode, t)
        fw.armed = ap.armed
        controls, msg = fw.step(imu, neighbours)
        if fw.landed and ap.armed:
            ap.set_armed(t, False, "landed")
            ap.set_mode(t, Mode.POSCTL)
        data = self.encoder.actuators(imu.t_usec, controls, fw.armed, lockstep=True)
        return StepOut(data, msg, controls)

    def snapshot(self, t_usec: int, load: float) -> Snapshot:
        """What the autopilot reports after the last step."""
        fw = self.firmware
        return Snapshot(t_usec, fw.last_Theta, fw.last_w, fw.last_p, fw.last_v, fw.out_norm,
                        fw.pwm_us, (fw.t_prev_usec or 0) * 1e-6, fw.last_gps_s, load,
                        fw.in_any > 0.5, fw.last_sat, fw.last_e, fw.last_valid, fw.last_gps,
                        fw.last_missing)
