"""The coupled chain's inputs: configuration, world signals on the grids (simulator side).

:func:`build` adds to :func:`flightstack.setup.vehicle_setup` what only the simulator side
needs: the :class:`flightstack.chain.ChainConfig` and the world signals (leader, obstacles,
disturbances) evaluated on the control and half-substep grids. Used by ``flightstack sim``
(:mod:`flightstack.sim`) and the SITL (:mod:`sitl.world`); never by the firmware.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from flightstack.chain import ChainConfig, Telemetry, Trajectories
from flightstack.setup import eval3, vehicle_setup

#: Step of the backward differences that give the leader's velocity and acceleration, s.
#: Backward (not central) so that a sample at a printed jump does not see the next branch.
LEADER_DIFF_S = 1e-4


class Setup(NamedTuple):
    """Everything :func:`flightstack.chain.fly` needs, by name (what :func:`build` returns)."""

    state0: object        # mixers.airframe.PlantState at t = 0
    cfg: object           # chain.ChainConfig
    traj: object          # chain.Trajectories (world signals on the time grids)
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


def obstacle_grid(scn, t: np.ndarray) -> np.ndarray:
    """Every obstacle of ``scn`` at times ``t``: (len(t), M, 7), rows [x, y, z, radius, vx, vy,
    vz] (the velocity a backward difference over ``LEADER_DIFF_S``, as the leader's; the APF
    reads the first four columns, Extension P the velocity)."""
    out = np.zeros((t.shape[0], len(scn.obstacles), 7))
    for m, ob in enumerate(scn.obstacles):
        out[:, m, :3] = eval3(ob.position_m, t)
        out[:, m, 3] = ob.radius_m
        out[:, m, 4:] = (out[:, m, :3] - eval3(ob.position_m, t - LEADER_DIFF_S)) / LEADER_DIFF_S
    return out


def build(scn, *, duration_s=None, dt_control_s=None, variant=None) -> Setup:
    """Kernel inputs for ``scn`` (a :class:`Setup`)."""
    v = vehicle_setup(scn, duration_s=duration_s, dt_control_s=dt_control_s, variant=variant)
    af = scn.airframe
    cfg = ChainConfig(
        n_steps=v.n_steps, substeps=v.substeps, log_every=v.log_every, dt_control=v.dt_control,
        g=v.g, h=v.h, H=v.H, Hinv=v.Hinv, mass=v.mass, inertia=v.inertia, psi_d=v.psi_d,
        thrust_min=v.thrust_min, thrust_max=v.thrust_max, law=v.law, pos_div=v.pos_div,
        kf=af.kf, ktau=af.ktau, arm_l=af.arm_l, omega_min=af.omega_min, omega_max=af.omega_max,
    )
    # World signals on the grids
    n_steps, dt, substeps = v.n_steps, v.dt_control, v.substeps
    eng = v.info["variant"] == "engineered"
    en = scn.engineered
    tk = np.arange(n_steps + 1) * dt
    leader_exprs = scn.leader.position_c1_m if (eng and en.leader_c1) else scn.leader.position_m
    p_t = eval3(leader_exprs, tk)
    p_t1 = eval3(leader_exprs, tk - LEADER_DIFF_S)
    p_t2 = eval3(leader_exprs, tk - 2 * LEADER_DIFF_S)
    v_t = (p_t - p_t1) / LEADER_DIFF_S
    a_t = (p_t - 2 * p_t1 + p_t2) / LEADER_DIFF_S**2
    th = np.arange(2 * n_steps * substeps + 1) * (dt / substeps / 2.0)
    traj = Trajectories(p_t=p_t, v_t=v_t, a_t=a_t, obs=obstacle_grid(scn, tk),
                        d_half=eval3(scn.disturbances.force_N, th),
                        taud_half=eval3(scn.disturbances.torque_Nm, th))
    return Setup(v.state0, cfg, traj, v.plant, v.apf, v.fobs, v.tobs, v.pos, v.att, v.saf,
                 v.airframe, v.n_log, v.info)


def alloc_telemetry(n_log: int, n: int, n_obs: int = 1):
    """Zeroed output buffers for :func:`flightstack.chain.fly`."""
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
