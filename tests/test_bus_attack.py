"""Forged frames from a local process without the swarm key cannot change a flight.

The probe of issue 10: one valid-looking frame on ``swarm/0/state`` with seq 2**32-1 and
p = (30, 30, 30) used to be accepted by vehicles 1-3 (they then dropped every genuine frame of
vehicle 0 as stale), and 1e300 values flew into the laws. Here a Zenoh session of this test
process, which does not hold the key, joins the running swarm's peer mesh and puts those frames
(in the wire-v2 layout with a made-up tag, and in the old v1 layout), forged hellos, and
replays of captured genuine frames, into a short lockstep `flightstack run`. The flight must be
bit-identical to a clean run of the same scenario, and every forged frame counted as dropped.

Ports are moved (HIL 14760+i, bus 17560+i, GCS 18870+i) so nothing collides with a user's flight
or tests/test_run.py; run it in a private network namespace (README of the tests). Every process
started is stopped by PID.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from flights import finish, paper_on_ports

from comms.busframe import ALIVE_WILDCARD, BusKey, Hello, encode_hello, hello_key, state_key

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh, pytest.mark.slow]

HIL_PORT, BUS_PORT, GCS_PORT = 14760, 17560, 18870
# long enough that the attack window (0.3 s .. FLIGHT_S - 0.4 s of simulated time, read from
# status.json) stays open whatever the speed of the flight on a loaded machine
FLIGHT_S = 4.0
N = 4
U32 = 0xFFFFFFFF
#: metrics.json entries that measure the wall clock, not the flight
WALL_KEYS = {"wall_s", "realtime_factor", "loop", "created_utc", "timestamp_utc"}


def _start(scn: Path, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", str(scn), "--out",
           str(out), "--duration", str(FLIGHT_S), "--no-progress"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _sim_time(out: Path) -> float:
    try:
        return float(json.loads((out / "status.json").read_text())["t_s"])
    except (OSError, ValueError, KeyError):
        return -1.0


def _v1_frame(seq: int, p) -> bytes:
    """The probe's frame in the old (v1, unauthenticated) 116-byte layout."""
    return struct.pack("<2sBBHHId12d", b"FS", 1, 1, 0, 1, seq, 0.5, *p, *([0.0] * 9))


def _v2_forgery(vid: int, seq: int, t_s: float, p, v) -> bytes:
    """A v2-layout state frame with a tag made without the swarm key."""
    body = struct.pack("<2sBBHHIQ13d", b"FS", 2, 1, vid, 1, seq, 12345, t_s, *p, *v,
                       *([0.0] * 6))
    guess = BusKey(b"\x00" * 32)   # the attacker's guess at the key
    return body + guess.tag(body)


def _attack(out: Path, proc: subprocess.Popen, counts: dict) -> None:
    """Join the swarm's peer mesh without the key and put forged frames mid-flight."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", "[]")
    cfg.insert_json5("connect/endpoints",
                     json.dumps([f"tcp/127.0.0.1:{BUS_PORT + j}" for j in range(N)]))
    cfg.insert_json5("connect/timeout_ms", "-1")
    cfg.insert_json5("connect/exit_on_failure", "false")
    # retry every 50-200 ms (Zenoh's default backs off 1 s, 2 s, 4 s: a flight that starts and
    # ends between two tries leaves the attacker out of it, as one CI run saw)
    cfg.insert_json5("connect/retry", '{"period_init_ms": 50, "period_max_ms": 200, '
                     '"period_increase_factor": 1.5}')
    alive: set[str] = set()
    captured: dict[int, bytes] = {}
    lock = threading.Lock()

    def on_alive(s):
        with lock:
            alive.add(str(s.key_expr))

    def on_state(s):
        with lock:
            captured[1] = s.payload.to_bytes()   # a genuine frame of vehicle 1 (see key)

    with zenoh.open(cfg) as session:
        subs = [session.liveliness().declare_subscriber(ALIVE_WILDCARD, on_alive,
                                                        history=True),
                session.declare_subscriber(state_key(1), on_state)]
        try:
            deadline = time.monotonic() + 300.0
            while time.monotonic() < deadline and proc.poll() is None:
                with lock:
                    ready = len(alive) == N
                if ready and _sim_time(out) > 0.3:
                    break
                time.sleep(0.02)
            else:
                return
            stolen = []
            for _ in range(20):   # bounded: 20 rounds, ~0.4 s of wall time at least
                if proc.poll() is not None or _sim_time(out) > FLIGHT_S - 0.4:
                    break
                t = _sim_time(out)
                session.put(state_key(0), _v2_forgery(0, U32, t, (30.0,) * 3, (0.0,) * 3))
                session.put(state_key(0), _v2_forgery(0, int(t / 0.002) + 1, t + 0.002,
                                                      (1e300,) * 3, (1e300,) * 3))
                session.put(state_key(0), _v1_frame(U32, (30.0,) * 3))
                session.put(hello_key(0), encode_hello(Hello(0, 1, 999, {}),
                                                       BusKey(b"\x01" * 32)))
                counts["forged_state"] += 2
                counts["v1"] += 1
                counts["forged_hello"] += 1
                with lock:
                    frame = captured.get(1)
                if frame is not None:
                    stolen.append(frame)
                if len(stolen) > 3:   # a genuine frame of vehicle 1 from some steps ago
                    session.put(state_key(1), stolen[-4])
                    counts["replayed"] += 1
                time.sleep(0.02)
            time.sleep(0.3)   # let the last puts drain before the session closes
        finally:
            for s in subs:
                s.undeclare()


def _flight(out: Path) -> tuple[dict, dict, list[dict]]:
    metrics = json.loads((out / "metrics.json").read_text())
    tel = dict(np.load(out / "telemetry.npz"))
    buses = [json.loads((out / f"vehicle_{i}.json").read_text())["bus"] for i in range(N)]
    return metrics, tel, buses


def test_forged_frames_without_the_key_change_nothing(tmp_path, repo_root):
    """GIVEN the paper scenario flown twice in lockstep (FLIGHT_S), once clean and once while a
    local Zenoh session without the key puts the probe's frames (seq 2**32-1, p = (30, 30, 30)),
    1e300 values, v1 frames, forged hellos and replays of captured genuine frames
    THEN the attacked flight's metrics (all but wall-clock figures) and telemetry are
    bit-identical to the clean flight's, and each vehicle counted every forged frame: v2 forgeries
    and hellos as auth_failed, v1 frames as malformed, replays as stale; none was accepted."""
    scn = paper_on_ports(tmp_path, repo_root, HIL_PORT, BUS_PORT, GCS_PORT)
    clean_out, attacked_out = tmp_path / "clean", tmp_path / "attacked"
    code, stdout = finish(_start(scn, clean_out), clean_out)
    assert code == 0, stdout

    counts = {"forged_state": 0, "v1": 0, "forged_hello": 0, "replayed": 0}
    proc = _start(scn, attacked_out)
    try:
        _attack(attacked_out, proc, counts)
    finally:
        code, stdout = finish(proc, attacked_out)
    assert code == 0, stdout
    assert counts["forged_state"] >= 10 and counts["replayed"] >= 3, counts

    m_clean, tel_clean, bus_clean = _flight(clean_out)
    m_att, tel_att, bus_att = _flight(attacked_out)
    assert m_att["completed"] is True
    flight = {k: v for k, v in m_clean.items() if k not in WALL_KEYS}
    assert flight == {k: v for k, v in m_att.items() if k not in WALL_KEYS}
    assert set(tel_clean) == set(tel_att)
    for name, arr in tel_clean.items():
        np.testing.assert_array_equal(arr, tel_att[name], err_msg=name)

    print(f"\nattack: put {counts}; vehicle 0..3 counted "
          + "; ".join(f"auth_failed {b['auth_failed']}, malformed {b['malformed']}, "
                      f"stale {b['stale']}" for b in bus_att)
          + f"; final formation error {m_att['final_formation_error_m']!r} m (clean "
          f"{m_clean['final_formation_error_m']!r} m)")
    for i in range(N):
        assert (bus_clean[i]["auth_failed"], bus_clean[i]["malformed"]) == (0, 0)
        b = bus_att[i]
        assert b["auth_failed"] == counts["forged_state"] + counts["forged_hello"], (i, b)
        assert b["malformed"] == counts["v1"], (i, b)
        assert b["seq_jump"] == b["rejected"] == b["wrong_epoch"] == 0, (i, b)
        # vehicle 1 never receives its own key's frames back (remote samples of swarm/1 only
        # come from the attacker, and it drops them as its own id); the others see them stale
        if i != 1:
            assert b["stale"] == counts["replayed"], (i, b)
        assert b["timeouts"] == 0 and b["missed"] == 0, (i, b)
