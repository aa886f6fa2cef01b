"""The bus hot path, side by side in one run: codec cost and Bus receive modes.

1. codec, per frame, in this process: the wire-v1 layout (struct pack + unpack + finite check,
   no tag; what the bus did before authentication) vs wire v2 (`encode_state` + `decode_state`:
   HMAC-SHA256 tag, plausibility checks);
2. `Bus` round trips, two peers in one process on loopback (publish -> wait_for -> publish ->
   wait_for), `rx="callback"` vs `rx="ring"` vs `express=True` (callback mode, the
   publishers put each sample on the wire at once instead of batching), interleaved in rounds
   so that machine load hits all alike: median and p99 round-trip time, CPU per
   publish+receive (`time.process_time`, both sides' Python and Zenoh threads) and context
   switches per publish+receive (`getrusage(RUSAGE_SELF)` voluntary + involuntary: every
   thread of this process, both peers).

Opens Zenoh sessions on 127.0.0.1 (ports 17650-17651): run it in a private network namespace
when others share the machine:

    unshare -n sh -c 'ip link set lo up && python bench/bus_speed.py'
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from comms.bus import Bus  # noqa: E402
from comms.busconfig import loopback_peer_config  # noqa: E402
from comms.busframe import BusKey, NeighbourState, decode_state, encode_state  # noqa: E402

BASE_PORT = 17650
_V1 = struct.Struct("<2sBBHHId12d")


def _msg(vid: int, k: int) -> NeighbourState:
    return NeighbourState(vid, k, 0.002 * k, (1.0 + k, 2.0, 3.0), (0.1, 0.2, 0.3),
                          (0.01, 0.02, 0.03), (0.04, 0.05, 0.06), 1)


def codec(n: int) -> dict:
    key = BusKey.generate()
    msgs = [_msg(1, k) for k in range(n)]
    t0 = time.perf_counter()
    for m in msgs:   # v1: what the unauthenticated codec did (pack, unpack, finite check)
        buf = _V1.pack(b"FS", 1, 1, m.vehicle_id, m.flags, m.seq, m.t_s, *m.p_W, *m.v_W,
                       *m.r, *m.a)
        vals = _V1.unpack(buf)[6:]
        assert all(math.isfinite(v) for v in vals)
        NeighbourState(m.vehicle_id, m.seq, vals[0], vals[1:4], vals[4:7], vals[7:10],
                       vals[10:13], m.flags)
    v1 = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for m in msgs:
        decode_state(encode_state(m, key, 7), key)
    v2 = (time.perf_counter() - t0) / n
    return {"v1_us": v1 * 1e6, "v2_us": v2 * 1e6}


def _wait_all(buses, timeout_s: float) -> bool:
    res = [False] * len(buses)

    def run(i):
        res[i] = buses[i].wait_peers(timeout_s)

    th = [threading.Thread(target=run, args=(i,)) for i in range(len(buses))]
    for t in th:
        t.start()
    for t in th:
        t.join(timeout_s + 5.0)
    return all(res)


def _ctx() -> int:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_nvcsw + ru.ru_nivcsw


def round_trips(rx: str, n: int, key: BusKey, seq0: int,
                express: bool = False) -> tuple[list[float], float, float]:
    with Bus(0, loopback_peer_config(0, 2, BASE_PORT), [1], key=key, rx=rx,
             express=express) as a, \
            Bus(1, loopback_peer_config(1, 2, BASE_PORT), [0], key=key, rx=rx,
                express=express) as b:
        if not _wait_all([a, b], 10.0):
            raise RuntimeError("peers did not meet")
        rtts = []
        cpu0 = time.process_time()
        ctx0 = _ctx()
        for k in range(seq0, seq0 + n):
            t0 = time.perf_counter()
            a.publish(_msg(0, k))
            b.wait_for(k, 2.0)
            b.publish(_msg(1, k))
            a.wait_for(k, 2.0)
            rtts.append(time.perf_counter() - t0)
        cpu = time.process_time() - cpu0
        ctx = _ctx() - ctx0
        if a.stats()["timeouts"] or b.stats()["timeouts"]:
            raise RuntimeError(f"{rx}: a wait timed out")
    return rtts, cpu / (2 * n), ctx / (2 * n)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000, help="codec: frames (default 20000)")
    ap.add_argument("--trips", type=int, default=500, help="round trips per round (500)")
    ap.add_argument("--rounds", type=int, default=4, help="rounds per mode, interleaved (4)")
    args = ap.parse_args(argv)
    c = codec(args.frames)
    print(f"codec per frame (encode + decode): v1 {c['v1_us']:.2f} us, v2 {c['v2_us']:.2f} us "
          f"(x{c['v2_us'] / c['v1_us']:.2f}); {args.frames} frames")
    key = BusKey.generate()
    variants = {"callback": ("callback", False), "ring": ("ring", False),
                "express": ("callback", True)}
    res = {name: ([], [], []) for name in variants}
    for r in range(args.rounds):
        for name, (rx, express) in variants.items():
            rtts, cpu, ctx = round_trips(rx, args.trips, key, 0, express)
            res[name][0].extend(rtts)
            res[name][1].append(cpu)
            res[name][2].append(ctx)
            print(f"  round {r + 1} {name:8s}: median {statistics.median(rtts) * 1e3:.3f} ms",
                  flush=True)
    rows = {}
    for rx, (rtts, cpus, ctxs) in res.items():
        rtts.sort()
        rows[rx] = (statistics.median(rtts), rtts[int(0.99 * (len(rtts) - 1))],
                    statistics.median(cpus), statistics.median(ctxs))
    print(f"\nBus round trip, 2 peers in one process, {args.rounds} x {args.trips} per mode:")
    print(f"{'rx':10s} {'median ms':>10s} {'p99 ms':>10s} {'CPU us/msg':>11s} "
          f"{'ctx sw/msg':>11s}")
    for rx, (med, p99, cpu, ctx) in rows.items():
        print(f"{rx:10s} {med * 1e3:10.3f} {p99 * 1e3:10.3f} {cpu * 1e6:11.1f} {ctx:11.2f}")
    cb = rows["callback"]
    for name in ("ring", "express"):
        r = rows[name]
        print(f"{name} / callback: median x{r[0] / cb[0]:.2f}, p99 x{r[1] / cb[1]:.2f}, "
              f"CPU x{r[2] / cb[2]:.2f}, context switches x{r[3] / cb[3]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
