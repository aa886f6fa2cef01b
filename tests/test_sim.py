"""The paper scenario flown in the suite through the coupled chain (shortened), and the run folder.

The full 90 s figures are in docs/results.md; here the first 16 s (the transient from the printed
start, where the collision risk and the formation time are decided) are flown and judged.
"""

import json
import math

import numpy as np
import pytest

from flightstack.metrics import formation_time
from flightstack.scenario import load_scenario
from flightstack.sim import fly_scenario, run_sim

PAPER = load_scenario("paper")


@pytest.fixture(scope="module")
def engineered_16s():
    tel, info = fly_scenario(PAPER, duration_s=16.0)
    return tel, info


def test_engineered_flight_forms_within_15s_without_collision(engineered_16s):
    """GIVEN the paper's printed start, a 1.2 kg vehicle's rotor limits and the coupled chain
    WHEN the engineered variant flies 16 s THEN every UAV is within 0.1 m of its slot from some
    t <= 15 s on, no distance ever falls below the 1 m danger radius, and the flight stays finite.
    """
    tel, info = engineered_16s
    assert info["ok"]
    t_form = formation_time(tel["t"], tel["e_form"], 0.1, None)
    assert t_form is not None and t_form <= 15.0
    assert tel["dist_uav"].min() > 1.0
    assert tel["dist_leader"].min() > 1.0
    assert tel["dist_obstacle"].min() > 1.0
    # rotor commands stayed inside the airframe's limits
    af = PAPER.airframe
    assert tel["omega_cmd"].min() >= af.omega_min - 1e-9
    assert tel["omega_cmd"].max() <= af.omega_max + 1e-9


def test_engineered_flight_observers_meet_their_rms(engineered_16s):
    """GIVEN the same flight WHEN the observers' estimates are compared with the true
    disturbances after 5 s THEN RMS errors are <= 0.05 N and <= 0.005 N m (the issue's bounds)."""
    tel, _ = engineered_16s
    m = tel["t"] > 5.0
    rms_f = math.sqrt(np.mean(np.sum((tel["d_hat_W"] - tel["d_W"]) ** 2, axis=-1)[m]))
    rms_t = math.sqrt(np.mean(np.sum((tel["tau_d_hat"] - tel["tau_d"]) ** 2, axis=-1)[m]))
    assert rms_f <= 0.05
    assert rms_t <= 0.005


def test_engineered_attitude_tracks_and_thrust_stays_within_limits(engineered_16s):
    """GIVEN the same flight THEN the tilt never exceeds the engineered 35 deg command limit by
    more than 10 deg, and the yaw settles on psi_d = 0.1 rad (|e_psi| < 0.02 rad over 14-16 s)."""
    tel, _ = engineered_16s
    tilt = np.degrees(np.arccos(np.cos(tel["Theta"][..., 0]) * np.cos(tel["Theta"][..., 1])))
    assert tilt.max() < PAPER.engineered.tilt_max_deg + 10.0
    late = tel["t"] >= 14.0
    assert np.abs(tel["e_psi"][late]).max() < 0.02


def test_literal_variant_is_not_what_flies():
    """GIVEN the paper's law and gains as printed through the same coupled chain WHEN flown for
    3 s THEN the chain runs to the end with finite states, and the vehicles tumble (roll or
    pitch past 180 deg) and scatter, while the engineered variant over the same 3 s stays under
    its tilt limit with a several times smaller formation error: the literal law, not a broken
    chain, is what fails (measured: 793 deg and 88.5 m vs 31.6 deg and 12.5 m). Why the
    engineered variant exists; the comparison is recorded in docs/results.md."""
    def fly(variant):
        tel, info = fly_scenario(PAPER, duration_s=3.0, variant=variant)
        assert info["ok"] and info["n_logged"] == 301 and tel["t"][-1] == pytest.approx(3.0)
        assert np.isfinite(tel["p_W"]).all() and np.isfinite(tel["Theta"]).all()
        return (np.degrees(np.abs(tel["Theta"][..., :2])).max(), np.nanmax(tel["e_form"][-1]))

    tilt_lit, worst_lit = fly("literal")
    tilt_eng, worst_eng = fly("engineered")
    assert tilt_lit > 180.0
    assert tilt_eng < PAPER.engineered.tilt_max_deg + 10.0
    assert worst_lit > 3.0 * worst_eng


def test_compiled_chain_equals_plain_python():
    """GIVEN the chain compiled by numba and the same functions in CPython WHEN both fly 0.1 s
    THEN every logged position agrees to 1e-9 m (the compiled path is the same math)."""
    fast, _ = fly_scenario(PAPER, duration_s=0.1)
    slow, _ = fly_scenario(PAPER, duration_s=0.1, compiled=False)
    assert fast["p_W"].shape == slow["p_W"].shape
    np.testing.assert_allclose(fast["p_W"], slow["p_W"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast["omega_cmd"], slow["omega_cmd"], atol=1e-6, rtol=0)


def test_run_sim_npz_by_default_csv_and_plots_on_request(tmp_path):
    """GIVEN a 0.2 s flight WHEN written by default, with csv=True, and with plots=False THEN
    the default folder has telemetry.npz and the plots but no CSV, csv=True adds the CSV, and
    plots=False leaves the PNGs to `flightstack report` with the same telemetry."""
    from flightstack.report import draw_report

    run_sim(PAPER, tmp_path / "a", duration_s=0.2, progress=False)
    run_sim(PAPER, tmp_path / "b", duration_s=0.2, progress=False, csv=True)
    run_sim(PAPER, tmp_path / "c", duration_s=0.2, progress=False, plots=False)
    assert (tmp_path / "a" / "telemetry.npz").is_file()
    assert not (tmp_path / "a" / "telemetry.csv").exists()
    assert (tmp_path / "b" / "telemetry.csv").stat().st_size > 1000
    assert len(list((tmp_path / "a").glob("*.png"))) == 10
    assert not list((tmp_path / "c").glob("*.png"))
    assert len(draw_report(tmp_path / "c")) == 10
    a, c = np.load(tmp_path / "a" / "telemetry.npz"), np.load(tmp_path / "c" / "telemetry.npz")
    assert a.files == c.files and all(np.array_equal(a[k], c[k]) for k in a.files)


def test_run_sim_writes_the_run_folder(tmp_path):
    """GIVEN a 1 s flight WHEN run_sim writes its folder THEN metrics.json has DESIGN.md's keys,
    agrees with the telemetry, and the plots exist."""
    metrics = run_sim(PAPER, tmp_path, duration_s=1.0, progress=False)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("schema", "scenario", "mode", "n_vehicles", "duration_s", "wall_s",
                "realtime_factor", "formation_time_s", "final_formation_error_m",
                "min_distance_m", "collision", "peak_force_N", "peak_torque_Nm",
                "observer_rms", "settle_window_s"):
        assert key in on_disk, key
    assert on_disk["mode"] == "sim" and on_disk["n_vehicles"] == 4
    assert on_disk["duration_s"] == pytest.approx(1.0)
    assert set(on_disk["formation_time_s"]) == {"0.1", "0.05", "0.01"}
    assert on_disk["final_formation_error_m"] == pytest.approx(metrics["final_formation_error_m"])
    tel = np.load(tmp_path / "telemetry.npz")
    assert on_disk["min_distance_m"]["uav_uav"] == pytest.approx(float(tel["dist_uav"].min()))
    # the metrics from the telemetry by hand (not by compute_metrics again)
    e_last = tel["e_form"][-1]
    assert on_disk["final_formation_error_m"] == pytest.approx(float(e_last.max()), abs=1e-12)
    assert on_disk["min_distance_m"]["uav_leader"] == pytest.approx(float(tel["dist_leader"].min()))
    assert on_disk["min_distance_m"]["uav_obstacle"] == pytest.approx(
        float(tel["dist_obstacle"].min()))
    ap = PAPER.apf
    hit = (tel["dist_uav"].min() < ap.danger_uav_m or tel["dist_leader"].min() < ap.danger_leader_m
           or tel["dist_obstacle"].min() < ap.danger_obstacle_m)
    assert on_disk["collision"] is bool(hit)
    for png in ("trajectories_3d.png", "formation_errors.png", "distances.png",
                "rotor_speeds.png", "observer_errors.png"):
        assert (tmp_path / png).stat().st_size > 1000, png
