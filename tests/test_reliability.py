"""Faults injected into real `flightstack run` flights: signals, kill -9, busy ports, full disk.

Each test asserts the outcome of the flight (records complete, metrics.json present, exit status,
every process gone), the matrix of docs/reliability.md. Ports are moved away from the defaults
(HIL 15560+i, bus 16460+i, GCS 19670+i, router 16447) and every process a test starts is stopped
by PID. Run inside a private network namespace (see tests/test_run.py).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from flights import kill_pids, paper_on_ports, pid_alive, wait_in_flight

from flightstack.record import read_record

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh, pytest.mark.slow]

HIL_PORT, BUS_PORT, GCS_PORT, ROUTER_PORT = 15560, 16460, 19670, 16447


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory, repo_root) -> Path:
    return paper_on_ports(tmp_path_factory.mktemp("scn"), repo_root, HIL_PORT, BUS_PORT,
                          GCS_PORT, ROUTER_PORT)


def _start(scenario_file: Path, out: Path, *extra: str, duration: float = 60.0):
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", str(scenario_file),
           "--out", str(out), "--duration", str(duration), "--no-progress", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)




def _wait_gone(pids, limit_s: float) -> float:
    t0 = time.monotonic()
    while any(pid_alive(p) for p in pids) and time.monotonic() - t0 < limit_s:
        time.sleep(0.05)
    return time.monotonic() - t0


def _finish(proc: subprocess.Popen, pids: dict, timeout: float = 180.0) -> str:
    try:
        stdout, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        kill_pids(pids.values())
    return stdout


def _assert_records_complete(out: Path, n: int = 4) -> None:
    """Every process's record converted to its .npz, none left as .rec, equal lengths."""
    assert not list(out.glob("*.rec")), list(out.glob("*.rec"))
    t_sitl = np.load(out / "sitl_truth.npz")["t"]
    for i in range(n):
        t_i = np.load(out / f"vehicle_{i}.npz")["t"]
        assert abs(len(t_i) - len(t_sitl)) <= 1, (i, len(t_i), len(t_sitl))


@pytest.mark.parametrize("how", ["parent_twice", "terminal"])
def test_sigint_twice_keeps_every_record(scenario_file, tmp_path, how):
    """GIVEN a run in flight WHEN Ctrl-C arrives twice (`parent_twice`: two SIGINTs to `run`
    0.1 s apart; `terminal`: SIGINT to `run` and to every child at once, as a terminal's group
    Ctrl-C does, then again)
    THEN every child is gone within 5 s, every record is complete, metrics.json is written, and
    `run` exits 130."""
    proc = _start(scenario_file, tmp_path)
    pids: dict = {}
    try:
        pids = wait_in_flight(proc, tmp_path)
        targets = [proc.pid] + (list(pids.values()) if how == "terminal" else [])
        t0 = time.monotonic()
        for _ in range(2):
            for pid in targets:
                with contextlib.suppress(ProcessLookupError):   # already gone: fine
                    os.kill(pid, signal.SIGINT)
            time.sleep(0.1)
        _wait_gone(pids.values(), 10.0)
        stopped_in = time.monotonic() - t0
        stdout = _finish(proc, pids)
        assert stopped_in <= 5.0
        assert proc.returncode == 130, stdout
        assert "did not stop" not in stdout and "Traceback" not in stdout, stdout
        _assert_records_complete(tmp_path)
        m = json.loads((tmp_path / "metrics.json").read_text())
        assert m["completed"] is False and 0.5 < m["duration_s"] < 60
        for i in range(4):
            info = json.loads((tmp_path / f"vehicle_{i}.json").read_text())
            assert info["signals"][:1] == ["SIGINT"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        kill_pids(pids.values())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["sigterm", "sighup"])
def test_sigterm_or_sighup_to_run_stops_children_and_writes_metrics(scenario_file, tmp_path, sig):
    """GIVEN a run in flight WHEN `run` gets SIGTERM (kill, systemd) or SIGHUP (its terminal
    closed) THEN every child is stopped (gone within 5 s), the records and metrics.json are
    written, and `run` exits 128 + the signal (143, 129)."""
    proc = _start(scenario_file, tmp_path)
    pids: dict = {}
    try:
        pids = wait_in_flight(proc, tmp_path)
        proc.send_signal(sig)
        assert _wait_gone(pids.values(), 10.0) <= 5.0
        stdout = _finish(proc, pids)
        assert proc.returncode == 128 + sig, stdout
        assert "did not stop" not in stdout and "Traceback" not in stdout, stdout
        assert not any(pid_alive(p) for p in pids.values())
        _assert_records_complete(tmp_path)
        m = json.loads((tmp_path / "metrics.json").read_text())
        assert m["completed"] is False and 0.5 < m["duration_s"] < 60
    finally:
        kill_pids(pids.values())


def test_kill9_of_run_takes_the_children_down(scenario_file, tmp_path):
    """GIVEN a run in flight WHEN `run` itself is killed (SIGKILL)
    THEN every child gets SIGTERM from the kernel (PR_SET_PDEATHSIG) and ends within 5 s with
    its record complete (no metrics.json: nobody is left to gather)."""
    proc = _start(scenario_file, tmp_path)
    pids: dict = {}
    try:
        pids = wait_in_flight(proc, tmp_path)
        proc.kill()
        proc.wait()
        assert _wait_gone(pids.values(), 10.0) <= 5.0
        _assert_records_complete(tmp_path)
        for i in range(4):
            info = json.loads((tmp_path / f"vehicle_{i}.json").read_text())
            assert "SIGTERM" in info["signals"]
    finally:
        _finish(proc, pids, timeout=5)


def test_kill9_of_the_sitl_keeps_its_truth(scenario_file, tmp_path):
    """GIVEN a run in flight past t = 1 s WHEN the SITL is killed (SIGKILL)
    THEN `run` exits 1 naming it, and metrics.json is still written from the truth flushed so far
    (at most 0.1 s of simulated time lost before the kill)."""
    proc = _start(scenario_file, tmp_path)
    pids: dict = {}
    try:
        pids = wait_in_flight(proc, tmp_path, t_min=1.0)
        t_status = json.loads((tmp_path / "status.json").read_text())["t_s"]
        os.kill(pids["sitl"], signal.SIGKILL)
        stdout = _finish(proc, pids)
        assert proc.returncode == 1, stdout
        assert "sitl" in stdout
        m = json.loads((tmp_path / "metrics.json").read_text())
        assert m["completed"] is False
        tel = np.load(tmp_path / "telemetry.npz")
        assert tel["t"][-1] >= t_status - 0.1 - 1e-9
        assert not any(pid_alive(p) for p in pids.values())
    finally:
        kill_pids(pids.values())


def _lines_with_times(proc: subprocess.Popen) -> tuple[list, threading.Thread]:
    """Read ``proc``'s output in a thread: the list fills with (monotonic time, line)."""
    got: list[tuple[float, str]] = []

    def read() -> None:
        for line in proc.stdout:
            got.append((time.monotonic(), line))

    th = threading.Thread(target=read, daemon=True)
    th.start()
    return got, th


def test_vehicle_dead_before_connecting_ends_the_run_fast(scenario_file, tmp_path):
    """GIVEN a run starting WHEN a vehicle dies before it connects (SIGKILL as soon as it exists)
    THEN `run` reports it on the console within 5 s, once, naming it and its cause (the exit
    status), and ends within 5 s with exit 1."""
    proc = _start(scenario_file, tmp_path)
    pids: dict = {}
    lines, reader = _lines_with_times(proc)
    try:
        deadline = time.monotonic() + 300
        while not (tmp_path / "pids.json").is_file() and time.monotonic() < deadline:
            time.sleep(0.02)
        pids = json.loads((tmp_path / "pids.json").read_text())
        os.kill(pids["vehicle_1"], signal.SIGKILL)
        t0 = time.monotonic()
        proc.wait(timeout=60)
        t_end = time.monotonic()
        reader.join(10.0)
        stdout = "".join(line for _, line in lines)
        said = [t for t, line in lines if "vehicle_1 exited with status -9" in line]
        assert said and said[0] - t0 <= 5.0, (said, t0, stdout)
        assert t_end - t0 <= 5.0, (t_end - t0, stdout)
        assert proc.returncode == 1, stdout
        assert stdout.count("vehicle_1 exited with status -9") == 1, stdout
        assert "exited with status 1" not in stdout, stdout
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        kill_pids(pids.values())


def test_busy_port_is_refused_within_5_s(scenario_file, tmp_path):
    """GIVEN another process listening on vehicle 2's HIL port WHEN `run` starts
    THEN it exits 1 within 5 s naming the port and --instance, having started nothing."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", HIL_PORT + 2))
        s.listen(1)
        t0 = time.monotonic()
        proc = _start(scenario_file, tmp_path, duration=2.0)
        stdout = _finish(proc, {}, timeout=60)
        assert time.monotonic() - t0 <= 5.0
    assert proc.returncode == 1
    assert f"HIL TCP of vehicle 2 (127.0.0.1:{HIL_PORT + 2}" in stdout and "in use" in stdout
    assert "--instance 1" in stdout and "Traceback" not in stdout
    assert not (tmp_path / "pids.json").exists()


def test_instance_flies_beside_a_busy_instance_0(scenario_file, tmp_path):
    """GIVEN instance 0's ports taken (a listener on its HIL port) WHEN `run --instance 1` flies
    THEN it completes on ports + 100 with its records and metrics."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", HIL_PORT))
        s.listen(1)
        proc = _start(scenario_file, tmp_path, "--instance", "1", duration=1.0)
        stdout = _finish(proc, {}, timeout=300)
    assert proc.returncode == 0, stdout
    assert f"127.0.0.1:{HIL_PORT + 100}..{HIL_PORT + 103}" in (tmp_path / "sitl.log").read_text()
    _assert_records_complete(tmp_path)
    assert json.loads((tmp_path / "metrics.json").read_text())["completed"] is True


def test_overlapping_ports_exit_2(scenario_file, tmp_path):
    """GIVEN a scenario whose HIL ports are its bus ports THEN `run` exits 2 with
    `error: FILE: KEY = VALUE: REASON` before starting anything."""
    text = scenario_file.read_text().replace(f"hil_base_port = {HIL_PORT}",
                                             f"hil_base_port = {BUS_PORT}")
    bad = scenario_file.parent / "clash.toml"
    bad.write_text(text)
    proc = _start(bad, tmp_path, duration=2.0)
    stdout = _finish(proc, {}, timeout=60)
    assert proc.returncode == 2, stdout
    assert stdout.startswith(f"error: {bad}: firmware.bus_base_port = {BUS_PORT}: "), stdout
    assert "the same as the HIL TCP of vehicle 0" in stdout


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None,
                    reason="needs root and unshare(1) for a private tmpfs")
def test_full_disk_is_refused_up_front(scenario_file, tmp_path):
    """GIVEN a run folder on a 4 MB file system WHEN `run` starts a 60 s flight
    THEN it exits 1 within 5 s saying how much space there is and is needed."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    cmd = (f"mount -t tmpfs -o size=4m none {mnt} && exec {sys.executable} -m flightstack run "
           f"--scenario {scenario_file} --out {mnt}/run --duration 60 --no-progress")
    t0 = time.monotonic()
    res = subprocess.run(["unshare", "-m", "sh", "-c", cmd], capture_output=True, text=True,
                         timeout=60, check=False)
    assert time.monotonic() - t0 <= 5.0
    assert res.returncode == 1, res.stderr
    assert "MB free, the run folder needs about" in res.stderr and "Traceback" not in res.stderr


def test_record_file_survives_a_torn_tail(tmp_path):
    """GIVEN a record file cut in the middle of a row (a process killed mid-write)
    THEN reading it gives every complete row, bit for bit."""
    from flightstack.record import RecordWriter

    rng = np.random.default_rng(1)
    log = {"t": rng.normal(size=10), "p_W": rng.normal(size=(10, 4, 3))}
    w = RecordWriter(tmp_path / "x.rec", {"t": (), "p_W": (4, 3)})
    w.append(log, 7)
    w.close()
    raw = (tmp_path / "x.rec").read_bytes()
    (tmp_path / "x.rec").write_bytes(raw[:-20])
    got = read_record(tmp_path / "x.rec")
    assert len(got["t"]) == 6
    np.testing.assert_array_equal(got["p_W"], log["p_W"][:6])
    np.testing.assert_array_equal(got["t"], log["t"][:6])
