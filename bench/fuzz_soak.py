"""Live fuzz soak: a real `flightstack run` under a flood of mutated inbound frames.

Flies the paper scenario twice on moved ports inside a private network namespace (the script
re-executes itself under ``unshare -n`` unless it is already in one): once clean, once while

- **HIL TCP** (each vehicle's link, both directions): the vehicles dial a relay in this
  process (``FLIGHTSTACK_HIL_DIAL_BASE_PORT``, default ``--hil-port`` + 50) that connects to the
  SITL's port and forwards the genuine byte stream both ways unchanged, writing mutated frames
  into each TCP stream at frame boundaries (:class:`HilRelay`, :class:`RelayLeg`);
- **GCS UDP** (each vehicle's port): this process sends mutated datagrams -- CRC-valid commands
  and PARAM_SETs with values the autopilot must refuse, and the same with CRC, length or id
  broken, torn, or garbage;
- **Zenoh bus** (every vehicle's session): this process joins the mesh and puts valid-looking
  state and hello frames: tags under no key, authenticated frames (the run's key) with
  non-finite values, another epoch, another vehicle's id, version 1 or a wrong length;

and checks: every process ended normally (0 crashes), every float the vehicles and the SITL
recorded is finite and the firmware counted no non-finite command, no sensor step on held values
and the SITL no held answer (nothing non-finite reached a law), the vehicles dialled the relays,
and -- every injected frame being one that must be refused -- the fuzzed flight's records are
bit-identical to the clean (relay-less) flight's. ``per_port`` in the report: per port what was
sent, what the receivers read (HIL: frames the relay wrote into the streams; GCS: datagrams the
vehicles read, ``gcs.datagrams``; bus: samples the vehicles' sessions were handed beyond the
clean flight's, ``bus.frames``), what they refused or dropped.
Prints a JSON report (also ``--report FILE``); exit status 0 when every check holds.

    python bench/fuzz_soak.py --frames 100000 --duration 30      # docs/reliability.md
    python bench/fuzz_soak.py --frames 2000 --duration 1.5       # tests/test_fuzz_soak.py
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import select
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
N_VEHICLES = 4
DT_S = 0.002
#: MAVLink message ids the relay reads in the genuine streams
HEARTBEAT_ID = 0
HIL_SENSOR_ID = 107
#: flightstack.ports.HIL_DIAL_ENV: the base port the vehicles dial (the relays')
HIL_DIAL_ENV = "FLIGHTSTACK_HIL_DIAL_BASE_PORT"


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
# HIL TCP: a man-in-the-middle relay per vehicle


class HilFrames:
    """Mutated HIL frames, every one a frame the receiving end must refuse (as a faulty or
    hostile peer on the link would write them between the genuine frames): garbage, frames
    whose CRC, length or message id is wrong, and CRC-valid frames whose stamp is a duplicate,
    a jump or (towards the SITL) no step's (odd microseconds), with absurd or non-finite
    values. Nothing a genuine peer could send, so a flight that refuses them all is
    bit-identical to a clean one."""

    def __init__(self, rng: random.Random) -> None:
        from comms.hil import JUMP_MAX_US, mav
        from comms.mavframe import DEFINITIONS

        self.rng, self.mav, self.definitions, self.jump_us = rng, mav, DEFINITIONS, JUMP_MAX_US
        self.tx = mav.MAVLink(None, srcSystem=1, srcComponent=51)

    def absurd(self) -> float:
        return self.rng.choice((math.nan, math.inf, -math.inf, 1e30, -1e9, 1e7))

    def mutate(self, frame: bytes) -> bytes:
        """A CRC-valid frame made invalid: CRC flipped, torn (length lies), length beyond the
        definition, or an id this end does not read."""
        rng, b = self.rng, bytearray(frame)
        how = rng.randrange(4)
        if how == 0:
            b[-1 - rng.randrange(2)] ^= 1 + rng.randrange(255)
        elif how == 1:
            return bytes(b[:rng.randrange(1, len(b) - 1)])
        elif how == 2:
            top = self.definitions[b[7] | (b[8] << 8) | (b[9] << 16)][0]
            if top < 255:
                b[1] = rng.randrange(top + 1, 256)
            else:
                b[-1] ^= 0x55
        else:
            b[7] = (b[7] + 1 + rng.randrange(200)) & 0xFF
        return bytes(b)

    def garbage(self) -> bytes:
        rng = self.rng
        b = bytearray(rng.randbytes(rng.randrange(1, 64)))
        if rng.random() < 0.5:
            b[rng.randrange(len(b))] = 0xFD
        return bytes(b)

    def to_vehicle(self, t: int) -> bytes:
        """One frame for the vehicle, ``t`` the stamp of the last HIL_SENSOR it was sent (us)."""
        rng, mav, absurd = self.rng, self.mav, self.absurd
        far = t + 2 * self.jump_us + rng.randrange(10**9)
        kind = rng.randrange(7)
        if kind == 0:
            return self.garbage()
        if kind == 1:   # HIL_SENSOR: a repeated or a jumping stamp, values absurd or not
            m = mav.MAVLink_hil_sensor_message(rng.choice((t, far)), absurd(), 0.0, -9.8,
                                               absurd(), 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0,
                                               0.0, absurd(), 20.0, 0x1BFF, 0)
        elif kind == 2:   # HIL_GPS: stamp of the last step (time ok at most) and no fix / lat
            m = mav.MAVLink_hil_gps_message(rng.choice((t, far)), rng.choice((0, 1, 3)),
                                            rng.choice((910000000, -2000000000)), 85455940,
                                            490000, 50, 50, 0, 0, 0, 0, 0, 16, 0, 0)
        elif kind == 3:   # truth: the last step's stamp again, or a jump; quaternion absurd
            m = mav.MAVLink_hil_state_quaternion_message(
                rng.choice((t, far)), [absurd(), 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 473977420,
                85455940, 490000, 0, 0, 0, 0, 0, 0, 0, 0)
        elif kind == 4:   # leader, far in the future
            m = mav.MAVLink_follow_target_message(
                far // 1000 % (1 << 32), 7, 473977420, 85455940, absurd(), [absurd(), 0, 0],
                [0, 0, 0], [1, 0, 0, 0], [0, 0, 0], [0, 0, 0], 0)
        elif kind == 5:   # obstacle, far in the future
            m = mav.MAVLink_obstacle_distance_3d_message(
                far // 1000 % (1 << 32), 0, mav.MAV_FRAME_LOCAL_NED, 0, absurd(), 0.0, 0.0,
                0.0, 10.0)
        else:             # a message the vehicle does not read
            m = mav.MAVLink_param_set_message(1, 1, b"MPC_XY_P", absurd(), 9)
        b = m.pack(self.tx)
        return self.mutate(b) if rng.random() < 0.6 else b

    def to_sitl(self, _t: int) -> bytes:
        """One frame for the SITL: answers for no step (odd stamps)."""
        rng, mav = self.rng, self.mav
        kind = rng.randrange(3)
        if kind == 0:
            return self.garbage()
        stamp = 2 * rng.randrange(1 << 40) + 1
        controls = [rng.choice((0.5, self.absurd(), 1.5, -0.2)) for _ in range(4)] + [0.0] * 12
        b = mav.MAVLink_hil_actuator_controls_message(stamp, controls, 160,
                                                      rng.choice((1, 3))).pack(self.tx)
        return self.mutate(b) if kind == 2 else b


class RelayLeg:
    """One direction of a relayed HIL link: the genuine bytes go on unchanged and in order;
    whole genuine frames are forwarded the moment their last byte is in (only the unfinished
    frame at a chunk's end waits for its rest, which the receiver could not use before either).
    Before each chunk's frames, when the receiver's framer holds nothing (no torn frame of ours
    pending), ``per_chunk`` mutated frames go first -- at a frame boundary, as the in-process
    injector of the earlier soak put them; after the chunk, 30 % of the time, half a frame, so
    the next chunk's genuine bytes must resynchronise the receiver."""

    def __init__(self, make, ready, per_chunk: int, rng: random.Random) -> None:
        self.make, self.ready, self.per_chunk, self.rng = make, ready, per_chunk, rng
        self.buf = bytearray()
        self.torn_pending = False
        self.unframed = False     # the genuine stream did not parse: pass through, no injection
        self.t_imu = -1           # the last genuine HIL_SENSOR's stamp (towards the vehicle)
        self.heartbeats = 0       # genuine HEARTBEATs (towards the SITL)
        self.n = {"genuine_frames": 0, "genuine_bytes": 0, "injected_frames": 0,
                  "torn_frames": 0, "injected_bytes": 0}
        self._unsent = dict.fromkeys(self.n, 0)   # what the last on_data made, until written

    def _split(self) -> int:
        """The length of the whole genuine frames at the start of ``buf``."""
        b, i = self.buf, 0
        while i < len(b):
            if b[i] != 0xFD:
                self.unframed = True
                return len(b)
            if i + 3 > len(b):
                break
            size = 12 + b[i + 1] + (13 if b[i + 2] & 0x01 else 0)
            if i + size > len(b):
                break
            msg_id = b[i + 7] | (b[i + 8] << 8) | (b[i + 9] << 16)
            if msg_id == HIL_SENSOR_ID:   # time_usec: the payload's first 8 bytes (truncated 0s)
                self.t_imu = int.from_bytes(bytes(b[i + 10:i + 10 + min(8, b[i + 1])]), "little")
            elif msg_id == HEARTBEAT_ID:
                self.heartbeats += 1
            self._unsent["genuine_frames"] += 1
            i += size
        return i

    def on_data(self, data: bytes) -> bytes:
        """What to write to the receiver for ``data`` from the sender."""
        self.buf += data
        if self.unframed:
            out, self.buf = bytes(self.buf), bytearray()
            self._unsent["genuine_bytes"] += len(out)
            return out
        inject = self.ready(self) and not self.torn_pending
        t = self.t_imu   # as the receiver last saw it, before this chunk
        whole = self._split()
        if whole == 0:
            return b""
        genuine = bytes(self.buf[:whole])
        del self.buf[:whole]
        self._unsent["genuine_bytes"] += len(genuine)
        parts = []
        if inject and not self.unframed:
            parts = [self.make(t) for _ in range(self.per_chunk)]
            self._unsent["injected_frames"] += len(parts)
        parts.append(genuine)
        self.torn_pending = False
        if (not self.buf and not self.unframed and self.ready(self)
                and self.rng.random() < 0.3):
            f = self.make(self.t_imu)
            parts.append(f[:max(1, len(f) // 2)])
            self._unsent["torn_frames"] += 1
            self.torn_pending = True
        out = b"".join(parts)
        self._unsent["injected_bytes"] += len(out) - len(genuine)
        return out

    def written(self) -> None:
        """The receiver's socket took what the last on_data / flush made: count it."""
        for k, v in self._unsent.items():
            self.n[k] += v
        self._unsent = dict.fromkeys(self.n, 0)

    def flush(self) -> bytes:
        """The bytes left at the sender's end of stream (an unfinished frame), unchanged."""
        out, self.buf = bytes(self.buf), bytearray()
        self._unsent["genuine_bytes"] += len(out)
        return out


class HilRelay(threading.Thread):
    """Vehicle ``i``'s HIL link through this process: listens on ``listen_port`` (the port the
    vehicle dials, ``FLIGHTSTACK_HIL_DIAL_BASE_PORT + i``), connects to the SITL's
    ``sitl_port`` once the vehicle is in, and relays both directions (:class:`RelayLeg`),
    TCP_NODELAY on both sockets, nothing held back but unfinished frames. Counts what each
    leg wrote (``counters``: only what ``sendall`` took)."""

    def __init__(self, vehicle_id: int, listen_port: int, sitl_port: int, per_chunk: int,
                 seed: int, stop: threading.Event) -> None:
        super().__init__(daemon=True, name=f"hil-relay-{vehicle_id}")
        rng = random.Random(seed * 7919 + vehicle_id)
        frames = HilFrames(rng)
        self.sitl_port, self.stop = sitl_port, stop
        # the vehicle: from its fifth step on (the stamps of the first ones are not all
        # settled); the SITL: once the vehicle's HEARTBEAT has gone through
        self.to_vehicle = RelayLeg(frames.to_vehicle, lambda leg: leg.t_imu >= 10_000,
                                   per_chunk, rng)
        self.to_sitl = RelayLeg(frames.to_sitl, lambda leg: leg.heartbeats > 0, per_chunk, rng)
        self.error = ""
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", listen_port))
        self.listener.listen(1)

    def counters(self) -> dict:
        return {"to_vehicle": dict(self.to_vehicle.n, unframed=self.to_vehicle.unframed),
                "to_sitl": dict(self.to_sitl.n, unframed=self.to_sitl.unframed),
                "error": self.error}

    def run(self) -> None:
        socks: list[socket.socket] = [self.listener]
        try:
            self.listener.settimeout(0.2)
            while True:
                try:
                    veh, _ = self.listener.accept()
                    break
                except TimeoutError:
                    if self.stop.is_set():
                        return
            socks.append(veh)
            deadline = time.monotonic() + 60.0
            while True:
                try:
                    sitl = socket.create_connection(("127.0.0.1", self.sitl_port), timeout=2.0)
                    break
                except OSError:
                    if time.monotonic() > deadline or self.stop.is_set():
                        raise
                    time.sleep(0.05)
            socks.append(sitl)
            for s in (veh, sitl):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(None)
            legs = {veh: (sitl, self.to_sitl), sitl: (veh, self.to_vehicle)}
            open_ = [veh, sitl]
            while open_ and not self.stop.is_set():
                for src in select.select(open_, [], [], 0.5)[0]:
                    dst, leg = legs[src]
                    try:
                        data = src.recv(65536)
                    except OSError:
                        data = b""
                    try:
                        if data:
                            dst.sendall(leg.on_data(data))
                            leg.written()
                            continue
                        dst.sendall(leg.flush())
                        leg.written()
                        dst.shutdown(socket.SHUT_WR)
                    except OSError:
                        pass   # the other end has gone: its side of the flight is over
                    open_.remove(src)
        except OSError as exc:
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            for s in socks:
                s.close()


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


def _key_readable(path: Path) -> bool:
    """Whether the run's bus key file is there and whole (it is written after it is created)."""
    from comms.buskey import read_key_file

    try:
        read_key_file(str(path))
    except Exception:   # noqa: BLE001 - absent, empty or half written: not yet
        return False
    return True


def bus_flood(bus_port: int, key_file: Path, total: int, rate_hz: float,
              stop: threading.Event, sent: list[int], seed: int,
              go: threading.Event | None = None) -> None:
    """Join the vehicles' peer mesh and put ``total`` refusable frames at ``rate_hz``.

    With ``go``, the session joins at once (its connects retried every 50-200 ms while the
    vehicles start listening) and the frames start when ``go`` is set: the links' set-up does
    not eat into a short flight."""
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
    # (Zenoh's default retry backs off 1 s, 2 s, 4 s: longer than a short flight's start)
    cfg.insert_json5("connect/retry", '{"period_init_ms": 50, "period_max_ms": 200, '
                     '"period_increase_factor": 1.5}')
    with zenoh.open(cfg) as session:
        pubs = {k: session.declare_publisher(k) for k in {k for k, _ in pool}}
        if go is not None:
            while not go.wait(0.05) and not stop.is_set():
                pass
        time.sleep(0.5 if go is None else 0.05)   # links up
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


def inbound_counts(out: Path, relays: list[HilRelay], gcs_sent: list[int], bus_sent: int,
                   clean: Path) -> dict:
    """Per port: what was written or sent, what the processes read, refused or dropped."""
    sitl = json.loads((out / "sitl.json").read_text())
    veh = [json.loads((out / f"vehicle_{i}.json").read_text()) for i in range(N_VEHICLES)]
    veh0 = [json.loads((clean / f"vehicle_{i}.json").read_text()) for i in range(N_VEHICLES)]
    si = sitl["inbound"]
    rep: dict = {"hil": [], "gcs": [], "bus": []}
    for i, v in enumerate(veh):
        h, r = v["hil_inbound"], relays[i].counters()
        rep["hil"].append({
            "relay": r, "vehicle_bad_frames": h["bad_frames"],
            "vehicle_refused": sum(h["refused"].values()), "vehicle_refused_by_reason":
                h["refused"], "vehicle_ignored": h.get("ignored", 0),
            "vehicle_imu_held": h["imu_held"], "sitl_bad_frames": si["bad_frames"][i],
            "sitl_refused_answers": si["refused_answers"][i],
            "sitl_held_answers": si["held_answers"][i]})
        g = v["gcs"]
        rep["gcs"].append({"sent": gcs_sent[i], **{k: g.get(k) for k in (
            "datagrams", "received", "bad", "refused", "ignored", "retries", "errors")}})
        b, b0 = v["bus"], veh0[i]["bus"]
        rep["bus"].append({"sent_to_mesh": bus_sent, "frames_clean": b0.get("frames"),
                           **{k: b.get(k, 0) for k in (
            "frames", "malformed", "auth_failed", "rejected", "wrong_epoch", "stale",
            "seq_jump", "received", "hellos", "timeouts", "missed")}})
        # the firmware's own view of non-finite values: its non-finite command fault (one
        # event per step, exact count), sensor steps flown on held values, SITL held answers
        rep.setdefault("firmware_non_finite", []).append({
            "non_finite_command_steps": v.get("events_summary", {}).get("by_kind", {}).get(
                "fault", 0), "imu_held": h["imu_held"], "sitl_held_answers":
                si["held_answers"][i]})
    rep["sitl_stale_answers"] = si["stale_answers"]
    rep["ok"] = [sitl["ok"]] + [v["ok"] for v in veh]
    rep["hil_ports"] = [v.get("hil_port") for v in veh]
    return rep


def port_summary(rep: dict, crashed: bool, non_finite: dict, identical: bool) -> dict:
    """Per port (summed over the vehicles, and the smallest vehicle's figure): sent,
    delivered or read, refused or dropped; the flight's crashes, non-finite, bit-identical."""
    inb = rep["inbound"]
    hil = [h["relay"] for h in inb["hil"]]

    def written(leg):
        return leg["injected_frames"] + leg["torn_frames"]

    flight = {"crashes": int(crashed), "non_finite_recorded": sum(non_finite.values()),
              "non_finite_firmware": sum(f["non_finite_command_steps"] + f["imu_held"]
                                         + f["sitl_held_answers"]
                                         for f in inb["firmware_non_finite"]),
              "bit_identical": identical}
    g, b = inb["gcs"], inb["bus"]
    return {
        "hil_tcp": {
            "sent_per_vehicle": [written(r["to_vehicle"]) + written(r["to_sitl"]) for r in hil],
            "written_to_vehicle": [written(r["to_vehicle"]) for r in hil],
            "written_to_sitl": [written(r["to_sitl"]) for r in hil],
            "genuine_frames_relayed": [r["to_vehicle"]["genuine_frames"]
                                       + r["to_sitl"]["genuine_frames"] for r in hil],
            "refused_by_vehicle": [h["vehicle_bad_frames"] + h["vehicle_refused"]
                                   for h in inb["hil"]],
            "refused_by_sitl": [h["sitl_bad_frames"] + h["sitl_refused_answers"]
                                for h in inb["hil"]],
            "sitl_stale_answers": inb["sitl_stale_answers"], **flight},
        "gcs_udp": {
            "sent_per_vehicle": [x["sent"] for x in g],
            "read_by_vehicle": [x["datagrams"] for x in g],
            "not_read": [x["sent"] - (x["datagrams"] or 0) for x in g],
            "refused": [(x["bad"] or 0) + (x["refused"] or 0) + (x["ignored"] or 0) for x in g],
            "errors": [x["errors"] for x in g], **flight},
        "bus": {
            "sent_to_mesh": b[0]["sent_to_mesh"],
            "arrived_at_vehicle_beyond_clean": [x["frames"] - (x["frames_clean"] or 0)
                                                for x in b],
            "refused": [x["malformed"] + x["auth_failed"] + x["rejected"] + x["wrong_epoch"]
                        for x in b],
            "timeouts": [x["timeouts"] for x in b], "missed": [x["missed"] for x in b],
            **flight},
    }


# ------------------------------------------------------------------------------------------


def soak(args) -> dict:
    base = Path(args.out).resolve()
    if base.exists():
        shutil.rmtree(base)
    base.mkdir(parents=True)
    scn = scenario_on_ports(base, args.hil_port, args.bus_port, args.gcs_port)
    env = dict(os.environ)
    env.pop(HIL_DIAL_ENV, None)
    steps = int(round(args.duration / DT_S))
    relay_port = args.relay_port or args.hil_port + 50
    # HIL: per chunk the relay forwards (one a step and direction), so that both directions
    # of each link reach --frames
    per_chunk = max(1, math.ceil(args.frames / (2 * max(1, steps - 10))) + 1)
    report: dict = {"frames_target_per_port": args.frames, "duration_s": args.duration,
                    "per_chunk": per_chunk, "relay_base_port": relay_port}

    t0 = time.monotonic()
    clean = base / "clean"
    code, log = finish_run(start_run(scn, clean, args.duration, env), clean, args.timeout)
    report["clean"] = {"exit": code, "wall_s": round(time.monotonic() - t0, 1)}
    if code != 0:
        report["clean"]["log"] = log[-3000:]
        return report
    wall = time.monotonic() - t0

    fuzzed = base / "fuzzed"
    stop = threading.Event()
    relays = [HilRelay(i, relay_port + i, args.hil_port + i, per_chunk, args.seed, stop)
              for i in range(N_VEHICLES)]
    for r in relays:
        r.start()
    gcs_sent = [0] * N_VEHICLES
    bus_sent = [0]
    t1 = time.monotonic()
    proc = start_run(scn, fuzzed, args.duration, dict(env, **{HIL_DIAL_ENV: str(relay_port)}))
    # the floods start once the flight does, and are paced to end within half the clean
    # flight's time in the air (the fuzzed one is slower; at least 0.2 s: a short flight of a
    # fast build flies 1.5 s in under 1 s, and a floor of 1 s let it land before the floods
    # were through)
    fly_wall = json.loads((clean / "sitl.json").read_text()).get("fly_wall_s", wall)
    span = max(0.2, 0.5 * fly_wall)
    report["flood_span_s"] = round(span, 2)
    # the bus flood joins the mesh while the vehicles start; both floods go at the first step
    go = threading.Event()
    while not _key_readable(fuzzed / "bus.key") and proc.poll() is None \
            and time.monotonic() - t1 < 600:
        time.sleep(0.02)
    bus_thread = threading.Thread(target=bus_flood, args=(
        args.bus_port, fuzzed / "bus.key", args.frames, args.frames / span, stop, bus_sent,
        args.seed + 1, go), daemon=True)
    bus_thread.start()
    threads = [bus_thread]
    while flight_t(fuzzed) < 0.02 and proc.poll() is None and time.monotonic() - t1 < 600:
        time.sleep(0.05)
    go.set()
    if proc.poll() is None:
        gcs_thread = threading.Thread(target=gcs_flood, args=(
            [args.gcs_port + i for i in range(N_VEHICLES)], args.frames, args.frames / span,
            stop, gcs_sent, args.seed), daemon=True)
        gcs_thread.start()
        threads.append(gcs_thread)
    code, log = finish_run(proc, fuzzed, args.timeout)
    stop.set()
    for t in threads + relays:
        t.join(timeout=10)
    report["fuzzed"] = {"exit": code, "wall_s": round(time.monotonic() - t1, 1)}
    if code != 0:
        report["fuzzed"]["log"] = log[-3000:]
        report["relays"] = [r.counters() for r in relays]
        return report
    report["inbound"] = inbound_counts(fuzzed, relays, gcs_sent, bus_sent[0], clean)
    rc, rf = records(clean), records(fuzzed)
    report["arrays_compared"] = len(rc)
    report["arrays_differing"] = compare(rc, rf)
    report["non_finite_clean"] = non_finite(rc)
    report["non_finite_fuzzed"] = non_finite(rf)
    crashed = not all(report["inbound"]["ok"])
    report["per_port"] = port_summary(report, crashed, report["non_finite_fuzzed"],
                                      not report["arrays_differing"])
    pp = report["per_port"]
    report["checks"] = {
        "no_crash": not crashed,
        "all_finite": not report["non_finite_fuzzed"] and not pp["bus"]["non_finite_firmware"],
        "bit_identical": not report["arrays_differing"],
        "through_the_relay": (report["inbound"]["hil_ports"]
                              == [relay_port + i for i in range(N_VEHICLES)]
                              and not any(r.error for r in relays)),
        "frames_reached": (min(pp["hil_tcp"]["sent_per_vehicle"]) >= args.frames
                           and min(gcs_sent) >= args.frames and bus_sent[0] >= args.frames),
    }
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000, help="mutated frames per port")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated flight, s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="/tmp/fuzz_soak", help="run folders (replaced)")
    ap.add_argument("--hil-port", type=int, default=24560, help="the SITL's HIL base port")
    ap.add_argument("--relay-port", type=int,
                    help="the relays' base port, the one the vehicles dial (default hil + 50)")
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
