"""The multi-process flight: real processes, real TCP MAVLink, real Zenoh, against the replay.

Every test flies a copy of the paper scenario whose ports are moved (HIL 14560+i, bus 17460+i)
so that a user's flight on the defaults is never disturbed, and stops every process it started
by PID. Flights are short (seconds); the 90 s figures are in docs/results.md.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from flights import (
    assert_records_cover_the_flight,
    finish,
    kill_pids,
    paper_on_ports,
    pid_alive,
    wait_in_flight,
)

from flightstack.scenario import load_scenario

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh, pytest.mark.slow]

HIL_PORT = 14560
BUS_PORT = 17460
GCS_PORT = 18670
ROUTER_PORT = 17447
FLIGHT_S = 2.0


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory, repo_root) -> Path:
    """The paper scenario with the test ports."""
    return paper_on_ports(tmp_path_factory.mktemp("scn"), repo_root, HIL_PORT, BUS_PORT,
                          GCS_PORT, ROUTER_PORT)


def _run(scenario_file: Path, out: Path, *extra: str, timeout: float = 400.0):
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", str(scenario_file),
           "--out", str(out), "--duration", str(FLIGHT_S), "--no-progress", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return finish(proc, out, timeout)


@pytest.fixture(scope="module")
def idle_run(scenario_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("run_idle")
    code, stdout = _run(scenario_file, out)
    assert code == 0, stdout
    return out


@pytest.fixture(scope="module")
def replay_run(scenario_file, tmp_path_factory):
    from flightstack.replay import run_replay

    out = tmp_path_factory.mktemp("replay")
    run_replay(load_scenario(scenario_file), out, duration_s=FLIGHT_S, progress=False)
    return out


def _start_long_run(scenario_file: Path, out: Path) -> subprocess.Popen:
    """A 120 s `run` (stopped by the test long before it ends)."""
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", str(scenario_file),
           "--out", str(out), "--duration", "120", "--no-progress"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)




def test_processes_are_real_and_separate(idle_run):
    """GIVEN a finished `flightstack run`
    THEN the SITL and each of the 4 vehicles ran as its own OS process (5 distinct PIDs, none the
    test's), each recorded its own PID, and none is left running."""
    pids = json.loads((idle_run / "pids.json").read_text())
    assert set(pids) == {"sitl", "vehicle_0", "vehicle_1", "vehicle_2", "vehicle_3"}
    assert len(set(pids.values())) == 5 and os.getpid() not in pids.values()
    assert json.loads((idle_run / "sitl.json").read_text())["pid"] == pids["sitl"]
    for i in range(4):
        info = json.loads((idle_run / f"vehicle_{i}.json").read_text())
        assert info["pid"] == pids[f"vehicle_{i}"]
        assert info["ok"] and info["steps"] == int(FLIGHT_S / 0.002) + 1
        # real Zenoh traffic: every step after the first received from the 3 others
        assert info["bus"]["received"] >= 3 * (info["steps"] - 1)
        assert info["counters"]["neighbour_missing"] == 0
    assert not any(pid_alive(p) for p in pids.values())


def test_run_folder_and_metrics(idle_run):
    """GIVEN the run THEN metrics.json has sim's schema plus `loop`, and the report is drawn."""
    m = json.loads((idle_run / "metrics.json").read_text())
    assert m["mode"] == "run" and m["completed"] is True and m["n_vehicles"] == 4
    assert m["duration_s"] == pytest.approx(FLIGHT_S)
    for key in ("formation_time_s", "final_formation_error_m", "min_distance_m", "collision",
                "observer_rms", "realtime_factor"):
        assert key in m
    assert m["loop"]["rate_hz"] == 500.0 and 0.0 <= m["loop"]["overrun_ratio"] <= 1.0
    assert (idle_run / "formation_errors.png").is_file()
    assert (idle_run / "telemetry.npz").is_file()


def test_run_equals_inprocess_replay(idle_run, replay_run):
    """GIVEN the same scenario flown by `run` (5 processes, TCP, Zenoh) and by the in-process
    replay of the firmware path
    THEN every position sample agrees to 1e-6 m (they are in fact bit-identical: same bytes)."""
    a = np.load(idle_run / "telemetry.npz")
    b = np.load(replay_run / "telemetry.npz")
    assert a["p_W"].shape == b["p_W"].shape
    assert np.max(np.abs(a["p_W"] - b["p_W"])) <= 1e-6
    np.testing.assert_array_equal(a["omega_cmd"], b["omega_cmd"])


def test_lockstep_is_load_independent(scenario_file, idle_run, tmp_path):
    """GIVEN both cores loaded by two busy processes
    WHEN the same lockstep run is flown again
    THEN its telemetry is identical to the idle run's."""
    burn = "import time\nt = time.time() + 600\nwhile time.time() < t: pass\n"
    burners = [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(2)]
    try:
        code, stdout = _run(scenario_file, tmp_path)
    finally:
        for b in burners:
            b.kill()
            b.wait()
    assert code == 0, stdout
    a = np.load(idle_run / "telemetry.npz")
    b = np.load(tmp_path / "telemetry.npz")
    for key in ("p_W", "v_W", "Theta", "omega_cmd", "d_hat_W", "tau_d_hat"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_realtime_run_flies_its_loops_in_sched_fifo(scenario_file, idle_run, tmp_path):
    """GIVEN a `run --realtime` (this machine lets root ask for SCHED_FIFO)
    THEN every vehicle says its loop and bus flew in SCHED_FIFO 50 and the SITL its steps in
    SCHED_FIFO 40, or, where the kernel refuses, why; a lockstep run asks for nothing."""
    from flightstack.run import SITL_RT_PRIORITY, VEHICLE_RT_PRIORITY

    code, stdout = _run(scenario_file, tmp_path, "--realtime")
    assert code == 0, stdout
    may = os.geteuid() == 0
    for i in range(4):
        sched = json.loads((tmp_path / f"vehicle_{i}.json").read_text())["sched"]
        assert sched == f"SCHED_FIFO {VEHICLE_RT_PRIORITY}" if may else "refused" in sched
        assert "sched" not in json.loads((idle_run / f"vehicle_{i}.json").read_text())
    sched = json.loads((tmp_path / "sitl.json").read_text())["sched"]
    assert sched == f"SCHED_FIFO {SITL_RT_PRIORITY}" if may else "refused" in sched
    assert "sched" not in json.loads((idle_run / "sitl.json").read_text())
    assert (tmp_path / "status.json").is_file()


def test_router_bus_gives_the_same_flight(scenario_file, idle_run, tmp_path):
    """GIVEN the same lockstep flight with the vehicles as Zenoh clients of a router process
    (`--bus router`) instead of a peer mesh
    THEN a router process ran beside the others and the telemetry is bit-identical."""
    code, stdout = _run(scenario_file, tmp_path, "--bus", "router")
    assert code == 0, stdout
    pids = json.loads((tmp_path / "pids.json").read_text())
    assert "router" in pids and len(set(pids.values())) == 6
    for i in range(4):
        assert json.loads((tmp_path / f"vehicle_{i}.json").read_text())["bus_mode"] == "router"
    a = np.load(idle_run / "telemetry.npz")
    b = np.load(tmp_path / "telemetry.npz")
    for key in ("p_W", "omega_cmd", "d_hat_W"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_ctrl_c_stops_everything_and_keeps_the_record(scenario_file, tmp_path):
    """GIVEN a long `run` in flight
    WHEN it gets SIGINT (Ctrl-C)
    THEN every child is gone within 5 s and the run folder holds what was flown so far: every
    record (the SITL's and each vehicle's) present, readable and covering the same flight to
    within 0.1 s of each other."""
    proc = _start_long_run(scenario_file, tmp_path)
    pids: dict = {}
    try:
        pids = wait_in_flight(proc, tmp_path)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        while any(pid_alive(p) for p in pids.values()) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        stopped_in = time.monotonic() - t0
        proc.communicate(timeout=120)
        assert stopped_in <= 5.0
        assert proc.returncode == 130
        m = json.loads((tmp_path / "metrics.json").read_text())
        assert m["completed"] is False and 0.5 < m["duration_s"] < 120
        tel = np.load(tmp_path / "telemetry.npz")
        assert len(tel["t"]) > 50
        assert_records_cover_the_flight(tmp_path)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        kill_pids(pids.values())


def test_crashed_vehicle_is_reported_and_logs_survive(scenario_file, tmp_path):
    """GIVEN a `run` in flight WHEN one vehicle process is killed (SIGKILL)
    THEN `run` exits 1 naming it, the others stop, the SITL's record and metrics.json are
    written, and the killed vehicle's record (its `.rec`, converted by `run`) lost at most the
    last 0.1 s: it reaches within 0.1 s of the SITL's progress when it was killed and of the
    SITL's record (lockstep: the SITL cannot fly past the dead vehicle's last answer)."""
    proc = _start_long_run(scenario_file, tmp_path)
    pids: dict = {}
    try:
        pids = wait_in_flight(proc, tmp_path, t_min=1.0)
        t_status = json.loads((tmp_path / "status.json").read_text())["t_s"]
        os.kill(pids["vehicle_2"], signal.SIGKILL)
        stdout, _ = proc.communicate(timeout=120)
        assert proc.returncode == 1
        assert "vehicle_2" in stdout
        sitl = json.loads((tmp_path / "sitl.json").read_text())
        assert "vehicle 2" in sitl["reason"]
        t_sitl = np.load(tmp_path / "sitl_truth.npz")["t"]
        m = json.loads((tmp_path / "metrics.json").read_text())
        assert m["completed"] is False
        assert not (tmp_path / "vehicle_2.rec").exists()
        t_killed = np.load(tmp_path / "vehicle_2.npz")["t"]
        # the SITL logs a sample every dt_log, its progress file every control step: its last
        # sample lies within one log interval of the progress read before the kill
        dt_log = float(t_sitl[1] - t_sitl[0])
        assert t_sitl[-1] >= t_status - dt_log - 1e-9, (t_sitl[-1], t_status)
        assert t_killed[-1] >= t_status - 0.1 - 1e-9, (t_killed[-1], t_status)
        assert t_killed[-1] >= t_sitl[-1] - 0.1 - 1e-9, (t_killed[-1], t_sitl[-1])
        assert not any(pid_alive(p) for p in pids.values())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        kill_pids(pids.values())


def test_gcs_outputs_equal_the_output_stage(idle_run, scenario_file):
    """GIVEN the run's ground-station logs (gcs_<i>.tlog, every packet the link sent)
    THEN every SERVO_OUTPUT_RAW lies within [MOT_PWM_MIN, MOT_PWM_MAX] and every
    ACTUATOR_OUTPUT_STATUS equals (as float32) the output stage's normalised commands recorded
    at that instant, for every vehicle."""
    from pymavlink import mavutil

    scn = load_scenario(scenario_file)
    lo, hi = scn.airframe.pwm_min_us, scn.airframe.pwm_max_us
    tel = np.load(idle_run / "telemetry.npz")
    t_log = tel["t"]
    for i in range(4):
        mlog = mavutil.mavlink_connection(str(idle_run / f"gcs_{i}.tlog"), dialect="ardupilotmega")
        n_servo = n_act = 0
        while True:
            m = mlog.recv_match(type=["SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS"])
            if m is None:
                break
            assert m.get_srcSystem() == i + 1
            if m.get_type() == "SERVO_OUTPUT_RAW":
                pwm = [m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw]
                assert all(lo <= x <= hi for x in pwm)
                n_servo += 1
            else:
                j = int(np.argmin(np.abs(t_log - m.time_usec * 1e-6)))
                assert abs(t_log[j] - m.time_usec * 1e-6) < 1e-9
                np.testing.assert_array_equal(np.float32(m.actuator[:4]),
                                              np.float32(tel["out_norm"][j, i]))
                assert m.active == 0b1111
                n_act += 1
        # 10 Hz streams over the flight (t = 0, 0.1, ..., 2.0 s)
        assert n_servo == n_act == int(FLIGHT_S * 10) + 1
