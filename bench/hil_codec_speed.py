"""Speed of the HIL link's MAVLink codec: pymavlink against the fast path, side by side.

Not a test (tests/test_hil_fastpath.py shows the two byte-identical). Run from the repository
root::

    python bench/hil_codec_speed.py [--reps 5] [--number 2000]

Per hot message type, microseconds of CPU time per message, both variants timed in turn
(round robin, ``--reps`` rounds of ``--number`` calls each, the median round reported) in one
process:

- ``pack``: the codec alone, ``MAVLink_<name>_message(*fields).pack(link)`` against
  ``FastPacker.pack(link, *fields)``;
- ``encode``: the SITL's / vehicle's encoder method (``HilEncoder.sensor`` ...: frames and
  geodetic conversions + pack), ``fast=False`` against ``fast=True``;
- ``frame+decode``: one frame through ``MavStream.feed`` (search, header, CRC, decode);
- ``HilDecoder``: the vehicle's whole inbound path for that frame (framing, decode, value
  checks, conversion to the paper's frames); for HIL_ACTUATOR_CONTROLS the SITL's
  ``ActuatorDecoder``.

Then the CRC alone (pymavlink's ``x25crc`` object, :func:`comms.mavfast.crc_x25`, the
binascii form) and one lockstep step of one vehicle at the paper scenario's rates (GPS every
50th step, leader and obstacle every 5th; the SITL's ``HilEncoder.step`` and the vehicle's
``HilDecoder.feed``, with and without HIL_STATE_QUATERNION; its answer, encoded by the vehicle
and decoded by the SITL).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import timeit
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from comms.frames import LocalTangent  # noqa: E402
from comms.hil import (  # noqa: E402
    SITL_RX_IDS,
    VEHICLE_RX_IDS,
    ActuatorDecoder,
    ActuatorEncoder,
    HilDecoder,
    HilEncoder,
)
from comms.mavfast import CRC_IMPL, FastPacker, crc_x25, crc_x25_hqx  # noqa: E402
from comms.mavframe import MavStream  # noqa: E402
from comms.mavlink import mav  # noqa: E402

TANGENT = LocalTangent(47.397742, 8.545594, 488.0)


#: The paper scenario's rates in steps of 2 ms: GPS at 10 Hz, leader and obstacle at 100 Hz.
GPS_EVERY, WORLD_EVERY = 50, 5


def sample(k: int, every_kind: bool = True):
    """Step ``k``'s world sample of a vehicle climbing at 2 m/s, 1 m east: every kind of
    message, or (``every_kind`` False) those the paper scenario sends at step k."""
    t = k * 2000
    imu = SimpleNamespace(f_B=np.array([0.11, -0.23, 9.93]), w_B=np.array([0.013, -0.021, 0.002]),
                          m_B=np.array([0.21, 0.01, -0.43]), pressure_hpa=1012.7,
                          pressure_alt_m=2.37)
    p = np.array([1.0, 0.3, 2.37])
    v = np.array([0.12, -0.03, 2.0])
    return SimpleNamespace(t_usec=t, imu=imu, truth_Theta=np.array([0.013, -0.021, 0.31]),
                           truth_w_B=np.array([0.013, -0.021, 0.002]), truth_p_W=p,
                           truth_v_W=v, truth_a_W=np.array([0.1, 0.0, 0.05]),
                           gps=SimpleNamespace(p_W=p, v_W=v)
                           if every_kind or k % GPS_EVERY == 0 else None,
                           leader=(np.array([0.0, 0.0, 2.5]), np.array([0.0, 0.0, 2.0]),
                                   np.zeros(3)) if every_kind or k % WORLD_EVERY == 0 else None,
                           obstacles=[(0, np.array([5.0, 5.0, 2.0]))])


def timed(fn, number: int) -> float:
    """Microseconds of this process's CPU time per call of ``fn`` over ``number`` calls (CPU,
    not wall: on a loaded machine the time waiting for a core is not the codec's)."""
    return timeit.timeit(fn, number=number, timer=time.process_time) / number * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=5, help="rounds (median reported)")
    ap.add_argument("--number", type=int, default=2000, help="calls per round and variant")
    args = ap.parse_args(argv)
    s = sample(10)
    enc = {False: HilEncoder(0, TANGENT, fast=False), True: HilEncoder(0, TANGENT)}
    act = {False: ActuatorEncoder(0, fast=False), True: ActuatorEncoder(0)}
    controls = [0.512, 0.498, 0.505, 0.501]
    # each message's encoder call at step k
    calls = {
        "HIL_SENSOR": lambda e, k: e.sensor(2000 * k, s.imu),
        "HIL_STATE_QUATERNION": lambda e, k: e.state(2000 * k, s),
        "HIL_GPS": lambda e, k: e.gps(2000 * k, s.gps, 50),
        "FOLLOW_TARGET": lambda e, k: e.follow_target(2000 * k, *s.leader),
        "OBSTACLE_DISTANCE_3D": lambda e, k: e.obstacle(2000 * k, 0, s.obstacles[0][1], 10.0),
    }
    tests = {name: (lambda f, k, c=call: c(enc[f], k), VEHICLE_RX_IDS,
                    lambda fast: HilDecoder(TANGENT, fast=fast))
             for name, call in calls.items()}
    tests["HIL_ACTUATOR_CONTROLS"] = (
        lambda f, k: act[f].actuators(2000 * k, controls, True), SITL_RX_IDS,
        lambda fast: ActuatorDecoder(fast=fast))
    n = args.number
    rows: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for _ in range(args.reps):
        for name, (encode, ids, decoder) in tests.items():
            r = rows.setdefault(name, {})
            frame = encode(True, 10)
            assert frame == encode(False, 10)
            ref = mav.MAVLink(None).decode(bytearray(frame))
            cls = type(ref)
            fields = [getattr(ref, f) for f in ref.get_fieldnames()]
            link = mav.MAVLink(None, srcSystem=ref.get_srcSystem(),
                               srcComponent=ref.get_srcComponent())
            fp = FastPacker(ref.get_msgId())
            # (each lambda is timed at once, in its own iteration: defaults bind it anyway)
            r.setdefault("pack", []).append(
                (timed(lambda c=cls, a=fields, lk=link: c(*a).pack(lk), n),
                 timed(lambda p=fp, a=fields, lk=link: p.pack(lk, *a), n)))
            r.setdefault("encode", []).append(
                tuple(timed(lambda e=encode, f=f: e(f, 10), n) for f in (False, True)))
            streams = {f: MavStream(ids, fast=f) for f in (False, True)}
            r.setdefault("frame+decode", []).append(
                tuple(timed(lambda st=streams[f], b=frame: st.feed(b), n) for f in (False, True)))
            # the whole inbound path: frames with rising stamps, so that every one is accepted
            frames = [encode(True, k) for k in range(1, n + 1)]
            pair = []
            for f in (False, True):
                d = decoder(f)
                it = iter(frames)
                pair.append(timed(lambda d=d, it=it: d.feed(next(it)), n))
                assert d.bad == 0 and not getattr(d, "refused", None)
            r.setdefault("decoder", []).append(tuple(pair))
    # the CRC of a HIL_SENSOR frame's bytes (header after 0xFD, payload, CRC_EXTRA)
    extra = bytes((mav.MAVLink_hil_sensor_message.crc_extra,))
    data = enc[True].sensor(s.t_usec, s.imu)[1:-2] + extra
    crc = [[], [], []]
    for _ in range(args.reps):
        crc[0].append(timed(lambda: mav.x25crc(data).crc, args.number * 5))
        crc[1].append(timed(lambda: crc_x25(data, 0xFFFF), args.number * 5))
        crc[2].append(timed(lambda: crc_x25_hqx(data), args.number * 5))
    # one lockstep step of one vehicle at the paper's rates (averaged over `args.number` steps,
    # k rising so that every message is accepted), and its answer
    samples = [sample(k, every_kind=False) for k in range(1, args.number + 1)]
    step_rows = {}
    for label, send_state in (("step + STATE_QUAT.", True), ("step, no STATE_Q.", False)):
        res = []
        for _ in range(args.reps):
            pair = []
            for fast in (False, True):
                e = HilEncoder(0, TANGENT, send_state=send_state, fast=fast)
                it_s = iter(samples)
                t_enc = timed(lambda e=e, it=it_s: e.step(next(it), 50, 10.0), args.number)
                e = HilEncoder(0, TANGENT, send_state=send_state, fast=fast)
                frames = [e.step(x, 50, 10.0) for x in samples]
                d = HilDecoder(TANGENT, fast=fast)
                it = iter(frames)
                t_dec = timed(lambda d=d, it=it: d.feed(next(it)), args.number)
                assert not d.refused and d.bad == 0
                a = ActuatorEncoder(0, fast=fast)
                sd = ActuatorDecoder(fast=fast)
                t_ans = timed(lambda a=a, sd=sd: sd.feed(a.actuators(2000, controls, True)),
                              args.number)
                pair.append((t_enc, t_dec, t_ans))
            res.append(pair)
        step_rows[label] = res
    print(f"HIL codec, us per message, median of {args.reps} rounds x {args.number} calls; "
          f"CRC: {CRC_IMPL}")
    print(f"{'message':22s} {'what':13s} {'pymavlink':>10s} {'fast':>8s} {'ratio':>7s}")
    for name, r in rows.items():
        for what, pairs in r.items():
            a = statistics.median(p[0] for p in pairs)
            b = statistics.median(p[1] for p in pairs)
            label = "HilDecoder" if what == "decoder" else what
            if what == "decoder" and name == "HIL_ACTUATOR_CONTROLS":
                label = "ActuatorDec."
            print(f"{name:22s} {label:13s} {a:10.2f} {b:8.2f} {a / b:6.2f}x")
    c = [statistics.median(x) for x in crc]
    print(f"{'CRC (75 bytes)':22s} {'x25crc obj':13s} {c[0]:10.2f} {c[1]:8.2f} {c[0] / c[1]:6.2f}x"
          f"   (binascii form: {c[2]:.2f} us)")
    for label, res in step_rows.items():
        for j, what in enumerate(("SITL encode", "vehicle dec.", "answer e+d")):
            a = statistics.median(p[0][j] for p in res)
            b = statistics.median(p[1][j] for p in res)
            print(f"{label:22s} {what:13s} {a:10.2f} {b:8.2f} {a / b:6.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
