"""Stale and lost neighbours: the firmware's degraded behaviour (flightstack/firmware.py).

In memory, through the firmware path and the bus codec (as flightstack/replay.py), with vehicle
0's frames withheld from vehicle 1 for a while: detection within 3 bus periods, extrapolation,
then the slot, then recovery. The same rule on a real link cut: tests/test_bus_netns.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from comms.busframe import BusKey, decode_state, encode_state
from flightstack.firmware import EXTRAPOLATE_S, STALE_PERIODS, VehicleCore
from flightstack.sim import kernel
from sitl.core import SitlCore

CUT = (200, 600)   # vehicle 0's frames of these seqs never reach vehicle 1


def _fly(scn, duration_s: float, cut=CUT):
    kern = kernel(True)
    key = BusKey.generate()
    sitl = SitlCore(scn, duration_s=duration_s, noise=False)
    cores = [VehicleCore(scn, i, kern, duration_s=duration_s, noise=False) for i in range(4)]
    prev: dict[int, bytes] = {}
    seen: dict[tuple[int, int], object] = {}   # (receiver, sender) -> last delivered state
    p0_known = {}    # step k -> vehicle 1's p_known[0] after step k
    p0_sent = {}     # seq -> vehicle 0's published p_W
    while True:
        outs = sitl.begin_step()
        new = {}
        for i, v in enumerate(cores):
            for imu in v.feed(outs[i]):
                neigh = {}
                for j, b in prev.items():
                    if j == i:
                        continue
                    msg = decode_state(b, key).msg
                    if not (i == 1 and j == 0 and cut[0] <= msg.seq < cut[1]):
                        seen[(i, j)] = msg
                    if (i, j) in seen:
                        neigh[j] = seen[(i, j)]
                k = v.firmware.bus_seq
                res = v.step(imu, neigh)
                new[i] = encode_state(res.publish, key, i + 1)
                if i == 0:
                    p0_sent[k] = np.array(res.publish.p_W)
                if i == 1:
                    p0_known[k] = v.firmware.p_known[0].copy()
                sitl.take_actuators(i, res.actuator_bytes)
        prev = new
        if sitl.done or not sitl.end_step():
            return cores, p0_known, p0_sent


@pytest.mark.slow
def test_stale_within_3_periods_then_lost_then_recovered(paper_scenario):
    """GIVEN vehicle 1 deprived of vehicle 0's frames of seqs 200..599 (0.8 s at 500 Hz)
    THEN vehicle 1 flags vehicle 0 stale at step 203 (3 periods after seq 200 was due at step
    201), extrapolates its last position with its last velocity, flags it lost once the
    extrapolation reaches 0.5 s (step 451) and holds the extrapolated end point, and is back to
    fresh data at step 601; no other vehicle flags anything and the flight stays finite."""
    cores, known, sent = _fly(paper_scenario, 1.4)
    fw1 = cores[1].firmware
    bound = int(round(EXTRAPOLATE_S / 0.002))
    stale_at = CUT[0] - 1 + STALE_PERIODS + 1
    lost_at = CUT[0] - 1 + bound + 2   # age - 1 = bound + 1 periods
    assert [(e["vehicle"], e["state"], e["seq"]) for e in fw1.link_events] == [
        (0, "stale", stale_at), (0, "lost", lost_at), (0, "fresh", CUT[1] + 1)]
    assert fw1.counters.neighbour_stale == lost_at - stale_at
    assert fw1.counters.neighbour_lost == CUT[1] + 1 - lost_at
    for other in (0, 2, 3):
        assert cores[other].firmware.link_events == []
    # before the cut and while fresh: the published position of the previous step, exactly
    for k in (150, stale_at - 1, CUT[1] + 1, CUT[1] + 50):
        want = sent[k - 1] if k - 1 < CUT[0] or k - 1 >= CUT[1] else sent[CUT[0] - 1]
        np.testing.assert_array_equal(known[k], want)
    # stale: extrapolated from seq 199 with its velocity; lost: frozen at the bound
    v199 = (sent[CUT[0] - 1] - sent[CUT[0] - 2]) / 0.002   # roughly its velocity
    k = stale_at + 10
    drift = known[k] - sent[CUT[0] - 1]
    assert np.linalg.norm(drift) > 0.0
    np.testing.assert_allclose(drift / ((k - CUT[0]) * 0.002), v199, atol=0.5)
    np.testing.assert_array_equal(known[CUT[0] + bound + 10], known[CUT[0] + bound + 100])
    for c in cores:
        assert np.isfinite(c.firmware.firmware_log()["u_W"]).all()


def test_obstacle_velocity_is_differenced_from_the_fixes(paper_scenario):
    """GIVEN OBSTACLE_DISTANCE_3D fixes every 2 ms on 1 ms stamps of a body moving at
    (1, -0.5, 0.2) m/s WHEN the firmware takes them THEN its obstacle row holds the latest
    centre and a velocity within 2 % (a difference of consecutive fixes would be 25 % off);
    after a 1 s gap in the fixes the velocity restarts from zero (no stale difference)."""
    from comms.hil import ObstacleMsg
    from flightstack.firmware import VehicleCore
    from flightstack.kernels import firmware_kernel

    fw = VehicleCore(paper_scenario, 0, firmware_kernel(False), duration_s=0.1,
                     noise=False).firmware
    v = np.array([1.0, -0.5, 0.2])
    p0 = np.array([10.0, 5.0, 3.0])
    for k in range(200):
        t = round(0.002 * k + 0.0007, 3)          # the message's millisecond stamp
        fw.on_message(ObstacleMsg(t, p0 + v * (0.002 * k + 0.0007), 0))
    np.testing.assert_allclose(fw.obs[0, :3], p0 + v * (0.002 * 199 + 0.0007))
    np.testing.assert_allclose(fw.obs[0, 4:], v, rtol=0.02)
    fw.on_message(ObstacleMsg(1.5, p0 + v * 1.5, 0))
    assert not fw.obs[0, 4:].any()
