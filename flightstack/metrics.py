"""``metrics.json`` of a run folder, computed from telemetry (docs/telemetry.md, DESIGN.md).

Not a math module (it writes files); numpy and json only. Symbols of Huang et al. 2020
(doi:10.1016/j.jfranklin.2020.01.014) -> series: ``||X_i - X_t - h_i||`` -> ``e_form``,
``u_i`` -> ``u_W`` (applied: ``u_applied_W``), ``d_i``/``d_hat_i`` -> ``d_W``/``d_hat_W``,
``tau_di``/``tau_hat_di`` -> ``tau_d``/``tau_d_hat``; radii ``d``/``delta`` (danger/sensing) ->
``meta['radii']['danger_*']``/``['sensing_*']``.

Definitions (the keys tools rely on are fixed by DESIGN.md, "Run folder"):

- ``formation_time_s[e]``: over the samples with ``t <= settle_window_s`` (all samples when the
  window is None), the earliest sample time after which every vehicle's ``e_form`` stays
  ``< e`` up to the window's last sample; the first sample's time when it is below ``e``
  throughout; null when it is not below ``e`` at the window's last sample.
- ``final_formation_error_m``: ``max_i e_form[-1, i]`` (last sample of the whole flight).
- ``min_distance_m``: minima over all samples of ``dist_uav`` (centres), ``dist_leader``
  (centres) and ``dist_obstacle`` (to the obstacle's surface); null when there is none (N = 1).
- ``collision``: any of those distances ever ``<`` its danger radius.
- ``peak_force_N`` / ``peak_torque_Nm``: largest Euclidean norm over samples and vehicles of
  ``u_applied_W`` / ``tau_applied_B``.
- ``observer_rms``: ``sqrt(mean_{k: t_k > 5 s, i} ||d_hat - d||^2)``, same for torque.
- ``peak_command_force_N`` / ``peak_command_torque_Nm``: the same norms of the commanded
  ``u_W`` / ``tau_B`` (before saturation); null when the series is not recorded.
- ``stuck_time_s``: a vehicle is *stuck* at sample k when ``e_form[k, i] > 0.5 m`` and
  ``||v_W[k, i] - v_t[k]|| < 0.2 m/s`` (far from its slot and not moving relative to it). Each
  sample stands for the interval to the next one (the last sample for the one before it); the
  longest contiguous stuck run of any vehicle, in seconds. Every sample counts, the first ones
  too: a vehicle that starts at rest far from a hovering leader's slot is stuck until it
  reaches 0.2 m/s. ``stuck_total_s``: the sum over vehicles of every stuck sample's interval.
  Both null without ``v_W`` / ``v_t``.
- ``peak_excursion_m``: ``max_{k, i} (e_form[k, i] - e_form[0, i])``, floored at 0: how far a
  vehicle is thrown beyond its initial slot error.
- ``forced_excursion_m``: ``max_{k, i} b[k, i]``, the displacement from the slot an obstacle
  forces: ``b[k, i] = max_m max(0, r_m + d_obs - ||s_i(k) - X_o,m(k)||)``, with
  ``s_i = X_i - e_form_W,i`` the slot and ``d_obs`` the obstacle's danger radius (no point
  outside every danger shell is nearer the slot than ``b``). 0 without obstacles.
  ``peak_excursion_unforced_m``: ``max_{k, i} (e_form[k, i] - max(e_form[0, i], b[k, i]))``,
  floored at 0: the excursion beyond both the initial error and what an obstacle forces at
  that instant. Both null without ``p_W``/``e_form_W`` or the obstacles' radii.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from flightstack.errors import ConfigError
from flightstack.telemetry import obstacles_of, require, write_json

SCHEMA = 1
METRICS_JSON = "metrics.json"
# Thresholds of formation_time_s, metres; the JSON keys are str(e): "0.1", "0.05", "0.01".
FORMATION_THRESHOLDS_M = (0.1, 0.05, 0.01)
# DESIGN.md: observer RMS "after 5 s" (the observers' transient is over well before then).
OBSERVER_RMS_AFTER_S = 5.0
REQUIRED = ("t", "dist_uav", "dist_leader", "dist_obstacle", "u_applied_W", "tau_applied_B",
            "d_W", "d_hat_W", "tau_d", "tau_d_hat")
#: ``stuck_time_s``: a vehicle farther than this from its slot, m ...
STUCK_ERROR_M = 0.5
#: ... and slower than this relative to it (the leader's velocity), m/s, is stuck.
STUCK_SPEED_MPS = 0.2
RADII = ("danger_uav", "sensing_uav", "danger_leader", "sensing_leader", "danger_obstacle",
         "sensing_obstacle")


def _float(x: object) -> float | None:
    """A finite Python float, or None."""
    if x is None:
        return None
    f = float(x)
    return f if np.isfinite(f) else None


def _nanmin(a: np.ndarray) -> float | None:
    a = np.asarray(a, dtype=np.float64)
    finite = a[np.isfinite(a)]
    return float(finite.min()) if finite.size else None


def _nanmax(a: np.ndarray) -> float | None:
    a = np.asarray(a, dtype=np.float64)
    finite = a[np.isfinite(a)]
    return float(finite.max()) if finite.size else None


def formation_error_norms(tel: Mapping[str, np.ndarray]) -> np.ndarray:
    """``e_form`` (K, N), or the norm of ``e_form_W`` when only that is recorded."""
    if "e_form" in tel:
        return np.asarray(tel["e_form"], dtype=np.float64)
    require(tel, ("e_form_W",))
    return np.linalg.norm(np.asarray(tel["e_form_W"], dtype=np.float64), axis=-1)


def formation_time(t: np.ndarray, e_form: np.ndarray, threshold_m: float,
                   settle_window_s: float | None) -> float | None:
    """Earliest sample time after which every ``e_form[:, i] < threshold_m`` to the window's end.

    Only samples with ``t <= settle_window_s`` count (all when None). A NaN error counts as not
    below the threshold. Returns None when the last sample of the window is not below it.
    """
    t = np.asarray(t, dtype=np.float64)
    e = np.asarray(e_form, dtype=np.float64).reshape(t.shape[0], -1)
    in_window = np.ones(t.shape, bool) if settle_window_s is None else t <= settle_window_s
    tw, ew = t[in_window], e[in_window]
    if tw.size == 0:
        return None
    ok = np.all(ew < threshold_m, axis=1)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    first_good = 0 if bad.size == 0 else bad[-1] + 1
    return float(tw[first_good])


def _radius(meta: Mapping[str, object], name: str) -> float:
    radii = meta.get("radii")
    if not isinstance(radii, Mapping) or name not in radii:
        raise ConfigError("meta.json", f"radii.{name}", None, "radius missing from run meta")
    return float(radii[name])


def _rms_norm(err: np.ndarray) -> float | None:
    """sqrt(mean over samples and vehicles of ||err||^2); None without samples."""
    if err.shape[0] == 0:
        return None
    return _float(np.sqrt(np.mean(np.sum(err * err, axis=-1))))


def sample_intervals(t: np.ndarray) -> np.ndarray:
    """The interval each sample stands for: ``t[k+1] - t[k]``; the last sample repeats the one
    before it (0 for a single sample)."""
    t = np.asarray(t, dtype=np.float64)
    if t.shape[0] < 2:
        return np.zeros(t.shape)
    d = np.diff(t)
    return np.append(d, d[-1])


def stuck_times(t: np.ndarray, e_form: np.ndarray, v_W: np.ndarray, v_t: np.ndarray,
                error_m: float = STUCK_ERROR_M,
                speed_mps: float = STUCK_SPEED_MPS) -> tuple[float, float]:
    """``(longest contiguous stuck interval over vehicles, total stuck time summed over
    vehicles)``, seconds; a vehicle is stuck at a sample when ``e_form > error_m`` and
    ``||v_W - v_t|| < speed_mps`` (module docstring). NaN counts as not stuck."""
    t = np.asarray(t, dtype=np.float64)
    e = np.asarray(e_form, dtype=np.float64).reshape(t.shape[0], -1)
    rel = np.linalg.norm(np.asarray(v_W, np.float64) - np.asarray(v_t, np.float64)[:, None, :],
                         axis=-1)
    stuck = (e > error_m) & (rel < speed_mps)
    w = sample_intervals(t)
    total = float(np.sum(w[:, None] * stuck))
    longest = 0.0
    for i in range(stuck.shape[1]):
        run = 0.0
        for k in np.flatnonzero(stuck[:, i]):
            # contiguous with the previous stuck sample?
            run = run + w[k] if k > 0 and stuck[k - 1, i] else w[k]
            longest = max(longest, run)
    return longest, total


def all_finite(tel: Mapping[str, np.ndarray]) -> bool:
    """True when every logged value is finite; ``dist_obstacle`` may be +inf, which there
    means that no obstacle is sensed (docs/telemetry.md), not a value gone wrong."""
    for name, a in tel.items():
        a = np.asarray(a, float)
        if name == "dist_obstacle":
            a = np.where(a == np.inf, 0.0, a)
        if not np.all(np.isfinite(a)):
            return False
    return True


def peak_excursion(e_form: np.ndarray) -> float | None:
    """``max_{k,i} (e_form[k, i] - e_form[0, i])`` floored at 0; None without samples."""
    e = np.asarray(e_form, dtype=np.float64)
    if e.shape[0] == 0:
        return None
    x = _nanmax(e - e[:1])
    return None if x is None else max(0.0, x)


def forced_displacement(tel: Mapping[str, np.ndarray], meta: Mapping[str, object],
                        d_obs: float) -> np.ndarray | None:
    """``b`` (K, N): the distance from each slot to the nearest point outside every obstacle's
    danger shell, ``max_m max(0, r_m + d_obs - ||s_i - X_o,m||)`` (0 where the slot is outside);
    None without ``p_W``/``e_form_W`` or when an obstacle's radius is unknown."""
    if "p_W" not in tel or "e_form_W" not in tel:
        return None
    slot = np.asarray(tel["p_W"], np.float64) - np.asarray(tel["e_form_W"], np.float64)
    b = np.zeros(slot.shape[:2])
    for centres, radius in obstacles_of(tel, meta):
        if radius is None:
            return None
        dist = np.linalg.norm(slot - centres[:, None, :], axis=-1)
        b = np.maximum(b, radius + d_obs - dist)
    return b


def peak_excursion_unforced(e_form: np.ndarray, b: np.ndarray | None) -> float | None:
    """``max_{k,i} (e_form[k, i] - max(e_form[0, i], b[k, i]))`` floored at 0; None without
    samples or ``b``."""
    e = np.asarray(e_form, dtype=np.float64)
    if b is None or e.shape[0] == 0:
        return None
    x = _nanmax(e - np.maximum(e[:1], b))
    return None if x is None else max(0.0, x)


def _peak_norm(tel: Mapping[str, np.ndarray], key: str) -> float | None:
    if key not in tel:
        return None
    return _nanmax(np.linalg.norm(np.asarray(tel[key], float), axis=-1))


def compute_metrics(tel: Mapping[str, np.ndarray], meta: Mapping[str, object]) -> dict:
    """The ``metrics.json`` dict (schema 1) of one run; see the module docstring.

    Raises :class:`ConfigError` when a required series or a danger radius is missing.
    """
    require(tel, REQUIRED)
    t = np.asarray(tel["t"], dtype=np.float64)
    e_form = formation_error_norms(tel)
    n = int(meta.get("n_vehicles", e_form.shape[1]))
    settle = meta.get("settle_window_s")
    settle = None if settle is None else float(settle)
    duration = _float(meta.get("duration_s", t[-1] - t[0]))
    wall = _float(meta.get("wall_s"))
    rtf = duration / wall if duration is not None and wall is not None and wall > 0 else None

    dist = {
        "uav_uav": np.asarray(tel["dist_uav"], dtype=np.float64),
        "uav_leader": np.asarray(tel["dist_leader"], dtype=np.float64),
        "uav_obstacle": np.asarray(tel["dist_obstacle"], dtype=np.float64),
    }
    danger = {
        "uav_uav": _radius(meta, "danger_uav"),
        "uav_leader": _radius(meta, "danger_leader"),
        "uav_obstacle": _radius(meta, "danger_obstacle"),
    }
    collisions = {k: bool(np.any(d < danger[k])) for k, d in dist.items()}
    forced = forced_displacement(tel, meta, danger["uav_obstacle"])
    first_collision = None
    for k, d in dist.items():
        hit = np.flatnonzero(np.any(d.reshape(t.shape[0], -1) < danger[k], axis=1))
        if hit.size and (first_collision is None or t[hit[0]] < first_collision):
            first_collision = float(t[hit[0]])

    after = t > OBSERVER_RMS_AFTER_S
    d_err = (np.asarray(tel["d_hat_W"], float) - np.asarray(tel["d_W"], float))[after]
    tau_err = (np.asarray(tel["tau_d_hat"], float) - np.asarray(tel["tau_d"], float))[after]

    m: dict = {
        "schema": SCHEMA,
        "scenario": meta.get("scenario"),
        "mode": meta.get("mode"),
        "variant": meta.get("variant"),
        "n_vehicles": n,
        "duration_s": duration,
        "wall_s": wall,
        "realtime_factor": rtf,
        "formation_time_s": {
            str(e): formation_time(t, e_form, e, settle) for e in FORMATION_THRESHOLDS_M
        },
        "settle_window_s": settle,
        "final_formation_error_m": _nanmax(e_form[-1]),
        "final_formation_error_per_vehicle_m": [_float(x) for x in e_form[-1]],
        "min_distance_m": {k: _nanmin(d) for k, d in dist.items()},
        "collision": any(collisions.values()),
        "collisions": collisions,
        "first_collision_s": first_collision,
        "peak_force_N": _nanmax(np.linalg.norm(np.asarray(tel["u_applied_W"], float), axis=-1)),
        "peak_torque_Nm": _nanmax(
            np.linalg.norm(np.asarray(tel["tau_applied_B"], float), axis=-1)),
        "peak_command_force_N": _peak_norm(tel, "u_W"),
        "peak_command_torque_Nm": _peak_norm(tel, "tau_B"),
        "peak_excursion_m": peak_excursion(e_form),
        "forced_excursion_m": None if forced is None else _nanmax(forced),
        "peak_excursion_unforced_m": peak_excursion_unforced(e_form, forced),
        "stuck_time_s": None,
        "stuck_total_s": None,
        "observer_rms": {"force_N": _rms_norm(d_err), "torque_Nm": _rms_norm(tau_err)},
        "n_samples": int(t.shape[0]),
        "all_finite": all_finite(tel),
    }
    if "v_W" in tel and "v_t" in tel:
        longest, total = stuck_times(t, e_form, tel["v_W"], tel["v_t"])
        m["stuck_time_s"], m["stuck_total_s"] = longest, total
    if "e_psi" in tel:
        e_psi = np.asarray(tel["e_psi"], dtype=np.float64)
        m["final_yaw_error_rad"] = _nanmax(np.abs(e_psi[-1]))
    if "thrust" in tel:
        m["peak_thrust_N"] = _nanmax(tel["thrust"])
    if "rotor_sat" in tel:
        # Fraction of samples in which any rotor of vehicle i is saturated; the worst vehicle.
        sat = np.asarray(tel["rotor_sat"]).astype(bool)
        frac = np.mean(np.any(sat, axis=-1), axis=0)
        m["max_rotor_saturation_fraction"] = _nanmax(frac)
    if "Theta" in tel:
        th = np.asarray(tel["Theta"], dtype=np.float64)
        # Tilt = angle between body z and world z: cos(tilt) = cos(phi) cos(theta) (ZYX).
        cos_tilt = np.clip(np.cos(th[..., 0]) * np.cos(th[..., 1]), -1.0, 1.0)
        tilt = _nanmax(np.arccos(cos_tilt))
        m["max_tilt_rad"] = tilt
        m["max_tilt_deg"] = None if tilt is None else float(np.degrees(tilt))
    if "loop" in meta:
        m["loop"] = meta["loop"]
    return m


def write_metrics(run_dir: str | Path, metrics: Mapping[str, object]) -> Path:
    """Write ``metrics.json`` into ``run_dir`` (``allow_nan=False``; NaN/inf/None -> null)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return write_json(run_dir / METRICS_JSON, dict(metrics))
