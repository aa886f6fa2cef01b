"""The autopilot's ground-station protocol, in process (flightstack.autopilot), and its effect on
the firmware (flightstack.firmware).

Messages are built with pymavlink as a ground station would send them, packed to bytes and
parsed back, so the tests see exactly what goes over the wire.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from comms.frames import LocalTangent
from comms.mavlink import mav
from flightstack.autopilot import DEFAULT_INTERVALS_US, Autopilot, Mode, Snapshot
from flightstack.params import param_specs
from flightstack.paramtable import ParamTable

GCS = mav.MAVLink(None, srcSystem=255, srcComponent=190)


def wire(msg):
    """Pack as the GCS would and parse back (what the vehicle receives)."""
    rx = mav.MAVLink(None)
    return rx.parse_buffer(msg.pack(GCS))[0]


def back(ap, msgs):
    """The vehicle's replies, through the wire too."""
    rx = mav.MAVLink(None)
    out = []
    for b in ap.pack(msgs):
        out += rx.parse_buffer(b) or []
    return out


@pytest.fixture()
def ap(paper_scenario):
    return Autopilot(0, ParamTable(param_specs(paper_scenario)),
                     LocalTangent(47.397742, 8.545594, 488.0))


def snap(t_usec=0, **kw):
    base = dict(t_usec=t_usec, Theta=np.array([0.1, -0.2, 0.3]), w_B=np.zeros(3),
                p_W=np.array([1.0, 2.0, 3.0]), v_W=np.zeros(3), out_norm=np.full(4, 0.4),
                pwm_us=np.full(4, 1400.0), last_imu_s=t_usec * 1e-6,
                last_gps_s=t_usec * 1e-6, load=0.2, in_field=False, saturated=False,
                formation_error_m=1.0)
    base.update(kw)
    return Snapshot(**base)


def test_param_list_count_and_indices(ap):
    """GIVEN PARAM_REQUEST_LIST WHEN the streams run THEN every parameter arrives once, with
    param_count = the table's count and param_index = its position."""
    ap.handle(wire(mav.MAVLink_param_request_list_message(1, 1)), 0.0)
    got = []
    for k in range(100):
        got += [m for m in back(ap, ap.telemetry(snap(k * 2000)))
                if m.get_type() == "PARAM_VALUE"]
    assert len(got) == ap.params.count
    assert [m.param_index for m in got] == list(range(ap.params.count))
    assert all(m.param_count == ap.params.count for m in got)
    assert [m.param_id for m in got] == ap.params.names


def test_param_read_by_index_and_by_id(ap):
    """GIVEN PARAM_REQUEST_READ by index and by name THEN the same PARAM_VALUE comes back."""
    i = ap.params.index("POS_ETA1")
    by_idx = back(ap, ap.handle(wire(mav.MAVLink_param_request_read_message(1, 1, b"", i)),
                                0.0))
    by_id = back(ap, ap.handle(wire(mav.MAVLink_param_request_read_message(
        1, 1, b"POS_ETA1", -1)), 0.0))
    assert by_idx[0].param_id == by_id[0].param_id == "POS_ETA1"
    assert by_idx[0].param_index == by_id[0].param_index == i
    assert by_idx[0].param_value == pytest.approx(ap.params.get("POS_ETA1"))


def test_param_set_validated(ap):
    """GIVEN a valid and an out-of-range PARAM_SET
    THEN the valid one is echoed with the new value; the bad one gets PARAM_ERROR
    (VALUE_OUT_OF_RANGE, to the sender), the old value echoed, and a STATUSTEXT saying why."""
    ok = back(ap, ap.handle(wire(mav.MAVLink_param_set_message(
        1, 1, b"POS_ETA1", 2.5, mav.MAV_PARAM_TYPE_REAL32)), 1.0))
    assert ok[0].param_value == pytest.approx(2.5)
    bad = back(ap, ap.handle(wire(mav.MAVLink_param_set_message(
        1, 1, b"POS_ETA1", 1e9, mav.MAV_PARAM_TYPE_REAL32)), 2.0))
    by_type = {m.get_type(): m for m in bad}
    assert by_type["PARAM_VALUE"].param_value == pytest.approx(2.5)
    err = by_type["PARAM_ERROR"]
    assert (err.param_id, err.error, err.target_system) == (
        "POS_ETA1", mav.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE, 255)
    texts = [m.text for m in back(ap, ap.telemetry(snap(2_000_000)))
             if m.get_type() == "STATUSTEXT"]
    assert any("POS_ETA1 refused" in t and "outside" in t for t in texts)


def on_ground(ap, t_usec=1_000_000, **kw):
    """The autopilot sees a healthy vehicle at rest on the ground (prearm checks pass)."""
    kw.setdefault("p_W", np.array([1.0, 2.0, 0.0]))
    kw.setdefault("gps", None)
    ap.watch(snap(t_usec, **kw))


@pytest.mark.parametrize("target_component", [1, 0])
def test_arm_disarm_ack_and_heartbeat(ap, target_component):
    """GIVEN COMMAND_LONG arm (to component 1, or 0 = all) THEN COMMAND_ACK ACCEPTED and the
    next HEARTBEAT carries the armed bit; disarm clears it."""
    on_ground(ap)
    ack = back(ap, ap.handle(wire(mav.MAVLink_command_long_message(
        1, target_component, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)), 0.0))
    assert ack[0].get_type() == "COMMAND_ACK" and ack[0].result == mav.MAV_RESULT_ACCEPTED
    grounded = dict(p_W=np.array([1.0, 2.0, 0.0]))
    hb = [m for m in back(ap, ap.telemetry(snap(1_000_000, **grounded)))
          if m.get_type() == "HEARTBEAT"][0]
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.system_status == mav.MAV_STATE_ACTIVE
    back(ap, ap.handle(wire(mav.MAVLink_command_long_message(
        1, target_component, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)), 1.0))
    hb = [m for m in back(ap, ap.telemetry(snap(2_000_000, **grounded)))
          if m.get_type() == "HEARTBEAT"][0]
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_modes_takeoff_land_and_unknown_command(ap):
    """GIVEN set-mode (PX4 main/sub modes) to HOLD, an unknown mode, takeoff, land, FORMATION
    and an unknown command
    THEN the modes are taken (HEARTBEAT custom_mode, PX4 encoding), takeoff needs arming, and the
    unknown mode and command are answered MAV_RESULT_UNSUPPORTED."""
    on_ground(ap)

    def cmd(c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return back(ap, ap.handle(wire(mav.MAVLink_command_long_message(1, 1, c, 0, *p)),
                                  1.0))[0].result
    assert cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3) == mav.MAV_RESULT_ACCEPTED
    assert ap.mode == Mode.HOLD
    assert cmd(mav.MAV_CMD_DO_SET_MODE, 1, 99) == mav.MAV_RESULT_UNSUPPORTED
    assert cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == mav.MAV_RESULT_DENIED
    cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
    assert ap.mode == Mode.TAKEOFF and ap.takeoff_alt_m == 3.0
    assert cmd(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED and ap.mode == Mode.LAND
    assert cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    hb = [m for m in back(ap, ap.telemetry(snap(0))) if m.get_type() == "HEARTBEAT"][0]
    assert hb.custom_mode == 6 << 16 and ap.mode == Mode.FORMATION
    assert cmd(mav.MAV_CMD_DO_FLIP_HEADING if hasattr(mav, "MAV_CMD_DO_FLIP_HEADING")
               else 31000) == mav.MAV_RESULT_UNSUPPORTED


def test_message_interval_and_streams(ap):
    """GIVEN the default streams WHEN ATTITUDE's interval is set to 0.5 s THEN over 2 s of
    simulated time ATTITUDE arrives 4 times instead of 20, HEARTBEAT twice."""
    def count(kind, seconds=2.0, dt_us=2000):
        n = 0
        t0 = ap._t0 if hasattr(ap, "_t0") else 0
        for k in range(int(seconds * 1e6 / dt_us)):
            n += sum(m.get_type() == kind for m in back(ap, ap.telemetry(snap(t0 + k * dt_us))))
        ap._t0 = t0 + int(seconds * 1e6)
        return n
    assert count("ATTITUDE") == 20
    res = back(ap, ap.handle(wire(mav.MAVLink_command_long_message(
        1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_ATTITUDE, 500_000,
        0, 0, 0, 0, 0)), 2.0))
    assert res[0].result == mav.MAV_RESULT_ACCEPTED
    assert count("ATTITUDE") == 4
    assert count("HEARTBEAT") == 2      # no wall clock given: simulated time
    assert set(DEFAULT_INTERVALS_US) >= {mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
                                         mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS}


def test_ftp_is_nakked(ap):
    """GIVEN a MAVFTP request (open a file) THEN one FILE_TRANSFER_PROTOCOL NAK comes back at once,
    echoing the request's opcode with seq + 1, so the GCS falls back to the parameter protocol."""
    payload = [0] * 251
    payload[0] = 7      # seq
    payload[3] = 4      # OpenFileRO
    rep = back(ap, ap.handle(wire(mav.MAVLink_file_transfer_protocol_message(0, 1, 1, payload)),
                             0.0))
    p = rep[0].payload
    assert rep[0].get_type() == "FILE_TRANSFER_PROTOCOL"
    assert p[0] == 8 and p[3] == 129 and p[5] == 4


def test_sys_status_health_is_honest(ap):
    """GIVEN a stale GPS (3 s old) THEN SYS_STATUS keeps GPS present but not healthy, IMU
    healthy; load is reported in per mille."""
    ss = [m for m in back(ap, ap.telemetry(snap(5_000_000, last_gps_s=2.0)))
          if m.get_type() == "SYS_STATUS"][0]
    gps = mav.MAV_SYS_STATUS_SENSOR_GPS
    assert ss.onboard_control_sensors_present & gps
    assert not ss.onboard_control_sensors_health & gps
    assert ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    assert ss.load == 200


def test_param_set_changes_the_law_from_the_next_step(paper_scenario):
    """GIVEN two identical firmware replays WHEN one gets POS_ETA1 = 4 through the autopilot at
    step 100 THEN both agree up to that step and differ from the step after (the law uses it)."""
    from flightstack.firmware import VehicleCore
    from flightstack.replay import lockstep
    from flightstack.sim import kernel
    from sitl.core import SitlCore

    kern = kernel(True)

    def fly(set_at):
        sitl = SitlCore(paper_scenario, duration_s=0.4, noise=False)
        cores = [VehicleCore(paper_scenario, i, kern, duration_s=0.4, noise=False)
                 for i in range(4)]
        u = []

        def before(i, v, imu):
            if i == 0 and v.firmware.k == set_at:
                v.autopilot.handle(wire(mav.MAVLink_param_set_message(
                    1, 1, b"POS_ETA1", 4.0, mav.MAV_PARAM_TYPE_REAL32)), 0.0)

        def after(i, v, imu, res):
            if i == 0:
                u.append(v.firmware.u_ff.copy())

        lockstep(sitl, cores, before=before, after=after)
        return np.array(u), cores[0].firmware

    u_ref, _ = fly(-1)
    u_set, fw = fly(100)
    np.testing.assert_array_equal(u_ref[:100], u_set[:100])
    assert np.abs(u_ref[100] - u_set[100]).max() > 1e-6
    assert fw.pos_p.eta1 == 4.0


def test_takeoff_hold_land_on_the_ground_plane(paper_scenario):
    """GIVEN the swarm disarmed on the ground (wait for the GCS, ground plane on)
    WHEN vehicle 1 is armed and commanded to take off to 3 m, then to land
    THEN it climbs to 3 m (within 0.3 m after 9 s) while the others stay on the ground with
    their rotors stopped, and after landing it is back on the ground and has disarmed itself."""
    from flightstack.firmware import VehicleCore
    from flightstack.replay import lockstep
    from flightstack.sim import kernel
    from sitl.core import SitlCore

    kern = kernel(True)
    sitl = SitlCore(paper_scenario, duration_s=30.0, noise=False, ground=True)
    cores = [VehicleCore(paper_scenario, i, kern, duration_s=30.0, noise=False, wait_gcs=True)
             for i in range(4)]
    ap = cores[0].autopilot

    def cmd(c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return back(ap, ap.handle(wire(mav.MAVLink_command_long_message(1, 1, c, 0, *p)),
                                  sitl.world.t))[0].result

    z_at = {}

    def tick(sitl):
        t = sitl.world.t
        if abs(t - 1.0) < 1e-9:
            assert cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
            assert ap.mode == Mode.POSCTL
        if abs(t - 2.0) < 1e-9:
            # armed for 1 s: still on the ground, rotors at idle, not chasing the formation
            assert sitl.world.state.p_W[0, 2] == 0.0
            omega_min = cores[0].firmware.omega_min
            assert np.allclose(sitl.world.state.omega[0], omega_min, rtol=0.05)
            assert cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
        if abs(t - 12.0) < 1e-9:
            assert cmd(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        for mark in (10.0, 11.9, 29.9):
            if abs(t - mark) < 1e-9:
                z_at[mark] = sitl.world.state.p_W[:, 2].copy()

    def after(i, v, imu, res):
        v.autopilot.watch(v.snapshot(imu.t_usec, 0.0))   # as the vehicle loop does

    assert lockstep(sitl, cores, tick=tick, after=after)
    assert set(z_at) == {10.0, 11.9, 29.9}
    assert abs(z_at[10.0][0] - 3.0) < 0.3 and abs(z_at[11.9][0] - 3.0) < 0.3
    assert np.all(z_at[10.0][1:] == 0.0) and np.all(sitl.world.state.omega[1:] < 1.0)
    # the accelerometer reads the ground's reaction (+g up): the grounded vehicles' estimates
    # stay on the ground (free fall read as specific force sank them ~25 m)
    for v in cores[1:]:
        assert abs(v.firmware.last_p[2]) < 0.2 and abs(v.firmware.last_v[2]) < 0.2
    assert z_at[29.9][0] == 0.0
    assert not ap.armed and any("disarmed (landed)" in e[1] for e in ap.events)


# --- conformance and hardening (issues 9, 10) -------------------------------------------------
def long_cmd(ap, c, *p, conf=0, tc=1, t_s=1.0, wall_s=None, src=GCS):
    """A COMMAND_LONG from ``src`` through the wire; the replies through the wire."""
    p = list(p) + [0.0] * (7 - len(p))
    rx = mav.MAVLink(None)
    m = rx.parse_buffer(mav.MAVLink_command_long_message(1, tc, c, conf, *p).pack(src))[0]
    return back(ap, ap.handle(m, t_s, wall_s))


def test_ack_goes_to_the_sender_for_long_and_int(ap):
    """GIVEN COMMAND_LONG and COMMAND_INT from MAVSDK's identity (245/190)
    THEN each COMMAND_ACK targets 245/190 (not the vehicle's own 1/1)."""
    on_ground(ap)
    sdk = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    ack = long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, src=sdk)[0]
    assert (ack.target_system, ack.target_component) == (245, 190)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    rx = mav.MAVLink(None)
    m = rx.parse_buffer(mav.MAVLink_command_int_message(
        1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
        0, 0, 4.0).pack(sdk))[0]
    ack = back(ap, ap.handle(m, 1.0))[0]
    assert (ack.target_system, ack.target_component, ack.command) == (
        245, 190, mav.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == mav.MAV_RESULT_ACCEPTED and ap.mode == Mode.TAKEOFF
    assert ap.takeoff_alt_m == 4.0


def test_retransmission_is_acked_not_executed_again(ap):
    """GIVEN REQUEST_MESSAGE(AUTOPILOT_VERSION) sent, then retransmitted (confirmation 1, 2)
    within the retry window THEN every copy is ACKed ACCEPTED but the message is sent once;
    after the window, or with other params, a retransmission is executed."""
    on_ground(ap)
    c, av = mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION

    def versions():
        return sum(m.get_type() == "AUTOPILOT_VERSION" for m in back(ap, ap.telemetry(snap(0))))
    for conf in (0, 1, 2):
        assert long_cmd(ap, c, av, conf=conf, wall_s=10.0 + conf * 0.5)[0].result == 0
    assert versions() == 1 and ap.counters["retries"] == 2
    assert long_cmd(ap, c, av, conf=3, wall_s=20.0)[0].result == 0      # window passed
    assert versions() == 1
    assert long_cmd(ap, c, mav.MAVLINK_MSG_ID_HEARTBEAT, conf=1, wall_s=20.1)[0].result == 0
    assert any(m.get_type() == "HEARTBEAT" for m in back(ap, ap.telemetry(snap(0))))


def test_px4_modes_are_named_by_pymavlink(ap):
    """GIVEN each mode THEN pymavlink's mode_string_v10 names the HEARTBEAT as PX4's; MAVSDK's
    hold (DO_SET_MODE 4/3) is HOLD and its return_to_launch (4/5) is refused UNSUPPORTED."""
    from pymavlink import mavutil
    on_ground(ap)
    names = {}
    for mode in Mode:
        ap.mode = mode
        hb = [m for m in back(ap, ap.telemetry(snap(0))) if m.get_type() == "HEARTBEAT"][0]
        ap.next_due_us.clear()
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
        names[mode] = mavutil.mode_string_v10(hb)
    assert names == {Mode.POSCTL: "POSCTL", Mode.HOLD: "LOITER", Mode.TAKEOFF: "TAKEOFF",
                     Mode.LAND: "LAND", Mode.FORMATION: "OFFBOARD"}
    ap.mode = Mode.FORMATION
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert long_cmd(ap, mav.MAV_CMD_DO_SET_MODE, base, 4, 3)[0].result == 0
    assert ap.mode == Mode.HOLD
    assert long_cmd(ap, mav.MAV_CMD_DO_SET_MODE, base, 4, 5)[0].result == \
        mav.MAV_RESULT_UNSUPPORTED
    assert ap.mode == Mode.HOLD


def test_disarm_in_air_needs_force_and_arming_needs_prearm(ap):
    """GIVEN a vehicle flying at 3 m THEN disarm is DENIED, forced (21196) ACCEPTED.
    GIVEN no GPS yet, or a bus peer missing THEN arming is TEMPORARILY_REJECTED with a
    STATUSTEXT reason and SYS_STATUS's prearm bit is unhealthy; healthy -> set."""
    prearm = mav.MAV_SYS_STATUS_PREARM_CHECK

    def sys_status(s):
        ap.next_due_us.clear()
        return [m for m in back(ap, ap.telemetry(s)) if m.get_type() == "SYS_STATUS"][0]
    ss = sys_status(snap(5_000_000, p_W=np.array([0.0, 0.0, 0.0]), last_gps_s=-1e9))
    assert ss.onboard_control_sensors_present & prearm
    assert not ss.onboard_control_sensors_health & prearm
    r = long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result
    assert r == mav.MAV_RESULT_TEMPORARILY_REJECTED and not ap.armed
    texts = [m.text for m in back(ap, ap.telemetry(snap(5_000_000)))
             if m.get_type() == "STATUSTEXT"]
    assert any("no GPS fix" in t for t in texts)
    ap.watch(snap(6_000_000, p_W=np.array([0.0, 0.0, 0.0]), peers_missing=2))
    assert long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == \
        mav.MAV_RESULT_TEMPORARILY_REJECTED
    ss = sys_status(snap(7_000_000, p_W=np.array([0.0, 0.0, 0.0])))
    assert ss.onboard_control_sensors_health & prearm
    assert long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == 0 and ap.armed
    ap.watch(snap(8_000_000))                       # p_W z = 3 m: in the air
    assert long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)[0].result == \
        mav.MAV_RESULT_DENIED
    assert ap.armed
    assert long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)[0].result == 0
    assert not ap.armed


INF, NAN = float("inf"), float("nan")
BAD_COMMANDS = [
    ("DO_SET_MODE main inf", mav.MAV_CMD_DO_SET_MODE, (1, INF, 0)),
    ("DO_SET_MODE main NaN", mav.MAV_CMD_DO_SET_MODE, (1, NAN, 3)),
    ("DO_SET_MODE main 1e30", mav.MAV_CMD_DO_SET_MODE, (1, 1e30, 3)),
    ("DO_SET_MODE main 4.5", mav.MAV_CMD_DO_SET_MODE, (1, 4.5, 3)),
    ("DO_SET_MODE sub -inf", mav.MAV_CMD_DO_SET_MODE, (1, 4, -INF)),
    ("DO_SET_MODE base NaN", mav.MAV_CMD_DO_SET_MODE, (NAN, 4, 3)),
    ("DO_SET_MODE no custom bit", mav.MAV_CMD_DO_SET_MODE, (0, 4, 3)),
    ("SET_MESSAGE_INTERVAL NaN", mav.MAV_CMD_SET_MESSAGE_INTERVAL, (30, NAN)),
    ("SET_MESSAGE_INTERVAL id inf", mav.MAV_CMD_SET_MESSAGE_INTERVAL, (INF, 1000)),
    ("SET_MESSAGE_INTERVAL -5", mav.MAV_CMD_SET_MESSAGE_INTERVAL, (30, -5)),
    ("SET_MESSAGE_INTERVAL 1e12", mav.MAV_CMD_SET_MESSAGE_INTERVAL, (30, 1e12)),
    ("REQUEST_MESSAGE NaN", mav.MAV_CMD_REQUEST_MESSAGE, (NAN,)),
    ("ARM_DISARM NaN", mav.MAV_CMD_COMPONENT_ARM_DISARM, (NAN,)),
    ("ARM_DISARM 0.5", mav.MAV_CMD_COMPONENT_ARM_DISARM, (0.5,)),
    ("NAV_TAKEOFF inf", mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, INF)),
    ("NAV_TAKEOFF -3", mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, -3.0)),
    ("NAV_TAKEOFF 1e6", mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 1e6)),
]


@pytest.mark.parametrize("name,command,params", BAD_COMMANDS, ids=[b[0] for b in BAD_COMMANDS])
def test_bad_fields_are_refused_not_obeyed(ap, name, command, params):
    """GIVEN an armed vehicle flying FORMATION at 3 m WHEN a command carries a non-finite or
    out-of-range field THEN it is ACKed DENIED to the sender, counted, raises nothing, and
    changes nothing (still armed, same mode, same stream intervals)."""
    on_ground(ap)
    long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ap.watch(snap(2_000_000))                       # in the air
    ap.mode = Mode.FORMATION
    intervals = dict(ap.intervals_us)
    ack = long_cmd(ap, command, *params)
    assert len(ack) == 1 and ack[0].result == mav.MAV_RESULT_DENIED
    assert (ack[0].target_system, ack[0].target_component) == (255, 190)
    assert ap.counters["refused"] == 1
    assert ap.armed and ap.mode == Mode.FORMATION and ap.intervals_us == intervals


def test_other_component_is_ignored(ap):
    """GIVEN a COMMAND_LONG for component 5 (not the autopilot, not broadcast) THEN no reply
    and no effect; it is counted as ignored."""
    on_ground(ap)
    assert long_cmd(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, tc=5) == []
    assert not ap.armed and ap.counters["ignored"] == 1


def test_ping_mission_gps_landed_state_and_version(ap):
    """PING is answered with its seq to the sender; MISSION_REQUEST_LIST -> MISSION_COUNT 0;
    an upload (MISSION_COUNT) -> MISSION_ACK UNSUPPORTED; GPS_RAW_INT carries the HIL_GPS fields;
    EXTENDED_SYS_STATE says on ground / in air; AUTOPILOT_VERSION advertises what is done."""
    from comms.hil import GpsMsg
    on_ground(ap)
    rep = back(ap, ap.handle(wire(mav.MAVLink_ping_message(123, 7, 0, 0)), 1.0))[0]
    assert (rep.get_type(), rep.seq, rep.time_usec, rep.target_system,
            rep.target_component) == ("PING", 7, 123, 255, 190)
    rep = back(ap, ap.handle(wire(mav.MAVLink_mission_request_list_message(1, 1, 0)), 1.0))[0]
    assert rep.get_type() == "MISSION_COUNT" and rep.count == 0 and rep.target_system == 255
    rep = back(ap, ap.handle(wire(mav.MAVLink_mission_count_message(1, 1, 3, 0)), 1.0))[0]
    assert rep.get_type() == "MISSION_ACK" and rep.type == mav.MAV_MISSION_UNSUPPORTED
    fix = GpsMsg(900_000, np.zeros(3), np.zeros(3), 3, 473977420, 85455940, 488000, 30, 50,
                 12, 9000, 16)
    got = {m.get_type(): m for m in back(ap, ap.telemetry(snap(1_000_000, gps=fix,
                                                              p_W=np.zeros(3))))}
    g = got["GPS_RAW_INT"]
    assert (g.fix_type, g.lat, g.eph, g.epv, g.satellites_visible) == (3, 473977420, 30, 50, 16)
    assert got["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    assert got["EXTENDED_SYS_STATE"].vtol_state == mav.MAV_VTOL_STATE_MC
    ss = got["SYS_STATUS"]
    assert (ss.voltage_battery, ss.current_battery, ss.battery_remaining) == (65535, -1, -1)
    ap.next_due_us.clear()
    got = {m.get_type(): m for m in back(ap, ap.telemetry(snap(2_000_000)))}
    assert got["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_IN_AIR
    long_cmd(ap, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    v = [m for m in back(ap, ap.telemetry(snap(2_000_000)))
         if m.get_type() == "AUTOPILOT_VERSION"][0]
    caps = v.capabilities
    assert caps & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and caps & \
        mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT and caps & mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    assert not caps & (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                       | mav.MAV_PROTOCOL_CAPABILITY_FTP)


def test_heartbeat_paced_by_the_wall_clock(ap):
    """GIVEN a flight ten times slower than real time (2 ms simulated per 20 ms of wall clock)
    THEN over 3 s of wall clock the HEARTBEAT comes at 1 Hz of wall clock (3 or 4), while a
    simulated-time stream (SYS_STATUS, 1 Hz) sends none after its first in 0.3 s simulated."""
    n = {"HEARTBEAT": 0, "SYS_STATUS": 0}
    for k in range(150):
        for m in back(ap, ap.telemetry(snap(k * 2000), wall_s=100.0 + k * 0.02)):
            if m.get_type() in n:
                n[m.get_type()] += 1
    assert n["HEARTBEAT"] == 3 and n["SYS_STATUS"] == 1


@settings(max_examples=300, deadline=None)
@given(command=st.sampled_from([400, 176, 22, 21, 511, 510, 512, 520, 0, 65535]),
       params=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=7,
                       max_size=7), conf=st.integers(0, 255))
def test_any_command_long_gets_exactly_one_ack(paper_scenario, command, params, conf):
    """GIVEN any COMMAND_LONG of the handled commands (and two unknown ones) with any float32
    params THEN handling raises nothing and exactly one COMMAND_ACK goes to the sender."""
    a = Autopilot(0, ParamTable(param_specs(paper_scenario)),
                  LocalTangent(47.397742, 8.545594, 488.0))
    on_ground(a)
    out = long_cmd(a, command, *params, conf=conf)
    assert len(out) == 1 and out[0].get_type() == "COMMAND_ACK"
    assert out[0].target_system == 255 and out[0].command == command
    back(a, a.telemetry(snap(2_000_000)))
