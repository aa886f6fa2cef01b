"""Acceptance: real MAVProxy, headless (stdin/stdout), against a running vehicle of `run`.

The swarm flies `run --wait-gcs` (vehicles disarmed on the ground) on test ports; MAVProxy
connects to vehicle 0's ground-station link (`--master=udpout:127.0.0.1:<port>`), and the test
types commands into its stdin and waits for its answers on stdout (events, not sleeps).
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flightstack.params import ParamTable, load_params, param_specs
from flightstack.scenario import load_scenario

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh, pytest.mark.slow]

HIL_PORT, BUS_PORT, GCS_PORT = 14760, 17560, 18770
MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
MAVLOGDUMP = shutil.which("mavlogdump.py") or str(Path(sys.executable).parent / "mavlogdump.py")


class Console:
    """MAVProxy's stdin/stdout: send a line, wait for a pattern (bounded in time)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, text: str) -> None:
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout: float = 30.0) -> re.Match:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.seen.append(line)
            m = rx.search(line)
            if m:
                return m
        tail = "\n".join(self.seen[-30:])
        raise AssertionError(f"MAVProxy never printed /{pattern}/; last lines:\n{tail}")


@pytest.fixture()
def swarm(tmp_path, repo_root):
    src = repo_root / "scenarios"
    shutil.copy(src / "quad_1200g.toml", tmp_path / "quad_1200g.toml")
    (tmp_path / "paper.toml").write_text(
        (src / "paper.toml").read_text()
        + f"\n[firmware]\nhil_base_port = {HIL_PORT}\nbus_base_port = {BUS_PORT}\n"
        f"gcs_base_port = {GCS_PORT}\ngcs_stream_port = 0\n")
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "flightstack", "run", "--scenario",
                             str(tmp_path / "paper.toml"), "--out", str(out), "--duration",
                             "300", "--wait-gcs", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pids: dict = {}
    try:
        deadline = time.monotonic() + 300
        status = out / "status.json"
        while time.monotonic() < deadline:
            try:
                if status.is_file() and json.loads(status.read_text())["t_s"] > 0.2:
                    break
            except ValueError:
                pass
            if proc.poll() is not None:
                pytest.fail(f"run exited early: {proc.stdout.read()}")
            time.sleep(0.2)
        pids = json.loads((out / "pids.json").read_text())
        yield tmp_path, out
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for pid in pids.values():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_mavproxy_drives_a_vehicle(swarm):
    """GIVEN a running swarm waiting for its ground station
    WHEN MAVProxy connects to vehicle 0, fetches the parameters, sets a gain, tries an
    out-of-range value, arms, shows the motor outputs and disarms
    THEN the vehicle is detected; the parameter count matches the table; the gain reads back and
    the law uses it; the bad value is refused and the old one kept; arming is ACCEPTED and shown
    armed by HEARTBEAT; the outputs idle above MOT_PWM_MIN while armed; disarming is ACCEPTED;
    the modes are named by MAVProxy (POSCTL on the ground, LOITER once set; RTL refused
    UNSUPPORTED); and MAVProxy's tlog decodes with pymavlink's mavlogdump."""
    tmp_path, out = swarm
    scn = load_scenario(tmp_path / "paper.toml")
    n_params = ParamTable(param_specs(scn)).count
    mp_dir = tmp_path / "mavproxy"
    mp_dir.mkdir()
    tlog = mp_dir / "gcs.tlog"
    proc = subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{GCS_PORT}",
                             "--logfile", str(tlog), "--state-basedir", str(mp_dir),
                             "--default-modules=param,arm,log,cmdlong"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=mp_dir)
    con = Console(proc)
    try:
        con.expect(r"Detected vehicle 1:1", 60)
        con.expect(r"Mode POSCTL", 30)            # PX4 custom mode, named by pymavlink
        con.send("param fetch")
        got = int(con.expect(r"Received (\d+) parameters", 60).group(1))
        assert got == n_params
        con.send("param set POS_ETA1 2.5")
        con.expect(r"AP: POS_ETA1 = 2\.5")
        con.send("param show POS_ETA1")
        con.expect(r"POS_ETA1\s+2\.5")
        con.send("param set POS_ETA1 1e9")
        con.expect(r"AP: POS_ETA1 refused: .*outside")
        con.send("param show POS_ETA1")
        con.expect(r"POS_ETA1\s+2\.5")
        saved = mp_dir / "saved.parm"
        con.send(f"param save {saved}")
        con.expect(r"Saved \d+ parameters to")
        con.send("arm throttle")
        con.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
        con.expect(r"\bARMED\b")                 # MAVProxy reports the HEARTBEAT armed flag
        con.send("status SERVO_OUTPUT_RAW")
        m = con.expect(r"SERVO_OUTPUT_RAW \{.*servo1_raw : (\d+), servo2_raw : (\d+)")
        assert all(scn.airframe.pwm_min_us < int(x) <= scn.airframe.pwm_max_us
                   for x in m.groups())
        con.send("disarm")
        con.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
        con.expect(r"DISARMED")
        # PX4 AUTO (4) / LOITER (3) = this vehicle's HOLD. (MAVProxy 1.8.75's `mode LOITER`
        # passes px4_map's tuple to pymavlink's set_mode and fails for any PX4 vehicle.)
        con.send("long DO_SET_MODE 1 4 3")
        con.expect(r"DO_SET_MODE: ACCEPTED")
        con.expect(r"Mode LOITER")
        con.send("long DO_SET_MODE 1 4 5")        # AUTO.RTL: a mode this vehicle does not have
        con.expect(r"DO_SET_MODE: UNSUPPORTED")
        con.send("exit")
        proc.stdin.close()        # MAVProxy leaves its input loop at end of input
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # MAVProxy's `param save` file loads into the vehicle's table with nothing refused, and
    # holds the value set above
    table = ParamTable(param_specs(scn))
    assert load_params(table, saved) == []
    assert table.get("POS_ETA1") == pytest.approx(2.5)
    dump = subprocess.run([sys.executable, MAVLOGDUMP, "--types", "HEARTBEAT,PARAM_VALUE",
                           str(tlog)], capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    assert "HEARTBEAT" in dump.stdout and "PARAM_VALUE" in dump.stdout
    # the law used the new gain: the vehicle reports the parameters in force when it stops
    run_proc_stop = out / "vehicle_0.json"
    os.kill(json.loads((out / "pids.json").read_text())["vehicle_0"], signal.SIGINT)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not run_proc_stop.is_file():
        time.sleep(0.2)
    info = json.loads(run_proc_stop.read_text())
    assert info["params_in_effect"]["pos"]["eta1"] == pytest.approx(2.5)
    assert info["params_changed"] == {"POS_ETA1": pytest.approx(2.5)}
    texts = [e[1] for e in info["events"]]
    assert "mode HOLD" in texts
    assert any(t.startswith("armed (ground station)") for t in texts)
    assert any(t.startswith("disarmed (ground station)") for t in texts)
