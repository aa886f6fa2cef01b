"""The Zenoh neighbour bus: codec (pure), configs, and real sessions on 127.0.0.1 only.

Zenoh tests use ports 17450-17499 (a distinct block per test) and bound every loop in count and
time. A subprocess test checks that a vehicle process exits by itself (no hang at exit).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh

from comms.bus import RX_MODES, Bus
from comms.busconfig import client_config, config_from_file, loopback_peer_config, router_config
from comms.busframe import (
    ALIVE_WILDCARD,
    STATE_WILDCARD,
    BusKey,
    CodecError,
    Hello,
    NeighbourState,
    alive_key,
    encode_hello,
    encode_state,
    hello_key,
    state_key,
    vehicle_id_from_key,
)
from comms.buskey import read_key_file, write_key_file
from comms.router import run_router
from flightstack.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
Z3 = (0.0, 0.0, 0.0)

KEY = BusKey(bytes(range(32)))


def _state(vid: int, seq: int, x: float = 0.0) -> NeighbourState:
    return NeighbourState(vid, seq, 0.002 * seq, (x, 1.0, 2.0), (0.1, 0.2, 0.3), Z3, Z3, 1)


def _json(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def _wait_all(buses, timeout_s: float) -> list[bool]:
    """Run every bus's wait_peers concurrently (each needs the others' hellos)."""
    results = [False] * len(buses)

    def run(i: int) -> None:
        results[i] = buses[i].wait_peers(timeout_s)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(buses))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s + 5.0)
    return results


# ---------------------------------------------------------------------------------------------
# Codec (frames and sender guard: tests/test_busframe.py)
# ---------------------------------------------------------------------------------------------


def test_keys():
    """GIVEN vehicle ids WHEN keys are built and parsed THEN they match docs/interfaces.md."""
    assert state_key(3) == "swarm/3/state"
    assert alive_key(3) == "swarm/3/alive"
    assert hello_key(3) == "swarm/3/hello"
    assert STATE_WILDCARD == "swarm/*/state" and ALIVE_WILDCARD == "swarm/*/alive"
    assert vehicle_id_from_key("swarm/12/state") == 12
    for bad in ("swarm/x/state", "swarm/-1/state", "other/1/state", "swarm/70000/state", "a"):
        with pytest.raises(CodecError):
            vehicle_id_from_key(bad)


# ---------------------------------------------------------------------------------------------
# Configs
# ---------------------------------------------------------------------------------------------


def test_loopback_peer_config_stays_on_loopback():
    """GIVEN vehicle 1 of 3 WHEN its default config is built THEN peer, no multicast, 127.0.0.1.

    It listens on base+1, connects to base+0 and base+2, and retries connects forever.
    """
    cfg = loopback_peer_config(1, 3, base_port=17000)
    assert _json(cfg, "mode") == "peer"
    assert _json(cfg, "scouting/multicast/enabled") is False
    assert _json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:17001"]
    assert _json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:17000", "tcp/127.0.0.1:17002"]
    assert _json(cfg, "connect/timeout_ms") == -1
    assert _json(cfg, "connect/exit_on_failure") is False
    with pytest.raises(ValueError):
        loopback_peer_config(3, 3)


def test_router_and_client_configs():
    """GIVEN an endpoint WHEN router/client configs are built THEN their mode and endpoint are
    set and multicast scouting is off."""
    r = router_config("tcp/127.0.0.1:17999")
    assert _json(r, "mode") == "router"
    assert _json(r, "listen/endpoints") == ["tcp/127.0.0.1:17999"]
    assert _json(r, "scouting/multicast/enabled") is False
    c = client_config("tcp/127.0.0.1:17999")
    assert _json(c, "mode") == "client"
    assert _json(c, "connect/endpoints") == ["tcp/127.0.0.1:17999"]
    assert _json(c, "scouting/multicast/enabled") is False


def test_config_from_file(tmp_path):
    """GIVEN json5 files WHEN loaded THEN a good one loads (multicast defaulted off unless set)
    and a missing or invalid one raises ConfigError naming the file."""
    good = tmp_path / "client.json5"
    good.write_text('{ mode: "client", // a comment\n'
                    ' connect: {endpoints: ["tcp/127.0.0.1:17447"]} }')
    cfg = config_from_file(good)
    assert _json(cfg, "mode") == "client"
    assert _json(cfg, "scouting/multicast/enabled") is False
    scouting = tmp_path / "scout.json5"
    scouting.write_text("{ scouting: { multicast: { enabled: true } } }")
    assert _json(config_from_file(scouting), "scouting/multicast/enabled") is True
    for name, text in (("missing.json5", None), ("broken.json5", "{ mode: "),
                       ("badmode.json5", '{ mode: "banana" }')):
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        with pytest.raises(ConfigError) as err:
            config_from_file(path)
        assert str(path) in str(err.value)


def test_key_file(tmp_path):
    """GIVEN write_key_file WHEN it makes a key THEN the file is 0600 from creation, holds 64 hex
    digits, reads back as the same key, and is never overwritten; read_key_file refuses a file
    readable by others, a short key, non-hex text and a missing file, naming the file."""
    f = tmp_path / "bus.key"
    key = write_key_file(f)
    assert (f.stat().st_mode & 0o777) == 0o600
    assert len(f.read_text().strip()) == 64
    assert read_key_file(f).fingerprint == key.fingerprint
    with pytest.raises(FileExistsError):
        write_key_file(f)
    f.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        read_key_file(f)
    for name, text in (("short.key", "ab" * 15), ("text.key", "not a key at all, no")):
        p = tmp_path / name
        p.write_text(text)
        p.chmod(0o600)
        with pytest.raises(ConfigError) as err:
            read_key_file(p)
        assert str(p) in str(err.value)
    with pytest.raises(ConfigError, match="no such file"):
        read_key_file(tmp_path / "missing.key")


def test_key_file_needs_no_zenoh():
    """GIVEN a fresh interpreter WHEN comms.buskey (the key file) is imported THEN neither zenoh
    nor the transport or its configs are loaded (the key is read and written without Zenoh)."""
    code = ("import sys, comms.buskey; "
            "bad = [m for m in ('zenoh', 'comms.bus', 'comms.busconfig') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr


def test_constructor_opens_nothing():
    """GIVEN a Bus that was constructed but not entered WHEN used THEN it is closed and refuses."""
    bus = Bus(0, loopback_peer_config(0, 2, 17498), [1], key=KEY)
    assert not bus.is_open
    with pytest.raises(RuntimeError):
        bus.publish(_state(0, 0))
    with pytest.raises(RuntimeError):
        bus.wait_peers(0.1)


# ---------------------------------------------------------------------------------------------
# Real sessions (loopback)
# ---------------------------------------------------------------------------------------------


@pytest.mark.zenoh
@pytest.mark.parametrize("rx", RX_MODES)
def test_three_peers_lockstep_exact_seq(rx):
    """GIVEN three peers on loopback WHEN they run 30 lockstep steps THEN every wait_for(k)
    returns exactly the others' seq-k messages, nothing is lost, stale, malformed or late."""
    base, n, steps = 17450, 3, 30
    with Bus(0, loopback_peer_config(0, n, base), range(n), key=KEY, rx=rx) as b0, \
            Bus(1, loopback_peer_config(1, n, base), range(n), key=KEY, rx=rx) as b1, \
            Bus(2, loopback_peer_config(2, n, base), range(n), key=KEY, rx=rx) as b2:
        buses = [b0, b1, b2]
        assert _wait_all(buses, 5.0) == [True, True, True]
        for k in range(steps):
            for b in buses:
                b.publish(_state(b.vehicle_id, k, x=10.0 * b.vehicle_id + k))
            for b in buses:
                t0 = time.monotonic()
                got = b.wait_for(k, 10.0)
                # Returned on the data, not on the 10 s timeout (bound 1 s: loaded CI machine).
                assert time.monotonic() - t0 < 1.0
                assert sorted(got) == [j for j in range(n) if j != b.vehicle_id]
                for j, msg in got.items():
                    assert msg.seq == k and msg.vehicle_id == j
                    assert msg.p_W[0] == 10.0 * j + k
        for b in buses:
            s = b.stats()
            assert s["received"] == 2 * steps
            assert (s["lost"], s["stale"], s["malformed"], s["timeouts"], s["missed"]) == (
                0, 0, 0, 0, 0)
            assert s["last_seq"] == {j: steps - 1 for j in range(n) if j != b.vehicle_id}
            assert b.alive() >= {j for j in range(n) if j != b.vehicle_id}


@pytest.mark.zenoh
def test_peers_started_in_any_order_connect():
    """GIVEN peer 1 already waiting while peer 0's endpoint is not listening yet WHEN peer 0
    starts 0.5 s later THEN both handshakes succeed and a message right after is delivered."""
    base = 17453
    with Bus(1, loopback_peer_config(1, 2, base), [0], key=KEY) as b1:
        result = {}
        waiter = threading.Thread(target=lambda: result.setdefault("b1", b1.wait_peers(8.0)))
        waiter.start()
        time.sleep(0.5)  # the point of the test: peer 0 is absent at first
        with Bus(0, loopback_peer_config(0, 2, base), [1], key=KEY) as b0:
            assert b0.wait_peers(8.0)
            waiter.join(10.0)
            assert result == {"b1": True}
            b0.publish(_state(0, 0))
            b1.publish(_state(1, 0))
            assert b1.wait_for(0, 2.0)[0].seq == 0
            assert b0.wait_for(0, 2.0)[1].seq == 0
            assert b0.stats()["timeouts"] == 0 and b1.stats()["timeouts"] == 0


@pytest.mark.zenoh
@pytest.mark.parametrize("rx_mode", RX_MODES)
def test_lost_stale_malformed_forged_and_rejected_are_counted(rx_mode):
    """GIVEN a receiver and a raw Zenoh session playing vehicle 1 (it holds the key) WHEN it
    skips seqs, repeats old ones, puts garbage, a frame whose id differs from its key, frames
    under another key, a 1e300 value, a far-future seq and another epoch THEN each counter counts
    exactly that, no callback raises (later messages still arrive) and no dropped frame is ever
    returned by wait_for."""
    base, epoch = 17455, 77
    with Bus(0, loopback_peer_config(0, 2, base), [1], key=KEY, rx=rx_mode) as rx, \
            zenoh.open(loopback_peer_config(1, 2, base)) as raw:
        # Sync on rx's liveliness token: Bus declares it after its state subscriber, and
        # declarations arrive in order. (`Publisher.matching_status` is True at once here, before
        # any link is up, and puts made then are lost: it is not a usable sync.)
        seen = threading.Event()
        token_sub = raw.liveliness().declare_subscriber(
            alive_key(0), lambda _s: seen.set(), history=True)
        pub = raw.declare_publisher(state_key(1))
        try:
            assert seen.wait(5.0)
            pub.put(encode_state(_state(1, 0), KEY, epoch))   # before any hello: wrong_epoch
            deadline = time.monotonic() + 5.0
            while rx.stats()["wrong_epoch"] == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            raw.put(hello_key(1), encode_hello(Hello(1, 1, epoch, {}), KEY))
            while rx.stats()["hellos"] == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            for seq in (0, 1, 2, 5, 3, 5, 6):  # gap 3..4 (2 lost), then 3 and 5 again (2 stale)
                pub.put(encode_state(_state(1, seq), KEY, epoch))
            assert rx.wait_for(6, 3.0)[1].seq == 6  # in-order link: everything before 6 is in
            s = rx.stats()
            assert (s["received"], s["lost"], s["stale"], s["malformed"]) == (8, 2, 2, 0)
            assert s["wrong_epoch"] == 1
            assert rx.wait_for(3, 0.0)[1].seq == 6  # 3 came too late: it was dropped as stale

            pub.put(b"garbage")
            pub.put(encode_state(_state(1, 7), KEY, epoch)[:-1])  # one byte short
            raw.put(state_key(1), encode_state(_state(2, 8), KEY, epoch))  # key 1, payload 2
            other = BusKey(bytes(32))
            pub.put(encode_state(_state(1, 7, x=30.0), other, epoch))   # another key
            raw.put(hello_key(1), encode_hello(Hello(1, 2, epoch + 1, {}), other))
            pub.put(encode_state(NeighbourState(1, 7, 0.014, (1e300, 0.0, 0.0), Z3, Z3, Z3, 1),
                                 KEY, epoch))   # authentic but absurd: rejected
            pub.put(encode_state(_state(1, 2**32 - 1, x=30.0), KEY, epoch))   # seq poisoning
            pub.put(encode_state(_state(1, 7), KEY, epoch + 1))   # another session
            pub.put(encode_state(_state(1, 9), KEY, epoch))  # valid: the sync point
            assert rx.wait_for(9, 3.0)[1].seq == 9
            # hellos and states go through different subscribers, whose callbacks zenoh-python
            # does not order with each other: the forged hello may be judged after seq 9
            deadline = time.monotonic() + 3.0
            while rx.stats()["auth_failed"] < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            pub.undeclare()
            token_sub.undeclare()
        s = rx.stats()
        assert s["malformed"] == 3 and s["auth_failed"] == 2 and s["rejected"] == 1, s
        assert s["seq_jump"] == 1 and s["wrong_epoch"] == 2
        assert (s["lost"], s["stale"]) == (4, 2)  # 7, 8 skipped by seq 9
        assert s["last_seq"] == {1: 9}
        assert rx.wait_for(7, 0.0)[1].seq == 9   # nothing dropped was kept
        # every sample handed to the session lands in at most one of these (a state's
        # verdicts -- stale, wrong_epoch, seq_jump -- are counted within received)
        assert s["frames"] >= (s["received"] + s["malformed"] + s["auth_failed"] + s["rejected"]
                               + s["hellos"]), s


@pytest.mark.zenoh
@pytest.mark.parametrize("rx", RX_MODES)
def test_timeout_fills_with_latest_and_counts(rx):
    """GIVEN vehicle 0 needs 1 and 2, vehicle 1 sent only seq 0 and vehicle 2 never runs
    WHEN wait_for(1) times out THEN it returns 1's seq-0 message, omits 2, counts one timeout
    and two missed; wait_peers with the absent peer returns False after its timeout."""
    base = 17458
    with Bus(0, loopback_peer_config(0, 3, base), [1, 2], key=KEY, rx=rx) as b0, \
            Bus(1, loopback_peer_config(1, 3, base), [0], key=KEY, rx=rx) as b1:
        results = {}
        waiter = threading.Thread(target=lambda: results.setdefault(1, b1.wait_peers(5.0)))
        waiter.start()
        t0 = time.monotonic()
        assert b0.wait_peers(0.3) is False  # vehicle 2 never comes
        assert 0.3 <= time.monotonic() - t0 < 3.0
        waiter.join(6.0)
        assert results == {1: True}  # 1 only needs 0, which answered its hellos
        b1.publish(_state(1, 0))
        assert b0.wait_for(0, 0.3)[1].seq == 0  # times out on 2, but 1's seq 0 is there
        t0 = time.monotonic()
        got = b0.wait_for(1, 0.3)
        waited = time.monotonic() - t0
        assert 0.3 <= waited < 3.0  # waited the timeout (upper bound: loaded machine)
        assert list(got) == [1] and got[1].seq == 0
        s = b0.stats()
        # wait_for(0) also timed out (2 absent): 2 timeouts, 3 missed (2@0, 1@1, 2@1).
        assert (s["timeouts"], s["missed"]) == (2, 3)


@pytest.mark.zenoh
def test_open_fails_loudly_when_port_is_taken():
    """GIVEN a session listening on a port WHEN a Bus wants to listen there too THEN entering
    raises and leaves the Bus closed."""
    base = 17466
    with zenoh.open(loopback_peer_config(0, 1, base)):
        bus = Bus(0, loopback_peer_config(0, 1, base), [], key=KEY)
        with pytest.raises(zenoh.ZError):
            bus.__enter__()
        assert not bus.is_open


_ECHO = textwrap.dedent(
    """
    import sys
    from comms.bus import Bus
    from comms.busconfig import loopback_peer_config
    from comms.busframe import NeighbourState
    from comms.buskey import read_key_file
    base, steps, key = int(sys.argv[1]), int(sys.argv[2]), read_key_file(sys.argv[3])
    with Bus(1, loopback_peer_config(1, 2, base), [0], key=key) as bus:
        if not bus.wait_peers(10.0):
            sys.exit(3)
        for k in range(steps):
            m = bus.wait_for(k, 5.0)[0]
            bus.publish(NeighbourState(1, k, m.t_s, (2 * m.p_W[0], 0.0, 0.0), m.v_W, m.r, m.a, 0))
        # Linger until vehicle 0 has seen our last message (its token going away ends this).
        bus.wait_for(steps, 5.0)
    """
)


def _spawn(code: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5.0)


@pytest.mark.zenoh
def test_second_process_lockstep_and_clean_exit(tmp_path):
    """GIVEN vehicle 1 in another OS process (key from a key file) echoing 2*x WHEN 20 lockstep
    steps run THEN each reply is exactly seq k carrying 2*x_k, and that process exits by itself
    with status 0."""
    base, steps = 17461, 20
    key_file = tmp_path / "bus.key"
    key = write_key_file(key_file)
    proc = _spawn(_ECHO, str(base), str(steps), str(key_file))
    try:
        with Bus(0, loopback_peer_config(0, 2, base), [1], key=key) as bus:
            assert bus.wait_peers(8.0)
            for k in range(steps):
                bus.publish(_state(0, k, x=float(k) + 0.25))
                reply = bus.wait_for(k, 5.0)[1]
                assert reply.seq == k and reply.p_W[0] == 2.0 * (k + 0.25)
            bus.publish(_state(0, steps))
            assert bus.stats()["timeouts"] == 0
        rc = proc.wait(8.0)
        assert rc == 0, proc.stderr.read().decode()
    finally:
        _stop(proc)


_ROUTER = "import sys; from comms.router import run_router; run_router(sys.argv[1])"


@pytest.mark.zenoh
def test_two_clients_through_router_process():
    """GIVEN `run_router` in another process and two vehicles in client mode WHEN they hand-
    shake and run 10 lockstep steps THEN messages arrive exactly; SIGTERM stops the router (0)."""
    ep = "tcp/127.0.0.1:17470"
    router = _spawn(_ROUTER, ep)
    try:
        with Bus(0, client_config(ep), [1], key=KEY) as b0, \
                Bus(1, client_config(ep), [0], key=KEY) as b1:
            assert _wait_all([b0, b1], 8.0) == [True, True]
            for k in range(10):
                b0.publish(_state(0, k, x=k))
                b1.publish(_state(1, k, x=-k))
                assert b0.wait_for(k, 3.0)[1].p_W[0] == -k
                assert b1.wait_for(k, 3.0)[0].p_W[0] == k
        os.kill(router.pid, signal.SIGTERM)
        assert router.wait(5.0) == 0, router.stderr.read().decode()
    finally:
        _stop(router)


@pytest.mark.zenoh
def test_run_router_returns_when_stop_event_is_set():
    """GIVEN run_router in a thread WHEN clients exchange a message and stop_event is set
    THEN the message went through the router and run_router returns (within 3 s)."""
    ep = "tcp/127.0.0.1:17471"
    stop = threading.Event()
    th = threading.Thread(target=run_router, args=(ep, stop))
    th.start()
    try:
        with Bus(0, client_config(ep), [1], key=KEY) as b0, \
                Bus(1, client_config(ep), [0], key=KEY) as b1:
            assert _wait_all([b0, b1], 8.0) == [True, True]
            b0.publish(_state(0, 0))
            assert b1.wait_for(0, 3.0)[0].seq == 0
    finally:
        stop.set()
        th.join(3.0)
    assert not th.is_alive()


@pytest.mark.zenoh
@pytest.mark.parametrize("rx", RX_MODES)
def test_round_trip_latency_and_cpu(capsys, rx):
    """GIVEN two peers in one process WHEN 400 publish -> wait_for round trips run THEN every
    wait returned on its data, none on its 2 s timeout (a behaviour, not a speed bound); the
    latency figures are printed (run with -s), docs/interfaces.md records them."""
    base, n = 17463, 400
    with Bus(0, loopback_peer_config(0, 2, base), [1], key=KEY, rx=rx) as a, \
            Bus(1, loopback_peer_config(1, 2, base), [0], key=KEY, rx=rx) as b:
        assert _wait_all([a, b], 5.0) == [True, True]
        rtts = []
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for k in range(n):
            t0 = time.perf_counter()
            a.publish(_state(0, k))
            b.wait_for(k, 2.0)
            b.publish(_state(1, k))
            a.wait_for(k, 2.0)
            rtts.append(time.perf_counter() - t0)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        assert a.stats()["timeouts"] == 0 and b.stats()["timeouts"] == 0
    rtts.sort()
    med, p99 = statistics.median(rtts), rtts[int(0.99 * (n - 1))]
    # Each round trip = 2 publishes + 2 receptions (callback + wait_for), all in this process.
    per_msg_us = cpu / (2 * n) * 1e6
    with capsys.disabled():
        print(f"\nbus round trip ({rx}): median {med * 1e3:.3f} ms, p99 {p99 * 1e3:.3f} ms; "
              f"CPU {per_msg_us:.0f} us per publish+receive; wall {wall:.2f} s for {n}")
    assert rtts[-1] < 2.0


def test_vehicle_refuses_to_fly_without_a_key_and_run_refuses_a_bad_one(tmp_path, capsys):
    """GIVEN `flightstack vehicle` without --bus-key (and no firmware.bus_key), and `flightstack
    run --bus-key` with a missing or world-readable file WHEN run THEN exit 2 naming the key,
    before any bus session or process starts (no run folder records are written by `run`)."""
    from flightstack import cli

    assert cli.main(["vehicle", "--id", "0", "--out", str(tmp_path / "v")]) == 2
    assert "bus_key" in capsys.readouterr().err
    loose = tmp_path / "loose.key"
    loose.write_text("ab" * 32)
    loose.chmod(0o644)
    for key in (tmp_path / "missing.key", loose):
        assert cli.main(["run", "--out", str(tmp_path / "r"), "--duration", "0.1",
                         "--no-progress", "--bus-key", str(key)]) == 2
        err = capsys.readouterr().err
        assert "error:" in err and str(key) in err and "Traceback" not in err
        assert not (tmp_path / "r" / "pids.json").exists()
