"""Fuzzing the inbound decoders in process: random and mutated frames never raise, nothing
non-finite or out of range passes, and every refusal is counted (docs/interfaces.md,
"Inbound fields").

The HIL link's framer (comms/mavframe.py) and checks (comms/hil.py, both ends), the SITL's
fallback (sitl/core.py) and the ground-station handler (flightstack/autopilot.py) are fed
CRC-valid frames with arbitrary field values, random bytes and lying length bytes. The live
soak of a real flight is tests/test_fuzz_soak.py / bench/fuzz_soak.py.
"""

from __future__ import annotations

import math
import re
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from comms.frames import LocalTangent
from comms.hil import (
    ACCEL_MAX_MS2,
    GYRO_MAX_RADS,
    JUMP_MAX_US,
    MAG_MAX_GAUSS,
    P_MAX_M,
    VEHICLE_RX_IDS,
    ActuatorDecoder,
    ActuatorEncoder,
    GpsMsg,
    HilDecoder,
    HilEncoder,
    ImuMsg,
    LeaderMsg,
    ObstacleMsg,
    TruthMsg,
    hil_command_as_sent,
    hil_command_from_speed,
    speed_from_hil_command,
)
from comms.mavframe import DEFINITIONS, MavStream, frame_crc
from comms.mavlink import mav

TANGENT = LocalTangent(47.397742, 8.545594, 488.0)
FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ------------------------------------------------------------------------------------------
# frames


def frame(msg_id: int, payload: bytes, seq: int = 0) -> bytes:
    """A MAVLink 2 frame around ``payload`` with a valid CRC (sysid 1, component 51)."""
    head = bytes((0xFD, len(payload), 0, 0, seq & 0xFF, 1, 51, msg_id & 0xFF,
                  (msg_id >> 8) & 0xFF, msg_id >> 16))
    body = head + payload + b"\0\0"
    crc = frame_crc(body, DEFINITIONS[msg_id][1])
    return head + payload + struct.pack("<H", crc)


def genuine_step(k: int, gps: bool = True, leader: bool = True) -> bytes:
    """Step k's bytes as the SITL's own encoder writes them (hover at 2 m, 1 m east)."""
    enc = HilEncoder(0, TANGENT)
    t = k * 2000
    imu = SimpleNamespace(f_B=np.array([0.01, -0.02, 9.81]), w_B=np.array([0.001, 0.0, -0.002]),
                          m_B=np.array([0.2, 0.0, -0.4]), pressure_hpa=1013.0,
                          pressure_alt_m=2.0)
    s = SimpleNamespace(t_usec=t, imu=imu, truth_Theta=np.array([0.01, -0.02, 0.3]),
                        truth_w_B=np.zeros(3), truth_p_W=np.array([1.0, 0.0, 2.0]),
                        truth_v_W=np.array([0.1, 0.0, 0.0]), truth_a_W=np.zeros(3),
                        gps=SimpleNamespace(p_W=np.array([1.0, 0.0, 2.0]),
                                            v_W=np.array([0.1, 0.0, 0.0])) if gps else None,
                        leader=(np.array([0.0, 0.0, 2.0]), np.array([0.1, 0.0, 0.0]),
                                np.zeros(3)) if leader else None,
                        obstacles=[(0, np.array([5.0, 5.0, 2.0]))])
    return enc.step(s, 50, 10.0)


def stream_of(steps: int) -> list[bytes]:
    """The frames of ``steps`` steps, one list entry per frame."""
    out = []
    for k in range(steps):
        out += MavStream().split_frames(genuine_step(k, gps=k % 5 == 0, leader=k % 5 == 0))
    return out


def payload_strategy(msg_id: int):
    """Every field of message ``msg_id`` drawn over its whole type (floats: NaN and inf too),
    packed as the wire carries it."""
    fmt = mav.mavlink_map[msg_id].unpacker.format
    parts = []
    for count, code in re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<")):
        n = int(count or 1)
        if code == "s":
            parts.append(st.binary(min_size=n, max_size=n))
            continue
        if code in "fd":
            one = st.one_of(st.floats(width=32 if code == "f" else 64),
                            st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e30]))
        else:
            size = struct.calcsize(code)
            signed = code.islower()
            lo = -(1 << (8 * size - 1)) if signed else 0
            hi = (1 << (8 * size - 1)) - 1 if signed else (1 << (8 * size)) - 1
            one = st.integers(lo, hi)
        parts.append(st.lists(one, min_size=n, max_size=n).map(
            lambda xs, c=code, n=n: struct.pack(f"<{n}{c}", *xs)))
    return st.tuples(*parts).map(b"".join)


def field_frames(msg_ids=VEHICLE_RX_IDS):
    return st.sampled_from(msg_ids).flatmap(
        lambda i: payload_strategy(i).map(lambda p, i=i: frame(i, p)))


def decoded_is_sane(m) -> None:
    """What a decoder passes on is finite and within the documented bounds."""
    if isinstance(m, ImuMsg):
        assert np.all(np.isfinite(m.f_B)) and np.max(np.abs(m.f_B)) <= ACCEL_MAX_MS2
        assert np.all(np.isfinite(m.w_B)) and np.max(np.abs(m.w_B)) <= GYRO_MAX_RADS
        assert np.all(np.isfinite(m.m_B)) and np.max(np.abs(m.m_B)) <= MAG_MAX_GAUSS
        assert math.isfinite(m.pressure_alt_m)
    elif isinstance(m, (GpsMsg, TruthMsg, LeaderMsg, ObstacleMsg)):
        for name in ("p_W", "v_W", "a_W", "Theta", "w_B"):
            v = getattr(m, name, None)
            if v is not None:
                assert np.all(np.isfinite(v)), name
        assert np.max(np.abs(m.p_W)) <= P_MAX_M
    else:
        raise AssertionError(f"unexpected {type(m)}")


# ------------------------------------------------------------------------------------------
# the framer


@FUZZ
@given(cuts=st.lists(st.integers(0, 4000), max_size=12))
def test_framer_decodes_a_genuine_stream_like_pymavlink_at_any_chunking(cuts):
    """GIVEN 20 genuine steps WHEN fed in arbitrary chunks THEN the framer yields exactly the
    messages pymavlink's parser yields from the whole, and counts nothing as bad."""
    data = b"".join(genuine_step(k, gps=k % 5 == 0) for k in range(20))
    ref = mav.MAVLink(None).parse_buffer(data)
    ms = MavStream()
    got = []
    bounds = sorted({c % len(data) for c in cuts} | {0, len(data)})
    for a, b in zip(bounds, bounds[1:], strict=False):
        got += ms.feed(data[a:b])
    assert [m.get_msgbuf() for m in got] == [m.get_msgbuf() for m in ref]
    assert ms.bad == 0 and ms.pending == 0


def test_a_lying_length_byte_does_not_stall_the_stream():
    """GIVEN a step's bytes preceded by a frame whose length byte claims more than it carries
    (the known bug: pymavlink waits for the next frames' bytes, swallowing the step's
    HIL_SENSOR) WHEN the vehicle's decoder reads them in one chunk THEN the step's HIL_SENSOR
    comes out at once and the lying frame is counted; a length beyond the message's
    definition is refused without waiting for anything."""
    frames = MavStream().split_frames(genuine_step(1))
    liar = bytearray(frames[0][:40])                 # FOLLOW_TARGET's first 40 bytes ...
    liar[1] = DEFINITIONS[mav.MAVLINK_MSG_ID_FOLLOW_TARGET][0]   # ... claiming its full size
    data = b"".join(frames[:-1]) + bytes(liar) + frames[-1]   # just before the HIL_SENSOR
    old = mav.MAVLink(None)
    old.robust_parsing = True
    assert "HIL_SENSOR" not in [m.get_type() for m in old.parse_buffer(data) or []]  # the bug
    dec = HilDecoder(TANGENT)
    out = dec.feed(data)
    assert [type(m) for m in out] == [LeaderMsg, ObstacleMsg, GpsMsg, TruthMsg, ImuMsg]
    assert out[-1].t_usec == 2000 and dec.bad >= 1
    # claiming more than the rest of the chunk: the complete HIL_SENSOR after it is not held
    liar2 = bytearray(frames[-1][:20])
    liar2[1] = DEFINITIONS[mav.MAVLINK_MSG_ID_HIL_SENSOR][0]
    dec2 = HilDecoder(TANGENT)
    out2 = dec2.feed(bytes(liar2) + frames[-1])
    assert len(out2) == 1 and isinstance(out2[0], ImuMsg) and dec2.bad >= 1
    # a length no HIL_SENSOR can have: refused at the header, nothing held back
    too_long = bytearray(frames[-1])
    assert too_long[7] == mav.MAVLINK_MSG_ID_HIL_SENSOR
    too_long[1] = DEFINITIONS[mav.MAVLINK_MSG_ID_HIL_SENSOR][0] + 1
    ms = MavStream(VEHICLE_RX_IDS)
    assert ms.feed(bytes(too_long[:12])) == [] and ms.pending == 0 and ms.bad >= 1


def test_a_lying_frame_whose_crc_passes_by_chance_does_not_swallow_the_next():
    """GIVEN a frame whose length byte lies and whose CRC was made to pass (a 16-bit CRC lets
    one in 65536 through; the 100,000-frame soak met one) with a genuine answer inside its span
    WHEN the SITL's decoder reads them THEN the genuine answer comes out (a candidate in whose
    span a verified frame starts is refused), where pymavlink's parser loses it."""
    from comms.mavframe import frame_crc

    good = ActuatorEncoder(0).actuators(4000, [0.5] * 4, armed=True)
    msg_id = mav.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
    length = 60        # span 72: header, 20 own bytes, 40 of the answer, CRC = answer[40:42]
    head = bytes((0xFD, length, 0, 0, 0, 1, 1, msg_id, 0, 0))
    for x in range(1 << 16):
        own = bytes(18) + x.to_bytes(2, "little")
        span = head + own + good[:length - 20] + good[length - 20:length - 18]
        if frame_crc(span, DEFINITIONS[msg_id][1]) == int.from_bytes(span[-2:], "little"):
            break
    else:
        pytest.fail("no CRC collision found")
    data = head + own + good
    old = mav.MAVLink(None)
    old.robust_parsing = True
    assert [m.time_usec for m in old.parse_buffer(data) or []
            if m.get_type() == "HIL_ACTUATOR_CONTROLS"] != [4000]
    dec = ActuatorDecoder()
    assert [m.t_usec for m in dec.feed(data)] == [4000] and dec.bad >= 1


@FUZZ
@given(junk=st.lists(st.binary(max_size=300), min_size=1, max_size=30), data=st.data())
def test_junk_between_frames_never_hides_a_genuine_frame(junk, data):
    """GIVEN random bytes (and lying frames) inserted between the frames of 10 genuine steps
    WHEN decoded THEN every genuine message comes out, bit for bit, in order; junk that could
    start a frame is counted."""
    frames = stream_of(10)
    stx = [bytes([0xFD]) + j for j in junk if j]  # junk that looks like a frame's start
    pieces = list(frames)
    for j in junk + stx:
        pos = data.draw(st.integers(0, len(pieces)))
        pieces.insert(pos, j)
    ms = MavStream(VEHICLE_RX_IDS)
    got = ms.feed(b"".join(pieces)) + ms.feed(genuine_step(99))   # a last step flushes
    bufs = [bytes(m.get_msgbuf()) for m in got]
    want = frames + MavStream().split_frames(genuine_step(99))
    # extra CRC-valid frames could only come from junk forming one (2^-16 per candidate)
    it = iter(bufs)
    assert all(any(w == b for b in it) for w in want)
    if stx:
        assert ms.bad >= 1


# ------------------------------------------------------------------------------------------
# the vehicle's checks


@FUZZ
@given(frames=st.lists(field_frames(), min_size=1, max_size=40))
def test_vehicle_decoder_passes_only_finite_in_range_values(frames):
    """GIVEN CRC-valid frames of every message the vehicle reads, each field drawn over its
    whole type (NaN, inf, absurd values, random stamps) WHEN decoded THEN nothing raises,
    everything passed on is finite and in range, and every frame is either passed on or
    counted as refused."""
    dec = HilDecoder(TANGENT)
    out = []
    for f in frames:
        out += dec.feed(f)
    for m in out:
        decoded_is_sane(m)
    assert len(out) + sum(dec.refused.values()) - dec.held == len(frames)
    assert dec.bad == 0


def _sensor(t_usec: int, acc=(0.0, 0.0, -9.81), gyro=(0.0, 0.0, 0.0), alt=490.0) -> bytes:
    m = mav.MAVLink_hil_sensor_message(t_usec, *acc, *gyro, 0.2, 0.0, 0.4, 1013.0, 0.0, alt,
                                       20.0, 0x1BFF, 0)
    return m.pack(mav.MAVLink(None, srcSystem=1, srcComponent=51))


def test_sensor_stamps_backwards_repeated_or_jumping_are_refused_and_bad_values_held():
    """GIVEN HIL_SENSOR at 2 ms WHEN one at 2 ms again, 1 ms, 2 ms + 1.1 s arrive THEN each is
    refused (no step); WHEN one at 4 ms has a NaN gyro THEN it is stepped at 4 ms with the
    last accepted values (held) and counted; a bad value before any accepted sample triggers
    nothing."""
    dec = HilDecoder(TANGENT)
    assert dec.feed(_sensor(0, gyro=(math.nan, 0.0, 0.0))) == []
    (first,) = dec.feed(_sensor(2000, acc=(0.1, 0.2, -9.8)))
    for t in (2000, 1000, 2000 + JUMP_MAX_US + 1):
        assert dec.feed(_sensor(t)) == []
    assert dec.refused["HIL_SENSOR.time"] == 3
    (held,) = dec.feed(_sensor(4000, acc=(1e3, 0.0, 0.0)))
    assert held.t_usec == 4000 and np.array_equal(held.f_B, first.f_B) and dec.held == 1
    (nxt,) = dec.feed(_sensor(6000, acc=(0.0, 0.0, -9.7)))
    assert nxt.f_B[2] == pytest.approx(9.7)   # FRD z down -> FLU z up
    assert dec.refused["HIL_SENSOR.value"] == 2
    assert dec.counters()["imu_held"] == 1


def test_gps_out_of_range_or_without_fix_is_refused():
    """GIVEN HIL_GPS with lat 91 deg, lon 181 deg, no 3-D fix, a repeated stamp WHEN decoded
    THEN each is refused (the estimator keeps its last update) and counted."""
    tx = mav.MAVLink(None, srcSystem=1, srcComponent=51)

    def gps(t, lat=473977420, lon=85455940, fix=3):
        return mav.MAVLink_hil_gps_message(t, fix, lat, lon, 490000, 50, 50, 0, 0, 0, 0, 0,
                                           16, 0, 0).pack(tx)

    dec = HilDecoder(TANGENT)
    assert len(dec.feed(gps(2000))) == 1
    for f in (gps(4000, lat=910000000), gps(4000, lon=1810000000), gps(4000, fix=2),
              gps(2000)):
        assert dec.feed(f) == []
    assert dec.refused == {"HIL_GPS.value": 3, "HIL_GPS.time": 1}


# ------------------------------------------------------------------------------------------
# the SITL's checks and fallback


@FUZZ
@given(frames=st.lists(field_frames(SITL_IDS := (mav.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS,
                                                 mav.MAVLINK_MSG_ID_HEARTBEAT)),
                       min_size=1, max_size=40))
def test_sitl_decoder_flags_every_out_of_range_answer(frames):
    """GIVEN CRC-valid HIL_ACTUATOR_CONTROLS / HEARTBEAT with arbitrary fields WHEN decoded
    THEN nothing raises and an answer is marked valid exactly when its motor controls are
    finite in [0, 1], the rest finite in [-1, 1] (1e-3 tolerance) and no reserved flag bit is
    set; every invalid one is counted."""
    dec = ActuatorDecoder()
    answers = []
    for f in frames:
        answers += dec.feed(f)
    for a in answers:
        c = a.controls
        ok = (np.all(np.isfinite(c)) and np.all(c[:4] >= -1e-3) and np.all(c[:4] <= 1.001)
              and np.all(np.abs(c[4:]) <= 1.001))
        if a.valid:
            assert ok
    assert dec.refused == sum(not a.valid for a in answers)
    assert len(answers) + dec.heartbeats == len(frames)


@FUZZ
@given(omega=st.lists(st.floats(-2000.0, 5000.0), min_size=4, max_size=4),
       omega_min=st.floats(0.0, 500.0), span=st.floats(1.0, 3000.0))
def test_command_as_sent_is_the_speed_through_the_float32_wire(omega, omega_min, span):
    """GIVEN rotor speeds (in range or not) and an ESC range WHEN the firmware's command is
    made THEN ``hil_command_as_sent`` equals, bit for bit, the float32 rounding of
    ``hil_command_from_speed`` and ``speed_from_hil_command`` of that; and for an in-range
    command, the speed is what the SITL flies after the answer went through the wire."""
    omega_max = omega_min + span
    ref_c = np.float32(hil_command_from_speed(omega, omega_min, omega_max)).astype(float)
    ref_w = speed_from_hil_command(ref_c, omega_min, omega_max)
    c, w = hil_command_as_sent(omega, omega_min, omega_max)
    assert c.dtype == np.float64 and w.dtype == np.float64
    assert np.array_equal(c, ref_c) and np.array_equal(w, ref_w)
    dec = ActuatorDecoder()
    (m,) = dec.feed(ActuatorEncoder(0).actuators(1000, c, True))
    if m.valid:
        assert np.array_equal(speed_from_hil_command(m.controls[:4], omega_min, omega_max), w)


@pytest.fixture(scope="module")
def sitl_core():
    from flightstack.scenario import load_scenario
    from sitl.core import SitlCore

    return SitlCore(load_scenario("paper"), duration_s=0.1, compiled=False)


def test_sitl_flies_the_last_valid_command_on_a_refused_answer(sitl_core):
    """GIVEN step k answered with 0.5 on every motor WHEN step k+1's answer carries a NaN or
    1.5 THEN the step is answered (lockstep goes on), the last valid speeds are kept and it
    is counted; an answer with another step's stamp is stale and does not answer."""
    core = sitl_core
    enc = ActuatorEncoder(0)
    core.begin_step()
    t = core.world.t_usec
    assert core.take_actuators(0, enc.actuators(t, [0.5] * 4, armed=True))
    omega = core.omega_cmd[0].copy()
    for bad in ([math.nan, 0.5, 0.5, 0.5], [1.5, 0.5, 0.5, 0.5]):
        core.answered[:] = False
        assert core.take_actuators(0, enc.actuators(t, bad, armed=True))
        assert np.array_equal(core.omega_cmd[0], omega) and core.armed[0]
    assert core.held_answers[0] == 2 and core.decoders[0].refused == 2
    core.answered[:] = False
    stale = core.stale_answers
    assert not core.take_actuators(0, enc.actuators(t + 2000, [0.1] * 4, armed=True))
    assert core.stale_answers == stale + 1
    assert core.counters()["held_answers"][0] == 2


# ------------------------------------------------------------------------------------------
# the ground-station handler

GCS_TYPES = ("COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "PARAM_REQUEST_READ",
             "PARAM_REQUEST_LIST", "SET_MODE", "MISSION_COUNT", "MISSION_REQUEST_LIST",
             "MISSION_CLEAR_ALL", "MISSION_ITEM_INT", "MISSION_REQUEST_INT", "MISSION_ACK",
             "FILE_TRANSFER_PROTOCOL", "PING", "HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED",
             "MANUAL_CONTROL", "REQUEST_DATA_STREAM", "SYSTEM_TIME", "TIMESYNC")
GCS_IDS = tuple(getattr(mav, f"MAVLINK_MSG_ID_{t}") for t in GCS_TYPES)
COMMANDS = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF,
            mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
            mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAV_CMD_REQUEST_MESSAGE,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)


def _gcs_frame(msg_id: int, payload: bytes, cmd: int, target: bool) -> bytes:
    """A random message; when ``target``, addressed to the vehicle (system 1, component 1) and,
    for COMMAND_*, carrying a command it handles (its params stay random)."""
    if not target:
        return frame(msg_id, payload)
    m = mav.MAVLink(None).decode(bytearray(frame(msg_id, payload)))
    for name, value in (("target_system", 1), ("target_component", 1), ("command", cmd)):
        if name in m.get_fieldnames():
            setattr(m, name, value)
    return m.pack(mav.MAVLink(None, srcSystem=255, srcComponent=190))


gcs_frames = st.tuples(st.sampled_from(GCS_IDS), st.sampled_from(COMMANDS),
                       st.booleans()).flatmap(
    lambda a: payload_strategy(a[0]).map(lambda p, a=a: _gcs_frame(a[0], p, a[1], a[2])))


@FUZZ
@given(frames=st.lists(gcs_frames, min_size=1, max_size=30))
def test_autopilot_never_raises_and_keeps_its_state_sane(paper_scenario, frames):
    """GIVEN CRC-valid ground-station messages with arbitrary fields (commands aimed at the
    vehicle with NaN, inf and absurd params) WHEN the autopilot handles them and packs its
    replies, then streams telemetry THEN nothing raises, every parameter stays finite and in
    its range, the takeoff altitude and stream intervals stay in range."""
    from flightstack.autopilot import DEFAULT_INTERVALS_US, INTERVAL_MAX_US, Autopilot, Snapshot
    from flightstack.params import param_specs
    from flightstack.paramtable import ParamTable

    ap = Autopilot(0, ParamTable(param_specs(paper_scenario)), TANGENT)
    rx = mav.MAVLink(None)
    rx.robust_parsing = True
    for f in frames:
        for m in rx.parse_buffer(f) or []:
            if m.get_type() != "BAD_DATA":
                ap.pack(ap.handle(m, 1.0, 1.0))
    s = Snapshot(2000, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 2.0]), np.zeros(3),
                 np.full(4, 0.4), np.full(4, 1400.0), 0.002, 0.0, 0.2, False, False, 1.0)
    ap.pack(ap.telemetry(s, wall_s=2.0))
    for name in ap.params.names:
        v = ap.params.get(name)
        sp = ap.params.spec(name)
        assert math.isfinite(v) and sp.min <= v <= sp.max, name
    assert math.isfinite(ap.takeoff_alt_m)
    for msg_id, us in ap.intervals_us.items():
        assert msg_id in DEFAULT_INTERVALS_US and -1 <= us <= INTERVAL_MAX_US


@pytest.mark.mavlink
def test_gcs_datagram_with_a_lying_length_does_not_swallow_the_next(tmp_path):
    """GIVEN the vehicle's GCS UDP link WHEN a datagram holds a frame whose length byte claims
    more than the datagram carries, then a genuine PING arrives THEN the PING is decoded (a
    datagram is parsed on its own), the torn frame is counted as bad and both datagrams as
    read."""
    import socket
    import time

    from comms.gcs import GcsLink

    gcs_tx = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    ping = mav.MAVLink_ping_message(1, 2, 0, 0).pack(gcs_tx)
    liar = bytearray(ping[:14])
    liar[1] = 255
    with GcsLink(0, tmp_path / "g.tlog", base_port=28570, qgc_port=None) as link, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(bytes(liar), ("127.0.0.1", 28570))
        s.sendto(ping, ("127.0.0.1", 28570))
        got = []
        deadline = time.monotonic() + 5.0
        while len(got) < 1 and time.monotonic() < deadline:
            got += link.poll()
            time.sleep(0.01)
    assert [m.get_type() for m in got] == ["PING"] and link.bad == 1
    assert link.counters()["datagrams"] == 2 and link.counters()["received"] == 1
