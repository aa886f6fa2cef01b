"""Assemble a firmware-path flight (``run`` or the replay) into the run folder of ``sim``.

The SITL records the ground truth, each vehicle its commands and estimates; this module merges
them into the telemetry keys of :class:`flightstack.chain.Telemetry` (plus the estimates),
derives formation errors, distances and the potential from the truth, and writes
``telemetry.npz``/``.csv``, ``meta.json``, ``metrics.json`` and the plots.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from flightstack.apf import APFParams, apf_distances, apf_potential
from flightstack.attitude_law import wrap_pi


def run_meta(scenario, info: Mapping[str, object], mode: str) -> dict:
    """``meta.json`` of a run folder (shared by ``sim`` and the firmware path)."""
    ap = scenario.apf
    meta = {
        "scenario": scenario.name, "mode": mode, "variant": info.get("variant"),
        "n_vehicles": info["n_vehicles"], "duration_s": info["duration_s"],
        "settle_window_s": scenario.settle_window_s, "wall_s": info.get("wall_s"),
        "dt_control_s": info["dt_control_s"], "dt_plant_s": info["dt_plant_s"],
        "dt_log_s": info["dt_log_s"], "ok": info.get("ok"),
        "radii": {"danger_uav": ap.danger_uav_m, "sensing_uav": ap.sensing_uav_m,
                  "danger_leader": ap.danger_leader_m, "sensing_leader": ap.sensing_leader_m,
                  "danger_obstacle": ap.danger_obstacle_m,
                  "sensing_obstacle": ap.sensing_obstacle_m},
        "omega_min_rad_s": scenario.airframe.omega_min,
        "omega_max_rad_s": scenario.airframe.omega_max,
        "obstacle_radii_m": [ob.radius_m for ob in scenario.obstacles],
        "thrust_max_N": info.get("thrust_max_N"),
        "pwm_min_us": scenario.airframe.pwm_min_us,
        "pwm_max_us": scenario.airframe.pwm_max_us,
    }
    for k in ("compile_s", "wall_with_compile_s"):
        if k in info:
            meta[k] = info[k]
    return meta


def assemble(truth: Mapping[str, np.ndarray], fw_logs: Sequence[Mapping[str, np.ndarray]],
             h: np.ndarray, psi_d: float, apf: APFParams,
             obstacle_radii: Sequence[float]) -> dict[str, np.ndarray]:
    """Telemetry of the whole swarm from the SITL's truth and the vehicles' logs.

    ``truth["p_o"]`` is (K, M, 3), the obstacles' centres; ``obstacle_radii`` their radii.
    """
    n_samples = min([len(truth["t"])] + [len(f["t"]) for f in fw_logs])
    if n_samples == 0:
        raise RuntimeError("no telemetry sample was recorded (the flight never made its "
                           "first step; see the processes' logs)")
    tel = {k: np.asarray(v)[:n_samples] for k, v in truth.items()}
    for key in fw_logs[0]:
        if key == "t":
            continue
        tel[key] = np.stack([np.asarray(f[key])[:n_samples]
                                                  for f in fw_logs], axis=1)
    tel["rotor_sat"] = tel["rotor_sat"].astype(bool)
    p = tel["p_W"]
    n = p.shape[1]
    e_w = p - tel["p_t"][:, None, :] - h[None, :, :]
    tel["e_form_W"] = e_w
    tel["e_form"] = np.linalg.norm(e_w, axis=2)
    tel["e_psi"] = wrap_pi(tel["Theta"][:, :, 2] - psi_d)
    npairs = n * (n - 1) // 2
    dist_uav = np.zeros((n_samples, npairs))
    dist_leader = np.zeros((n_samples, n))
    dist_obs = np.zeros((n_samples, n))
    U = np.zeros(n_samples)
    iu = np.triu_indices(n, 1)
    obs = np.zeros((len(obstacle_radii), 4))
    obs[:, 3] = np.asarray(obstacle_radii, dtype=float)
    for k in range(n_samples):
        obs[:, :3] = tel["p_o"][k]
        d_uav, d_lead, d_o = apf_distances(p[k], tel["p_t"][k], obs)
        dist_uav[k] = d_uav[iu]
        dist_leader[k] = d_lead
        dist_obs[k] = d_o
        U[k] = apf_potential(p[k], tel["p_t"][k], obs, apf)
    tel.update(dist_uav=dist_uav, dist_leader=dist_leader, dist_obstacle=dist_obs, U=U)
    return tel


def write_run_folder(out: Path, tel: Mapping[str, np.ndarray], meta: dict,
                     extra_metrics: Mapping[str, object] | None = None, *,
                     draw: bool = True, csv: bool = False) -> dict:
    """Write telemetry (``csv``: also ``telemetry.csv``), metrics and (``draw``) the plots into
    ``out``; return the metrics."""
    from flightstack.metrics import compute_metrics, write_metrics
    from flightstack.report import draw_report
    from flightstack.telemetry import save_telemetry

    out.mkdir(parents=True, exist_ok=True)
    save_telemetry(out, tel, meta, csv=csv)
    metrics = compute_metrics(tel, meta)
    metrics["completed"] = bool(meta.get("ok"))
    if extra_metrics:
        metrics.update(extra_metrics)
    write_metrics(out, metrics)
    if draw:
        draw_report(out)
    return metrics
