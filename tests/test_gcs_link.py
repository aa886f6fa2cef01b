"""The ground-station link over real UDP sockets on loopback: pymavlink as the ground station,
comms.gcs.GcsLink + flightstack.autopilot.Autopilot served by the vehicle loop's own
``serve_gcs``. Run inside a private network namespace like every socket test."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from comms.frames import LocalTangent
from comms.gcs import MAX_PEERS, GcsLink
from comms.mavlink import mav
from flightstack.autopilot import Autopilot, Mode, Snapshot
from flightstack.params import param_specs
from flightstack.paramtable import ParamTable
from flightstack.vehicle import serve_gcs

# isort: split
# after comms.mavlink (MAVLINK20 set): pymavlink's ground-station client speaks MAVLink 2
from pymavlink import mavutil

pytestmark = [pytest.mark.mavlink]
PORT = 18990


def _snap(t_usec: int, z_m: float) -> Snapshot:
    return Snapshot(t_usec, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, z_m]), np.zeros(3),
                    np.zeros(4), np.full(4, 1000.0), t_usec * 1e-6, t_usec * 1e-6, 0.1, False,
                    False, 1.0)


@pytest.fixture()
def vehicle(paper_scenario):
    ap = Autopilot(0, ParamTable(param_specs(paper_scenario)),
                   LocalTangent(47.397742, 8.545594, 488.0))
    with GcsLink(0, None, base_port=PORT, qgc_port=None) as link:
        yield ap, link


def _serve(ap, link, t_s: float = 1.0, rounds: int = 10) -> None:
    """Serve the link as the vehicle loop does, a bounded number of 10 ms rounds."""
    for _ in range(rounds):
        serve_gcs(link, ap, t_s)
        time.sleep(0.01)


def _ack(gcs, ap, link, timeout_s: float = 2.0):
    _serve(ap, link)
    return gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout_s)


def test_pymavlink_commands_over_udp(vehicle):
    """GIVEN pymavlink (sysid 245, comp 190) on udpout to the vehicle's port
    WHEN it sends non-finite / out-of-range commands, then valid ones
    THEN every ACK arrives over UDP addressed to 245/190: the bad ones DENIED (the vehicle stays
    armed and in its mode), arm / mode / takeoff ACCEPTED, disarm in the air DENIED."""
    ap, link = vehicle
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{PORT}", source_system=245,
                                     source_component=190, dialect="ardupilotmega")
    try:
        ap.watch(_snap(1_000_000, 0.0))
        c = gcs.mav.command_long_send
        c(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        a = _ack(gcs, ap, link)
        assert (a.result, a.target_system, a.target_component) == (0, 245, 190) and ap.armed
        c(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 3.0)
        assert _ack(gcs, ap, link).result == 0 and ap.mode == Mode.TAKEOFF
        ap.watch(_snap(4_000_000, 3.0))
        for cmd, params in ((mav.MAV_CMD_DO_SET_MODE, (1, float("inf"), 0)),
                            (mav.MAV_CMD_SET_MESSAGE_INTERVAL, (30, float("nan"))),
                            (mav.MAV_CMD_REQUEST_MESSAGE, (float("nan"),)),
                            (mav.MAV_CMD_COMPONENT_ARM_DISARM, (float("nan"),)),
                            (mav.MAV_CMD_COMPONENT_ARM_DISARM, (0,))):
            p = list(params) + [0.0] * (7 - len(params))
            c(1, 1, cmd, 0, *p)
            a = _ack(gcs, ap, link)
            assert a is not None and a.command == cmd
            assert (a.result, a.target_system) == (mav.MAV_RESULT_DENIED, 245)
        assert ap.armed and ap.mode == Mode.TAKEOFF and ap.counters["errors"] == 0
        c(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
        assert _ack(gcs, ap, link).result == 0 and ap.mode == Mode.HOLD
        for m in ap.pack(ap.telemetry(_snap(5_000_000, 3.0))):
            link.send(m)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
        assert mavutil.mode_string_v10(hb) == "LOITER"
    finally:
        gcs.close()


def test_peer_list_is_bounded_most_recent_kept(vehicle):
    """GIVEN 6 ground-station sockets that each send one packet, in order
    THEN the link keeps the MAX_PEERS (4) heard last, counts 2 dropped, and its telemetry
    reaches exactly those 4; a dropped one that talks again is served again."""
    ap, link = vehicle
    socks = []
    try:
        hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                           0, 3).pack(mav.MAVLink(None, 255, 190))
        for _ in range(6):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.5)
            s.sendto(hb, ("127.0.0.1", PORT))
            socks.append(s)
            _serve(ap, link, rounds=2)
        assert MAX_PEERS == 4 and link.peers_dropped == 2
        assert link.peers == [s.getsockname() for s in socks[2:]]
        link.send(b"x")
        for s in socks[2:]:
            assert s.recv(100) == b"x"
        for s in socks[:2]:
            with pytest.raises(TimeoutError):
                s.recv(100)
        socks[0].sendto(hb, ("127.0.0.1", PORT))
        _serve(ap, link, rounds=2)
        assert link.peers[-1] == socks[0].getsockname() and len(link.peers) == 4
    finally:
        for s in socks:
            s.close()


def test_an_error_in_handling_is_counted_not_fatal(paper_scenario):
    """GIVEN an autopilot with an injected defect (its PING handling raises: fault injection,
    since no GCS field is known to make the real one raise) WHEN a ground station sends PING
    then a valid COMMAND_LONG over UDP THEN serve_gcs counts the error, keeps serving, and the
    command is still ACKed."""
    class Faulty(Autopilot):
        def handle(self, m, t_s, wall_s=None):
            if m.get_type() == "PING":
                raise ValueError("injected")
            return super().handle(m, t_s, wall_s)

    ap = Faulty(0, ParamTable(param_specs(paper_scenario)),
                LocalTangent(47.397742, 8.545594, 488.0))
    with GcsLink(0, None, base_port=PORT, qgc_port=None) as link:
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{PORT}", source_system=245,
                                         source_component=190, dialect="ardupilotmega")
        try:
            gcs.mav.ping_send(1, 1, 0, 0)
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1,
                                      0, 0, 0, 0, 0, 0)
            a = _ack(gcs, ap, link)
            assert a is not None and a.result == 0 and a.target_system == 245
            assert ap.counters["errors"] == 1
        finally:
            gcs.close()
