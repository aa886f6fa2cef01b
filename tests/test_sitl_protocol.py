"""`flightstack sitl` speaks PX4's simulator MAVLink API to any client (here: bare pymavlink).

The test plays the 4 vehicles itself over real TCP sockets: connects to 127.0.0.1:(base+i),
sends HEARTBEAT, decodes what arrives with pymavlink and answers HIL_ACTUATOR_CONTROLS.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from comms.mavlink import mav

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]

BASE = 14660


@pytest.fixture()
def sitl_proc(tmp_path, repo_root):
    src = repo_root / "scenarios"
    shutil.copy(src / "quad_1200g.toml", tmp_path / "quad_1200g.toml")
    (tmp_path / "paper.toml").write_text((src / "paper.toml").read_text()
                                         + f"\n[firmware]\nhil_base_port = {BASE}\n")
    proc = subprocess.Popen([sys.executable, "-m", "flightstack", "sitl", "--scenario",
                             str(tmp_path / "paper.toml"), "--out", str(tmp_path / "out"),
                             "--duration", "1.0"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        yield proc, tmp_path / "out"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def _connect(port, deadline):
    while True:
        try:
            return socket.create_connection(("127.0.0.1", port), timeout=5.0)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def _read_until_sensor(sock, parser, deadline):
    got = []
    while time.monotonic() < deadline:
        data = sock.recv(65536)
        assert data, "SITL closed the link"
        for m in parser.parse_buffer(data) or []:
            got.append(m)
            if m.get_type() == "HIL_SENSOR":
                return got
    pytest.fail("no HIL_SENSOR")


def test_lockstep_hil_messages(sitl_proc):
    """GIVEN the SITL and four bare pymavlink clients
    WHEN each sends HEARTBEAT and then answers every HIL_SENSOR
    THEN step k's messages carry time_usec = k * 2000, HIL_SENSOR has the honest
    fields_updated bits and a specific force of about -g on z (FRD, level, hover thrust),
    HIL_GPS and HIL_STATE_QUATERNION arrive, and no vehicle gets step k+1 before all
    answered step k."""
    proc, out = sitl_proc
    deadline = time.monotonic() + 120
    socks = [_connect(BASE + i, deadline) for i in range(4)]
    parsers = [mav.MAVLink(None) for _ in range(4)]
    senders = [mav.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(4)]
    try:
        for i, s in enumerate(socks):
            s.sendall(mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, 0, 0, 0, 3).pack(senders[i]))
        seen_types = set()
        for k in range(5):
            for i, s in enumerate(socks):
                # the first step waits for the SITL to compile (or load) its kernels
                s.settimeout(max(5.0, deadline - time.monotonic()) if k == 0 else 5.0)
                msgs = _read_until_sensor(s, parsers[i], deadline)
                seen_types |= {m.get_type() for m in msgs}
                hs = msgs[-1]
                assert hs.time_usec == k * 2000
                assert hs.fields_updated == 0x1BFF
                # FRD z points down: rotor thrust (~ m g at hover speed) plus the scenario's
                # vertical disturbance (|d_z| < 1.5 N on 1.2 kg) and noise: -g +- 1.5 m/s^2
                assert -11.4 < hs.zacc < -8.2
                if i == 0:
                    # vehicle 1..3 have not answered: vehicle 0 must not see step k+1 yet
                    s.settimeout(0.3)
                    with pytest.raises(TimeoutError):
                        s.recv(65536)
                    s.settimeout(5.0)
            for i, s in enumerate(socks):
                s.sendall(mav.MAVLink_hil_actuator_controls_message(
                    k * 2000, [0.55] * 4 + [0.0] * 12, mav.MAV_MODE_FLAG_SAFETY_ARMED, 1
                ).pack(senders[i]))
        assert {"HIL_GPS", "HIL_STATE_QUATERNION", "FOLLOW_TARGET"} <= seen_types
        # step 5 arrives only once all answers of step 4 were taken
        assert _read_until_sensor(socks[0], parsers[0], deadline)[-1].time_usec == 5 * 2000
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        for s in socks:
            s.close()
    info = json.loads((out / "sitl.json").read_text())
    assert info["steps"] == 5 and info["ok"] is False and "SIGINT" in info["reason"]
    assert (out / "sitl_truth.npz").is_file()
