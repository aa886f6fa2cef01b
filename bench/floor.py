"""The floor under `flightstack run`: its processes and messages with no computation at all.

Not a test. Run from the repository root, in a network namespace of its own::

    unshare -n sh -c 'ip link set lo up && python bench/floor.py [--n 4 8 16] [--steps 3000]'

What `run` does per lockstep step, with every computation taken out: one `sitl`-role process
and N `vehicle`-role processes (``python bench/floor.py --role ...``, real separate processes);

- the SITL sends each vehicle a blob of the size of one step's HIL messages (`HIL_BYTES`: a
  HIL_SENSOR and a HIL_STATE_QUATERNION, what the paper scenario sends at most steps) on
  its own TCP connection, and starts the next step once every vehicle has answered with a blob
  of the size of HIL_ACTUATOR_CONTROLS (`ANSWER_BYTES`);
- each vehicle, on its blob of step k, waits for every other vehicle's bus frame of step k - 1
  (a real Zenoh peer session on loopback, `comms.busconfig.loopback_peer_config`, a ring
  channel drained in the loop as `comms.bus.Bus(rx="ring")` does, the same sleeps), puts its
  own frame of step k (`comms.busframe.STATE_SIZE` bytes) and answers.

No MAVLink codec, no HMAC, no firmware, no physics, no logging. So the real-time factor it
measures (500 Hz steps per second of wall time / 500) bounds `run`'s from above on this
machine: whatever `run` computes only adds to it. Also reported per process: CPU per step
(`time.process_time`, every thread: Python's and Zenoh's) and context switches per step
(``getrusage``, voluntary + involuntary, the process's threads), over the measured steps only.

``--topology unix`` flies the peer mesh on Unix domain sockets (Zenoh's ``unixsock-stream``
endpoints) instead of TCP on 127.0.0.1; ``--topology router`` flies the bus as clients of one
router process (`comms.busconfig`'s ``client_config`` / ``router_config``, what
``run --bus router`` starts) instead of the peer mesh; the router's CPU is reported apart.
``--no-bus`` measures the HIL exchange alone (the vehicles put and wait for nothing);
``--rx-threads K`` sets Zenoh's receive runtime to K worker threads (``ZENOH_RUNTIME``) in
the vehicles. Each configuration is flown ``--rounds`` times, the configurations interleaved
so that the host's swings of speed hit all of them alike.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: Bytes per step and vehicle on the HIL link: HIL_SENSOR (74) + HIL_STATE_QUATERNION (75), the
#: paper scenario's steps without a GPS fix or a leader message (sitl.core).
HIL_BYTES = 149
#: HIL_ACTUATOR_CONTROLS, MAVLink 2, unsigned.
ANSWER_BYTES = 93
#: Steps flown before the measured ones (Zenoh's routes settle, caches warm).
WARMUP_STEPS = 200
#: How long a vehicle waits for one step's frames before it counts a timeout and goes on [s].
FRAME_TIMEOUT_S = 2.0
#: How long any process waits for its counterparts to come up [s].
START_TIMEOUT_S = 60.0
HIL_BASE_PORT = 24560
BUS_BASE_PORT = 27450
ROUTER_PORT = 27447
#: Folder of the Unix sockets of ``--topology unix`` (cleared before each flight).
UNIX_DIR = Path(tempfile.gettempdir()) / "flightstack-floor"
PERIOD_S = 0.002
_SEQ = struct.Struct("<HI")


def _usage() -> tuple[float, int]:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return time.process_time(), ru.ru_nvcsw + ru.ru_nivcsw


def _recv_exact(sock: socket.socket, size: int, buf: bytearray) -> bool:
    view = memoryview(buf)
    got = 0
    while got < size:
        k = sock.recv_into(view[got:size])
        if k == 0:
            return False
        got += k
    return True


def sitl_role(n: int, steps: int, out: Path) -> None:
    listeners = []
    for i in range(n):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", HIL_BASE_PORT + i))
        s.listen(1)
        s.settimeout(START_TIMEOUT_S)
        listeners.append(s)
    conns = []
    for s in listeners:
        c, _ = s.accept()
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c.settimeout(START_TIMEOUT_S)
        conns.append(c)
    blob = bytes(HIL_BYTES)
    buf = bytearray(ANSWER_BYTES)
    t0 = c0 = s0 = None
    for k in range(WARMUP_STEPS + steps):
        if k == WARMUP_STEPS:
            t0 = time.perf_counter()
            c0, s0 = _usage()
        for c in conns:
            c.sendall(blob)
        for c in conns:
            if not _recv_exact(c, ANSWER_BYTES, buf):
                raise SystemExit(f"floor sitl: a vehicle closed its link at step {k}")
    wall = time.perf_counter() - t0
    c1, s1 = _usage()
    for c in conns + listeners:
        c.close()
    out.write_text(json.dumps({"role": "sitl", "wall_s": wall, "cpu_s": c1 - c0,
                               "switches": s1 - s0, "steps": steps}))


def _unix_endpoint(i: int) -> str:
    return f"unixsock-stream/{UNIX_DIR}/floor-bus-{i}.sock"


def router_role(out: Path) -> None:
    import zenoh

    from comms.busconfig import router_config

    cfg = router_config(f"tcp/127.0.0.1:{ROUTER_PORT}")
    with zenoh.open(cfg):
        c0, s0 = _usage()
        t0 = time.monotonic()
        # until the parent stops it (SIGTERM): CPU written every 0.2 s, the last one counts
        while time.monotonic() - t0 < START_TIMEOUT_S + 600:
            time.sleep(0.2)
            c1, s1 = _usage()
            out.write_text(json.dumps({"role": "router", "cpu_s": c1 - c0,
                                       "switches": s1 - s0}))


def vehicle_role(i: int, n: int, steps: int, bus: bool, topology: str, out: Path) -> None:
    import zenoh

    from comms.bus import RING_POLL_MAX_S, RING_POLL_MIN_S
    from comms.busconfig import client_config, loopback_peer_config
    from comms.busframe import STATE_SIZE

    others = n - 1
    if topology == "router":
        cfg = client_config(f"tcp/127.0.0.1:{ROUTER_PORT}")
    elif topology == "unix":   # the peer mesh on Unix domain sockets instead of TCP
        cfg = loopback_peer_config(i, n, BUS_BASE_PORT)
        cfg.insert_json5("listen/endpoints", json.dumps([_unix_endpoint(i)]))
        cfg.insert_json5("connect/endpoints", json.dumps([_unix_endpoint(j) for j in range(n)
                                                          if j != i]))
    else:
        cfg = loopback_peer_config(i, n, BUS_BASE_PORT)
    timeouts = 0
    with zenoh.open(cfg) as session:
        ring = session.declare_subscriber("floor/state/*", zenoh.handlers.RingChannel(256),
                                          allowed_origin=zenoh.Locality.REMOTE)
        pub = session.declare_publisher(f"floor/state/{i}")
        token = session.liveliness().declare_token(f"floor/alive/{i}")
        deadline = time.monotonic() + START_TIMEOUT_S
        while bus:   # every peer's token seen, then a second for the routes to settle
            seen = {str(r.ok.key_expr) for r in session.liveliness().get("floor/alive/*")
                    if r.ok is not None}
            if len(seen - {f"floor/alive/{i}"}) >= others:
                break
            if time.monotonic() > deadline:
                raise SystemExit(f"floor vehicle {i}: peers not seen within "
                                 f"{START_TIMEOUT_S:g} s")
            time.sleep(0.05)
        time.sleep(1.0)
        sock = socket.create_connection(("127.0.0.1", HIL_BASE_PORT + i),
                                        timeout=START_TIMEOUT_S)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        frame = bytearray(STATE_SIZE)
        answer = bytes(ANSWER_BYTES)
        buf = bytearray(HIL_BYTES)
        have: dict[int, int] = {}     # seq -> frames of that seq received
        c0 = s0 = None
        for k in range(WARMUP_STEPS + steps):
            if not _recv_exact(sock, HIL_BYTES, buf):
                raise SystemExit(f"floor vehicle {i}: the SITL closed the link at step {k}")
            if k == WARMUP_STEPS:
                c0, s0 = _usage()
            if bus:
                if k > 0:
                    want = k - 1
                    sleep_s = RING_POLL_MIN_S
                    t_end = time.monotonic() + FRAME_TIMEOUT_S
                    while True:
                        while (sample := ring.try_recv()) is not None:
                            _j, seq = _SEQ.unpack_from(sample.payload.to_bytes())
                            have[seq] = have.get(seq, 0) + 1
                        if have.get(want, 0) >= others:
                            break
                        if time.monotonic() > t_end:
                            timeouts += 1
                            break
                        time.sleep(sleep_s)
                        sleep_s = min(2 * sleep_s, RING_POLL_MAX_S)
                    have.pop(want, None)
                _SEQ.pack_into(frame, 0, i, k)
                pub.put(bytes(frame))
            sock.sendall(answer)
        c1, s1 = _usage()
        sock.close()
        token.undeclare()
        pub.undeclare()
        ring.undeclare()
    out.write_text(json.dumps({"role": "vehicle", "id": i, "cpu_s": c1 - c0,
                               "switches": s1 - s0, "steps": steps, "timeouts": timeouts}))


def fly(n: int, steps: int, bus: bool, rx_threads: int | None, topology: str,
        folder: Path) -> dict:
    """One flight of the skeleton; its figures."""
    env = dict(os.environ)
    if rx_threads:
        env["ZENOH_RUNTIME"] = f"(rx: (worker_threads: {rx_threads}))"
    me = [sys.executable, str(Path(__file__).resolve())]
    common = (["--n", str(n), "--steps", str(steps), "--topology", topology]
              + ([] if bus else ["--no-bus"]))
    for f in folder.glob("*.json"):
        f.unlink()
    UNIX_DIR.mkdir(exist_ok=True)
    for f in UNIX_DIR.glob("*.sock"):
        f.unlink()
    router = None
    if bus and topology == "router":
        router = subprocess.Popen(me + ["--role", "router", "--out",
                                        str(folder / "router.json")], env=env)
    procs = [subprocess.Popen(me + ["--role", "sitl", "--out", str(folder / "sitl.json")]
                              + common, env=env)]
    try:
        for i in range(n):
            procs.append(subprocess.Popen(me + ["--role", "vehicle", "--id", str(i), "--out",
                                                str(folder / f"v{i}.json")] + common, env=env))
        limit = time.monotonic() + START_TIMEOUT_S + 60 + steps * 0.05
        for p in procs:
            p.wait(timeout=max(1.0, limit - time.monotonic()))
    finally:
        for p in procs + ([router] if router else []):
            if p.poll() is None:
                p.kill()
                p.wait()
    names = ["sitl"] + [f"vehicle {i}" for i in range(n)]
    bad = [name for name, p in zip(names, procs, strict=True) if p.returncode != 0]
    if bad:
        raise SystemExit(f"floor: the {', '.join(bad)} process(es) failed")
    sitl = json.loads((folder / "sitl.json").read_text())
    veh = [json.loads((folder / f"v{i}.json").read_text()) for i in range(n)]
    step_s = sitl["wall_s"] / steps
    rout = (json.loads((folder / "router.json").read_text()) if router else None)
    return {
        # the router's CPU over its whole life (start-up included): an upper bound per step
        "router_cpu_us": rout["cpu_s"] / (steps + WARMUP_STEPS) * 1e6 if rout else 0.0,
        "rtf": PERIOD_S / step_s,
        "sitl_cpu_us": sitl["cpu_s"] / steps * 1e6,
        "vehicle_cpu_us": statistics.median(v["cpu_s"] for v in veh) / steps * 1e6,
        "sitl_switches": sitl["switches"] / steps,
        "vehicle_switches": statistics.median(v["switches"] for v in veh) / steps,
        "timeouts": sum(v["timeouts"] for v in veh),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-bus", action="store_true", help="the HIL exchange alone")
    ap.add_argument("--rx-threads", type=int, nargs="+", default=[0],
                    help="Zenoh rx worker threads to compare (0: Zenoh's default)")
    ap.add_argument("--topology", choices=("peer", "router", "unix"), nargs="+", default=["peer"],
                    help="Zenoh topologies to compare (default: the peer mesh)")
    ap.add_argument("--role", choices=("sitl", "vehicle", "router"), help=argparse.SUPPRESS)
    ap.add_argument("--id", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role == "sitl":
        sitl_role(a.n[0], a.steps, a.out)
        return 0
    if a.role == "vehicle":
        vehicle_role(a.id, a.n[0], a.steps, not a.no_bus, a.topology[0], a.out)
        return 0
    if a.role == "router":
        router_role(a.out)
        return 0
    configs = [(n, bus, rx, top) for n in a.n
               for bus in ((False,) if a.no_bus else (False, True))
               for rx in (a.rx_threads if bus else [0])
               for top in (a.topology if bus else ["-"])]
    print(f"{'N':>3} {'bus':>6} {'rx thr':>6} {'x real time':>11} {'SITL us/step':>12} "
          f"{'vehicle us/step':>15} {'router us/step':>14} {'SITL sw/step':>12} "
          f"{'vehicle sw/step':>15} timeouts")
    with tempfile.TemporaryDirectory(prefix="floor-") as tmp:
        for r in range(a.rounds):
            for n, bus, rx, top in configs:
                f = fly(n, a.steps, bus, rx or None, top if bus else "peer", Path(tmp))
                print(f"{n:>3} {top if bus else 'no':>6} {rx or 'dflt':>6} {f['rtf']:>11.2f} "
                      f"{f['sitl_cpu_us']:>12.0f} {f['vehicle_cpu_us']:>15.0f} "
                      f"{f['router_cpu_us']:>14.0f} "
                      f"{f['sitl_switches']:>12.2f} {f['vehicle_switches']:>15.2f} "
                      f"{f['timeouts']:>8}  (round {r + 1})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
