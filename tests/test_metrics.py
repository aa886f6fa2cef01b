"""Tests of flightstack.telemetry (run-folder files) and flightstack.metrics (metrics.json)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flightstack.errors import ConfigError
from flightstack.metrics import compute_metrics, formation_time, write_metrics
from flightstack.telemetry import (
    SERIES,
    csv_columns,
    load_telemetry,
    n_from_pairs,
    pair_list,
    save_telemetry,
)

RADII = {"danger_uav": 1.0, "sensing_uav": 2.5, "danger_leader": 1.0, "sensing_leader": 2.5,
         "danger_obstacle": 1.0, "sensing_obstacle": 2.5}
DT = 0.01
# Amplitudes and time constant of the synthetic exponential formation error A_i exp(-t / TAU).
AMPL = np.array([1.0, 2.0, 0.5])
TAU = 2.0


def synthetic(n: int = 3, duration: float = 20.0) -> tuple[dict, dict]:
    """Telemetry whose metrics are known by construction.

    e_form_i = AMPL_i exp(-t/TAU); all distances 3 m; u_applied = 0 except [3, 4, 12] N (norm
    13) at one sample; tau_applied = 0 except [0, 0.6, 0.8] N m (norm 1) at one sample;
    observer force error = 10 N per axis until 5 s and [0.3, 0.4, 0] N (norm 0.5) after;
    torque error [0, 0, 0.1] N m after 5 s.
    """
    k = int(round(duration / DT)) + 1
    t = np.arange(k) * DT
    p = n * (n - 1) // 2
    e_form = np.resize(AMPL, n)[None, :] * np.exp(-t[:, None] / TAU)
    e_vec = np.zeros((k, n, 3))
    e_vec[:, :, 0] = e_form
    u = np.zeros((k, n, 3))
    u[k // 3, n - 1] = [3.0, 4.0, 12.0]
    tau = np.zeros((k, n, 3))
    tau[k // 2, 0] = [0.0, 0.6, 0.8]
    d = np.zeros((k, n, 3))
    d_hat = np.zeros((k, n, 3))
    d_hat[t <= 5.0] = 10.0
    d_hat[t > 5.0] = [0.3, 0.4, 0.0]
    tau_d = np.zeros((k, n, 3))
    tau_d_hat = np.zeros((k, n, 3))
    tau_d_hat[t > 5.0] = [0.0, 0.0, 0.1]
    tel = {
        "t": t,
        "p_W": np.zeros((k, n, 3)), "v_W": np.zeros((k, n, 3)),
        "Theta": np.zeros((k, n, 3)), "Theta_d": np.zeros((k, n, 3)),
        "u_W": u.copy(), "u_applied_W": u, "thrust": np.full((k, n), 11.8),
        "tau_B": tau.copy(), "tau_applied_B": tau,
        "omega": np.full((k, n, 4), 400.0), "omega_cmd": np.full((k, n, 4), 400.0),
        "rotor_sat": np.zeros((k, n, 4), bool),
        "d_W": d, "d_hat_W": d_hat, "tau_d": tau_d, "tau_d_hat": tau_d_hat,
        "U": np.zeros(k), "p_t": np.zeros((k, 3)), "v_t": np.zeros((k, 3)),
        "p_o": np.zeros((k, 3)),
        "e_form_W": e_vec, "e_form": e_form, "e_psi": np.zeros((k, n)),
        "dist_uav": np.full((k, p), 3.0), "dist_leader": np.full((k, n), 3.0),
        "dist_obstacle": np.full((k, n), 3.0), "sigma": np.ones((k, n)),
    }
    meta = {"scenario": "synthetic", "mode": "sim", "variant": "engineered", "n_vehicles": n,
            "duration_s": duration, "settle_window_s": 15.0, "radii": dict(RADII),
            "wall_s": 4.0, "dt_control_s": 0.002, "dt_plant_s": 0.0005}
    return tel, meta


def first_sample_after(t: np.ndarray, t_star: float) -> float:
    return float(t[np.flatnonzero(t > t_star)[0]])


# ---------------------------------------------------------------- telemetry files


def test_synthetic_covers_every_documented_series():
    """GIVEN the synthetic telemetry WHEN compared with SERIES THEN it holds every series.

    (So the round-trip and report tests exercise the whole documented format.)
    """
    tel, _ = synthetic()
    assert set(SERIES) == set(tel)


def test_save_load_round_trip(tmp_path):
    """GIVEN telemetry with float, bool and extra series WHEN saved and loaded THEN arrays
    (values, dtypes, shapes) and meta come back exactly."""
    tel, meta = synthetic(n=4, duration=1.0)
    tel["rotor_sat"][3, 2, 1] = True
    tel["pwm_us"] = np.full((tel["t"].shape[0], 4, 4), 1500, dtype=np.int64)  # an extra series
    meta["loop"] = {"rate_hz": 500, "overrun_ratio": np.float64(0.0)}
    save_telemetry(tmp_path, tel, meta, csv=True)
    tel2, meta2 = load_telemetry(tmp_path)
    assert set(tel2) == set(tel)
    for k, a in tel.items():
        assert tel2[k].dtype == a.dtype, k
        np.testing.assert_array_equal(tel2[k], a, err_msg=k)
    assert meta2 == json.loads(json.dumps(meta, default=float))
    assert (tmp_path / "telemetry.npz").stat().st_size > 0


def test_csv_columns_and_values(tmp_path):
    """GIVEN telemetry of 3 vehicles WHEN the CSV is written THEN it has one column per scalar
    series with the documented names and the values of the arrays."""
    tel, meta = synthetic(n=3, duration=0.5)
    tel["p_W"][:, 2, 0] = np.linspace(-1.0, 1.0, tel["t"].shape[0])
    tel["omega"][:, 0, 3] = 123.25
    tel["dist_uav"][:, 2] = 7.5  # pair (1, 2)
    tel["Theta"][:, 1, 2] = 0.1
    save_telemetry(tmp_path, tel, meta, csv=True)
    lines = (tmp_path / "telemetry.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert len(lines) == tel["t"].shape[0] + 1
    expected_cols = sum(int(np.prod(a.shape[1:])) for a in tel.values())
    assert len(header) == expected_cols == len(set(header))
    data = np.loadtxt(tmp_path / "telemetry.csv", delimiter=",", skiprows=1)
    col = {name: data[:, j] for j, name in enumerate(header)}
    # Values written with %.10g: relative error <= 5e-10.
    np.testing.assert_allclose(col["t"], tel["t"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(col["p_W[2].x"], tel["p_W"][:, 2, 0], rtol=1e-9, atol=1e-12)
    assert np.all(col["omega[0][3]"] == 123.25)
    assert np.all(col["dist_uav[1-2]"] == 7.5)
    assert np.all(col["Theta[1].psi"] == 0.1)
    assert np.all(col["p_t.z"] == 0.0)
    assert np.all(col["rotor_sat[2][0]"] == 0.0)
    assert "e_form[2]" in col and "U" in col


def test_csv_names_order_matches_matrix():
    """GIVEN a series with distinct values per component WHEN flattened for the CSV THEN each
    column name labels the value of that component (C order)."""
    k = 2
    tel = {"t": np.zeros(k), "p_W": np.arange(k * 2 * 3, dtype=float).reshape(k, 2, 3)}
    names, m = csv_columns(tel)
    j = names.index("p_W[1].y")
    np.testing.assert_array_equal(m[:, j], tel["p_W"][:, 1, 1])


@given(st.integers(min_value=1, max_value=30))
def test_pairs_count_inverts(n):
    """GIVEN N vehicles WHEN listing pairs THEN there are N(N-1)/2, ordered, and P gives N back."""
    pairs = pair_list(n)
    assert len(pairs) == n * (n - 1) // 2
    assert pairs == sorted(pairs) and all(i < j for i, j in pairs)
    if n > 1:
        assert n_from_pairs(len(pairs)) == n


def test_load_missing_files_and_keys(tmp_path):
    """GIVEN folders lacking a file or a series WHEN loaded THEN ConfigError names the file and
    key."""
    with pytest.raises(ConfigError) as exc:
        load_telemetry(tmp_path)
    assert "telemetry.npz" in exc.value.file
    tel, meta = synthetic(duration=0.2)
    save_telemetry(tmp_path, tel, meta, csv=False)
    (tmp_path / "meta.json").unlink()
    with pytest.raises(ConfigError) as exc:
        load_telemetry(tmp_path)
    assert "meta.json" in exc.value.file
    save_telemetry(tmp_path, {"t": tel["t"]}, meta, csv=False)
    with pytest.raises(ConfigError) as exc:
        load_telemetry(tmp_path, required=("p_W",))
    assert exc.value.key == "p_W"


def test_save_rejects_inconsistent_lengths(tmp_path):
    """GIVEN a series whose first axis is not K WHEN saved THEN ConfigError names it."""
    with pytest.raises(ConfigError) as exc:
        save_telemetry(tmp_path, {"t": np.zeros(5), "U": np.zeros(4)}, {})
    assert exc.value.key == "U"


# ---------------------------------------------------------------- metrics


def test_metrics_known_by_construction():
    """GIVEN exponential errors, a force and torque peak, and constant observer errors WHEN
    metrics are computed THEN every value equals the constructed one."""
    tel, meta = synthetic()
    m = compute_metrics(tel, meta)
    t = tel["t"]
    assert m["schema"] == 1 and m["scenario"] == "synthetic" and m["mode"] == "sim"
    assert m["n_vehicles"] == 3 and m["duration_s"] == 20.0 and m["wall_s"] == 4.0
    assert m["realtime_factor"] == pytest.approx(5.0)
    # The worst vehicle (A = 2) crosses e at t* = TAU ln(2/e); the answer is the next sample.
    for key, e in (("0.1", 0.1), ("0.05", 0.05), ("0.01", 0.01)):
        assert m["formation_time_s"][key] == first_sample_after(t, TAU * math.log(2.0 / e))
    assert m["settle_window_s"] == 15.0
    # Tolerance: float rounding of exp() only.
    assert m["final_formation_error_m"] == pytest.approx(2.0 * math.exp(-20.0 / TAU), rel=1e-12)
    assert m["final_formation_error_per_vehicle_m"] == pytest.approx(
        list(AMPL * math.exp(-20.0 / TAU)), rel=1e-12)
    assert m["min_distance_m"] == {"uav_uav": 3.0, "uav_leader": 3.0, "uav_obstacle": 3.0}
    assert m["collision"] is False and m["first_collision_s"] is None
    assert m["peak_force_N"] == pytest.approx(13.0, rel=1e-12)
    assert m["peak_torque_Nm"] == pytest.approx(1.0, rel=1e-12)
    # The 10 N error before 5 s is excluded; after it the norm is 0.5 N / 0.1 N m everywhere.
    assert m["observer_rms"]["force_N"] == pytest.approx(0.5, rel=1e-12)
    assert m["observer_rms"]["torque_Nm"] == pytest.approx(0.1, rel=1e-12)
    assert m["max_rotor_saturation_fraction"] == 0.0
    assert m["max_tilt_rad"] == 0.0
    assert "loop" not in m


def test_spike_after_settle_window_is_ignored():
    """GIVEN a 1 m error spike at 17 s, after the 15 s settle window WHEN metrics are computed
    THEN formation times ignore it; with no window THEN the spike decides them."""
    tel, meta = synthetic()
    t = tel["t"]
    spike = (t >= 17.0) & (t < 17.5)
    tel["e_form"][spike, 0] = 1.0
    m = compute_metrics(tel, meta)
    assert m["formation_time_s"]["0.1"] == first_sample_after(t, TAU * math.log(20.0))
    meta["settle_window_s"] = None
    m = compute_metrics(tel, meta)
    last_spike = float(t[np.flatnonzero(spike)[-1]])
    assert m["formation_time_s"]["0.1"] == first_sample_after(t, last_spike)
    assert m["settle_window_s"] is None


def test_formation_time_never_and_always():
    """GIVEN an error floor above a threshold THEN its time is null; GIVEN errors below a
    threshold throughout THEN the time is the first sample's."""
    t = np.linspace(2.0, 10.0, 81)
    e = np.full((81, 2), 0.02)
    assert formation_time(t, e, 0.01, None) is None
    assert formation_time(t, e, 0.05, None) == 2.0
    assert formation_time(t, e, 0.05, 1.0) is None  # empty window
    e[10, 1] = np.nan  # a NaN sample counts as "not below"
    assert formation_time(t, e, 0.05, None) == float(t[11])


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 40), st.integers(1, 4)),
              elements=st.floats(0.0, 1.0)),
       st.floats(0.05, 0.95), st.one_of(st.none(), st.floats(0.0, 40.0)))
def test_formation_time_definition(e, thr, window):
    """GIVEN any error history WHEN the formation time is computed THEN it satisfies the
    definition: every windowed sample from it on is below thr for every vehicle, and the
    sample before it is not (or it is the window's first sample)."""
    t = np.arange(e.shape[0], dtype=float)
    tf = formation_time(t, e, thr, window)
    w = np.ones(t.shape, bool) if window is None else t <= window
    ok = np.all(e < thr, axis=1)
    if tf is None:
        assert not np.any(w) or not ok[w][-1]
        return
    idx = int(tf)
    assert w[idx] and np.all(ok[idx:][w[idx:]])
    assert idx == 0 or not ok[idx - 1]


def test_dip_below_danger_radius_is_a_collision():
    """GIVEN one sample of one distance kind below its danger radius WHEN metrics are computed
    THEN collision is true, the minimum is that distance and the first collision time is set."""
    for key, kind in (("dist_uav", "uav_uav"), ("dist_leader", "uav_leader"),
                      ("dist_obstacle", "uav_obstacle")):
        tel, meta = synthetic()
        tel[key][1234, 0] = 0.9
        m = compute_metrics(tel, meta)
        assert m["collision"] is True, key
        assert m["collisions"][kind] is True
        assert sum(m["collisions"].values()) == 1
        assert m["min_distance_m"][kind] == 0.9
        assert m["first_collision_s"] == pytest.approx(12.34, abs=1e-9)
    tel, meta = synthetic()
    tel["dist_obstacle"][50, 2] = 1.0  # exactly at the radius: not below it
    assert compute_metrics(tel, meta)["collision"] is False


def test_saturation_tilt_and_loop():
    """GIVEN one vehicle saturated 25 % of the time, a known tilt, and loop stats in meta WHEN
    metrics are computed THEN they are reported."""
    tel, meta = synthetic()
    k = tel["t"].shape[0]
    tel["rotor_sat"][: k // 4, 1, 2] = True
    tel["Theta"][100, 0] = [0.3, 0.4, 1.0]
    meta["loop"] = {"rate_hz": 500, "overrun_ratio": 0.0, "jitter_p99_us": 80}
    m = compute_metrics(tel, meta)
    assert m["max_rotor_saturation_fraction"] == pytest.approx((k // 4) / k)
    assert m["max_tilt_rad"] == pytest.approx(math.acos(math.cos(0.3) * math.cos(0.4)), 1e-12)
    assert m["loop"] == meta["loop"]


def test_single_vehicle_has_no_pair_distance():
    """GIVEN one vehicle (no pairs) WHEN metrics are computed THEN uav_uav is null."""
    tel, meta = synthetic(n=1)
    m = compute_metrics(tel, meta)
    assert m["min_distance_m"]["uav_uav"] is None and m["collision"] is False


def test_missing_series_or_radius_raises():
    """GIVEN telemetry without d_hat_W, or meta without a danger radius WHEN metrics are
    computed THEN ConfigError names the key."""
    tel, meta = synthetic(duration=1.0)
    del tel["d_hat_W"]
    with pytest.raises(ConfigError) as exc:
        compute_metrics(tel, meta)
    assert exc.value.key == "d_hat_W"
    tel, meta = synthetic(duration=1.0)
    del meta["radii"]["danger_leader"]
    with pytest.raises(ConfigError) as exc:
        compute_metrics(tel, meta)
    assert exc.value.key == "radii.danger_leader"


def test_write_metrics_strict_json(tmp_path):
    """GIVEN metrics holding NaN, inf and numpy scalars WHEN written THEN metrics.json is strict
    JSON with nulls in their place."""
    tel, meta = synthetic(duration=1.0)
    meta["wall_s"] = float("nan")
    tel["u_applied_W"][:] = np.nan  # a diverged run: no finite force
    m = compute_metrics(tel, meta)
    m["extra"] = np.float64(np.inf)
    path = write_metrics(tmp_path, m)

    def reject(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    back = json.loads(path.read_text(), parse_constant=reject)
    assert back["wall_s"] is None and back["realtime_factor"] is None
    assert back["peak_force_N"] is None and back["extra"] is None
    assert back["all_finite"] is False
    assert back["formation_time_s"].keys() == {"0.1", "0.05", "0.01"}


def test_stuck_time_counts_far_and_still_relative_to_the_slot():
    """GIVEN a leader moving at 1 m/s and three vehicles: UAV 1 far from its slot and moving
    with the leader (still relative to its slot) over [2, 5) s and [8, 9) s, UAV 2 far and at
    rest in the world (moving 1 m/s relative to its slot) throughout, UAV 3 still relative to its
    slot but only 0.5 m from it (not more) WHEN metrics are computed THEN only UAV 1 is stuck:
    longest run 3 s, total 4 s."""
    tel, meta = synthetic(n=3, duration=12.0)
    t = tel["t"]
    v_lead = np.array([1.0, 0.0, 0.0])
    tel["v_t"][:] = v_lead
    tel["v_W"][:] = v_lead  # every vehicle still relative to its slot ...
    tel["v_W"][:, 1] = 0.0  # ... except UAV 2, 1 m/s relative to its slot
    tel["e_form"][:] = 0.1
    tel["e_form"][:, 1] = 5.0
    tel["e_form"][:, 2] = 0.5  # exactly at the bound: not beyond it
    run1 = (t >= 2.0 - 1e-9) & (t < 5.0 - 1e-9)
    run2 = (t >= 8.0 - 1e-9) & (t < 9.0 - 1e-9)
    tel["e_form"][run1 | run2, 0] = 0.8
    # Inside the first run, a relative speed of 0.25 m/s would break it; 0.15 m/s does not.
    tel["v_W"][run1, 0] = v_lead + [0.0, 0.15, 0.0]
    m = compute_metrics(tel, meta)
    assert m["stuck_time_s"] == pytest.approx(3.0, abs=1e-9)
    assert m["stuck_total_s"] == pytest.approx(4.0, abs=1e-9)
    # A sample in the middle moving at 0.25 m/s relative splits the 3 s run into 1.5 + 1.49.
    mid = int(np.flatnonzero(np.isclose(t, 3.5))[0])
    tel["v_W"][mid, 0] = v_lead + [0.0, 0.25, 0.0]
    m = compute_metrics(tel, meta)
    assert m["stuck_time_s"] == pytest.approx(1.5, abs=1e-9)
    assert m["stuck_total_s"] == pytest.approx(4.0 - DT, abs=1e-9)


def test_stuck_time_longest_run_is_per_vehicle_and_reaches_the_last_sample():
    """GIVEN two vehicles each stuck 2 s at the same time (total 4 s, longest 2 s, not 4 s),
    then UAV 2 stuck again over the last 1.5 s of the flight WHEN metrics are computed THEN the
    longest run is 2 s and the total 5.5 s (the last sample stands for one interval)."""
    tel, meta = synthetic(n=2, duration=10.0)
    t = tel["t"]
    tel["e_form"][:] = 0.0
    both = (t >= 1.0 - 1e-9) & (t < 3.0 - 1e-9)
    tel["e_form"][both, :] = 2.0
    tail = t >= 8.5 - 1e-9
    tel["e_form"][tail, 1] = 2.0
    m = compute_metrics(tel, meta)
    assert m["stuck_time_s"] == pytest.approx(2.0, abs=1e-9)
    assert m["stuck_total_s"] == pytest.approx(5.5 + DT, abs=1e-9)
    del tel["v_W"]
    m = compute_metrics(tel, meta)
    assert m["stuck_time_s"] is None and m["stuck_total_s"] is None


def test_peak_excursion_is_beyond_each_vehicles_initial_error():
    """GIVEN UAV 1 starting 10 m from its slot and decaying, UAV 2 starting 0.2 m away and
    thrown to 1.7 m once WHEN metrics are computed THEN the excursion is 1.5 m (UAV 2's, not UAV
    1's 10 m initial error); GIVEN errors only decaying THEN it is 0."""
    tel, meta = synthetic(n=2, duration=5.0)
    k = tel["t"].shape[0]
    tel["e_form"][:, 0] = np.linspace(10.0, 0.0, k)
    tel["e_form"][:, 1] = 0.2
    tel["e_form"][k // 2, 1] = 1.7
    assert compute_metrics(tel, meta)["peak_excursion_m"] == pytest.approx(1.5, abs=1e-12)
    tel["e_form"][k // 2, 1] = 0.2
    tel["e_form"][:, 1] = np.linspace(0.2, 0.1, k)
    assert compute_metrics(tel, meta)["peak_excursion_m"] == 0.0


def test_peak_command_force_and_torque_are_the_commanded_ones():
    """GIVEN a commanded force of norm 26 N saturated to the applied 13 N, and a commanded
    torque of norm 2 N m applied as 1 N m WHEN metrics are computed THEN the command peaks are
    26 N and 2 N m beside the applied 13 N and 1 N m."""
    tel, meta = synthetic()
    k, n = tel["t"].shape[0], 3
    tel["u_W"][k // 3, n - 1] = [6.0, 8.0, 24.0]
    tel["tau_B"][k // 2, 0] = [0.0, 1.2, 1.6]
    m = compute_metrics(tel, meta)
    assert m["peak_command_force_N"] == pytest.approx(26.0, rel=1e-12)
    assert m["peak_command_torque_Nm"] == pytest.approx(2.0, rel=1e-12)
    assert m["peak_force_N"] == pytest.approx(13.0, rel=1e-12)
    assert m["peak_torque_Nm"] == pytest.approx(1.0, rel=1e-12)


def test_forced_and_unforced_excursion_against_the_obstacles_geometry():
    """GIVEN a sphere (r = 1.5 m) sweeping along x through both UAVs' slots at the origin,
    UAV 0 held exactly on the shell's edge (its error the forced b(t) = r + d - |x_o(t)|) and
    thrown 0.4 m beyond it at one sample, UAV 1 at 0.2 m throughout WHEN metrics are computed
    THEN the forced displacement is r + d at the crossing, the unforced excursion is UAV 0's
    0.4 m, the raw excursion is r + d + 0.4 - 0.2; without the radius both are null."""
    tel, meta = synthetic(n=2, duration=5.0)
    t = tel["t"]
    k_x = int(np.argmin(np.abs(t - 2.5)))
    d_obs = RADII["danger_obstacle"]
    x_o = t - t[k_x]                                      # the sphere's centre on the x axis
    tel["p_o"] = np.stack([x_o, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    meta["obstacle_radii_m"] = [1.5]
    b = np.clip(1.5 + d_obs - np.abs(x_o), 0.0, None)     # independent: |slot - X_o| = |x_o|
    e = np.zeros((t.shape[0], 2))
    e[:, 0] = np.maximum(0.2, b)
    e[k_x, 0] += 0.4
    e[:, 1] = 0.2
    tel["e_form"] = e
    tel["e_form_W"] = np.zeros((t.shape[0], 2, 3))
    tel["e_form_W"][:, :, 1] = e                          # displaced along y, slot at 0
    tel["p_W"] = tel["e_form_W"].copy()
    m = compute_metrics(tel, meta)
    assert m["forced_excursion_m"] == pytest.approx(1.5 + d_obs, abs=1e-12)
    assert m["peak_excursion_unforced_m"] == pytest.approx(0.4, abs=1e-12)
    assert m["peak_excursion_m"] == pytest.approx(1.5 + d_obs + 0.4 - 0.2, abs=1e-12)
    # a slot that moves with the vehicle (no displacement) is never forced past its error
    tel["p_W"] = tel["e_form_W"] + np.array([0.0, 0.0, 50.0])
    assert compute_metrics(tel, meta)["forced_excursion_m"] == 0.0
    del meta["obstacle_radii_m"]
    m = compute_metrics(tel, meta)
    assert m["forced_excursion_m"] is None and m["peak_excursion_unforced_m"] is None


def test_as_stored_is_what_write_json_puts_on_disk(tmp_path):
    from pathlib import Path

    from flightstack.telemetry import as_stored, write_json
    obj = {"a": np.float64(np.nan), "b": (1, np.int64(2)), "c": Path("x/y"),
           "d": np.bool_(True), "e": [np.inf, -1.5]}
    stored = as_stored(obj)
    assert stored == json.loads(write_json(tmp_path / "o.json", obj).read_text())
    assert stored == {"a": None, "b": [1, 2], "c": "x/y", "d": True, "e": [None, -1.5]}


def test_all_finite_takes_no_obstacle_as_finite():
    """GIVEN telemetry of a flight without obstacles (dist_obstacle +inf: none sensed) WHEN the
    metrics are computed THEN all_finite holds; a NaN or -inf there, or +inf in any other
    series, makes it false."""
    tel, meta = synthetic(duration=1.0)
    tel["dist_obstacle"] = np.full(np.shape(tel["dist_leader"]), np.inf)
    assert compute_metrics(tel, meta)["all_finite"] is True
    for bad in (np.nan, -np.inf):
        t2 = {**tel, "dist_obstacle": tel["dist_obstacle"].copy()}
        t2["dist_obstacle"][3, 1] = bad
        assert compute_metrics(t2, meta)["all_finite"] is False
    t3 = {**tel, "dist_leader": np.full(np.shape(tel["dist_leader"]), np.inf)}
    assert compute_metrics(t3, meta)["all_finite"] is False
