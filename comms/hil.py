"""The HIL link's MAVLink codec (PX4 simulator API): pure encode/decode, no sockets.

Codec apart from transport (STYLE.md 4): :class:`HilEncoder` / :class:`HilDecoder` turn the SITL's
samples (world ENU / body FLU, SI) into MAVLink 2 bytes and back; :mod:`sitl.server` and
:mod:`flightstack.vehicle` only move the bytes, :mod:`flightstack.replay` moves them in memory.
Every sign flip is :mod:`comms.frames`' (NED/FRD at the wire). docs/interfaces.md lists each
message, field, unit, frame and rate.

SITL -> vehicle, per lockstep step, in this order (HIL_SENSOR last: it triggers the vehicle's
step, so everything else of the step has arrived before it):
FOLLOW_TARGET and OBSTACLE_DISTANCE_3D (world rate), HIL_GPS (GPS rate), HIL_STATE_QUATERNION,
HIL_SENSOR. Vehicle -> SITL: HEARTBEAT once at connection, then HIL_ACTUATOR_CONTROLS answering
every HIL_SENSOR with the same ``time_usec``.

Fast path (``fast=True``, the default, both ends): the hot messages are packed and decoded by
:mod:`comms.mavfast` -- the same bytes and field values as pymavlink's (tests/test_hil_fastpath.py),
without pymavlink's message objects; ``fast=False`` goes through pymavlink for everything.
HIL_STATE_QUATERNION goes only to vehicles that read it (``HilEncoder(send_state=...)``,
:func:`vehicle_reads_state`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from comms.frames import (
    LocalTangent,
    accel_mg_from_a_B,
    deg_to_e7,
    e7_to_deg,
    euler_from_quat_NF,
    m_to_mm,
    mm_to_m,
    quat_NF_tuple,
    velocity_ned_cm_s,
)
from comms.mavfast import FastPacker
from comms.mavframe import MavStream
from comms.mavlink import mav
from flightstack.euler import rotation_matrix

#: HIL_SENSOR fields_updated bits: accel x/y/z (0-2), gyro (3-5), mag (6-8), abs_pressure (9),
#: pressure_alt (11), temperature (12). No airspeed sensor, so diff_pressure (10) is never set.
HIL_SENSOR_UPDATED = 0x1FF | (1 << 9) | (1 << 11) | (1 << 12)
#: HIL_ACTUATOR_CONTROLS flags bit: lockstep (MAVLink HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP).
LOCKSTEP_FLAG = 1
#: FOLLOW_TARGET est_capabilities bits: position, velocity, acceleration.
FOLLOW_CAPS = 1 | 2 | 4
#: Component ids: the SITL speaks as a simulator component, the vehicle as an autopilot.
SITL_COMPONENT = 51
AUTOPILOT_COMPONENT = mav.MAV_COMP_ID_AUTOPILOT1
TEMPERATURE_C = 20.0


def vehicle_reads_state(fw) -> bool:
    """True when a vehicle flying the scenario's ``[firmware]`` table ``fw`` reads
    HIL_STATE_QUATERNION: its attitude (``attitude = "truth"``) or its position and velocity
    (``estimator = "truth"``) come from it (``flightstack.firmware.Firmware.estimate``, the only
    reader of the decoded truth). Otherwise the SITL does not send it."""
    return fw.attitude == "truth" or fw.estimator == "truth"


def _floats(v) -> list[float]:
    """A vector's components as Python floats (the encoders' frame flips on scalars: a sign
    flip is exact, so the values are those of :mod:`comms.frames`' array forms)."""
    return np.asarray(v, dtype=float).tolist()


def _packer(msg_id: int, fast: bool):
    """``pack(link, *fields)``: the fast packer, or pymavlink's message class and ``pack``."""
    if fast:
        return FastPacker(msg_id).pack
    cls = mav.mavlink_map[msg_id]
    return lambda link, *fields: cls(*fields).pack(link)


class HilEncoder:
    """SITL side of vehicle ``vehicle_id``'s link: samples -> bytes.

    ``send_state``: HIL_STATE_QUATERNION in every step (False for a vehicle that does not read
    it, :func:`vehicle_reads_state`); ``fast``: the fast packers (byte-identical) or pymavlink.
    """

    def __init__(self, vehicle_id: int, tangent: LocalTangent, *, send_state: bool = True,
                 fast: bool = True) -> None:
        self.tangent = tangent
        self.mav = mav.MAVLink(None, srcSystem=vehicle_id + 1, srcComponent=SITL_COMPONENT)
        self.send_state = send_state
        self._sensor = _packer(mav.MAVLINK_MSG_ID_HIL_SENSOR, fast)
        self._gps = _packer(mav.MAVLINK_MSG_ID_HIL_GPS, fast)
        self._state = _packer(mav.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, fast)
        self._follow = _packer(mav.MAVLINK_MSG_ID_FOLLOW_TARGET, fast)
        self._obstacle = _packer(mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D, fast)

    def sensor(self, t_usec: int, imu) -> bytes:
        """HIL_SENSOR: accelerometer specific force and gyro in FRD, magnetometer, barometer."""
        # FLU -> FRD (comms.frames.flu_to_frd) on Python floats: y and z negated
        fx, fy, fz = _floats(imu.f_B)
        wx, wy, wz = _floats(imu.w_B)
        mx, my, mz = _floats(imu.m_B)
        return self._sensor(
            self.mav, t_usec, fx, -fy, -fz, wx, -wy, -wz, mx, -my, -mz, imu.pressure_hpa, 0.0,
            imu.pressure_alt_m + self.tangent.alt0_m, TEMPERATURE_C, HIL_SENSOR_UPDATED, 0)

    def gps(self, t_usec: int, fix, eph_cm: int) -> bytes:
        """HIL_GPS: 3-D fix, lat/lon degE7, alt mm AMSL, NED velocity cm/s."""
        lat, lon, alt = self.tangent.geodetic_from_W(fix.p_W)
        # ENU -> NED (comms.frames.enu_to_ned) on Python floats: v_N = (v_E[1], v_E[0], -v_E[2])
        ve, vn_m, _vu = _floats(fix.v_W)
        vn, ve_cm, vd = velocity_ned_cm_s(fix.v_W)   # int16, saturating
        speed = min(65535, int(round(100.0 * math.hypot(vn_m, ve))))
        cog = int(round(math.degrees(math.atan2(ve, vn_m)) % 360.0 * 100.0)) % 36000
        return self._gps(self.mav, t_usec, 3, deg_to_e7(lat), deg_to_e7(lon), m_to_mm(alt),
                         eph_cm, eph_cm, speed, vn, ve_cm, vd, cog, 16, 0, 0)

    def state(self, t_usec: int, s) -> bytes:
        """HIL_STATE_QUATERNION: ground truth (attitude FRD->NED, rates FRD, position, velocity)."""
        q = quat_NF_tuple(s.truth_Theta)
        wx, wy, wz = _floats(s.truth_w_B)
        lat, lon, alt = self.tangent.geodetic_from_W(s.truth_p_W)
        vx, vy, vz = velocity_ned_cm_s(s.truth_v_W)   # int16, saturating
        # kinematic acceleration in the body (FRD mG on the wire, as PX4's simulator sends it)
        ax, ay, az = accel_mg_from_a_B(rotation_matrix(s.truth_Theta).T @ s.truth_a_W)
        return self._state(self.mav, t_usec, list(q), wx, -wy, -wz, deg_to_e7(lat),
                           deg_to_e7(lon), m_to_mm(alt), vx, vy, vz, 0, 0, ax, ay, az)

    def follow_target(self, t_usec: int, p_t, v_t, a_t) -> bytes:
        """FOLLOW_TARGET: the leader's position (degE7, alt m), NED velocity and acceleration."""
        lat, lon, alt = self.tangent.geodetic_from_W(p_t)
        # ENU -> NED (comms.frames.enu_to_ned) on Python floats
        vx, vy, vz = _floats(v_t)
        ax, ay, az = _floats(a_t)
        return self._follow(self.mav, t_usec // 1000, FOLLOW_CAPS, deg_to_e7(lat),
                            deg_to_e7(lon), alt, [vy, vx, -vz], [ay, ax, -az],
                            [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0)

    def obstacle(self, t_usec: int, obstacle_id: int, p_o_W, range_m: float) -> bytes:
        """OBSTACLE_DISTANCE_3D: obstacle ``obstacle_id``'s centre in MAV_FRAME_LOCAL_NED (m)."""
        x, y, z = _floats(p_o_W)   # ENU -> NED: (y, x, -z)
        return self._obstacle(self.mav, t_usec // 1000, mav.MAV_DISTANCE_SENSOR_UNKNOWN,
                              mav.MAV_FRAME_LOCAL_NED, obstacle_id, y, x, -z, 0.0, range_m)

    def step(self, s, eph_cm: int, range_m: float) -> bytes:
        """All messages of one lockstep step for one vehicle, HIL_SENSOR last (and
        HIL_STATE_QUATERNION only with ``send_state``)."""
        parts = []
        if s.leader is not None:
            parts.append(self.follow_target(s.t_usec, *s.leader))
            for m, p_o_W in s.obstacles:
                parts.append(self.obstacle(s.t_usec, m, p_o_W, range_m))
        if s.gps is not None:
            parts.append(self.gps(s.t_usec, s.gps, eph_cm))
        if self.send_state:
            parts.append(self.state(s.t_usec, s))
        parts.append(self.sensor(s.t_usec, s.imu))
        return b"".join(parts)


# --------------------------------------------------------------------------------------------
# Decoded messages, in the paper's frames


@dataclass
class ImuMsg:
    t_usec: int
    f_B: np.ndarray
    w_B: np.ndarray
    m_B: np.ndarray
    pressure_alt_m: float


@dataclass
class GpsMsg:
    t_usec: int
    p_W: np.ndarray
    v_W: np.ndarray
    # the HIL_GPS fields as received (GPS_RAW_INT reports them to ground stations)
    fix_type: int = 0
    lat_e7: int = 0
    lon_e7: int = 0
    alt_mm: int = 0
    eph_cm: int = 65535
    epv_cm: int = 65535
    vel_cm_s: int = 65535
    cog_cdeg: int = 65535
    satellites: int = 255


@dataclass
class TruthMsg:
    t_usec: int
    Theta: np.ndarray
    w_B: np.ndarray
    p_W: np.ndarray
    v_W: np.ndarray


@dataclass
class LeaderMsg:
    t_s: float
    p_W: np.ndarray
    v_W: np.ndarray
    a_W: np.ndarray


@dataclass
class ObstacleMsg:
    t_s: float
    p_W: np.ndarray
    obstacle_id: int = 0


# --------------------------------------------------------------------------------------------
# What the vehicle accepts from the SITL (docs/interfaces.md, "Inbound fields")

#: Accelerometer full scale, m/s^2 per axis (16 g, the common MEMS IMU range).
ACCEL_MAX_MS2 = 16.0 * 9.80665
#: Gyro full scale, rad/s per axis (2000 deg/s).
GYRO_MAX_RADS = 35.0
#: Magnetometer full scale, gauss per axis (Earth's field is about 0.25-0.65 gauss).
MAG_MAX_GAUSS = 16.0
#: Barometric / GPS / leader altitude AMSL accepted, m.
ALT_MIN_M, ALT_MAX_M = -1000.0, 20000.0
#: Any decoded position beyond this from home, m (as the bus: ``busframe.P_MAX_M``).
P_MAX_M = 1.0e6
#: Any decoded velocity component beyond this, m/s; acceleration, m/s^2.
V_MAX_MS = 1.0e3
A_MAX_MS2 = 1.0e4
#: |quaternion| of HIL_STATE_QUATERNION within 1 +- this.
QUAT_NORM_TOL = 1.0e-2
#: A stamp more than this ahead of the last HIL_SENSOR's is a jump (us); simulated time starts
#: at 0 and ends before `T_MAX_US` (1e8 s, as the bus's t_s).
JUMP_MAX_US = 1_000_000
T_MAX_US = 100_000_000 * 1_000_000
#: What the vehicle decodes; any other message id is refused at the frame header.
VEHICLE_RX_IDS = (mav.MAVLINK_MSG_ID_HIL_SENSOR, mav.MAVLINK_MSG_ID_HIL_GPS,
                  mav.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, mav.MAVLINK_MSG_ID_FOLLOW_TARGET,
                  mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D)
#: What the SITL decodes.
SITL_RX_IDS = (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS)


def _finite_within(xs, bound: float) -> bool:
    """Every value finite and of magnitude at most ``bound`` (finite): NaN and the infinities
    fail the comparison itself, so one chained comparison per value (a loop, not a generator:
    it runs ~10 times per step on the vehicle)."""
    lo = -bound
    for x in xs:
        if not lo <= x <= bound:
            return False
    return True


def _sum_squares(xs) -> float:
    """``sum(c * c for c in xs)`` (the same additions from 0, in order) without the generator."""
    total = 0
    for c in xs:
        total += c * c
    return total


def _enu_from_ned(x: float, y: float, z: float) -> np.ndarray:
    """:func:`comms.frames.ned_to_enu` of one vector given as three floats: ``(y, x, -z)``."""
    return np.array((float(y), float(x), -float(z)))


def _flu_from_frd(x: float, y: float, z: float) -> np.ndarray:
    """:func:`comms.frames.frd_to_flu` of one vector given as three floats: ``(x, -y, -z)``."""
    return np.array((float(x), -float(y), -float(z)))


def _geodetic_ok(lat_e7: int, lon_e7: int) -> bool:
    return -900_000_000 <= lat_e7 <= 900_000_000 and -1_800_000_000 <= lon_e7 <= 1_800_000_000


class HilDecoder:
    """Vehicle side: bytes from the SITL -> decoded, checked messages.

    Framing (:class:`comms.mavframe.MavStream`): frames that do not verify are counted in
    ``bad``. Values: every field the firmware uses is checked; a message with a field outside
    its accepted range (docs/interfaces.md) is refused and counted in ``refused`` by
    ``"<MESSAGE>.<reason>"`` -- the firmware keeps the last accepted message of that kind. A
    HIL_SENSOR with a good stamp (after the last one, at most `JUMP_MAX_US` ahead) but a bad
    value is the step's trigger and cannot be dropped without stalling lockstep: it is stepped
    with the last accepted sensor values at its stamp (``held``); one before any accepted, or
    with a bad stamp, triggers no step.
    """

    def __init__(self, tangent: LocalTangent, *, fast: bool = True) -> None:
        self.tangent = tangent
        self.stream = MavStream(VEHICLE_RX_IDS, fast=fast)
        self.ignored = 0
        self.held = 0
        self.refused: dict[str, int] = {}
        self.last_imu: ImuMsg | None = None
        self._t_imu: int | None = None          # last accepted HIL_SENSOR stamp, us
        self._t_last: dict[str, int] = {}       # last accepted stamp per message kind

    @property
    def bad(self) -> int:
        return self.stream.bad

    def _refuse(self, what: str) -> None:
        self.refused[what] = self.refused.get(what, 0) + 1

    def _stamp_ok(self, kind: str, t_usec: int, strict: bool = True) -> bool:
        """After the last accepted ``kind`` (not before it for millisecond stamps, which a
        fast world rate may repeat: ``strict`` False), and within a jump of the last IMU."""
        if not 0 <= t_usec <= T_MAX_US:
            return False
        last = self._t_last.get(kind)
        if last is not None and (t_usec <= last if strict else t_usec < last):
            return False
        return self._t_imu is None or abs(t_usec - self._t_imu) <= JUMP_MAX_US

    def _position(self, lat_e7: int, lon_e7: int, alt_m: float) -> np.ndarray | None:
        """World position of a geodetic fix, or None when it is absurd."""
        if not (_geodetic_ok(lat_e7, lon_e7) and math.isfinite(alt_m)
                and ALT_MIN_M <= alt_m <= ALT_MAX_M):
            return None
        p_W = self.tangent.W_from_geodetic(e7_to_deg(lat_e7), e7_to_deg(lon_e7), alt_m)
        return p_W if _finite_within(p_W, P_MAX_M) else None

    def _imu(self, m) -> ImuMsg | None:
        t = m.time_usec
        last = self._t_imu
        if not (0 <= t <= T_MAX_US and (last is None or last < t <= last + JUMP_MAX_US)):
            self._refuse("HIL_SENSOR.time")
            return None
        f = (m.xacc, m.yacc, m.zacc)
        w = (m.xgyro, m.ygyro, m.zgyro)
        b = (m.xmag, m.ymag, m.zmag)
        alt = m.pressure_alt
        if not (_finite_within(f, ACCEL_MAX_MS2) and _finite_within(w, GYRO_MAX_RADS)
                and _finite_within(b, MAG_MAX_GAUSS) and math.isfinite(alt)
                and ALT_MIN_M <= alt <= ALT_MAX_M):
            self._refuse("HIL_SENSOR.value")
            if self.last_imu is None:
                return None
            self._t_imu = t
            self.held += 1
            h = self.last_imu
            return ImuMsg(t, h.f_B.copy(), h.w_B.copy(), h.m_B.copy(), h.pressure_alt_m)
        self._t_imu = t
        self.last_imu = ImuMsg(t, _flu_from_frd(*f), _flu_from_frd(*w), _flu_from_frd(*b),
                               alt - self.tangent.alt0_m)
        return self.last_imu

    def _gps(self, m) -> GpsMsg | None:
        if not self._stamp_ok("gps", m.time_usec):
            self._refuse("HIL_GPS.time")
            return None
        p_W = self._position(m.lat, m.lon, mm_to_m(m.alt))
        if m.fix_type < 3 or p_W is None:
            self._refuse("HIL_GPS.value")
            return None
        self._t_last["gps"] = m.time_usec
        v_W = _enu_from_ned(m.vn / 100.0, m.ve / 100.0, m.vd / 100.0)
        return GpsMsg(m.time_usec, p_W, v_W, m.fix_type, m.lat, m.lon, m.alt, m.eph, m.epv,
                      m.vel, m.cog, m.satellites_visible)

    def _truth(self, m) -> TruthMsg | None:
        if not self._stamp_ok("truth", m.time_usec):
            self._refuse("HIL_STATE_QUATERNION.time")
            return None
        q = m.attitude_quaternion
        rates = (m.rollspeed, m.pitchspeed, m.yawspeed)
        p_W = self._position(m.lat, m.lon, mm_to_m(m.alt))
        if not (_finite_within(q, 1.0 + QUAT_NORM_TOL) and _finite_within(rates, GYRO_MAX_RADS)
                and abs(math.sqrt(_sum_squares(q)) - 1.0) <= QUAT_NORM_TOL
                and p_W is not None):
            self._refuse("HIL_STATE_QUATERNION.value")
            return None
        self._t_last["truth"] = m.time_usec
        v_W = _enu_from_ned(m.vx / 100.0, m.vy / 100.0, m.vz / 100.0)
        Theta = euler_from_quat_NF(q)
        w_B = _flu_from_frd(*rates)
        return TruthMsg(m.time_usec, Theta, w_B, p_W, v_W)

    def _leader(self, m) -> LeaderMsg | None:
        if not self._stamp_ok("leader", m.timestamp * 1000, strict=False):
            self._refuse("FOLLOW_TARGET.time")
            return None
        p_W = self._position(m.lat, m.lon, m.alt)
        if p_W is None or not (_finite_within(m.vel, V_MAX_MS)
                               and _finite_within(m.acc, A_MAX_MS2)):
            self._refuse("FOLLOW_TARGET.value")
            return None
        self._t_last["leader"] = m.timestamp * 1000
        return LeaderMsg(m.timestamp / 1000.0, p_W, _enu_from_ned(*m.vel),
                         _enu_from_ned(*m.acc))

    def _obstacle(self, m) -> ObstacleMsg | None:
        kind = f"obstacle{m.obstacle_id}"
        if not self._stamp_ok(kind, m.time_boot_ms * 1000, strict=False):
            self._refuse("OBSTACLE_DISTANCE_3D.time")
            return None
        xyz = (m.x, m.y, m.z)
        if m.frame != mav.MAV_FRAME_LOCAL_NED or not _finite_within(xyz, P_MAX_M):
            self._refuse("OBSTACLE_DISTANCE_3D.value")
            return None
        self._t_last[kind] = m.time_boot_ms * 1000
        return ObstacleMsg(m.time_boot_ms / 1000.0, _enu_from_ned(*xyz), m.obstacle_id)

    def feed(self, data: bytes) -> list:
        """Parse ``data`` (any chunking); return the accepted messages in arrival order."""
        out = []
        for m in self.stream.feed(data):
            t = m.get_type()
            if t == "HIL_SENSOR":
                d = self._imu(m)
            elif t == "HIL_GPS":
                d = self._gps(m)
            elif t == "HIL_STATE_QUATERNION":
                d = self._truth(m)
            elif t == "FOLLOW_TARGET":
                d = self._leader(m)
            elif t == "OBSTACLE_DISTANCE_3D":
                d = self._obstacle(m)
            else:
                self.ignored += 1
                d = None
            if d is not None:
                out.append(d)
        return out

    def counters(self) -> dict:
        """What was refused (for ``vehicle_<i>.json``)."""
        return {"bad_frames": self.bad, "refused": dict(sorted(self.refused.items())),
                "imu_held": self.held, "ignored": self.ignored}


# --------------------------------------------------------------------------------------------
# Vehicle -> SITL


class ActuatorEncoder:
    """Vehicle side: HEARTBEAT and HIL_ACTUATOR_CONTROLS."""

    def __init__(self, vehicle_id: int, *, fast: bool = True) -> None:
        self.mav = mav.MAVLink(None, srcSystem=vehicle_id + 1, srcComponent=AUTOPILOT_COMPONENT)
        self._actuators = _packer(mav.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, fast)

    def heartbeat(self, armed: bool) -> bytes:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_HIL_ENABLED
        if armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        msg = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC,
                                            base, 0, mav.MAV_STATE_ACTIVE, 3)
        return msg.pack(self.mav)

    def actuators(self, t_usec: int, controls, armed: bool, lockstep: bool = True) -> bytes:
        """HIL_ACTUATOR_CONTROLS with ``controls`` (up to 16, motors 0..1) for ``t_usec``."""
        c = [0.0] * 16
        # an array's items as Python floats at once (iterating it makes numpy scalars)
        for j, x in enumerate(controls.tolist() if isinstance(controls, np.ndarray)
                              else controls):
            c[j] = float(x)
        mode = mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        flags = LOCKSTEP_FLAG if lockstep else 0
        mode |= mav.MAV_MODE_FLAG_HIL_ENABLED
        return self._actuators(self.mav, t_usec, c, mode, flags)


#: Motor outputs (controls 0..3) lie in [0, 1], the others in [-1, 1] (PX4's convention),
#: each within this of the bound (float rounding of a saturated speed; clipped on use).
CONTROL_TOL = 1.0e-3
#: HIL_ACTUATOR_CONTROLS flags: bit 0 (lockstep) is the only one MAVLink defines. ``mode`` is a
#: MAV_MODE_FLAG byte (every value is a flag set; only SAFETY_ARMED is read).
FLAG_BITS = LOCKSTEP_FLAG


@dataclass
class ActuatorMsg:
    t_usec: int
    controls: np.ndarray   # (16,) float32 values as float64
    armed: bool
    lockstep: bool
    valid: bool = True     # every field within its accepted range (see `actuators_valid`)


def actuators_valid(controls, flags: int) -> bool:
    """HIL_ACTUATOR_CONTROLS' fields within their accepted ranges (docs/interfaces.md)."""
    lo, hi = -CONTROL_TOL, 1.0 + CONTROL_TOL
    for c in controls[:4]:   # a loop, not a generator: it runs per answer on the SITL
        if not lo <= c <= hi:   # NaN fails the comparison itself, the infinities the bounds
            return False
    return _finite_within(controls[4:], hi) and flags & ~FLAG_BITS == 0


class ActuatorDecoder:
    """SITL side: bytes from a vehicle -> HEARTBEAT count and actuator messages.

    Frames that do not verify are counted in ``bad``; an answer with a field outside its range
    is returned with ``valid`` False and counted in ``refused`` (the SITL decides the fallback).
    """

    def __init__(self, *, fast: bool = True) -> None:
        self.stream = MavStream(SITL_RX_IDS, fast=fast)
        self.heartbeats = 0
        self.ignored = 0
        self.refused = 0

    @property
    def bad(self) -> int:
        return self.stream.bad

    def feed(self, data: bytes) -> list[ActuatorMsg]:
        out = []
        for m in self.stream.feed(data):
            t = m.get_type()
            if t == "HIL_ACTUATOR_CONTROLS":
                ok = actuators_valid(m.controls, m.flags)
                self.refused += not ok
                out.append(ActuatorMsg(m.time_usec, np.array(m.controls, dtype=float),
                                       bool(m.mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
                                       bool(m.flags & LOCKSTEP_FLAG), ok))
            elif t == "HEARTBEAT":
                self.heartbeats += 1
            else:
                self.ignored += 1
        return out


def hil_command_from_speed(omega, omega_min: float, omega_max: float) -> np.ndarray:
    """HIL motor command in [0, 1] from rotor speed: ``c = (w - w_min) / (w_max - w_min)``.

    The simulator's ESC model (linear in speed), not the output stage of
    :mod:`mixers.output` (thrust curve, idle spin) that the ground station sees.
    """
    return (np.asarray(omega, dtype=float) - omega_min) / (omega_max - omega_min)


def speed_from_hil_command(c, omega_min: float, omega_max: float) -> np.ndarray:
    """Inverse of :func:`hil_command_from_speed` (clipped to [0, 1])."""
    return omega_min + np.clip(np.asarray(c, dtype=float), 0.0, 1.0) * (omega_max - omega_min)


def hil_command_as_sent(omega, omega_min: float, omega_max: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The HIL motor command for rotor speed ``omega`` as the wire carries it, and the speed it
    means: ``(controls, omega_sent)``.

    ``controls`` is :func:`hil_command_from_speed` rounded to float32 (HIL_ACTUATOR_CONTROLS'
    field type), as float64; ``omega_sent`` is :func:`speed_from_hil_command` of it, the rotor
    speed the simulator's ESC model flies for that command (clipped to [0, 1] first).
    """
    controls = np.float32(hil_command_from_speed(omega, omega_min, omega_max)).astype(float)
    return controls, speed_from_hil_command(controls, omega_min, omega_max)
