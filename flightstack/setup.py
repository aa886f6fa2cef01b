"""Kernel parameters from a scenario: what every vehicle flies with (configuration layer).

:func:`vehicle_setup` turns a :class:`flightstack.scenario.Scenario` into the NamedTuples the
laws, observers, safety filter and vehicle model take (and the time grid's counts). The
firmware builds from it alone; the simulator side (:mod:`flightstack.chainsetup`) adds the
coupled chain's configuration and the world signals on the grids. Imports kernels and the
configuration only: no simulator, no harness.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flightstack.apf import APFParams
from flightstack.attitude_law import AttitudeParams
from flightstack.distributed import LAW_EXCHANGE, LAW_JACOBI
from flightstack.errors import ConfigError
from flightstack.observers import ForceObserverParams, TorqueObserverParams
from flightstack.position_law import PositionParams
from flightstack.safety import SafetyParams, safety_params_off
from mixers.airframe import PlantParams, initial_state

#: Extension P: the projected slot lies this far beyond an obstacle's field and hysteresis, m
PROJECTION_SLACK_M = 0.1
#: Extension P: weight of the vehicle's own side in the push-out direction (measured: 0.5
#: threw vehicles farther, docs/equations.md section 5)
PROJECTION_BIAS = 5.0
#: Extension P: bound on the projected slot's rate fed forward, m/s (measured: 5 m/s threw
#: vehicles farther, docs/equations.md section 5)
PROJECTION_RATE_MAX_MPS = 0.5
#: Extension S: closing speed added to an obstacle's estimated velocity, m/s (the chain's
#: differenced path is exact; the firmware's 0.1 s difference of exact fixes is within ~1 %)
OBSTACLE_SPEED_MARGIN_MPS = 0.3


def eval3(exprs, t: np.ndarray) -> np.ndarray:
    """Three scenario expressions evaluated at times ``t``: (len(t), 3)."""
    return np.stack([np.broadcast_to(e.evaluate(t), t.shape).astype(float) for e in exprs],
                    axis=-1)


class VehicleSetup(NamedTuple):
    """The scenario's vehicles, laws and time grid (what :func:`vehicle_setup` returns)."""

    state0: object        # mixers.airframe.PlantState at t = 0
    n_steps: int
    substeps: int
    log_every: int
    dt_control: float
    g: float
    h: np.ndarray         # (N, 3) formation offsets
    H: np.ndarray         # noqa: N815 - paper symbol
    Hinv: np.ndarray      # noqa: N815
    mass: np.ndarray      # (N,)
    inertia: np.ndarray   # (N, 3)
    psi_d: float
    thrust_min: float
    thrust_max: float
    law: int
    pos_div: int
    plant: object         # mixers.airframe.PlantParams
    apf: object           # apf.APFParams
    fobs: object          # observers.ForceObserverParams
    tobs: object          # observers.TorqueObserverParams
    pos: object           # position_law.PositionParams
    att: object           # attitude_law.AttitudeParams
    saf: object           # safety.SafetyParams (Extensions S and D)
    airframe: tuple       # (kf, ktau, arm_l)
    n_log: int
    info: dict


def obstacle_speed_bound(scn) -> float:
    """chi of Eq. (38) for the swarm: the largest of the obstacles' bounds (0 without any)."""
    return scn.chi_mps


def safety_params(scn, cfg, att) -> object:
    """Extensions S and D from the scenario's ``[engineered]`` table and the real limits.

    The braking acceleration is ``brake_frac`` of the smallest acceleration the vehicle can
    produce in any direction with the tilt limit, the thrust cap and the smallest vertical
    demand it flies with: ``min(g tan(tilt_max), T_max / m - g, g - ua3_min)``. ``cfg`` is
    anything with ``mass`` and ``thrust_max``.
    """
    en = scn.engineered
    g = float(scn.g)
    m_max = float(np.max(cfg.mass))
    capacity = min(g * math.tan(att.tilt_max), cfg.thrust_max / m_max - g, g - att.ua3_min)
    if not capacity > 0.0:
        raise ConfigError(scn.path, "engineered.tilt_max_deg", en.tilt_max_deg,
                          f"the vehicle has no braking authority left (tilt, thrust cap and "
                          f"ua3_min give {capacity:.3g} m/s^2)")
    return SafetyParams(
        enabled=en.safety_filter, a_brake=en.brake_frac * capacity, t_react=en.t_react_s,
        gamma=en.gamma, margin=en.safety_margin_m,
        chi_obs=math.sqrt(3.0) * obstacle_speed_bound(scn), a_max=capacity * en.accel_max_frac,
        v_slide=en.slide_mps, e_escape=en.escape_error_m, k_escape=en.escape_gain, iters=60,
        p_slack=PROJECTION_SLACK_M if en.slot_projection else 0.0, p_band=en.obstacle_band_m,
        p_bias=PROJECTION_BIAS, p_rate_max=PROJECTION_RATE_MAX_MPS,
        p_horizon=en.projection_horizon_s, v_obs_margin=OBSTACLE_SPEED_MARGIN_MPS)


def vehicle_setup(scn, *, duration_s=None, dt_control_s=None, variant=None) -> VehicleSetup:
    """Vehicle, law and grid parameters for ``scn`` (a :class:`VehicleSetup`)."""
    variant = variant or scn.variant
    if variant not in ("engineered", "literal"):
        raise ConfigError(scn.path, "scenario.variant", variant, "must be engineered or literal")
    duration = float(duration_s if duration_s is not None else scn.duration_s)
    dt = float(dt_control_s if dt_control_s is not None else scn.timing.dt_control_s)
    if not (duration > 0 and math.isfinite(duration)):
        raise ConfigError("--duration", "duration", duration, "must be a positive number")
    if not (0 < dt <= 0.05):
        raise ConfigError("--dt", "dt", dt, "control period must be in (0, 0.05] s")
    substeps = max(1, round(dt / scn.timing.dt_plant_s))
    log_every = max(1, round(scn.timing.dt_log_s / dt))
    n_steps = int(round(duration / dt))
    eng = variant == "engineered"
    en = scn.engineered
    n = len(scn.vehicles.mass_kg)
    af = scn.airframe
    H = np.asarray(scn.topology.H, dtype=float)
    mass = np.asarray(scn.vehicles.mass_kg, dtype=float)
    inertia = np.tile(np.asarray(scn.vehicles.inertia_kgm2, dtype=float), (n, 1))
    thrust_max_rotors = 4.0 * af.kf * af.omega_max**2
    thrust_min = 4.0 * af.kf * af.omega_min**2
    thrust_max = (en.thrust_max_frac if eng else 1.0) * thrust_max_rotors
    law = (LAW_JACOBI if scn.firmware.law == "jacobi" else LAW_EXCHANGE) if eng else -1
    plant = PlantParams(mass=mass, inertia=inertia, g=float(scn.g), kf=af.kf, ktau=af.ktau,
                        arm_l=af.arm_l, tau_motor=af.tau_motor, omega_min=af.omega_min,
                        omega_max=af.omega_max)
    ap = scn.apf
    apf = APFParams(ap.danger_uav_m, ap.sensing_uav_m, ap.kappa_uav, ap.danger_leader_m,
                    ap.sensing_leader_m, ap.kappa_leader, ap.danger_obstacle_m,
                    ap.sensing_obstacle_m, ap.kappa_obstacle)
    fo, to = scn.observer_force, scn.observer_torque
    fobs = ForceObserverParams(fo.k11, fo.k12, fo.k13, fo.k14, fo.alpha11)
    tobs = TorqueObserverParams(to.k21, to.k22, to.k23, to.k24, to.alpha21)
    ps, at = scn.position, scn.attitude
    inf = math.inf
    if eng:
        pos = PositionParams(en.beta1, en.a, ps.k, ps.zeta, en.eta1, ps.eta2, ps.alpha1, ps.u_s,
                             obstacle_speed_bound(scn), en.e_max, en.apf_max,
                             en.apf_rate_max, en.hysteresis, en.local_apf, en.q_norm_ratio,
                             en.slot_surface)
        att = AttitudeParams(en.beta2, at.b, at.lam, en.eta4, at.eta5, at.alpha2, at.u_s,
                             en.filter_wn, math.radians(en.tilt_max_deg), en.ua3_min)
    else:
        pos = PositionParams(ps.beta1, ps.a, ps.k, ps.zeta, ps.eta1, ps.eta2, ps.alpha1, ps.u_s,
                             obstacle_speed_bound(scn), inf, inf, inf, 0.0, False)
        att = AttitudeParams(at.beta2, at.b, at.lam, at.eta4, at.eta5, at.alpha2, at.u_s,
                             en.filter_wn, math.radians(89.0), 0.1)
    saf = safety_params(scn, _Limits(mass, thrust_max), att) if eng else safety_params_off()
    # each rotor starts at its own vehicle's hover speed (equal masses: one value, as before)
    omega_hover = np.array([[math.sqrt(float(m) * scn.g / (4.0 * af.kf))] for m in mass])
    state0 = initial_state(np.asarray(scn.vehicles.initial_position_m, dtype=float),
                           omega_hover, n)
    n_log = n_steps // log_every + 1
    info = {"variant": variant, "duration_s": duration, "dt_control_s": dt,
            "dt_plant_s": dt / substeps, "dt_log_s": dt * log_every, "n_vehicles": n,
            "thrust_max_N": thrust_max}
    return VehicleSetup(
        state0, n_steps, substeps, log_every, dt, float(scn.g),
        np.asarray(scn.vehicles.offsets_m, dtype=float), H, np.linalg.inv(H), mass, inertia,
        float(scn.vehicles.yaw_desired_rad), thrust_min, thrust_max, law,
        scn.firmware.position_divider, plant, apf, fobs, tobs, pos, att, saf,
        (af.kf, af.ktau, af.arm_l), n_log, info)


class _Limits(NamedTuple):
    mass: np.ndarray
    thrust_max: float
