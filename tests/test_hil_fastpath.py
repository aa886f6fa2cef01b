"""The HIL link's fast path (comms/mavfast.py) is pymavlink's codec, byte for byte.

Over seeded random messages of every hot type (fields drawn with 0, -0.0, NaN, inf, float32
extremes, subnormals, integer extremes, and trailing fields zero so MAVLink 2 truncates the
payload): the fast packer writes pymavlink's frame, the fast decoder returns pymavlink's fields
(bit for bit, NaN payloads included), the framer with the fast path yields the same messages and
counts the same refusals as with pymavlink on mutated streams, and the X.25 CRC forms equal
pymavlink's pure-Python CRC for every length 0..300. Then: the SITL sends no
HIL_STATE_QUATERNION to a vehicle that does not read it, and that vehicle still flies; and the
codec's frame flips on Python floats are comms.frames' array forms bit for bit, both ways.
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from comms import frames as fr
from comms.frames import LocalTangent
from comms.hil import (
    HIL_SENSOR_UPDATED,
    SITL_RX_IDS,
    TEMPERATURE_C,
    VEHICLE_RX_IDS,
    ActuatorDecoder,
    ActuatorEncoder,
    HilDecoder,
    HilEncoder,
    vehicle_reads_state,
)
from comms.mavfast import (
    HOT_IDS,
    FastMessage,
    FastPacker,
    FastUnpacker,
    crc_x25,
    crc_x25_hqx,
    frame_crc_fast,
)
from comms.mavframe import MavStream, frame_crc_pymavlink
from comms.mavlink import mav
from flightstack.euler import rotation_matrix

TANGENT = LocalTangent(47.397742, 8.545594, 488.0)
#: random messages per hot type (each packed and decoded both ways)
N_PER_TYPE = 2000
#: random mutated streams fed to both framers
N_STREAMS = 150
F32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
F32_TINY = struct.unpack("<f", b"\x01\x00\x00\x00")[0]   # the smallest subnormal
FLOAT_SPECIALS = (0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, F32_MAX, -F32_MAX,
                  F32_TINY, -F32_TINY, 1.0, -1.0, 1e-3, 9.80665)


def _bits_equal(a, b) -> bool:
    """``a`` and ``b`` identical: floats bit for bit (NaN payload, sign of zero), lists item
    by item, ints by value."""
    if isinstance(a, list) or isinstance(b, list):
        return (isinstance(a, list) and isinstance(b, list) and len(a) == len(b)
                and all(_bits_equal(x, y) for x, y in zip(a, b, strict=True)))
    if isinstance(a, float) or isinstance(b, float):
        return (type(a) is type(b) and struct.pack("<d", a) == struct.pack("<d", b))
    return type(a) is type(b) and a == b


def _scalar(rng: random.Random, code: str):
    """One value for a ``struct`` code: specials and extremes often, else uniform."""
    if code in "fd":
        r = rng.random()
        if r < 0.35:
            return rng.choice(FLOAT_SPECIALS)
        if r < 0.45:   # a double that float32 rounds (and, for 'f', its exponent's extremes)
            return rng.uniform(-1.0, 1.0) * 10.0 ** rng.randint(-40, 38)
        return rng.uniform(-1e4, 1e4)
    size = struct.calcsize(code)
    lo, hi = ((-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if code.islower()
              else (0, (1 << (8 * size)) - 1))
    r = rng.random()
    if r < 0.4:
        return rng.choice((lo, hi, 0, 1, -1 if lo else 1))
    return rng.randint(lo, hi)


def _codes(cls) -> list[str]:
    """The ``struct`` code of each wire element of ``cls`` (arrays expanded)."""
    import re
    out = []
    for count, code in re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format.lstrip("<")):
        out += [code] * int(count or 1)
    return out


def random_fields(rng: random.Random, msg_id: int) -> list:
    """Constructor fields (pymavlink's order) of a random message of ``msg_id``; with
    probability 1/3 every field from a random wire position on is zero (the payload's tail
    then truncates)."""
    cls = mav.mavlink_map[msg_id]
    codes = _codes(cls)
    # the wire elements' values, then grouped into the constructor's fields
    vals = [_scalar(rng, c) for c in codes]
    if rng.random() < 1 / 3:
        cut = rng.randrange(len(vals) + 1)
        vals[cut:] = [0.0 if c in "fd" else 0 for c in codes[cut:]]
    wire: dict[str, object] = {}
    k = 0
    for name, n in zip(cls.ordered_fieldnames, cls.lengths, strict=True):
        wire[name] = vals[k] if n == 1 else vals[k:k + n]
        k += n
    return [wire[name] for name in cls.fieldnames]


def random_link(rng: random.Random):
    link = mav.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))
    link.seq = rng.randrange(256)
    return link


# ------------------------------------------------------------------------------------------
# CRC


def test_crc_forms_equal_pymavlinks_pure_python_crc_for_every_length():
    """GIVEN random byte strings of every length 0..300 (5 each, and the all-0x00/0xFF ones)
    WHEN CRC-16/MCRF4XX is computed by binascii.crc_hqx over bit-reversed bytes and by the
    CRC the framer uses THEN both equal pymavlink's per-byte Python CRC, also continued from
    another CRC; and the frame CRC with CRC_EXTRA equals the framer's former one."""
    rng = random.Random(12)
    slow = mav._x25crc_slow
    for n in range(301):
        for data in [rng.randbytes(n) for _ in range(5)] + [bytes(n), b"\xff" * n]:
            want = slow(data).crc
            assert crc_x25_hqx(data) == want, n
            assert crc_x25(data, 0xFFFF) == want, n
            assert crc_x25_hqx(bytearray(data)) == want
            head, tail = data[:n // 3], data[n // 3:]
            ref = slow(head)
            ref.accumulate(tail)
            assert crc_x25_hqx(tail, slow(head).crc) == ref.crc == want
            if n >= 3:
                extra = rng.randrange(256)
                assert frame_crc_fast(data, extra) == frame_crc_pymavlink(data, extra)


# ------------------------------------------------------------------------------------------
# encode and decode, message by message


@pytest.mark.parametrize("msg_id", HOT_IDS, ids=lambda i: mav.mavlink_map[i].msgname)
def test_fast_pack_writes_pymavlinks_bytes(msg_id):
    """GIVEN N_PER_TYPE random messages of a hot type from links with random sysid, compid
    and seq WHEN packed by FastPacker and by pymavlink THEN the frames are identical (a value
    float32 cannot hold raises the same error both ways), and the link's seq is not advanced
    by either."""
    rng = random.Random(1000 + msg_id)
    cls = mav.mavlink_map[msg_id]
    fast = FastPacker(msg_id)
    truncated = raised = 0
    for _ in range(N_PER_TYPE):
        fields = random_fields(rng, msg_id)
        link = random_link(rng)
        seq = link.seq
        try:
            want = cls(*fields).pack(link)
        except (struct.error, OverflowError) as e:
            with pytest.raises(type(e)):
                fast.pack(link, *fields)
            raised += 1
            continue
        got = fast.pack(link, *fields)
        assert got == want, (cls.msgname, fields)
        assert link.seq == seq
        truncated += want[1] < cls.unpacker.size
    assert truncated > N_PER_TYPE // 10 and raised < N_PER_TYPE // 2   # both cases were met


def test_fast_pack_of_a_signing_link_is_pymavlinks_signed_frame():
    """GIVEN a link that signs its frames (not the HIL link's case) WHEN a message is packed by
    FastPacker THEN it is pymavlink's signed frame (the fast path hands it over), the signing
    timestamp advanced as pymavlink advances it."""
    fields = random_fields(random.Random(3), mav.MAVLINK_MSG_ID_HIL_SENSOR)
    frames = []
    for pack in (FastPacker(mav.MAVLINK_MSG_ID_HIL_SENSOR).pack,
                 lambda lk, *f: mav.MAVLink_hil_sensor_message(*f).pack(lk)):
        link = mav.MAVLink(None, srcSystem=1, srcComponent=51)
        link.signing.secret_key = bytes(range(32))
        link.signing.sign_outgoing = True
        link.signing.timestamp = 1000
        frames.append(pack(link, *fields))
        assert link.signing.timestamp == 1001
    assert frames[0] == frames[1] and frames[0][2] == mav.MAVLINK_IFLAG_SIGNED


@pytest.mark.parametrize("msg_id", HOT_IDS, ids=lambda i: mav.mavlink_map[i].msgname)
def test_fast_decode_returns_pymavlinks_fields(msg_id):
    """GIVEN N_PER_TYPE frames pymavlink packed (truncated payloads among them) WHEN decoded
    by FastUnpacker and by pymavlink THEN every field is identical (floats bit for bit, arrays
    as lists) and so are the type, id, seq, sysid, compid, CRC and frame bytes."""
    rng = random.Random(2000 + msg_id)
    cls = mav.mavlink_map[msg_id]
    fast = FastUnpacker(msg_id)
    n = 0
    while n < N_PER_TYPE:
        try:
            frame = cls(*random_fields(rng, msg_id)).pack(random_link(rng))
        except (struct.error, OverflowError):
            continue
        n += 1
        ref = mav.MAVLink(None).decode(bytearray(frame))
        got = fast.unpack(bytearray(frame))
        assert isinstance(got, FastMessage)
        for name in cls.fieldnames:
            assert _bits_equal(getattr(got, name), getattr(ref, name)), (name, frame.hex())
        assert got.get_fieldnames() == ref.get_fieldnames()
        assert (got.get_type(), got.get_msgId(), got.get_seq(), got.get_srcSystem(),
                got.get_srcComponent(), got.get_crc()) == (
            ref.get_type(), ref.get_msgId(), ref.get_seq(), ref.get_srcSystem(),
            ref.get_srcComponent(), ref.get_crc())
        assert got.get_msgbuf() == ref.get_msgbuf() == frame


# ------------------------------------------------------------------------------------------
# the framer, fast against pymavlink


def _mutate(rng: random.Random, frame: bytes) -> bytes:
    """A frame broken one way: a flipped bit, a lying length, torn, a foreign id, or junk."""
    b = bytearray(frame)
    r = rng.randrange(6)
    if r == 0:
        k = rng.randrange(len(b))
        b[k] ^= 1 << rng.randrange(8)
    elif r == 1:
        b[1] = rng.randrange(256)
    elif r == 2:
        b = b[:rng.randrange(1, len(b))]
    elif r == 3:
        b[7] = rng.randrange(256)
    elif r == 4:
        b = bytearray([0xFD]) + rng.randbytes(rng.randrange(40))
    else:
        b = bytearray(rng.randbytes(rng.randrange(1, 60)))
    return bytes(b)


@pytest.mark.parametrize("ids", [VEHICLE_RX_IDS, SITL_RX_IDS, None],
                         ids=["vehicle", "sitl", "dialect"])
def test_framer_fast_and_pymavlink_yield_the_same_messages_and_counts(ids):
    """GIVEN N_STREAMS streams of random hot-type frames (and HEARTBEATs) with broken frames
    and junk between them, cut into random chunks WHEN fed to MavStream with and without the
    fast path THEN both yield the same messages (type, frame bytes, every field bit for bit)
    and count the same refusals, with the same bytes pending, after every chunk."""
    rng = random.Random(7 if ids is None else ids[0] + 7)
    pool = list(HOT_IDS) + [mav.MAVLINK_MSG_ID_HEARTBEAT]
    for _ in range(N_STREAMS):
        parts = []
        for _ in range(rng.randrange(1, 12)):
            msg_id = rng.choice(pool)
            try:
                f = mav.mavlink_map[msg_id](*random_fields(rng, msg_id)).pack(random_link(rng))
            except (struct.error, OverflowError):
                continue
            parts.append(_mutate(rng, f) if rng.random() < 0.3 else f)
        data = b"".join(parts)
        fast, ref = MavStream(ids), MavStream(ids, fast=False)
        cuts = sorted(rng.randrange(len(data) + 1) for _ in range(rng.randrange(4)))
        for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
            got, want = fast.feed(data[a:b]), ref.feed(data[a:b])
            assert [m.get_type() for m in got] == [m.get_type() for m in want]
            for g, w in zip(got, want, strict=True):
                assert g.get_msgbuf() == w.get_msgbuf()
                for name in w.get_fieldnames():
                    assert _bits_equal(getattr(g, name), getattr(w, name)), name
            assert (fast.bad, fast.pending) == (ref.bad, ref.pending)


# ------------------------------------------------------------------------------------------
# the HIL codec classes, fast against pymavlink


def _sample(rng: random.Random, k: int, gps: bool, leader: bool):
    """A step's world sample with random (finite) values in the ranges a flight has."""
    def v(scale):
        return np.array([rng.uniform(-scale, scale) for _ in range(3)])

    imu = SimpleNamespace(f_B=v(30.0), w_B=v(5.0), m_B=v(0.6),
                          pressure_hpa=rng.uniform(900.0, 1100.0),
                          pressure_alt_m=rng.uniform(-5.0, 100.0))
    return SimpleNamespace(
        t_usec=k * 2000, imu=imu, truth_Theta=v(1.0), truth_w_B=v(5.0), truth_p_W=v(500.0),
        truth_v_W=v(20.0), truth_a_W=v(20.0),
        gps=SimpleNamespace(p_W=v(500.0), v_W=v(20.0)) if gps else None,
        leader=(v(500.0), v(20.0), v(5.0)) if leader else None,
        obstacles=[(0, v(50.0)), (1, v(50.0))] if leader else [])


def test_hil_codec_fast_and_pymavlink_agree_both_ways():
    """GIVEN 300 random steps (every message kind, random values, one vehicle's encoder
    each way) WHEN encoded and decoded with and without the fast path THEN the SITL's and the
    vehicle's bytes are identical and so is everything the decoders pass on and count."""
    rng = random.Random(5)
    enc_f, enc_p = HilEncoder(2, TANGENT), HilEncoder(2, TANGENT, fast=False)
    dec_f, dec_p = HilDecoder(TANGENT), HilDecoder(TANGENT, fast=False)
    act_f, act_p = ActuatorEncoder(2), ActuatorEncoder(2, fast=False)
    sdec_f, sdec_p = ActuatorDecoder(), ActuatorDecoder(fast=False)
    for k in range(300):
        s = _sample(rng, k, gps=k % 5 == 0, leader=k % 3 == 0)
        data = enc_f.step(s, 50, 10.0)
        assert data == enc_p.step(s, 50, 10.0)
        got, want = dec_f.feed(data), dec_p.feed(data)
        assert len(got) == len(want) >= 2
        for g, w in zip(got, want, strict=True):
            assert type(g) is type(w)
            for name, value in vars(w).items():
                assert np.array_equal(getattr(g, name), value, equal_nan=True), name
        controls = [rng.choice((0.0, -0.0, 1.0, math.nan, rng.random(), 1.5))
                    for _ in range(rng.randrange(17))]
        armed = rng.random() < 0.8
        answer = act_f.actuators(s.t_usec, controls, armed, lockstep=k % 7 != 0)
        assert answer == act_p.actuators(s.t_usec, controls, armed, lockstep=k % 7 != 0)
        (a,), (b,) = sdec_f.feed(answer), sdec_p.feed(answer)
        assert (a.t_usec, a.armed, a.lockstep, a.valid) == (b.t_usec, b.armed, b.lockstep,
                                                            b.valid)
        assert np.array_equal(a.controls, b.controls, equal_nan=True)
    assert dec_f.counters() == dec_p.counters()
    assert (sdec_f.refused, sdec_f.bad) == (sdec_p.refused, sdec_p.bad) and sdec_f.refused > 0


def test_value_check_is_finite_and_within_the_bound():
    """GIVEN triples of specials, extremes and random floats (Python and numpy) and every
    bound the decoders use WHEN checked THEN the chained comparison of ``_finite_within``
    answers as ``isfinite(x) and abs(x) <= bound`` for every value."""
    from comms import hil

    bounds = (hil.ACCEL_MAX_MS2, hil.GYRO_MAX_RADS, hil.MAG_MAX_GAUSS, hil.P_MAX_M,
              hil.V_MAX_MS, hil.A_MAX_MS2, 1.0 + hil.QUAT_NORM_TOL, 1.0 + hil.CONTROL_TOL)
    rng = random.Random(9)
    pool = [*FLOAT_SPECIALS, *(b * f for b in bounds for f in (1.0, -1.0, 1.0 + 1e-16, 0.999))]
    for _ in range(20000):
        xs = [rng.choice(pool) if rng.random() < 0.7 else rng.uniform(-2e6, 2e6)
              for _ in range(3)]
        bound = rng.choice(bounds)
        want = all(math.isfinite(x) and abs(x) <= bound for x in xs)
        assert hil._finite_within(xs, bound) is want
        assert hil._finite_within(np.array(xs), bound) is want


# ------------------------------------------------------------------------------------------
# HIL_STATE_QUATERNION only to vehicles that read it


def test_state_goes_only_to_vehicles_that_read_it(paper_scenario):
    """GIVEN the paper scenario (attitude "truth") and variants WHEN the SITL's encoders are
    made THEN HIL_STATE_QUATERNION is in every step when the firmware reads it (attitude or
    estimator "truth") and in none when it does not (attitude "filter", estimator "kf")."""
    from sitl.core import SitlCore

    fw = paper_scenario.firmware
    cases = {("truth", "kf"): True, ("filter", "truth"): True, ("truth", "truth"): True,
             ("filter", "kf"): False}
    assert fw.attitude == "truth" and vehicle_reads_state(fw)
    for (att, est), reads in cases.items():
        assert vehicle_reads_state(replace(fw, attitude=att, estimator=est)) is reads
    scn = replace(paper_scenario, firmware=replace(fw, attitude="filter", estimator="kf"))
    for s, want in ((paper_scenario, True), (scn, False)):
        core = SitlCore(s, duration_s=0.02, compiled=False)
        types = set()
        for _ in range(5):
            for data in core.begin_step():
                types |= {m.get_type() for m in MavStream().feed(data)}
            core.answered[:] = True
            assert core.end_step()
        assert ("HIL_STATE_QUATERNION" in types) is want and "HIL_SENSOR" in types


@pytest.mark.slow
def test_a_vehicle_without_truth_gets_none_and_flies(paper_scenario):
    """GIVEN the paper swarm with attitude "filter" and estimator "kf" flown 3 s through the
    firmware path (noise on) WHEN it ends THEN no vehicle received a HIL_STATE_QUATERNION (no
    truth decoded, nothing ignored or refused), every step was answered, and it flies as well as
    the default flight (attitude "truth"): climbing, tilting at most 0.1 rad more, every
    vehicle's formation error at the end at most 0.5 m above that flight's."""
    from flightstack.replay import collect, replay

    scn = replace(paper_scenario,
                  firmware=replace(paper_scenario.firmware, attitude="filter", estimator="kf"))
    res = {}
    for name, s in (("filter", scn), ("truth", paper_scenario)):
        sitl, vehicles, info = replay(s, duration_s=3.0, noise=True)
        assert info["ok"]
        tel, _ = collect(s, sitl, vehicles, info, "sim-firmware", info["wall_s"])
        res[name] = (sitl, vehicles, tel)
    sitl, vehicles, tel = res["filter"]
    assert not sitl.send_state
    for v in vehicles:
        assert v.firmware.truth is None
        c = v.decoder.counters()
        assert c["bad_frames"] == 0 and c["refused"] == {} and c["ignored"] == 0
        assert v.firmware.counters.steps == sitl.world.n_steps + 1
    assert sitl.stale_answers == 0 and sum(sitl.held_answers) == 0
    # as well as the default flight (attitude from the truth); 3 s in, the swarm is still
    # converging on the climbing leader (formation errors 1.5-4.7 m in both flights)
    assert np.all(np.isfinite(tel["p_W"])) and np.all(tel["p_W"][-1][:, 2] > 2.0)   # climbing
    tilt = np.abs(tel["Theta"][:, :, :2]).max()
    assert tilt < np.abs(res["truth"][2]["Theta"][:, :, :2]).max() + 0.1
    e_filter, e_truth = tel["e_form"][-1], res["truth"][2]["e_form"][-1]   # (N,) m
    assert np.all(e_filter < e_truth + 0.5), (e_filter, e_truth)


class _ArrayFlipEncoder(HilEncoder):
    """The encoder as it was before the sign flips moved onto Python floats: every frame flip
    through :mod:`comms.frames`' array forms (the reference of the scalar flips)."""

    def sensor(self, t_usec, imu):
        f_F, w_F, m_F = (fr.flu_to_frd(imu.f_B), fr.flu_to_frd(imu.w_B),
                         fr.flu_to_frd(imu.m_B))
        return self._sensor(
            self.mav, t_usec, f_F[0], f_F[1], f_F[2], w_F[0], w_F[1], w_F[2], m_F[0], m_F[1],
            m_F[2], imu.pressure_hpa, 0.0, imu.pressure_alt_m + self.tangent.alt0_m,
            TEMPERATURE_C, HIL_SENSOR_UPDATED, 0)

    def gps(self, t_usec, fix, eph_cm):
        lat, lon, alt = self.tangent.geodetic_from_W(fix.p_W)
        v_N = fr.enu_to_ned(fix.v_W)
        vn, ve, vd = fr.velocity_ned_cm_s(fix.v_W)
        speed = min(65535, int(round(100.0 * math.hypot(v_N[0], v_N[1]))))
        cog = int(round(math.degrees(math.atan2(v_N[1], v_N[0])) % 360.0 * 100.0)) % 36000
        return self._gps(self.mav, t_usec, 3, fr.deg_to_e7(lat), fr.deg_to_e7(lon),
                         fr.m_to_mm(alt), eph_cm, eph_cm, speed, vn, ve, vd, cog, 16, 0, 0)

    def state(self, t_usec, s):
        q = fr.quat_NF_from_euler(s.truth_Theta)
        w_F = fr.flu_to_frd(s.truth_w_B)
        lat, lon, alt = self.tangent.geodetic_from_W(s.truth_p_W)
        vx, vy, vz = fr.velocity_ned_cm_s(s.truth_v_W)
        ax, ay, az = fr.accel_mg_from_a_B(rotation_matrix(s.truth_Theta).T @ s.truth_a_W)
        return self._state(self.mav, t_usec, [float(c) for c in q], w_F[0], w_F[1], w_F[2],
                           fr.deg_to_e7(lat), fr.deg_to_e7(lon), fr.m_to_mm(alt), vx, vy, vz,
                           0, 0, ax, ay, az)

    def follow_target(self, t_usec, p_t, v_t, a_t):
        lat, lon, alt = self.tangent.geodetic_from_W(p_t)
        v_N, a_N = fr.enu_to_ned(v_t), fr.enu_to_ned(a_t)
        return self._follow(self.mav, t_usec // 1000, 7, fr.deg_to_e7(lat), fr.deg_to_e7(lon),
                            alt, [float(c) for c in v_N], [float(c) for c in a_N],
                            [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0)

    def obstacle(self, t_usec, obstacle_id, p_o_W, range_m):
        p_N = fr.enu_to_ned(p_o_W)
        return self._obstacle(self.mav, t_usec // 1000, mav.MAV_DISTANCE_SENSOR_UNKNOWN,
                              mav.MAV_FRAME_LOCAL_NED, obstacle_id, p_N[0], p_N[1], p_N[2],
                              0.0, range_m)


def _with_zeros(rng: random.Random, v: np.ndarray) -> np.ndarray:
    """``v`` with some components replaced by 0.0 or -0.0 (the flips' sign-of-zero cases)."""
    v = v.copy()
    for j in range(3):
        if rng.random() < 0.2:
            v[j] = rng.choice((0.0, -0.0))
    return v


def _array_form_values(m) -> dict:
    """What the decoder's scalar flips must give for the raw message ``m``, by
    :mod:`comms.frames`' array forms (the decoder's former code)."""
    t = m.get_type()
    if t == "HIL_SENSOR":
        return {"f_B": fr.frd_to_flu(np.array((m.xacc, m.yacc, m.zacc))),
                "w_B": fr.frd_to_flu(np.array((m.xgyro, m.ygyro, m.zgyro))),
                "m_B": fr.frd_to_flu(np.array((m.xmag, m.ymag, m.zmag)))}
    if t == "HIL_GPS":
        return {"v_W": fr.ned_to_enu(np.array([m.vn, m.ve, m.vd]) / 100.0)}
    if t == "HIL_STATE_QUATERNION":
        R_WB = fr.R_WB_from_R_NF(fr.R_from_quat(np.array(m.attitude_quaternion)))
        return {"v_W": fr.ned_to_enu(np.array([m.vx, m.vy, m.vz]) / 100.0),
                "Theta": fr.euler_from_R_WB(R_WB),
                "w_B": fr.frd_to_flu(np.array((m.rollspeed, m.pitchspeed, m.yawspeed)))}
    if t == "FOLLOW_TARGET":
        return {"v_W": fr.ned_to_enu(np.array(m.vel)), "a_W": fr.ned_to_enu(np.array(m.acc))}
    return {"p_W": fr.ned_to_enu(np.array((m.x, m.y, m.z)))}


def test_scalar_frame_flips_are_the_array_forms_bit_for_bit():
    """GIVEN 300 random steps (every message kind; components 0.0 and -0.0 among them)
    WHEN the encoder flips frames on Python floats and the decoder builds its vectors from the
    fields THEN the SITL's bytes are those of the array forms of comms.frames (the former code)
    and every decoded vector is theirs bit for bit (the sign of zero included)."""
    rng = random.Random(11)
    enc, ref = HilEncoder(1, TANGENT), _ArrayFlipEncoder(1, TANGENT)
    dec, raw = HilDecoder(TANGENT), MavStream(VEHICLE_RX_IDS)
    checked = 0
    for k in range(300):
        s = _sample(rng, k, gps=k % 4 == 0, leader=k % 3 == 0)
        s.imu.f_B, s.imu.w_B, s.imu.m_B = (_with_zeros(rng, s.imu.f_B),
                                           _with_zeros(rng, s.imu.w_B),
                                           _with_zeros(rng, s.imu.m_B))
        s.truth_w_B, s.truth_v_W = _with_zeros(rng, s.truth_w_B), _with_zeros(rng, s.truth_v_W)
        if s.gps is not None:
            s.gps.v_W = _with_zeros(rng, s.gps.v_W)
        if s.leader is not None:
            s.leader = tuple(_with_zeros(rng, x) for x in s.leader)
            s.obstacles = [(m, _with_zeros(rng, p)) for m, p in s.obstacles]
        data = enc.step(s, 50, 10.0)
        assert data == ref.step(s, 50, 10.0)
        for got, m in zip(dec.feed(data), raw.feed(data), strict=True):
            for name, want in _array_form_values(m).items():
                assert getattr(got, name).tobytes() == want.tobytes(), (m.get_type(), name)
                checked += 1
    assert checked > 300 * 5
