"""The Zenoh neighbour bus: codec (pure), configs, and real sessions on 127.0.0.1 only.

Zenoh tests use ports 17450-17499 (a distinct block per test) and bound every loop in count and
time. A subprocess test checks that a vehicle process exits by itself (no hang at exit).
"""

from __future__ import annotations

import json
import math
import os
import signal
import statistics
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from comms.bus import (
    ALIVE_WILDCARD,
    STATE_SIZE,
    STATE_WILDCARD,
    Bus,
    CodecError,
    Hello,
    NeighbourState,
    alive_key,
    client_config,
    config_from_file,
    decode_hello,
    decode_state,
    encode_hello,
    encode_state,
    hello_key,
    loopback_peer_config,
    router_config,
    state_key,
    vehicle_id_from_key,
)
from comms.router import run_router
from flightstack.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
Z3 = (0.0, 0.0, 0.0)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec3 = st.tuples(finite, finite, finite)
states = st.builds(
    NeighbourState,
    vehicle_id=st.integers(0, 0xFFFF),
    seq=st.integers(0, 0xFFFFFFFF),
    t_s=finite,
    p_W=vec3,
    v_W=vec3,
    r=vec3,
    a=vec3,
    flags=st.integers(0, 0xFFFF),
)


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
# Codec
# ---------------------------------------------------------------------------------------------


@given(states)
def test_state_round_trip(msg):
    """GIVEN any in-range state with finite floats WHEN encoded and decoded THEN it is identical.

    Exact equality: float64 on the wire, so there is no quantisation (tolerance 0).
    """
    buf = encode_state(msg)
    assert len(buf) == STATE_SIZE == 116
    assert decode_state(buf) == msg


def test_state_layout_is_the_documented_little_endian_struct():
    """GIVEN a state WHEN encoded THEN bytes follow magic, ver, kind, id, flags, seq, t, 12 f64."""
    msg = NeighbourState(258, 0x01020304, 1.5, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0),
                         (7.0, 8.0, 9.0), (10.0, 11.0, 12.0), 0x0102)
    buf = encode_state(msg)
    assert buf[:2] == b"FS" and buf[2] == 1 and buf[3] == 1
    assert buf[4:6] == b"\x02\x01"  # vehicle_id 258, little-endian u16
    assert buf[6:8] == b"\x02\x01"  # flags
    assert buf[8:12] == b"\x04\x03\x02\x01"  # seq u32
    assert struct.unpack_from("<13d", buf, 12) == (1.5,) + tuple(float(i) for i in range(1, 13))


@given(states, st.integers(0, 200).filter(lambda n: n != 116))
def test_wrong_length_is_rejected(msg, n):
    """GIVEN a valid frame WHEN truncated or padded to another length THEN CodecError."""
    buf = encode_state(msg)
    bad = buf[:n] if n < len(buf) else buf + b"\x00" * (n - len(buf))
    with pytest.raises(CodecError):
        decode_state(bad)


@pytest.mark.parametrize(
    ("offset", "value", "what"),
    [(0, b"XS", "magic"), (2, b"\x02", "version"), (3, b"\x02", "kind")],
)
def test_bad_header_is_rejected(offset, value, what):
    """GIVEN a valid frame WHEN the magic, version or kind byte is changed THEN CodecError."""
    buf = bytearray(encode_state(_state(1, 1)))
    buf[offset:offset + len(value)] = value
    with pytest.raises(CodecError, match=what):
        decode_state(bytes(buf))


@given(states, st.integers(0, 12), st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_float_is_rejected(msg, index, bad):
    """GIVEN a valid frame WHEN any of its 13 floats is made NaN/inf THEN CodecError."""
    buf = bytearray(encode_state(msg))
    struct.pack_into("<d", buf, 12 + 8 * index, bad)
    with pytest.raises(CodecError, match="non-finite"):
        decode_state(bytes(buf))


@pytest.mark.parametrize(
    "msg",
    [
        NeighbourState(-1, 0, 0.0, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0x10000, 0, 0.0, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0, 2**32, 0.0, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0, 0, 0.0, Z3, Z3, Z3, Z3, 0x10000),
        NeighbourState(0, 0, math.nan, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0, 0, 0.0, (0.0, math.inf, 0.0), Z3, Z3, Z3, 0),
        NeighbourState(0, 0, 0.0, (0.0, 0.0), Z3, Z3, Z3, 0),
    ],
)
def test_encode_rejects_what_decode_would_reject(msg):
    """GIVEN an out-of-range id/seq/flags, a NaN/inf or a 2-vector WHEN encoded THEN CodecError."""
    with pytest.raises(CodecError):
        encode_state(msg)


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF),
       st.frozensets(st.integers(0, 0xFFFF), max_size=40))
def test_hello_round_trip(vid, seq, heard):
    """GIVEN any hello WHEN encoded and decoded THEN identical; a state decoder refuses it."""
    buf = encode_hello(Hello(vid, seq, heard))
    assert decode_hello(buf) == Hello(vid, seq, heard)
    with pytest.raises(CodecError):
        decode_state(buf)
    with pytest.raises(CodecError):
        decode_hello(buf + b"\x00")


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


def test_constructor_opens_nothing():
    """GIVEN a Bus that was constructed but not entered WHEN used THEN it is closed and refuses."""
    bus = Bus(0, loopback_peer_config(0, 2, 17498), [1])
    assert not bus.is_open
    with pytest.raises(RuntimeError):
        bus.publish(_state(0, 0))
    with pytest.raises(RuntimeError):
        bus.wait_peers(0.1)


# ---------------------------------------------------------------------------------------------
# Real sessions (loopback)
# ---------------------------------------------------------------------------------------------


@pytest.mark.zenoh
def test_three_peers_lockstep_exact_seq():
    """GIVEN three peers on loopback WHEN they run 30 lockstep steps THEN every wait_for(k)
    returns exactly the others' seq-k messages, nothing is lost, stale, malformed or late."""
    base, n, steps = 17450, 3, 30
    with Bus(0, loopback_peer_config(0, n, base), range(n)) as b0, \
            Bus(1, loopback_peer_config(1, n, base), range(n)) as b1, \
            Bus(2, loopback_peer_config(2, n, base), range(n)) as b2:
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
    with Bus(1, loopback_peer_config(1, 2, base), [0]) as b1:
        result = {}
        waiter = threading.Thread(target=lambda: result.setdefault("b1", b1.wait_peers(8.0)))
        waiter.start()
        time.sleep(0.5)  # the point of the test: peer 0 is absent at first
        with Bus(0, loopback_peer_config(0, 2, base), [1]) as b0:
            assert b0.wait_peers(8.0)
            waiter.join(10.0)
            assert result == {"b1": True}
            b0.publish(_state(0, 0))
            b1.publish(_state(1, 0))
            assert b1.wait_for(0, 2.0)[0].seq == 0
            assert b0.wait_for(0, 2.0)[1].seq == 0
            assert b0.stats()["timeouts"] == 0 and b1.stats()["timeouts"] == 0


@pytest.mark.zenoh
def test_lost_stale_and_malformed_are_counted():
    """GIVEN a receiver and a raw Zenoh session playing vehicle 1 WHEN it skips seqs, repeats
    old ones, puts garbage and a frame whose id differs from its key THEN lost, stale and
    malformed count exactly that, and no callback raises (later messages still arrive)."""
    base = 17455
    with Bus(0, loopback_peer_config(0, 2, base), [1]) as rx, \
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
            for seq in (0, 1, 2, 5, 3, 5, 6):  # gap 3..4 (2 lost), then 3 and 5 again (2 stale)
                pub.put(encode_state(_state(1, seq)))
            assert rx.wait_for(6, 3.0)[1].seq == 6  # in-order link: everything before 6 is in
            s = rx.stats()
            assert (s["received"], s["lost"], s["stale"], s["malformed"]) == (7, 2, 2, 0)
            assert rx.wait_for(3, 0.0)[1].seq == 6  # 3 came too late: it was dropped as stale

            pub.put(b"garbage")
            pub.put(encode_state(_state(1, 7))[:-1])  # one byte short
            raw.put(state_key(1), encode_state(_state(2, 8)))  # key says 1, payload says 2
            pub.put(encode_state(_state(1, 9)))  # valid: the sync point
            assert rx.wait_for(9, 3.0)[1].seq == 9
        finally:
            pub.undeclare()
            token_sub.undeclare()
        s = rx.stats()
        assert s["malformed"] == 3
        assert (s["received"], s["lost"], s["stale"]) == (8, 4, 2)  # 7, 8 skipped by seq 9


@pytest.mark.zenoh
def test_timeout_fills_with_latest_and_counts():
    """GIVEN vehicle 0 needs 1 and 2, vehicle 1 sent only seq 0 and vehicle 2 never runs
    WHEN wait_for(1) times out THEN it returns 1's seq-0 message, omits 2, counts one timeout
    and two missed; wait_peers with the absent peer returns False after its timeout."""
    base = 17458
    with Bus(0, loopback_peer_config(0, 3, base), [1, 2]) as b0, \
            Bus(1, loopback_peer_config(1, 3, base), [0]) as b1:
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
        bus = Bus(0, loopback_peer_config(0, 1, base), [])
        with pytest.raises(zenoh.ZError):
            bus.__enter__()
        assert not bus.is_open


_ECHO = textwrap.dedent(
    """
    import sys
    from comms.bus import Bus, NeighbourState, loopback_peer_config
    base, steps = int(sys.argv[1]), int(sys.argv[2])
    with Bus(1, loopback_peer_config(1, 2, base), [0]) as bus:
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
def test_second_process_lockstep_and_clean_exit():
    """GIVEN vehicle 1 in another OS process echoing 2*x WHEN 20 lockstep steps run THEN each
    reply is exactly seq k carrying 2*x_k, and that process exits by itself with status 0."""
    base, steps = 17461, 20
    proc = _spawn(_ECHO, str(base), str(steps))
    try:
        with Bus(0, loopback_peer_config(0, 2, base), [1]) as bus:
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
        with Bus(0, client_config(ep), [1]) as b0, Bus(1, client_config(ep), [0]) as b1:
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
        with Bus(0, client_config(ep), [1]) as b0, Bus(1, client_config(ep), [0]) as b1:
            assert _wait_all([b0, b1], 8.0) == [True, True]
            b0.publish(_state(0, 0))
            assert b1.wait_for(0, 3.0)[0].seq == 0
    finally:
        stop.set()
        th.join(3.0)
    assert not th.is_alive()


@pytest.mark.zenoh
def test_round_trip_latency_and_cpu(capsys):
    """GIVEN two peers in one process WHEN 400 publish -> wait_for round trips run THEN every
    wait returned on its data, none on its 2 s timeout (a behaviour, not a speed bound); the
    latency figures are printed (run with -s), docs/interfaces.md records them."""
    base, n = 17463, 400
    with Bus(0, loopback_peer_config(0, 2, base), [1]) as a, \
            Bus(1, loopback_peer_config(1, 2, base), [0]) as b:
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
        print(f"\nbus round trip: median {med * 1e3:.3f} ms, p99 {p99 * 1e3:.3f} ms; "
              f"CPU {per_msg_us:.0f} us per publish+receive; wall {wall:.2f} s for {n}")
    assert rtts[-1] < 2.0
