"""The vehicle as a MAVLink autopilot for ground stations: telemetry, parameters, commands.

No I/O and no clock: :class:`Autopilot` turns the firmware's :class:`Snapshot` of one step and
the messages a ground station sent into the MAVLink messages to send back (pymavlink message
objects; :class:`comms.gcs.GcsLink` packs and moves them). Time is simulated time from the HIL
link, so streams, and hence a lockstep flight's .tlog contents, do not depend on machine load.

Identity: sysid ``i + 1``, component 1 (MAV_COMP_ID_AUTOPILOT1), MAV_TYPE_QUADROTOR,
MAV_AUTOPILOT_PX4. Modes: :class:`Mode`, on the wire in PX4's custom_mode encoding
(:data:`PX4_MODES`) so MAVSDK, MAVProxy and QGroundControl name them. Every field a ground
station sends is checked before use; a refused command is ACKed DENIED / TEMPORARILY_REJECTED /
UNSUPPORTED to its sender and counted (:attr:`Autopilot.counters`). The HEARTBEAT is paced by a
wall clock the I/O layer passes in (``wall_s``), since this module reads no clock. Parameters:
:mod:`flightstack.params` (docs/parameters.md). Messages, rates and commands: docs/interfaces.md,
"Ground-station link".
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from comms.frames import (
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
from comms.mavlink import mav
from flightstack.chunklog import BoundedEvents


class Mode(enum.IntEnum):
    """Flight modes (the firmware's; on the wire PX4's custom_mode, :data:`PX4_MODES`)."""

    HOLD = 1        # hold the slot the vehicle had when entering the mode
    FORMATION = 2   # the paper's formation tracking behind the leader
    LAND = 3        # descend at LAND_SPEED from the current slot, disarm on the ground
    TAKEOFF = 4     # climb to the commanded altitude above the current slot, then HOLD
    POSCTL = 5      # on the ground, rotors idle when armed: waits for TAKEOFF or FORMATION


#: PX4 custom_mode encoding (px4_custom_mode.h; pymavlink mavutil.interpret_px4_mode): main mode
#: in bits 16-23, sub mode in bits 24-31.
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_LAND = 6
#: Mode -> (PX4 main mode, sub mode), as MAVSDK, MAVProxy and QGroundControl name them:
#: POSCTL "POSCTL"/"Position", HOLD AUTO.LOITER "LOITER"/"Hold", TAKEOFF AUTO.TAKEOFF, LAND
#: AUTO.LAND, FORMATION OFFBOARD (the swarm law takes its setpoints from outside the vehicle:
#: the leader and the neighbours).
PX4_MODES = {
    Mode.POSCTL: (PX4_MAIN_POSCTL, 0),
    Mode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    Mode.LAND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
    Mode.FORMATION: (PX4_MAIN_OFFBOARD, 0),
}
_MODE_OF_PX4 = {v: k for k, v in PX4_MODES.items()}


def px4_custom_mode(mode: Mode) -> int:
    """HEARTBEAT custom_mode of ``mode`` (PX4 encoding)."""
    main, sub = PX4_MODES[mode]
    return (main << 16) | (sub << 24)


def mode_from_px4(main: int, sub: int) -> Mode | None:
    """The mode a PX4 (main, sub) pair names, or None when this vehicle has no such mode."""
    return _MODE_OF_PX4.get((main, sub))


#: Default stream intervals, us (MAV_CMD_SET_MESSAGE_INTERVAL changes them; -1 = off).
#: HEARTBEAT's counts wall-clock time when the vehicle loop gives it (``wall_s``), the others
#: simulated time.
DEFAULT_INTERVALS_US = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1_000_000,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: 1_000_000,
    mav.MAVLINK_MSG_ID_ATTITUDE: 100_000,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 100_000,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100_000,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 200_000,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 5_000_000,
    mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 100_000,
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 100_000,
}
#: Messages REQUEST_MESSAGE sends once (besides every streamed one).
ON_REQUEST = (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)
#: SET_MESSAGE_INTERVAL param2 range (us) besides -1 (off) and 0 (default): 1 us .. 100 s.
INTERVAL_MAX_US = 100_000_000

#: SYS_STATUS sensor bits this vehicle has (present and enabled); health is judged per sample.
_S = mav
SENSORS_PRESENT = (_S.MAV_SYS_STATUS_SENSOR_3D_GYRO | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | _S.MAV_SYS_STATUS_SENSOR_3D_MAG | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | _S.MAV_SYS_STATUS_SENSOR_GPS | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                   | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                   | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                   | _S.MAV_SYS_STATUS_PREARM_CHECK)
#: A sensor is healthy when its last sample is at most this old (simulated s).
IMU_STALE_S = 0.05
GPS_STALE_S = 1.0
#: An avoidance on/off change is reported once it has held this long (simulated s).
FIELD_DEBOUNCE_S = 0.5
FTP_NAK = 129
FTP_ERR_FAIL = 1
#: On the ground: the estimate is below this height (m, above z = 0) and |v_z| below this (m/s).
ON_GROUND_Z_M = 0.15
ON_GROUND_VZ_M_S = 0.3
#: NAV_TAKEOFF altitude above home (z = 0), m: accepted range; NaN = MIS_TAKEOFF_ALT.
TAKEOFF_ALT_MIN_M = 0.5
TAKEOFF_ALT_MAX_M = 50.0
#: MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming past the checks / disarming in the air.
FORCE_MAGIC = 21196.0
#: A retransmitted command (confirmation > 0, same sender, command and params) within this
#: window (s; wall clock when the vehicle loop gives it, else simulated) is ACKed again with the
#: first result, not executed again.
RETRY_WINDOW_S = 3.0
#: the event log keeps its first and its last this many events (counts stay exact: a ground
#: station's flood of refused frames must not grow the vehicle's memory)
EVENTS_KEPT = 100
#: STATUSTEXTs queued for the next telemetry step at most (the oldest dropped, counted)
TEXTS_QUEUED = 32
#: Commands that may come as COMMAND_INT (their params 5-7 are x, y, z there).
_COMMAND_INT_OK = {mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE,
                   mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND,
                   mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_MESSAGE_INTERVAL,
                   mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES}
#: COMMAND_INT frames whose z is an altitude above home (NAV_TAKEOFF).
_RELATIVE_ALT_FRAMES = {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
#: What AUTOPILOT_VERSION advertises: only what the vehicle does (no MAVFTP, no missions).
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)


class RefusedError(Exception):
    """A ground-station command refused: ``result`` is the MAV_RESULT to ACK with."""

    def __init__(self, result: int, reason: str) -> None:
        super().__init__(reason)
        self.result = result
        self.reason = reason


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
    gps: object | None = None        # the last comms.hil.GpsMsg (GPS_RAW_INT), None before one
    peers_missing: int = 0           # bus neighbours missing at the last position step


@dataclass
class _Cmd:
    """COMMAND_LONG or COMMAND_INT, one view: params 1-7 (COMMAND_INT: 5, 6, 7 = x, y, z)."""

    command: int
    p: tuple
    confirmation: int
    frame: int | None     # COMMAND_INT only
    src: tuple[int, int]


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _whole(x: float, lo: int, hi: int, what: str) -> int:
    """``x`` as an int when it is a whole number in [lo, hi]; else refused (DENIED)."""
    if not math.isfinite(x) or x != math.floor(x) or not lo <= x <= hi:
        raise RefusedError(mav.MAV_RESULT_DENIED, f"{what} must be a whole number in [{lo}, {hi}]")
    return int(x)


@dataclass
class Autopilot:
    """Arming, mode, parameters, commands and telemetry streams of vehicle ``vehicle_id``."""

    vehicle_id: int
    params: object                      # flightstack.paramtable.ParamTable
    tangent: LocalTangent
    armed: bool = False
    mode: Mode = Mode.FORMATION
    intervals_us: dict = field(default_factory=lambda: dict(DEFAULT_INTERVALS_US))
    next_due_us: dict = field(default_factory=dict)
    texts: deque = field(default_factory=lambda: deque(maxlen=TEXTS_QUEUED))
    #: (t_s, text) for the vehicle's log, by kind; bounded (`EVENTS_KEPT`)
    events: BoundedEvents = field(default_factory=lambda: BoundedEvents(EVENTS_KEPT))
    #: GCS input counters: refused commands / parameters, ignored (not addressed to us),
    #: retransmissions re-ACKed, errors raised while handling (caught by the vehicle loop)
    counters: dict = field(default_factory=lambda: {"refused": 0, "ignored": 0, "retries": 0,
                                                    "errors": 0})
    texts_dropped: int = 0
    takeoff_alt_m: float = 2.5
    _param_stream: list = field(default_factory=list)
    _in_field: bool = False
    _formed: bool = False
    _formed_since: float | None = None
    _sat_text_s: float = -1e9
    _field_since: float | None = None
    _requested: list = field(default_factory=list)   # REQUEST_MESSAGE ids, sent next step
    _last: Snapshot | None = None
    _hb_next_wall_s: float | None = None
    _recent: dict = field(default_factory=dict)      # (sys, comp, command) -> (key, result, t)

    def __post_init__(self) -> None:
        self.mav = mav.MAVLink(None, srcSystem=self.vehicle_id + 1,
                               srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)

    # ---------------------------------------------------------------------------------------
    def say(self, t_s: float, text: str, severity: int = mav.MAV_SEVERITY_INFO,
            kind: str = "info") -> None:
        """Queue a STATUSTEXT (<= 50 characters on the wire; at most `TEXTS_QUEUED`, the
        oldest dropped) and log the event under ``kind``."""
        if len(self.texts) == self.texts.maxlen:
            self.texts_dropped += 1
        self.texts.append((severity, text[:50]))
        self.events.append((round(t_s, 4), text), kind)

    def set_armed(self, t_s: float, armed: bool, why: str) -> None:
        if armed != self.armed:
            self.armed = armed
            self.say(t_s, f"{'armed' if armed else 'disarmed'} ({why})",
                     mav.MAV_SEVERITY_NOTICE, "arming")

    def set_mode(self, t_s: float, mode: Mode) -> None:
        if mode != self.mode:
            self.mode = mode
            self.say(t_s, f"mode {mode.name}", mav.MAV_SEVERITY_NOTICE, "mode")

    @property
    def on_ground(self) -> bool:
        """From the last snapshot's estimate; True before the first one (vehicles start still)."""
        s = self._last
        if s is None:
            return True
        z, vz = float(s.p_W[2]), float(s.v_W[2])
        return not (z >= ON_GROUND_Z_M or abs(vz) >= ON_GROUND_VZ_M_S)   # NaN: not on ground

    def prearm_failure(self) -> str:
        """Why arming would be refused now ('' = it would be accepted)."""
        s = self._last
        if s is None:
            return "no sensor data yet"
        t = s.t_usec * 1e-6
        if t - s.last_imu_s > IMU_STALE_S:
            return "IMU stale"
        if t - s.last_gps_s > GPS_STALE_S:
            return "no GPS fix"
        if not (_finite(*map(float, s.p_W)) and _finite(*map(float, s.v_W))):
            return "no position estimate"
        if s.peers_missing > 0:
            return f"bus peers missing ({s.peers_missing})"
        if not s.valid:
            return "non-finite command"
        return ""

    def landed_state(self) -> int:
        A = mav
        if self.mode == Mode.TAKEOFF and self.armed:
            return A.MAV_LANDED_STATE_TAKEOFF
        if self.on_ground:
            return A.MAV_LANDED_STATE_ON_GROUND
        if self.mode == Mode.LAND:
            return A.MAV_LANDED_STATE_LANDING
        return A.MAV_LANDED_STATE_IN_AIR

    # ---------------------------------------------------------------------------------------
    def _for_me(self, m) -> bool:
        """Addressed to this vehicle (system i+1 or broadcast, component 1 or broadcast)."""
        me = self.vehicle_id + 1
        ok = getattr(m, "target_system", 0) in (me, 0) and getattr(
            m, "target_component", 0) in (0, mav.MAV_COMP_ID_AUTOPILOT1)
        if not ok:
            self.counters["ignored"] += 1
        return ok

    def handle(self, m, t_s: float, wall_s: float | None = None) -> list:
        """React to one message from a ground station; return the replies.

        ``wall_s``: the vehicle loop's wall clock (s, any origin), for the retry window; the
        module reads no clock itself.
        """
        typ = m.get_type()
        if typ in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "COMMAND_LONG",
                   "COMMAND_INT", "SET_MODE", "FILE_TRANSFER_PROTOCOL", "MISSION_REQUEST_LIST",
                   "MISSION_COUNT", "MISSION_CLEAR_ALL", "PING") and not self._for_me(m):
            return []
        if typ == "PARAM_REQUEST_LIST":
            self._param_stream = list(range(self.params.count))
            return []
        if typ == "PARAM_REQUEST_READ":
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
            name = _param_id(m.param_id)
            try:
                idx = self.params.index(name)
            except KeyError:
                self.counters["refused"] += 1
                self.say(t_s, f"PARAM_SET {name}: unknown parameter", mav.MAV_SEVERITY_WARNING,
                         "param_refused")
                return [self._param_error(m, name, -1, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)]
            ok, reason = self.params.set(name, float(m.param_value))
            if ok:
                self.say(t_s, f"{name} = {self.params.get(name):g}", kind="param")
                return [self._param_value(idx)]
            self.counters["refused"] += 1
            why = reason[len(name) + 2:] if reason.startswith(name + ": ") else reason
            self.say(t_s, f"{name} refused: {why}", mav.MAV_SEVERITY_WARNING, "param_refused")
            err = (mav.MAV_PARAM_ERROR_READ_ONLY if self.params.spec(name).read_only
                   else mav.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            # PARAM_ERROR (development.xml) to the sender, then the value in force (the old one)
            return [self._param_error(m, name, idx, err), self._param_value(idx)]
        if typ in ("COMMAND_LONG", "COMMAND_INT"):
            if typ == "COMMAND_LONG":
                c = _Cmd(m.command, (m.param1, m.param2, m.param3, m.param4, m.param5,
                                     m.param6, m.param7), m.confirmation, None,
                         (m.get_srcSystem(), m.get_srcComponent()))
            else:
                c = _Cmd(m.command, (m.param1, m.param2, m.param3, m.param4, float(m.x),
                                     float(m.y), m.z), 0, m.frame,
                         (m.get_srcSystem(), m.get_srcComponent()))
            return [self._ack(c, self._command_once(c, t_s, t_s if wall_s is None else wall_s))]
        if typ == "SET_MODE":
            if not m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self.counters["refused"] += 1
                return []
            main, sub = (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF
            mode = mode_from_px4(main, sub)
            try:
                if mode is None:
                    raise RefusedError(mav.MAV_RESULT_UNSUPPORTED, f"no mode {main}/{sub}")
                self._enter(mode, t_s)
            except RefusedError as r:
                self.counters["refused"] += 1
                self.say(t_s, f"SET_MODE refused: {r.reason}", mav.MAV_SEVERITY_WARNING,
                         "mode_refused")
            return []
        if typ == "PING":
            if m.target_system != 0 or m.target_component != 0:
                return []   # an answer to someone's ping, not a request
            return [mav.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(),
                                             m.get_srcComponent())]
        if typ == "MISSION_REQUEST_LIST":
            return [mav.MAVLink_mission_count_message(m.get_srcSystem(), m.get_srcComponent(),
                                                      0, m.mission_type)]
        if typ == "MISSION_COUNT":
            self.counters["refused"] += 1
            return [mav.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(),
                                                    mav.MAV_MISSION_UNSUPPORTED,
                                                    m.mission_type)]
        if typ == "MISSION_CLEAR_ALL":
            return [mav.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(),
                                                    mav.MAV_MISSION_ACCEPTED, m.mission_type)]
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

    def _ack(self, c: _Cmd, result: int):
        """COMMAND_ACK to the command's sender (its system and component)."""
        return mav.MAVLink_command_ack_message(c.command, result, 0, 0, c.src[0], c.src[1])

    def _command_once(self, c: _Cmd, t_s: float, now_s: float) -> int:
        """Execute ``c`` unless it retransmits one executed within RETRY_WINDOW_S."""
        key = (c.src[0], c.src[1], c.command)
        sig = (tuple(repr(float(x)) for x in c.p), c.frame)
        prev = self._recent.get(key)
        if (c.confirmation > 0 and prev is not None and prev[0] == sig
                and 0.0 <= now_s - prev[2] <= RETRY_WINDOW_S):
            self.counters["retries"] += 1
            return prev[1]
        try:
            result = self._command(c, t_s)
        except RefusedError as r:
            self.counters["refused"] += 1
            if r.result != mav.MAV_RESULT_UNSUPPORTED:
                self.say(t_s, f"cmd {c.command} refused: {r.reason}", mav.MAV_SEVERITY_WARNING,
                         "command_refused")
            result = r.result
        self._recent[key] = (sig, result, now_s)
        if len(self._recent) > 64:        # bounded: forget the oldest sender/command
            self._recent.pop(next(iter(self._recent)))
        return result

    def _enter(self, mode: Mode, t_s: float) -> None:
        """Mode change with its preconditions (refused: :class:`RefusedError`)."""
        D = mav.MAV_RESULT_DENIED
        if mode == Mode.TAKEOFF and not self.armed:
            raise RefusedError(D, "takeoff needs arming")
        if mode == Mode.TAKEOFF and not self.on_ground:
            raise RefusedError(D, "takeoff: already in air")
        if mode == Mode.POSCTL and not self.on_ground:
            raise RefusedError(D, "POSCTL is the ground mode; in air")
        self.set_mode(t_s, mode)

    def _command(self, c: _Cmd, t_s: float) -> int:
        A = mav
        D = A.MAV_RESULT_DENIED
        p1, p2, p3, _p4, _p5, _p6, p7 = (float(x) for x in c.p)
        cmd = c.command
        if c.frame is not None and cmd not in _COMMAND_INT_OK:
            raise RefusedError(A.MAV_RESULT_UNSUPPORTED, "not as COMMAND_INT")
        if cmd == A.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = _whole(p1, 0, 1, "param1 (arm)") == 1
            force = p2 == FORCE_MAGIC
            if arm:
                if not self.armed:
                    why = self.prearm_failure()
                    if why and not force:
                        raise RefusedError(A.MAV_RESULT_TEMPORARILY_REJECTED, f"arming: {why}")
                    self.set_armed(t_s, True, "ground station, forced" if why else
                                   "ground station")
            elif self.armed:
                if not self.on_ground and not force:
                    raise RefusedError(D, "disarm in air (force: 21196)")
                self.set_armed(t_s, False, "ground station" if self.on_ground else
                               "ground station, forced in air")
                if self.on_ground:
                    self.set_mode(t_s, Mode.POSCTL)
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_DO_SET_MODE:
            base = _whole(p1, 0, 255, "param1 (base mode)")
            if not base & A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                raise RefusedError(D, "only custom modes (param1 bit 1)")
            main = _whole(p2, 0, 255, "param2 (main mode)")
            sub = _whole(p3, 0, 255, "param3 (sub mode)")
            mode = mode_from_px4(main, sub)
            if mode is None:
                raise RefusedError(A.MAV_RESULT_UNSUPPORTED, f"no mode {main}/{sub}")
            if mode == Mode.TAKEOFF:
                self.takeoff_alt_m = self._takeoff_alt(float("nan"))
            self._enter(mode, t_s)
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_NAV_TAKEOFF:
            if c.frame is not None and c.frame not in _RELATIVE_ALT_FRAMES:
                raise RefusedError(D, "frame: GLOBAL_RELATIVE_ALT(_INT) only")
            alt = self._takeoff_alt(p7)
            if not self.armed:
                raise RefusedError(D, "takeoff needs arming")
            self.takeoff_alt_m = alt
            self._enter(Mode.TAKEOFF, t_s)
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_NAV_LAND:
            if not self.armed:
                raise RefusedError(D, "land: not armed")
            self._enter(Mode.LAND, t_s)
            return A.MAV_RESULT_ACCEPTED
        if cmd in (A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAV_CMD_GET_MESSAGE_INTERVAL):
            msg_id = _whole(p1, 0, 0xFFFFFF, "param1 (message id)")
            if msg_id not in DEFAULT_INTERVALS_US:
                raise RefusedError(A.MAV_RESULT_UNSUPPORTED, f"message {msg_id} not streamed")
            if cmd == A.MAV_CMD_GET_MESSAGE_INTERVAL:
                self._requested.append(("interval", msg_id))
                return A.MAV_RESULT_ACCEPTED
            interval = _whole(p2, -1, INTERVAL_MAX_US, "param2 (interval us)")
            self.intervals_us[msg_id] = (DEFAULT_INTERVALS_US[msg_id] if interval == 0
                                         else interval)
            self.next_due_us.pop(msg_id, None)
            if msg_id == A.MAVLINK_MSG_ID_HEARTBEAT:
                self._hb_next_wall_s = None
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_REQUEST_MESSAGE:
            msg_id = _whole(p1, 0, 0xFFFFFF, "param1 (message id)")
            if msg_id in DEFAULT_INTERVALS_US or msg_id in ON_REQUEST:
                self._requested.append(msg_id)
                return A.MAV_RESULT_ACCEPTED
            raise RefusedError(A.MAV_RESULT_UNSUPPORTED, f"message {msg_id} not offered")
        if cmd == A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._requested.append(A.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return A.MAV_RESULT_ACCEPTED
        raise RefusedError(A.MAV_RESULT_UNSUPPORTED, f"command {cmd}")

    def _takeoff_alt(self, alt_m: float) -> float:
        """NAV_TAKEOFF altitude above home (m): NaN -> MIS_TAKEOFF_ALT; range-checked."""
        if math.isnan(alt_m):
            alt_m = float(self.params.get("MIS_TAKEOFF_ALT"))
        if not (math.isfinite(alt_m) and TAKEOFF_ALT_MIN_M <= alt_m <= TAKEOFF_ALT_MAX_M):
            raise RefusedError(mav.MAV_RESULT_DENIED, f"takeoff alt outside "
                               f"[{TAKEOFF_ALT_MIN_M:g}, {TAKEOFF_ALT_MAX_M:g}] m")
        return alt_m

    def _param_error(self, m, name: str, idx: int, error: int):
        return mav.MAVLink_param_error_message(m.get_srcSystem(), m.get_srcComponent(),
                                               name.encode()[:16], idx, error)

    def _param_value(self, idx: int):
        name, value = self.params.by_index(idx)
        return mav.MAVLink_param_value_message(name.encode(), float(value),
                                               mav.MAV_PARAM_TYPE_REAL32, self.params.count,
                                               idx)

    # ---------------------------------------------------------------------------------------
    def watch(self, s: Snapshot) -> None:
        """Events worth a STATUSTEXT, from one step's snapshot."""
        t = s.t_usec * 1e-6
        self._last = s
        # avoidance on/off, reported once the state has held for FIELD_DEBOUNCE_S
        if s.in_field != self._in_field:
            if self._field_since is None:
                self._field_since = t
            elif t - self._field_since >= FIELD_DEBOUNCE_S:
                self._in_field = s.in_field
                self._field_since = None
                self.say(t, "avoidance active (APF field)" if s.in_field else "avoidance ended",
                         kind="avoidance")
        else:
            self._field_since = None
        if self.armed and s.saturated and t - self._sat_text_s > 5.0:
            self.say(t, "rotor saturation", mav.MAV_SEVERITY_WARNING, "saturation")
            self._sat_text_s = t
        if not s.valid:
            self.say(t, "fault: non-finite command, motors held", mav.MAV_SEVERITY_CRITICAL,
                     "fault")
        if self.mode == Mode.FORMATION and s.formation_error_m < 0.1:
            if self._formed_since is None:
                self._formed_since = t
            if not self._formed and t - self._formed_since >= 1.0:
                self._formed = True
                self.say(t, "formation reached (< 0.1 m for 1 s)", kind="formation")
        else:
            self._formed_since = None

    def liveness(self, wall_s: float) -> list:
        """HEARTBEAT when due by the wall clock (``wall_s``, s, any origin; from the I/O layer),
        so a flight slower than real time keeps the link alive."""
        interval = self.intervals_us[mav.MAVLINK_MSG_ID_HEARTBEAT]
        if interval < 0:
            return []
        if self._hb_next_wall_s is not None and wall_s < self._hb_next_wall_s:
            return []
        self._hb_next_wall_s = wall_s + interval * 1e-6
        return [self._heartbeat()]

    def telemetry(self, s: Snapshot, wall_s: float | None = None) -> list:
        """Messages due at this step (rates in simulated time; HEARTBEAT's in wall-clock time
        when ``wall_s`` is given), requested ones, texts, parameters being listed."""
        out = []
        t_us = s.t_usec
        self._last = s
        todo = list(self._requested)
        self._requested.clear()
        if wall_s is not None:
            out += self.liveness(wall_s)
        for msg_id, interval in self.intervals_us.items():
            if interval < 0 or (wall_s is not None and msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT):
                continue
            due = self.next_due_us.get(msg_id, t_us)
            if t_us >= due:
                todo.append(msg_id)
                self.next_due_us[msg_id] = t_us + interval
        for msg_id in todo:
            if isinstance(msg_id, tuple):     # GET_MESSAGE_INTERVAL's answer
                iv = self.intervals_us[msg_id[1]]
                out.append(mav.MAVLink_message_interval_message(msg_id[1], iv if iv >= 0 else -1))
                continue
            out.append(self._build(msg_id, s))
        while self.texts:
            sev, text = self.texts.popleft()
            out.append(mav.MAVLink_statustext_message(sev, text.encode(), 0, 0))
        for _ in range(min(len(self._param_stream), 20)):   # 20 PARAM_VALUE per step at most
            out.append(self._param_value(self._param_stream.pop(0)))
        return out

    def _heartbeat(self):
        A = mav
        base = (A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | A.MAV_MODE_FLAG_HIL_ENABLED
                | A.MAV_MODE_FLAG_STABILIZE_ENABLED)
        if self.mode != Mode.POSCTL:
            base |= A.MAV_MODE_FLAG_GUIDED_ENABLED | A.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= A.MAV_MODE_FLAG_SAFETY_ARMED
        status = A.MAV_STATE_ACTIVE if self.armed else A.MAV_STATE_STANDBY
        return A.MAVLink_heartbeat_message(A.MAV_TYPE_QUADROTOR, A.MAV_AUTOPILOT_PX4, base,
                                           px4_custom_mode(self.mode), status, 3)

    def _build(self, msg_id: int, s: Snapshot):
        A = mav
        t_ms = (s.t_usec // 1000) & 0xFFFFFFFF
        if msg_id == A.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if msg_id == A.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return A.MAVLink_extended_sys_state_message(A.MAV_VTOL_STATE_MC, self.landed_state())
        if msg_id == A.MAVLINK_MSG_ID_GPS_RAW_INT:
            g = s.gps
            if g is None:     # no sample yet: no fix (GPS_RAW_INT's unknown values)
                return A.MAVLink_gps_raw_int_message(s.t_usec, A.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                                     65535, 65535, 65535, 65535, 255)
            return A.MAVLink_gps_raw_int_message(g.t_usec, g.fix_type, g.lat_e7, g.lon_e7,
                                                 g.alt_mm, g.eph_cm, g.epv_cm, g.vel_cm_s,
                                                 g.cog_cdeg, g.satellites)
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
            if not self.prearm_failure():
                health |= A.MAV_SYS_STATUS_PREARM_CHECK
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
            return A.MAVLink_autopilot_version_message(CAPABILITIES, 0, 0, 0, 0, [0] * 8, [0] * 8,
                                                       [0] * 8, 0, 0, self.vehicle_id + 1,
                                                       [0] * 18)
        raise ValueError(f"no builder for message id {msg_id}")

    def pack(self, msgs: list) -> list[bytes]:
        return [m.pack(self.mav) for m in msgs]


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0].strip()
