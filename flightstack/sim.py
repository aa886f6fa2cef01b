"""``flightstack sim``: the scenario flown in one process through the full coupled chain.

Builds the kernel parameters from a :class:`flightstack.scenario.Scenario`, precomputes the
world signals (leader, obstacle, disturbances) from the scenario's expressions, flies
:func:`flightstack.chain.fly` compiled with numba (:mod:`flightstack.accel`), and writes the run
folder: ``telemetry.npz``/``.csv``, ``meta.json``, ``metrics.json``, PNG plots.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from flightstack import accel
from flightstack.errors import ConfigError

KERNEL_MODULES = [
    "flightstack.mathutil",
    "flightstack.euler",
    "flightstack.apf",
    "flightstack.observers",
    "flightstack.position_law",
    "flightstack.safety",
    "flightstack.attitude_law",
    "mixers.allocation",
    "sitl.dynamics",
    "flightstack.chain",
    "flightstack.distributed",
]

#: Step of the backward differences that give the leader's velocity and acceleration, s.
#: Backward (not central) so that a sample at a printed jump does not see the next branch.
LEADER_DIFF_S = 1e-4

_COMPILED: dict[str, object] | None = None


def compiling(show: bool = True):
    """Context manager: report numba's compilations of the kernel on stderr (``show``), or
    nothing. Compiles nothing itself; the first calls of the kernel's functions inside do."""
    import contextlib

    if not show:
        return contextlib.nullcontext()
    return accel.compile_progress(kernel(True))


def kernel(compiled: bool = True) -> dict[str, object]:
    """The chain's functions, compiled (cached on disk by numba) or plain Python."""
    global _COMPILED
    if not compiled:
        import importlib

        out: dict[str, object] = {}
        for name in KERNEL_MODULES:
            m = importlib.import_module(name)
            out.update({k: v for k, v in vars(m).items() if callable(v)})
        return out
    if _COMPILED is None:
        _COMPILED = accel.compile_modules(KERNEL_MODULES)
    return _COMPILED


def _eval3(exprs, t: np.ndarray) -> np.ndarray:
    return np.stack([np.broadcast_to(e.evaluate(t), t.shape).astype(float) for e in exprs],
                    axis=-1)


class Setup(NamedTuple):
    """Everything :func:`flightstack.chain.fly` needs, by name (what :func:`build` returns)."""

    state0: object        # sitl.dynamics.PlantState at t = 0
    cfg: object           # chain.ChainConfig
    traj: object          # chain.Trajectories (world signals on the time grids)
    plant: object         # sitl.dynamics.PlantParams
    apf: object           # apf.APFParams
    fobs: object          # observers.ForceObserverParams
    tobs: object          # observers.TorqueObserverParams
    pos: object           # position_law.PositionParams
    att: object           # attitude_law.AttitudeParams
    saf: object           # safety.SafetyParams (Extensions S and D)
    airframe: tuple       # (kf, ktau, arm_l)
    n_log: int
    info: dict


def obstacle_grid(scn, t: np.ndarray) -> np.ndarray:
    """Every obstacle of ``scn`` at times ``t``: (len(t), M, 4), rows [x, y, z, radius]."""
    out = np.zeros((t.shape[0], len(scn.obstacles), 4))
    for m, ob in enumerate(scn.obstacles):
        out[:, m, :3] = _eval3(ob.position_m, t)
        out[:, m, 3] = ob.radius_m
    return out


def obstacle_speed_bound(scn) -> float:
    """chi of Eq. (38) for the swarm: the largest of the obstacles' bounds (0 without any)."""
    return scn.chi_mps


def safety_params(scn, cfg, att) -> object:
    """Extensions S and D from the scenario's ``[engineered]`` table and the real limits.

    The braking acceleration is ``brake_frac`` of the smallest acceleration the vehicle can
    produce in any direction with the tilt limit, the thrust cap and the smallest vertical
    demand it flies with: ``min(g tan(tilt_max), T_max / m - g, g - ua3_min)``.
    """
    from flightstack.safety import SafetyParams

    en = scn.engineered
    g = float(scn.g)
    m_max = float(np.max(cfg.mass))
    capacity = min(g * math.tan(att.tilt_max), cfg.thrust_max / m_max - g, g - att.ua3_min)
    if not capacity > 0.0:
        raise ConfigError(scn.path, "engineered.tilt_max_deg", en.tilt_max_deg,
                          f"the vehicle has no braking authority left (tilt, thrust cap and "
                          f"ua3_min give {capacity:.3g} m/s^2)")
    return SafetyParams(en.safety_filter, en.brake_frac * capacity, en.t_react_s, en.gamma,
                        en.safety_margin_m, math.sqrt(3.0) * obstacle_speed_bound(scn),
                        capacity * en.accel_max_frac, en.slide_mps, en.escape_error_m,
                        en.escape_gain, 60)


def build(scn, *, duration_s=None, dt_control_s=None, variant=None) -> Setup:
    """Kernel inputs for ``scn`` (a :class:`Setup`)."""
    from flightstack.apf import APFParams
    from flightstack.attitude_law import AttitudeParams
    from flightstack.chain import ChainConfig, Trajectories, initial_state
    from flightstack.distributed import LAW_EXCHANGE, LAW_JACOBI
    from flightstack.observers import ForceObserverParams, TorqueObserverParams
    from flightstack.position_law import PositionParams
    from flightstack.safety import safety_params_off
    from sitl.dynamics import PlantParams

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
    cfg = ChainConfig(
        n_steps=n_steps, substeps=substeps, log_every=log_every, dt_control=dt, g=float(scn.g),
        h=np.asarray(scn.vehicles.offsets_m, dtype=float), H=H, Hinv=np.linalg.inv(H),
        mass=mass, inertia=inertia, psi_d=float(scn.vehicles.yaw_desired_rad),
        thrust_min=4.0 * af.kf * af.omega_min**2,
        thrust_max=(en.thrust_max_frac if eng else 1.0) * thrust_max_rotors,
        law=(LAW_JACOBI if scn.firmware.law == "jacobi" else LAW_EXCHANGE) if eng else -1,
        pos_div=scn.firmware.position_divider,
        kf=af.kf, ktau=af.ktau, arm_l=af.arm_l, omega_min=af.omega_min, omega_max=af.omega_max,
    )
    # World signals on the grids
    tk = np.arange(n_steps + 1) * dt
    leader_exprs = scn.leader.position_c1_m if (eng and en.leader_c1) else scn.leader.position_m
    p_t = _eval3(leader_exprs, tk)
    p_t1 = _eval3(leader_exprs, tk - LEADER_DIFF_S)
    p_t2 = _eval3(leader_exprs, tk - 2 * LEADER_DIFF_S)
    v_t = (p_t - p_t1) / LEADER_DIFF_S
    a_t = (p_t - 2 * p_t1 + p_t2) / LEADER_DIFF_S**2
    th = np.arange(2 * n_steps * substeps + 1) * (dt / substeps / 2.0)
    traj = Trajectories(p_t=p_t, v_t=v_t, a_t=a_t, obs=obstacle_grid(scn, tk),
                        d_half=_eval3(scn.disturbances.force_N, th),
                        taud_half=_eval3(scn.disturbances.torque_Nm, th))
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
                             en.apf_rate_max, en.hysteresis, en.local_apf, en.q_norm_ratio)
        att = AttitudeParams(en.beta2, at.b, at.lam, en.eta4, at.eta5, at.alpha2, at.u_s,
                             en.filter_wn, math.radians(en.tilt_max_deg), en.ua3_min)
    else:
        pos = PositionParams(ps.beta1, ps.a, ps.k, ps.zeta, ps.eta1, ps.eta2, ps.alpha1, ps.u_s,
                             obstacle_speed_bound(scn), inf, inf, inf, 0.0, False)
        att = AttitudeParams(at.beta2, at.b, at.lam, at.eta4, at.eta5, at.alpha2, at.u_s,
                             en.filter_wn, math.radians(89.0), 0.1)
    saf = safety_params(scn, cfg, att) if eng else safety_params_off()
    # each rotor starts at its own vehicle's hover speed (equal masses: one value, as before)
    omega_hover = np.array([[math.sqrt(float(m) * scn.g / (4.0 * af.kf))] for m in mass])
    state0 = initial_state(np.asarray(scn.vehicles.initial_position_m, dtype=float),
                           omega_hover, n)
    n_log = n_steps // log_every + 1
    info = {"variant": variant, "duration_s": duration, "dt_control_s": dt,
            "dt_plant_s": dt / substeps, "dt_log_s": dt * log_every, "n_vehicles": n,
            "thrust_max_N": cfg.thrust_max}
    return Setup(state0, cfg, traj, plant, apf, fobs, tobs, pos, att, saf,
                 (af.kf, af.ktau, af.arm_l), n_log, info)


def alloc_telemetry(n_log: int, n: int, n_obs: int = 1):
    """Zeroed output buffers for :func:`flightstack.chain.fly`."""
    from flightstack.chain import Telemetry

    npairs = n * (n - 1) // 2
    shapes = {
        "t": (n_log,), "thrust": (n_log, n), "U": (n_log,), "p_t": (n_log, 3),
        "v_t": (n_log, 3), "p_o": (n_log, n_obs, 3), "e_form": (n_log, n),
        "e_psi": (n_log, n),
        "dist_uav": (n_log, npairs), "dist_leader": (n_log, n), "dist_obstacle": (n_log, n),
        "sigma": (n_log, n), "omega": (n_log, n, 4), "omega_cmd": (n_log, n, 4),
    }
    fields = {}
    for name in Telemetry._fields:
        if name == "rotor_sat":
            fields[name] = np.zeros((n_log, n, 4), dtype=np.bool_)
        else:
            fields[name] = np.zeros(shapes.get(name, (n_log, n, 3)))
    return Telemetry(**fields)


def fly_scenario(scn, *, duration_s=None, dt_control_s=None, variant=None, compiled=True):
    """Fly ``scn``; return ``(telemetry dict, info dict)`` (info has wall_s, ok)."""
    b = build(scn, duration_s=duration_s, dt_control_s=dt_control_s, variant=variant)
    info = b.info
    tel = alloc_telemetry(b.n_log, b.state0.p_W.shape[0], b.traj.obs.shape[1])
    k = kernel(compiled)
    t0 = time.perf_counter()
    _, n_done, ok = k["fly"](b.state0, b.cfg, b.traj, b.plant, b.apf, b.fobs, b.tobs, b.pos,
                             b.att, b.saf, b.airframe[0], b.airframe[1], b.airframe[2], tel)
    wall = time.perf_counter() - t0
    out = {name: np.asarray(getattr(tel, name))[:n_done] for name in tel._fields}
    info.update({"wall_s": wall, "ok": bool(ok), "n_logged": int(n_done),
                 "realtime_factor": info["duration_s"] / wall if wall > 0 else None})
    return out, info


def run_sim(scenario, out_dir, *, duration_s=None, dt_control_s=None, variant=None,
            ideal_force=False, progress=True, csv=False, plots=True) -> dict:
    """Fly ``scenario`` (a Scenario) and write the run folder ``out_dir``; return the metrics.

    ``csv``: also write ``telemetry.csv``; ``plots``: draw the report (else ``flightstack report
    DIR`` draws it later).
    """
    from flightstack.gather import run_meta
    from flightstack.metrics import compute_metrics, write_metrics
    from flightstack.report import draw_report
    from flightstack.telemetry import save_telemetry

    if ideal_force:
        raise ConfigError("--ideal-force", "ideal_force", True,
                          "the ideal-force diagnostic is not implemented; the coupled chain is")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if progress:
        print(f"flying {scenario.name} ({variant or scenario.variant}) ...", file=sys.stderr)
    # Compile (or load from numba's disk cache) with a 10 ms flight first, so that wall_s and
    # realtime_factor measure the flight, not the compilation (reported as compile_s).
    t0 = time.perf_counter()
    with compiling(progress):
        fly_scenario(scenario, duration_s=0.01, dt_control_s=dt_control_s, variant=variant)
    compile_s = time.perf_counter() - t0
    tel, info = fly_scenario(scenario, duration_s=duration_s, dt_control_s=dt_control_s,
                             variant=variant)
    compile_and_fly = time.perf_counter() - t0
    meta = run_meta(scenario, {**info, "compile_s": compile_s,
                               "wall_with_compile_s": compile_and_fly}, "sim")
    save_telemetry(out, tel, meta, csv=csv)
    metrics = compute_metrics(tel, meta)
    metrics["completed"] = info["ok"]
    write_metrics(out, metrics)
    if plots:
        draw_report(out)
    (out / "sim.log").write_text(json.dumps(info, indent=2) + "\n")
    return metrics
