"""Live fuzz soak: a real `flightstack run` under a flood of mutated inbound frames.

Flies the paper scenario twice on moved ports inside a private network namespace (the script
re-executes itself under ``unshare -n`` unless it is already in one): once clean, once while

- **HIL TCP** (each vehicle's link, both directions): ``bench/fuzz_inject/sitecustomize.py``
  puts mutated frames into the byte stream the vehicle's and the SITL's HIL decoders read,
  between the genuine frames (the port takes one client, so no second one can reach it);
- **GCS UDP** (each vehicle's port): this process sends mutated datagrams -- CRC-valid commands
  and PARAM_SETs with values the autopilot must refuse, and the same with CRC, length or id
  broken, torn, or garbage;
- **Zenoh bus** (every vehicle's session): this process joins the mesh and puts valid-looking
  state and hello frames: tags under no key, authenticated frames (the run's key) with
  non-finite values, another epoch, another vehicle's id, version 1 or a wrong length;

and checks: every process ended normally (0 crashes), every float the vehicles and the SITL
recorded is finite (nothing non-finite reached a law), and -- every injected frame being one
that must be refused -- the fuzzed flight's records are bit-identical to the clean flight's.
Prints a JSON report (also ``--report FILE``); exit status 0 when every check holds.

    python bench/fuzz_soak.py --frames 100000 --duration 10      # docs/reliability.md
    python bench/fuzz_soak.py --frames 3000 --duration 1.5       # tests/test_fuzz_soak.py
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
INJECT_DIR = REPO / "bench" / "fuzz_inject"
N_VEHICLES = 4
DT_S = 0.002


# ------------------------------------------------------------------------------------------
# the flights


def in_private_netns() -> bool:
    """True when loopback is the only network interface (``unshare -n``)."""
    return [name for _, name in socket.if_nameindex()] == ["lo"]


def scenario_on_ports(d: Path, hil: int, bus: int, gcs: int) -> Path:
    """The paper scenario (and its vehicle file) in ``d`` with the ports moved."""
    src = REPO / "scenarios"
    shutil.copy(src / "quad_1200g.toml", d / "quad_1200g.toml")
    text = (src / "paper.toml").read_text()
    text += (f"\n[firmware]\nhil_base_port = {hil}\nbus_base_port = {bus}\n"
             f"gcs_base_port = {gcs}\ngcs_stream_port = 0\n")
    (d / "paper.toml").write_text(text)
    return d / "paper.toml"


def start_run(scn: Path, out: Path, duration_s: float, env: dict) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", str(scn), "--out", str(out),
           "--duration", str(duration_s), "--no-progress", "--no-plots"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=str(REPO))


def finish_run(proc: subprocess.Popen, out: Path, timeout_s: float) -> tuple[int, str]:
    """Wait for the run; kill it and its children (``pids.json``) if it outlives the timeout."""
    try:
        stdout, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        stdout = "timeout"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        pids = out / "pids.json"
        if pids.is_file():
            for pid in json.loads(pids.read_text()).values():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
    return proc.returncode, stdout


def flight_t(out: Path) -> float:
    """The SITL's simulated time (status.json), -1 before it is written."""
    try:
        return float(json.loads((out / "status.json").read_text())["t_s"])
    except (OSError, ValueError, KeyError):
        return -1.0


# ------------------------------------------------------------------------------------------
# GCS UDP frames


def gcs_pool(rng: random.Random, vehicle_id: int, count: int) -> list[bytes]:
    """Datagrams for vehicle ``vehicle_id``'s GCS port, each one the autopilot must refuse."""
    from comms.mavframe import DEFINITIONS
    from comms.mavlink import mav

    tx = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    me = vehicle_id + 1
    nan, inf = float("nan"), float("inf")
    c = mav

    def cmd(command, *p, target=me):
        p = list(p) + [0.0] * (7 - len(p))
        return mav.MAVLink_command_long_message(target, 1, command, rng.randrange(3), *p)

    valid_refused = [
        lambda: cmd(c.MAV_CMD_COMPONENT_ARM_DISARM, rng.choice((nan, inf, 2.0, 0.5, -1.0))),
        lambda: cmd(c.MAV_CMD_DO_SET_MODE, rng.choice((nan, 0.0, 256.0))),
        lambda: cmd(c.MAV_CMD_DO_SET_MODE, 1.0, rng.choice((nan, 7.0, 2.5)), 0.0),
        lambda: cmd(c.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, rng.choice((inf, -3.0, 1e9, 60.0))),
        lambda: cmd(c.MAV_CMD_SET_MESSAGE_INTERVAL, rng.choice((nan, 2.0 ** 25, -1.0))),
        lambda: cmd(c.MAV_CMD_SET_MESSAGE_INTERVAL, 33.0, rng.choice((nan, -7.0, 1e12, 0.5))),
        lambda: cmd(c.MAV_CMD_REQUEST_MESSAGE, rng.choice((nan, -1.0, 1e9, 3.5))),
        lambda: cmd(9999, nan, inf),
        lambda: cmd(c.MAV_CMD_NAV_LAND, target=me + 100),     # someone else's
        lambda: mav.MAVLink_command_int_message(me, 1, 0, c.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0,
                                                0, 0, 0, 0, 5.0),   # frame GLOBAL: denied
        lambda: mav.MAVLink_param_set_message(me, 1, b"MIS_TAKEOFF_ALT",
                                              rng.choice((nan, inf, 1e30, -5.0)), 9),
        lambda: mav.MAVLink_param_set_message(me, 1, b"FW_BUS_TIMEOUT",
                                              rng.choice((nan, -inf, 0.0, 1e6)), 9),
        lambda: mav.MAVLink_param_set_message(me, 1, rng.randbytes(16), 1.0, 9),
        lambda: mav.MAVLink_set_mode_message(me, rng.choice((0, 1)), rng.randrange(1 << 32)
                                             & ~0x00FF_0000 | 0x0007_0000),   # main mode 7
        lambda: mav.MAVLink_mission_count_message(me, 1, rng.randrange(1 << 16), 0),
        lambda: mav.MAVLink_param_request_read_message(me, 1, b"", 30000),
    ]
    out = []
    for _ in range(count):
        b = bytearray(rng.choice(valid_refused)().pack(tx))
        how = rng.randrange(6)
        if how == 1:
            b[-1 - rng.randrange(2)] ^= 1 + rng.randrange(255)
        elif how == 2:
            b = b[:rng.randrange(1, len(b) - 1)]
        elif how == 3:
            top = DEFINITIONS[b[7] | (b[8] << 8) | (b[9] << 16)][0]
            b[1] = min(255, top + 1 + rng.randrange(40))
        elif how == 4:
            b = bytearray(rng.randbytes(rng.randrange(1, 120)))
        elif how == 5:
            b = b + bytes(rng.randbytes(rng.randrange(1, 30)))
        out.append(bytes(b))
    return out


def gcs_flood(ports: list[int], per_port: int, rate_hz: float, stop: threading.Event,
              sent: list[int], seed: int) -> None:
    """Send ``per_port`` datagrams to each port, paced at ``rate_hz`` per port."""
    rng = random.Random(seed)
    pools = [gcs_pool(rng, i, 4000) for i in range(len(ports))]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setblocking(False)
        t0 = time.monotonic()
        k = 0
        while k < per_port and not stop.is_set():
            for i, port in enumerate(ports):
                try:
                    s.sendto(pools[i][k % len(pools[i])], ("127.0.0.1", port))
                    sent[i] += 1
                except (BlockingIOError, ConnectionRefusedError):
                    pass
            k += 1
            while True:   # drain the vehicles' telemetry to us
                try:
                    s.recv(65536)
                except (BlockingIOError, ConnectionRefusedError):
                    break
            lag = t0 + k / rate_hz - time.monotonic()
            if lag > 0:
                time.sleep(lag)


# ------------------------------------------------------------------------------------------
# Zenoh bus frames


def bus_pool(rng: random.Random, key, count: int) -> list[tuple[str, bytes]]:
    """(key expression, payload) pairs the vehicles' buses must refuse."""
    from comms.busframe import (
        KIND_HELLO,
        KIND_STATE,
        MAGIC,
        WIRE_VERSION,
        Hello,
        NeighbourState,
        encode_hello,
        encode_state,
        hello_key,
        state_key,
    )

    header = struct.Struct("<2sBBHHIQ")
    body = struct.Struct("<13d")

    def raw_state(vid, seq, epoch, vals, version=WIRE_VERSION, tagged=True):
        b = header.pack(MAGIC, version, KIND_STATE, vid, 1, seq, epoch) + body.pack(*vals)
        return b + (key.tag(b) if tagged else rng.randbytes(16))

    def plausible(seq):
        return [seq * DT_S * 5] + [rng.uniform(-5, 5) for _ in range(12)]

    out = []
    for _ in range(count):
        j = rng.randrange(N_VEHICLES)
        seq = rng.randrange(1, 2000)
        epoch = rng.randrange(1 << 64)
        kind = rng.randrange(7)
        k = state_key(j)
        if kind == 0:     # no key
            p = raw_state(j, seq, epoch, plausible(seq), tagged=False)
        elif kind == 1:   # authentic, a non-finite or absurd value
            vals = plausible(seq)
            vals[1 + rng.randrange(12)] = rng.choice((math.nan, math.inf, 1e9))
            p = raw_state(j, seq, epoch, vals)
        elif kind == 2:   # authentic, plausible, another session's epoch
            p = encode_state(NeighbourState(j, seq, seq * DT_S * 5, (0.0, 1.0, 2.0),
                                            (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                            1), key, epoch)
        elif kind == 3:   # authentic, another vehicle's id under this key
            p = raw_state((j + 1) % N_VEHICLES, seq, epoch, plausible(seq))
        elif kind == 4:   # version 1, or torn
            p = raw_state(j, seq, epoch, plausible(seq), version=1)
            if rng.random() < 0.5:
                p = p[:rng.randrange(1, len(p))]
        elif kind == 5:   # a hello of another epoch that lists nobody's real epoch
            heard = {i: rng.randrange(1 << 64) for i in range(N_VEHICLES) if i != j}
            k = hello_key(j)
            p = encode_hello(Hello(j, rng.randrange(1 << 32), epoch, heard), key)
        else:             # a hello header with garbage after it
            k = hello_key(j)
            p = header.pack(MAGIC, WIRE_VERSION, KIND_HELLO, j, 0, 1, epoch) + rng.randbytes(
                rng.randrange(0, 60))
        out.append((k, p))
    return out


def bus_flood(bus_port: int, key_file: Path, total: int, rate_hz: float,
              stop: threading.Event, sent: list[int], seed: int) -> None:
    """Join the vehicles' peer mesh and put ``total`` refusable frames at ``rate_hz``."""
    import zenoh

    from comms.buskey import read_key_file

    rng = random.Random(seed)
    pool = bus_pool(rng, read_key_file(str(key_file)), 3000)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", "[]")
    cfg.insert_json5("connect/endpoints", json.dumps(
        [f"tcp/127.0.0.1:{bus_port + i}" for i in range(N_VEHICLES)]))
    with zenoh.open(cfg) as session:
        pubs = {k: session.declare_publisher(k) for k in {k for k, _ in pool}}
        time.sleep(0.5)   # links up
        t0 = time.monotonic()
        k = 0
        while k < total and not stop.is_set():
            key, payload = pool[k % len(pool)]
            pubs[key].put(payload)
            sent[0] += 1
            k += 1
            if k % 50 == 0:
                lag = t0 + k / rate_hz - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
        for p in pubs.values():
            p.undeclare()


# ------------------------------------------------------------------------------------------
# checks


def records(out: Path) -> dict[str, np.ndarray]:
    """Every array the run folder's records hold, by ``file:key``."""
    got = {}
    for name in ["telemetry.npz", "sitl_truth.npz"] + [f"vehicle_{i}.npz"
                                                       for i in range(N_VEHICLES)]:
        with np.load(out / name) as z:
            for k in z.files:
                got[f"{name}:{k}"] = z[k]
    return got


def compare(clean: dict, fuzzed: dict) -> list[str]:
    """Names of the arrays that differ (not bit for bit equal)."""
    diff = sorted(set(clean) ^ set(fuzzed))
    for k in sorted(set(clean) & set(fuzzed)):
        a, b = clean[k], fuzzed[k]
        if a.shape != b.shape or a.dtype != b.dtype or a.tobytes() != b.tobytes():
            diff.append(k)
    return diff


def non_finite(rec: dict) -> dict[str, int]:
    return {k: int(np.sum(~np.isfinite(v))) for k, v in rec.items()
            if v.dtype.kind == "f" and not np.all(np.isfinite(v))}


def inbound_counts(out: Path, gcs_sent: list[int], bus_sent: int) -> dict:
    """Per port: what was injected or sent, and what the processes refused or counted."""
    sitl = json.loads((out / "sitl.json").read_text())
    veh = [json.loads((out / f"vehicle_{i}.json").read_text()) for i in range(N_VEHICLES)]
    si = sitl["inbound"]
    rep = {"hil": [], "gcs": [], "bus": []}
    for i, v in enumerate(veh):
        h = v["hil_inbound"]
        rep["hil"].append({
            "injected_to_vehicle": h.get("injected", 0), "injected_to_sitl": si["injected"][i],
            "vehicle_bad_frames": h["bad_frames"], "vehicle_refused": sum(h["refused"].values()),
            "vehicle_refused_by_reason": h["refused"], "vehicle_imu_held": h["imu_held"],
            "sitl_bad_frames": si["bad_frames"][i], "sitl_refused_answers":
                si["refused_answers"][i], "sitl_held_answers": si["held_answers"][i]})
        g = v["gcs"]
        rep["gcs"].append({"sent": gcs_sent[i], "received": g["received"], "bad": g["bad"],
                           "refused": g["refused"], "ignored": g["ignored"],
                           "errors": g["errors"]})
        b = v["bus"]
        rep["bus"].append({"sent_to_mesh": bus_sent, **{k: b.get(k, 0) for k in (
            "malformed", "auth_failed", "rejected", "wrong_epoch", "stale", "seq_jump",
            "received", "timeouts", "missed")}})
    rep["sitl_stale_answers"] = si["stale_answers"]
    rep["ok"] = [sitl["ok"]] + [v["ok"] for v in veh]
    return rep


# ------------------------------------------------------------------------------------------


def soak(args) -> dict:
    base = Path(args.out).resolve()
    if base.exists():
        shutil.rmtree(base)
    base.mkdir(parents=True)
    scn = scenario_on_ports(base, args.hil_port, args.bus_port, args.gcs_port)
    env = dict(os.environ)
    steps = int(round(args.duration / DT_S))
    # HIL: per decoder feed, so that vehicle + SITL injections reach --frames per port
    per_call = max(1, math.ceil(args.frames / (2 * max(1, steps - 10))) + 1)
    report: dict = {"frames_target_per_port": args.frames, "duration_s": args.duration,
                    "per_call": per_call}

    t0 = time.monotonic()
    clean = base / "clean"
    code, log = finish_run(start_run(scn, clean, args.duration, env), clean, args.timeout)
    report["clean"] = {"exit": code, "wall_s": round(time.monotonic() - t0, 1)}
    if code != 0:
        report["clean"]["log"] = log[-3000:]
        return report
    wall = time.monotonic() - t0

    fuzz_env = dict(env, FLIGHTSTACK_FUZZ=json.dumps({"per_call": per_call, "seed": args.seed}),
                    PYTHONPATH=str(INJECT_DIR) + (os.pathsep + env["PYTHONPATH"]
                                                  if env.get("PYTHONPATH") else ""))
    fuzzed = base / "fuzzed"
    stop = threading.Event()
    gcs_sent = [0] * N_VEHICLES
    bus_sent = [0]
    t1 = time.monotonic()
    proc = start_run(scn, fuzzed, args.duration, fuzz_env)
    # the floods start once the flight does, and are paced to end within half the clean
    # flight's time in the air (the fuzzed one is slower)
    threads = []
    while flight_t(fuzzed) < 0.02 and proc.poll() is None and time.monotonic() - t1 < 600:
        time.sleep(0.05)
    fly_wall = json.loads((clean / "sitl.json").read_text()).get("fly_wall_s", wall)
    span = max(1.0, 0.5 * fly_wall)
    report["flood_span_s"] = round(span, 2)
    if proc.poll() is None:
        threads = [
            threading.Thread(target=gcs_flood, args=(
                [args.gcs_port + i for i in range(N_VEHICLES)], args.frames, args.frames / span,
                stop, gcs_sent, args.seed), daemon=True),
            threading.Thread(target=bus_flood, args=(
                args.bus_port, fuzzed / "bus.key", args.frames, args.frames / span, stop,
                bus_sent, args.seed + 1), daemon=True)]
        for t in threads:
            t.start()
    code, log = finish_run(proc, fuzzed, args.timeout)
    stop.set()
    for t in threads:
        t.join(timeout=10)
    report["fuzzed"] = {"exit": code, "wall_s": round(time.monotonic() - t1, 1)}
    if code != 0:
        report["fuzzed"]["log"] = log[-3000:]
        return report
    report["inbound"] = inbound_counts(fuzzed, gcs_sent, bus_sent[0])
    rc, rf = records(clean), records(fuzzed)
    report["arrays_compared"] = len(rc)
    report["arrays_differing"] = compare(rc, rf)
    report["non_finite_clean"] = non_finite(rc)
    report["non_finite_fuzzed"] = non_finite(rf)
    hil = report["inbound"]["hil"]
    report["hil_frames_per_port"] = [h["injected_to_vehicle"] + h["injected_to_sitl"]
                                     for h in hil]
    report["gcs_frames_per_port"] = gcs_sent
    report["bus_frames_per_port"] = bus_sent[0]
    report["checks"] = {
        "no_crash": all(report["inbound"]["ok"]),
        "all_finite": not report["non_finite_fuzzed"],
        "bit_identical": not report["arrays_differing"],
        "frames_reached": (min(report["hil_frames_per_port"]) >= args.frames
                           and min(gcs_sent) >= args.frames and bus_sent[0] >= args.frames),
    }
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000, help="mutated frames per port")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated flight, s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="/tmp/fuzz_soak", help="run folders (replaced)")
    ap.add_argument("--hil-port", type=int, default=24560)
    ap.add_argument("--bus-port", type=int, default=27460)
    ap.add_argument("--gcs-port", type=int, default=28670)
    ap.add_argument("--timeout", type=float, default=1800.0, help="per flight, s")
    ap.add_argument("--report", help="also write the JSON report here")
    args = ap.parse_args(argv)
    if not in_private_netns():
        cmd = " ".join([sys.executable, str(Path(__file__).resolve()), *map(_quote, sys.argv[1:])])
        return subprocess.call(["unshare", "-n", "sh", "-c", f"ip link set lo up && {cmd}"])
    report = soak(args)
    text = json.dumps(report, indent=2, default=str)
    print(text)
    if args.report:
        Path(args.report).write_text(text + "\n")
    return 0 if report.get("checks") and all(report["checks"].values()) else 1


def _quote(s: str) -> str:
    import shlex

    return shlex.quote(s)


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
