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
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
# ardupilotmega includes common and adds OBSTACLE_DISTANCE_3D (id 11037)
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402 - after MAVLINK20

from comms.frames import (  # noqa: E402
    LocalTangent,
    accel_mg_from_a_B,
    deg_to_e7,
    e7_to_deg,
    enu_to_ned,
    euler_from_quat_NF,
    flu_to_frd,
    frd_to_flu,
    m_to_mm,
    mm_to_m,
    ned_to_enu,
    quat_NF_from_euler,
    velocity_ned_cm_s,
)
from flightstack.euler import rotation_matrix  # noqa: E402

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


class HilEncoder:
    """SITL side of vehicle ``vehicle_id``'s link: samples -> bytes."""

    def __init__(self, vehicle_id: int, tangent: LocalTangent) -> None:
        self.tangent = tangent
        self.mav = mav.MAVLink(None, srcSystem=vehicle_id + 1, srcComponent=SITL_COMPONENT)

    def sensor(self, t_usec: int, imu) -> bytes:
        """HIL_SENSOR: accelerometer specific force and gyro in FRD, magnetometer, barometer."""
        f_F = flu_to_frd(imu.f_B)
        w_F = flu_to_frd(imu.w_B)
        m_F = flu_to_frd(imu.m_B)
        msg = mav.MAVLink_hil_sensor_message(
            t_usec, f_F[0], f_F[1], f_F[2], w_F[0], w_F[1], w_F[2], m_F[0], m_F[1], m_F[2],
            imu.pressure_hpa, 0.0, imu.pressure_alt_m + self.tangent.alt0_m, TEMPERATURE_C,
            HIL_SENSOR_UPDATED, 0)
        return msg.pack(self.mav)

    def gps(self, t_usec: int, fix, eph_cm: int) -> bytes:
        """HIL_GPS: 3-D fix, lat/lon degE7, alt mm AMSL, NED velocity cm/s."""
        lat, lon, alt = self.tangent.geodetic_from_W(fix.p_W)
        v_N = enu_to_ned(fix.v_W)
        vn, ve, vd = velocity_ned_cm_s(fix.v_W)   # int16, saturating
        speed = min(65535, int(round(100.0 * math.hypot(v_N[0], v_N[1]))))
        cog = int(round(math.degrees(math.atan2(v_N[1], v_N[0])) % 360.0 * 100.0)) % 36000
        msg = mav.MAVLink_hil_gps_message(
            t_usec, 3, deg_to_e7(lat), deg_to_e7(lon), m_to_mm(alt), eph_cm, eph_cm,
            speed, vn, ve, vd, cog, 16, 0, 0)
        return msg.pack(self.mav)

    def state(self, t_usec: int, s) -> bytes:
        """HIL_STATE_QUATERNION: ground truth (attitude FRD->NED, rates FRD, position, velocity)."""
        q = quat_NF_from_euler(s.truth_Theta)
        w_F = flu_to_frd(s.truth_w_B)
        lat, lon, alt = self.tangent.geodetic_from_W(s.truth_p_W)
        vx, vy, vz = velocity_ned_cm_s(s.truth_v_W)   # int16, saturating
        # kinematic acceleration in the body (FRD mG on the wire, as PX4's simulator sends it)
        ax, ay, az = accel_mg_from_a_B(rotation_matrix(s.truth_Theta).T @ s.truth_a_W)
        msg = mav.MAVLink_hil_state_quaternion_message(
            t_usec, [float(c) for c in q], w_F[0], w_F[1], w_F[2], deg_to_e7(lat),
            deg_to_e7(lon), m_to_mm(alt), vx, vy, vz, 0, 0, ax, ay, az)
        return msg.pack(self.mav)

    def follow_target(self, t_usec: int, p_t, v_t, a_t) -> bytes:
        """FOLLOW_TARGET: the leader's position (degE7, alt m), NED velocity and acceleration."""
        lat, lon, alt = self.tangent.geodetic_from_W(p_t)
        v_N = enu_to_ned(v_t)
        a_N = enu_to_ned(a_t)
        msg = mav.MAVLink_follow_target_message(
            t_usec // 1000, FOLLOW_CAPS, deg_to_e7(lat), deg_to_e7(lon), alt,
            [float(c) for c in v_N], [float(c) for c in a_N], [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0)
        return msg.pack(self.mav)

    def obstacle(self, t_usec: int, obstacle_id: int, p_o_W, range_m: float) -> bytes:
        """OBSTACLE_DISTANCE_3D: obstacle ``obstacle_id``'s centre in MAV_FRAME_LOCAL_NED (m)."""
        p_N = enu_to_ned(p_o_W)
        msg = mav.MAVLink_obstacle_distance_3d_message(
            t_usec // 1000, mav.MAV_DISTANCE_SENSOR_UNKNOWN, mav.MAV_FRAME_LOCAL_NED,
            obstacle_id, p_N[0], p_N[1], p_N[2], 0.0, range_m)
        return msg.pack(self.mav)

    def step(self, s, eph_cm: int, range_m: float) -> bytes:
        """All messages of one lockstep step for one vehicle, HIL_SENSOR last."""
        parts = []
        if s.leader is not None:
            parts.append(self.follow_target(s.t_usec, *s.leader))
            for m, p_o_W in s.obstacles:
                parts.append(self.obstacle(s.t_usec, m, p_o_W, range_m))
        if s.gps is not None:
            parts.append(self.gps(s.t_usec, s.gps, eph_cm))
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


class HilDecoder:
    """Vehicle side: bytes from the SITL -> decoded messages. Malformed packets are counted."""

    def __init__(self, tangent: LocalTangent) -> None:
        self.tangent = tangent
        self.mav = mav.MAVLink(None)
        self.mav.robust_parsing = True
        self.bad = 0
        self.ignored = 0

    def feed(self, data: bytes) -> list:
        """Parse ``data`` (any chunking); return the decoded messages in arrival order."""
        out = []
        msgs = self.mav.parse_buffer(data) or []
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.bad += 1
            elif t == "HIL_SENSOR":
                out.append(ImuMsg(m.time_usec,
                                  frd_to_flu(np.array([m.xacc, m.yacc, m.zacc])),
                                  frd_to_flu(np.array([m.xgyro, m.ygyro, m.zgyro])),
                                  frd_to_flu(np.array([m.xmag, m.ymag, m.zmag])),
                                  m.pressure_alt - self.tangent.alt0_m))
            elif t == "HIL_GPS":
                p_W = self.tangent.W_from_geodetic(e7_to_deg(m.lat), e7_to_deg(m.lon),
                                                   mm_to_m(m.alt))
                v_W = ned_to_enu(np.array([m.vn, m.ve, m.vd]) / 100.0)
                out.append(GpsMsg(m.time_usec, p_W, v_W))
            elif t == "HIL_STATE_QUATERNION":
                p_W = self.tangent.W_from_geodetic(e7_to_deg(m.lat), e7_to_deg(m.lon),
                                                   mm_to_m(m.alt))
                v_W = ned_to_enu(np.array([m.vx, m.vy, m.vz]) / 100.0)
                Theta = euler_from_quat_NF(np.array(m.attitude_quaternion))
                w_B = frd_to_flu(np.array([m.rollspeed, m.pitchspeed, m.yawspeed]))
                out.append(TruthMsg(m.time_usec, Theta, w_B, p_W, v_W))
            elif t == "FOLLOW_TARGET":
                p_W = self.tangent.W_from_geodetic(e7_to_deg(m.lat), e7_to_deg(m.lon), m.alt)
                out.append(LeaderMsg(m.timestamp / 1000.0, p_W, ned_to_enu(np.array(m.vel)),
                                     ned_to_enu(np.array(m.acc))))
            elif t == "OBSTACLE_DISTANCE_3D":
                out.append(ObstacleMsg(m.time_boot_ms / 1000.0,
                                       ned_to_enu(np.array([m.x, m.y, m.z])), m.obstacle_id))
            else:
                self.ignored += 1
        return out


# --------------------------------------------------------------------------------------------
# Vehicle -> SITL


class ActuatorEncoder:
    """Vehicle side: HEARTBEAT and HIL_ACTUATOR_CONTROLS."""

    def __init__(self, vehicle_id: int) -> None:
        self.mav = mav.MAVLink(None, srcSystem=vehicle_id + 1, srcComponent=AUTOPILOT_COMPONENT)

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
        for j, x in enumerate(controls):
            c[j] = float(x)
        mode = mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        flags = LOCKSTEP_FLAG if lockstep else 0
        mode |= mav.MAV_MODE_FLAG_HIL_ENABLED
        msg = mav.MAVLink_hil_actuator_controls_message(t_usec, c, mode, flags)
        return msg.pack(self.mav)


@dataclass
class ActuatorMsg:
    t_usec: int
    controls: np.ndarray   # (16,) float32 values as float64
    armed: bool
    lockstep: bool


class ActuatorDecoder:
    """SITL side: bytes from a vehicle -> HEARTBEAT flag and actuator messages."""

    def __init__(self) -> None:
        self.mav = mav.MAVLink(None)
        self.mav.robust_parsing = True
        self.bad = 0
        self.heartbeats = 0
        self.ignored = 0

    def feed(self, data: bytes) -> list[ActuatorMsg]:
        out = []
        for m in self.mav.parse_buffer(data) or []:
            t = m.get_type()
            if t == "HIL_ACTUATOR_CONTROLS":
                out.append(ActuatorMsg(m.time_usec, np.array(m.controls, dtype=float),
                                       bool(m.mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
                                       bool(m.flags & LOCKSTEP_FLAG)))
            elif t == "HEARTBEAT":
                self.heartbeats += 1
            elif t == "BAD_DATA":
                self.bad += 1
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
