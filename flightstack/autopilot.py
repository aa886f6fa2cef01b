"""The vehicle as a MAVLink autopilot for ground stations: telemetry, parameters, commands.

No I/O and no clock: :class:`Autopilot` turns the firmware's :class:`Snapshot` of one step and
the messages a ground station sent into the MAVLink messages to send back (pymavlink message
objects; :class:`comms.gcs.GcsLink` packs and moves them). Time is simulated time from the HIL
link, so streams, and hence a lockstep flight's .tlog contents, do not depend on machine load.

Identity: sysid ``i + 1``, component 1 (MAV_COMP_ID_AUTOPILOT1), MAV_TYPE_QUADROTOR,
MAV_AUTOPILOT_GENERIC. Modes (HEARTBEAT ``custom_mode``): :class:`Mode`. Parameters:
:mod:`flightstack.params` (docs/parameters.md). Messages, rates and commands: docs/interfaces.md,
"Ground-station link".
"""

from __future__ import annotations

import enum
import math
import os
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from comms.frames import (  # noqa: E402
    LocalTangent,
    deg_to_e7,
    enu_to_ned,
    flu_to_frd,
    heading_cdeg_from_psi,
    m_to_mm,
    mavlink_rpy_from_euler,
    quat_NF_from_euler,
    velocity_ned_cm_s,
)


class Mode(enum.IntEnum):
    """Flight modes (HEARTBEAT custom_mode; MAV_CMD_DO_SET_MODE param2)."""

    HOLD = 1        # hold the slot the vehicle had when entering the mode
    FORMATION = 2   # the paper's formation tracking behind the leader
    LAND = 3        # descend at LAND_SPEED from the current slot, disarm on the ground
    TAKEOFF = 4     # climb to the commanded altitude above the current slot, then HOLD


#: Default stream intervals, us (MAV_CMD_SET_MESSAGE_INTERVAL changes them; -1 = off).
DEFAULT_INTERVALS_US = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    mav.MAVLINK_MSG_ID_ATTITUDE: 100_000,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 100_000,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100_000,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 200_000,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 5_000_000,
    mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 100_000,
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 100_000,
}

#: SYS_STATUS sensor bits this vehicle has (present and enabled); health is judged per sample.
_S = mav
SENSORS_PRESENT = (_S.MAV_SYS_STATUS_SENSOR_3D_GYRO | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | _S.MAV_SYS_STATUS_SENSOR_3D_MAG | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | _S.MAV_SYS_STATUS_SENSOR_GPS | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                   | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                   | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
#: A sensor is healthy when its last sample is at most this old (simulated s).
IMU_STALE_S = 0.05
GPS_STALE_S = 1.0
#: An avoidance on/off change is reported once it has held this long (simulated s).
FIELD_DEBOUNCE_S = 0.5
FTP_NAK = 129
FTP_ERR_FAIL = 1


@dataclass
class Snapshot:
    """What the firmware knows after one step (paper frames, SI)."""

    t_usec: int
    Theta: np.ndarray
    w_B: np.ndarray
    p_W: np.ndarray
    v_W: np.ndarray
    out_norm: np.ndarray      # output stage, normalised (ACTUATOR_OUTPUT_STATUS)
    pwm_us: np.ndarray        # output stage, microseconds (SERVO_OUTPUT_RAW)
    last_imu_s: float
    last_gps_s: float
    load: float               # compute time / loop period
    in_field: bool
    saturated: bool
    formation_error_m: float  # own estimate of ||X_i - X_t - h_i||
    valid: bool = True


@dataclass
class Autopilot:
    """Arming, mode, parameters, commands and telemetry streams of vehicle ``vehicle_id``."""

    vehicle_id: int
    params: object                      # flightstack.params.ParamTable
    tangent: LocalTangent
    armed: bool = False
    mode: Mode = Mode.FORMATION
    intervals_us: dict = field(default_factory=lambda: dict(DEFAULT_INTERVALS_US))
    next_due_us: dict = field(default_factory=dict)
    texts: list = field(default_factory=list)
    events: list = field(default_factory=list)   # (t_s, text) for the vehicle's log
    _param_stream: list = field(default_factory=list)
    _in_field: bool = False
    _formed: bool = False
    _formed_since: float | None = None
    _sat_text_s: float = -1e9
    _field_since: float | None = None
    _requested: list = field(default_factory=list)   # REQUEST_MESSAGE ids, sent next step

    def __post_init__(self) -> None:
        self.mav = mav.MAVLink(None, srcSystem=self.vehicle_id + 1,
                               srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)

    # ---------------------------------------------------------------------------------------
    def say(self, t_s: float, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT (<= 50 characters on the wire) and log the event."""
        self.texts.append((severity, text[:50]))
        self.events.append((round(t_s, 4), text))

    def set_armed(self, t_s: float, armed: bool, why: str) -> None:
        if armed != self.armed:
            self.armed = armed
            self.say(t_s, f"{'armed' if armed else 'disarmed'} ({why})",
                     mav.MAV_SEVERITY_NOTICE)

    def set_mode(self, t_s: float, mode: Mode) -> None:
        if mode != self.mode:
            self.mode = mode
            self.say(t_s, f"mode {mode.name}", mav.MAV_SEVERITY_NOTICE)

    # ---------------------------------------------------------------------------------------
    def handle(self, m, t_s: float) -> list:
        """React to one message from a ground station; return the replies."""
        typ = m.get_type()
        me = self.vehicle_id + 1
        if typ == "PARAM_REQUEST_LIST":
            if m.target_system in (me, 0):
                self._param_stream = list(range(self.params.count))
            return []
        if typ == "PARAM_REQUEST_READ":
            if m.target_system not in (me, 0):
                return []
            if m.param_index >= 0:
                if m.param_index >= self.params.count:
                    return []
                return [self._param_value(m.param_index)]
            name = _param_id(m.param_id)
            try:
                return [self._param_value(self.params.index(name))]
            except KeyError:
                return []
        if typ == "PARAM_SET":
            if m.target_system not in (me, 0):
                return []
            name = _param_id(m.param_id)
            try:
                idx = self.params.index(name)
            except KeyError:
                self.say(t_s, f"PARAM_SET {name}: unknown parameter", mav.MAV_SEVERITY_WARNING)
                return []
            ok, reason = self.params.set(name, float(m.param_value))
            if ok:
                self.say(t_s, f"{name} = {self.params.get(name):g}")
            else:
                why = reason[len(name) + 2:] if reason.startswith(name + ": ") else reason
                self.say(t_s, f"{name} refused: {why}", mav.MAV_SEVERITY_WARNING)
            return [self._param_value(idx)]   # the value in force (old one when refused)
        if typ == "COMMAND_LONG":
            if m.target_system not in (me, 0):
                return []
            result = self._command(m, t_s)
            return [mav.MAVLink_command_ack_message(m.command, result, 0, 0, m.target_system,
                                                    m.target_component)]
        if typ == "SET_MODE":
            if m.target_system in (me, 0) and m.custom_mode in Mode._value2member_map_:
                self.set_mode(t_s, Mode(m.custom_mode))
            return []
        if typ == "FILE_TRANSFER_PROTOCOL":
            # MAVFTP is not offered: NAK every request at once so the GCS falls back to PARAM_*
            p = bytearray(m.payload)
            seq, session, opcode = p[0] | (p[1] << 8), p[2], p[3]
            reply = bytearray(251)
            reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
            reply[2] = session
            reply[3] = FTP_NAK
            reply[4] = 1          # size of data
            reply[5] = opcode     # req_opcode
            reply[12] = FTP_ERR_FAIL
            return [mav.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(),
                                                               m.get_srcComponent(),
                                                               list(reply))]
        return []

    def _command(self, m, t_s: float) -> int:
        c = m.command
        A = mav
        if c == A.MAV_CMD_COMPONENT_ARM_DISARM:
            self.set_armed(t_s, m.param1 > 0.5, "ground station")
            return A.MAV_RESULT_ACCEPTED
        if c == A.MAV_CMD_DO_SET_MODE:
            custom = int(round(m.param2))
            if custom not in Mode._value2member_map_:
                return A.MAV_RESULT_DENIED
            self.set_mode(t_s, Mode(custom))
            return A.MAV_RESULT_ACCEPTED
        if c == A.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return A.MAV_RESULT_DENIED
            self.takeoff_alt_m = float(m.param7) if math.isfinite(m.param7) else 2.0
            self.set_mode(t_s, Mode.TAKEOFF)
            return A.MAV_RESULT_ACCEPTED
        if c == A.MAV_CMD_NAV_LAND:
            self.set_mode(t_s, Mode.LAND)
            return A.MAV_RESULT_ACCEPTED
        if c == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(m.param1)
            interval = int(m.param2)
            if msg_id not in DEFAULT_INTERVALS_US:
                return A.MAV_RESULT_UNSUPPORTED
            self.intervals_us[msg_id] = (DEFAULT_INTERVALS_US[msg_id] if interval == 0
                                         else interval)
            self.next_due_us.pop(msg_id, None)
            return A.MAV_RESULT_ACCEPTED
        if c == A.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(m.param1)
            if msg_id in DEFAULT_INTERVALS_US or msg_id == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._requested.append(msg_id)
                return A.MAV_RESULT_ACCEPTED
            return A.MAV_RESULT_UNSUPPORTED
        if c == A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._requested.append(A.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return A.MAV_RESULT_ACCEPTED
        return A.MAV_RESULT_UNSUPPORTED

    def _param_value(self, idx: int):
        name, value = self.params.by_index(idx)
        return mav.MAVLink_param_value_message(name.encode(), float(value),
                                               mav.MAV_PARAM_TYPE_REAL32, self.params.count,
                                               idx)

    # ---------------------------------------------------------------------------------------
    def watch(self, s: Snapshot) -> None:
        """Events worth a STATUSTEXT, from one step's snapshot."""
        t = s.t_usec * 1e-6
        # avoidance on/off, reported once the state has held for FIELD_DEBOUNCE_S
        if s.in_field != self._in_field:
            if self._field_since is None:
                self._field_since = t
            elif t - self._field_since >= FIELD_DEBOUNCE_S:
                self._in_field = s.in_field
                self._field_since = None
                self.say(t, "avoidance active (APF field)" if s.in_field else "avoidance ended")
        else:
            self._field_since = None
        if self.armed and s.saturated and t - self._sat_text_s > 5.0:
            self.say(t, "rotor saturation", mav.MAV_SEVERITY_WARNING)
            self._sat_text_s = t
        if not s.valid:
            self.say(t, "fault: non-finite command, motors held", mav.MAV_SEVERITY_CRITICAL)
        if self.mode == Mode.FORMATION and s.formation_error_m < 0.1:
            if self._formed_since is None:
                self._formed_since = t
            if not self._formed and t - self._formed_since >= 1.0:
                self._formed = True
                self.say(t, "formation reached (< 0.1 m for 1 s)")
        else:
            self._formed_since = None

    def telemetry(self, s: Snapshot) -> list:
        """Messages due at this step (their rates in simulated time), requested ones, texts."""
        out = []
        t_us = s.t_usec
        todo = list(self._requested)
        self._requested.clear()
        for msg_id, interval in self.intervals_us.items():
            if interval < 0:
                continue
            due = self.next_due_us.get(msg_id, t_us)
            if t_us >= due:
                todo.append(msg_id)
                self.next_due_us[msg_id] = t_us + interval
        for msg_id in todo:
            out.append(self._build(msg_id, s))
        while self.texts:
            sev, text = self.texts.pop(0)
            out.append(mav.MAVLink_statustext_message(sev, text.encode(), 0, 0))
        for _ in range(min(len(self._param_stream), 20)):   # 20 PARAM_VALUE per step at most
            out.append(self._param_value(self._param_stream.pop(0)))
        return out

    def _build(self, msg_id: int, s: Snapshot):
        A = mav
        t_ms = (s.t_usec // 1000) & 0xFFFFFFFF
        if msg_id == A.MAVLINK_MSG_ID_HEARTBEAT:
            base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | A.MAV_MODE_FLAG_HIL_ENABLED
            if self.armed:
                base |= A.MAV_MODE_FLAG_SAFETY_ARMED
            status = A.MAV_STATE_ACTIVE if self.armed else A.MAV_STATE_STANDBY
            return A.MAVLink_heartbeat_message(A.MAV_TYPE_QUADROTOR, A.MAV_AUTOPILOT_GENERIC,
                                               base, int(self.mode), status, 3)
        if msg_id == A.MAVLINK_MSG_ID_SYS_STATUS:
            t = s.t_usec * 1e-6
            imu_ok = t - s.last_imu_s <= IMU_STALE_S
            gps_ok = t - s.last_gps_s <= GPS_STALE_S
            health = 0
            if imu_ok:
                health |= (A.MAV_SYS_STATUS_SENSOR_3D_GYRO | A.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                           | A.MAV_SYS_STATUS_SENSOR_3D_MAG
                           | A.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE)
            if gps_ok:
                health |= A.MAV_SYS_STATUS_SENSOR_GPS
            if s.valid:
                health |= (A.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                           | A.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                           | A.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                           | A.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                           | A.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
            load = int(min(1000, max(0, round(1000 * s.load))))
            return A.MAVLink_sys_status_message(SENSORS_PRESENT, SENSORS_PRESENT, health, load,
                                                65535, -1, -1, 0, 0, 0, 0, 0, 0)
        if msg_id == A.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch, yaw = mavlink_rpy_from_euler(s.Theta)
            w_F = flu_to_frd(s.w_B)
            return A.MAVLink_attitude_message(t_ms, roll, pitch, yaw, w_F[0], w_F[1], w_F[2])
        if msg_id == A.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = quat_NF_from_euler(s.Theta)
            w_F = flu_to_frd(s.w_B)
            return A.MAVLink_attitude_quaternion_message(t_ms, q[0], q[1], q[2], q[3], w_F[0],
                                                         w_F[1], w_F[2], [0.0] * 4)
        if msg_id == A.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p_N = enu_to_ned(s.p_W)
            v_N = enu_to_ned(s.v_W)
            return A.MAVLink_local_position_ned_message(t_ms, p_N[0], p_N[1], p_N[2], v_N[0],
                                                        v_N[1], v_N[2])
        if msg_id == A.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self.tangent.geodetic_from_W(s.p_W)
            vn, ve, vd = velocity_ned_cm_s(s.v_W)
            return A.MAVLink_global_position_int_message(
                t_ms, deg_to_e7(lat), deg_to_e7(lon), m_to_mm(alt), m_to_mm(float(s.p_W[2])),
                vn, ve, vd, heading_cdeg_from_psi(float(s.Theta[2])))
        if msg_id == A.MAVLINK_MSG_ID_HOME_POSITION:
            tg = self.tangent
            return A.MAVLink_home_position_message(
                deg_to_e7(tg.lat0_deg), deg_to_e7(tg.lon0_deg), m_to_mm(tg.alt0_m), 0.0, 0.0,
                0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.t_usec)
        if msg_id == A.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            pwm = [int(round(float(x))) for x in s.pwm_us] + [0] * (16 - len(s.pwm_us))
            return A.MAVLink_servo_output_raw_message(s.t_usec & 0xFFFFFFFF, 0, *pwm)
        if msg_id == A.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS:
            n = len(s.out_norm)
            vals = [float(x) for x in s.out_norm] + [0.0] * (32 - n)
            return A.MAVLink_actuator_output_status_message(s.t_usec, (1 << n) - 1, vals)
        if msg_id == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = A.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | A.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            return A.MAVLink_autopilot_version_message(caps, 0, 0, 0, 0, [0] * 8, [0] * 8,
                                                       [0] * 8, 0, 0, self.vehicle_id + 1,
                                                       [0] * 18)
        raise ValueError(f"no builder for message id {msg_id}")

    def pack(self, msgs: list) -> list[bytes]:
        return [m.pack(self.mav) for m in msgs]


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0].strip()
