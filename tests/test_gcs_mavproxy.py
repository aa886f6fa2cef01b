"""Acceptance: real MAVProxy, headless (stdin/stdout), against a running vehicle of `run`.

The swarm flies `run --wait-gcs` (vehicles disarmed on the ground) on test ports; MAVProxy
connects to vehicle 0's ground-station link (`--master=udpout:127.0.0.1:<port>`), and the test
types commands into its stdin and waits for its answers on stdout (events, not sleeps).
"""

from __future__ import annotations

import hashlib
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
from flights import kill_pids, paper_on_ports, pid_alive, wait_in_flight

import comms.mavlink  # noqa: F401 - MAVLink 2 (MAVLINK20) for the pymavlink clients below
from flightstack.paramfile import load_params
from flightstack.params import param_specs
from flightstack.paramtable import ParamTable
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

    def expect(self, pattern: str, timeout: float = 30.0, seen: bool = False) -> re.Match:
        """The first line from now on matching ``pattern`` (``seen``: or one printed already)."""
        rx = re.compile(pattern)
        for line in self.seen if seen else []:
            m = rx.search(line)
            if m:
                return m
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


def _fly(tmp_path: Path, ports: tuple[int, int, int], extra: list[str]):
    """`run --wait-gcs` of the paper swarm on ``ports`` (HIL, bus, GCS) with ``extra``
    arguments; yields once the SITL has flown 0.2 s, stops every process after."""
    repo = Path(__file__).resolve().parents[1]
    scn = paper_on_ports(tmp_path, repo, *ports)
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "flightstack", "run", "--scenario",
                             str(scn), "--out", str(out), "--duration", "300", "--wait-gcs",
                             "--no-progress", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pids: dict = {}
    try:
        pids = wait_in_flight(proc, out, t_min=0.2)
        yield tmp_path, out
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        kill_pids(pids.values())


@pytest.fixture()
def swarm(tmp_path):
    yield from _fly(tmp_path, (HIL_PORT, BUS_PORT, GCS_PORT), [])


def _mavproxy(mp_dir: Path, port: int, *args: str) -> subprocess.Popen:
    """MAVProxy on udpout to ``port``, headless, its state and HOME in ``mp_dir`` (so no
    ~/.mavproxy file of the user's, e.g. signing.keys, takes part)."""
    return subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{port}",
                             "--logfile", str(mp_dir / "gcs.tlog"), "--state-basedir",
                             str(mp_dir), *args],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=mp_dir,
                            env={**os.environ, "HOME": str(mp_dir)})


def _stop_vehicle(out: Path, i: int = 0) -> dict:
    """SIGINT vehicle ``i`` of the run in ``out``; its final vehicle_<i>.json, read once the
    process has ended (it writes the file twice: before its bus closes, then at exit)."""
    pid = json.loads((out / "pids.json").read_text())[f"vehicle_{i}"]
    os.kill(pid, signal.SIGINT)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and pid_alive(pid):
        time.sleep(0.2)
    return json.loads((out / f"vehicle_{i}.json").read_text())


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
    proc = _mavproxy(mp_dir, GCS_PORT, "--default-modules=param,arm,log,cmdlong")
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
        # MAVProxy's status shows the last SERVO_OUTPUT_RAW it received, which may still be
        # one sent before the arming took effect: ask again (bounded) until one is armed's
        idle = None
        for _ in range(20):
            con.send("status SERVO_OUTPUT_RAW")
            m = con.expect(r"SERVO_OUTPUT_RAW \{.*servo1_raw : (\d+), servo2_raw : (\d+)")
            idle = [int(x) for x in m.groups()]
            if all(x > scn.airframe.pwm_min_us for x in idle):
                break
            time.sleep(0.25)
        assert all(scn.airframe.pwm_min_us < x <= scn.airframe.pwm_max_us for x in idle), idle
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
    info = _stop_vehicle(out)
    assert info["params_in_effect"]["pos"]["eta1"] == pytest.approx(2.5)
    assert info["params_changed"] == {"POS_ETA1": pytest.approx(2.5)}
    texts = [e[1] for e in info["events"]]
    assert "mode HOLD" in texts
    assert any(t.startswith("armed (ground station)") for t in texts)
    assert any(t.startswith("disarmed (ground station)") for t in texts)


SIGNED_PORTS = (14860, 17660, 18870)
PASSPHRASE = "flightstack-test-swarm"


@pytest.fixture()
def signed_swarm(tmp_path):
    """The swarm of `swarm`, on other ports, its ground-station links signed under the key of
    PASSPHRASE (written as MAVProxy derives it: SHA-256 of the passphrase, 64 hex digits)."""
    key = tmp_path / "gcs.key"
    fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(hashlib.sha256(PASSPHRASE.encode()).hexdigest() + "\n")
    yield from _fly(tmp_path, SIGNED_PORTS, ["--gcs-key", str(key)])


def _intruder(port: int, secret: bytes | None):
    """A pymavlink ground station (sysid 245) on udpout to ``port``, unsigned or signing under
    ``secret`` (not the swarm's)."""
    from pymavlink import mavutil

    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=245,
                                   source_component=190, dialect="ardupilotmega")
    if secret is not None:
        c.setup_signing(secret, sign_outgoing=True)
    return c


def _attack(c, value: float) -> None:
    """The commands a ground station flies with: HEARTBEAT, PARAM_SET, arm, SET_MODE HOLD,
    DO_SET_MODE HOLD."""
    from comms.mavlink import mav

    c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    c.mav.param_set_send(1, 1, b"POS_ETA1", value, mav.MAV_PARAM_TYPE_REAL32)
    c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (4 << 16) | (3 << 24))
    c.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)


def test_signed_mavproxy_obeyed_unsigned_client_refused(signed_swarm):
    """GIVEN a swarm whose ground-station links are signed (`run --gcs-key FILE`)
    WHEN an unsigned pymavlink client and one signing under another key send PARAM_SET, arm and
    mode commands to vehicle 0; then MAVProxy, signing with `--cmd "signing key PASSPHRASE"`,
    sets a parameter, arms, disarms and sets HOLD; then the unsigned client tries again
    THEN the intruders get no answer at all and change nothing (counted unsigned and
    bad_signature), MAVProxy detects the vehicle and every command of its is ACCEPTED and
    obeyed; the vehicle's tlog shows every frame it sent signed."""
    from comms.mavlink import mav

    tmp_path, out = signed_swarm
    port = SIGNED_PORTS[2]
    intruders = [_intruder(port, None), _intruder(port, hashlib.sha256(b"other").digest())]
    try:
        for c in intruders:
            _attack(c, 3.0)
        for c in intruders:      # not even telemetry: an unauthenticated sender is no peer
            assert c.recv_match(blocking=True, timeout=3.0) is None
        mp_dir = tmp_path / "mavproxy"
        mp_dir.mkdir()
        proc = _mavproxy(mp_dir, port, "--default-modules=param,arm,log,cmdlong,signing",
                         "--cmd", f"signing key {PASSPHRASE}")
        con = Console(proc)
        try:
            con.expect(r"Setup signing key", 60)
            con.expect(r"Detected vehicle 1:1", 60)
            con.expect(r"Mode POSCTL", 30)
            con.expect(r"Received \d+ parameters", 60, seen=True)   # MAVProxy fetches them
            con.send("param set POS_ETA1 2.5")
            con.expect(r"AP: POS_ETA1 = 2\.5")
            con.send("arm throttle")
            con.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
            con.expect(r"\bARMED\b")
            con.send("disarm")
            con.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
            con.expect(r"DISARMED")
            con.send("long DO_SET_MODE 1 4 3")
            con.expect(r"DO_SET_MODE: ACCEPTED")
            con.expect(r"Mode LOITER")
            _attack(intruders[0], 3.0)     # while MAVProxy is served: still nothing
            assert intruders[0].recv_match(blocking=True, timeout=3.0) is None
            con.send("exit")
            proc.stdin.close()
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        for c in intruders:
            c.close()
    info = _stop_vehicle(out)
    g = info["gcs"]
    assert g["signed"] is True and info["gcs_key"]["fingerprint"]
    assert g["unsigned"] >= 10 and g["bad_signature"] >= 5, g
    assert info["params_changed"] == {"POS_ETA1": pytest.approx(2.5)}
    texts = [e[1] for e in info["events"]]
    assert sum(t.startswith("armed (ground station)") for t in texts) == 1
    assert sum(t.startswith("disarmed (ground station)") for t in texts) == 1
    assert "POS_ETA1 = 3" not in texts and texts[-1] == "mode HOLD"
    # the vehicle's own record of the link: every frame from system 1 carries a signature
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(out / "gcs_0.tlog"), dialect="ardupilotmega")
    sent = signed = 0
    for _ in range(1_000_000):
        m = log.recv_match()
        if m is None:
            break
        if m.get_srcSystem() == 1 and m.get_type() != "BAD_DATA":
            sent += 1
            signed += bool(m._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED)
    assert sent > 50 and signed == sent
