"""What a vehicle holds in memory stays bounded however long it flies or however hard a ground
station floods it: the autopilot's event log and STATUSTEXT queue, the firmware's link events,
the loop's timing statistics (flightstack/chunklog.py; docs/reliability.md, "Bounded memory").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from comms.busframe import NeighbourState
from comms.frames import LocalTangent
from comms.mavlink import mav
from flightstack.autopilot import EVENTS_KEPT, TEXTS_QUEUED, Autopilot
from flightstack.chunklog import BoundedEvents, DurationHistogram, LoopTiming
from flightstack.firmware import LINK_EVENTS_KEPT, STALE_PERIODS, Estimate, VehicleCore
from flightstack.kernels import firmware_kernel
from flightstack.params import param_specs
from flightstack.paramtable import ParamTable

GCS = mav.MAVLink(None, srcSystem=255, srcComponent=190)
N_FLOOD = 100_000


def _wire(msg):
    """Pack as a ground station would and parse back (what the vehicle receives)."""
    return mav.MAVLink(None).parse_buffer(msg.pack(GCS))[0]


def test_bounded_events_keeps_first_and_last_with_exact_counts():
    """GIVEN a log keeping 3 WHEN 10 events of two kinds are logged THEN it holds events 0-2
    and 7-9 in order, counts 10 (4 dropped) and each kind exactly."""
    log = BoundedEvents(3)
    for k in range(10):
        log.append(k, "even" if k % 2 == 0 else "odd")
    assert list(log) == [0, 1, 2, 7, 8, 9] and log == [0, 1, 2, 7, 8, 9] and len(log) == 6
    assert log.summary() == {"total": 10, "kept": 6, "dropped": 4,
                             "by_kind": {"even": 5, "odd": 5}}
    short = BoundedEvents(3)
    short.append("a")
    assert short == ["a"] and short.dropped == 0


def test_autopilot_flood_of_refused_frames_stays_bounded(paper_scenario):
    """GIVEN the real autopilot WHEN 100,000 refused ground-station frames arrive (unknown and
    out-of-range PARAM_SETs, refused SET_MODEs and commands) and no telemetry step drains its
    queue THEN it holds at most 2 x EVENTS_KEPT events and TEXTS_QUEUED STATUSTEXTs, the first
    and last events are the flood's, and every counter is exact."""
    ap = Autopilot(0, ParamTable(param_specs(paper_scenario)),
                   LocalTangent(47.397742, 8.545594, 488.0))
    frames = [
        _wire(mav.MAVLink_param_set_message(1, 1, b"NO_SUCH", 1.0, mav.MAV_PARAM_TYPE_REAL32)),
        _wire(mav.MAVLink_param_set_message(1, 1, b"POS_ETA1", 1e9, mav.MAV_PARAM_TYPE_REAL32)),
        _wire(mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           99 << 16)),
        # takeoff while disarmed: DENIED, with a STATUSTEXT (confirmation 0: no retry window)
        _wire(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0,
                                               0, 0, 0, 0, 0, 0, 5.0)),
    ]
    for k in range(N_FLOOD):
        ap.handle(frames[k % 4], k * 1e-3, k * 1e-3)
    ev = ap.events
    assert len(ev) == 2 * EVENTS_KEPT and len(ap.texts) == TEXTS_QUEUED
    assert ap.counters["refused"] == N_FLOOD and ap.counters["errors"] == 0
    assert ev.summary() == {"total": N_FLOOD, "kept": 2 * EVENTS_KEPT,
                            "dropped": N_FLOOD - 2 * EVENTS_KEPT,
                            "by_kind": {"param_refused": N_FLOOD // 2,
                                        "mode_refused": N_FLOOD // 4,
                                        "command_refused": N_FLOOD // 4}}
    assert ap.texts_dropped == N_FLOOD - TEXTS_QUEUED
    kept = list(ev)
    assert kept[0] == (0.0, "PARAM_SET NO_SUCH: unknown parameter")
    assert kept[-1][0] == round((N_FLOOD - 1) * 1e-3, 4) and "refused" in kept[-1][1]
    assert kept[1][1].startswith("POS_ETA1 refused") and kept[2][1].startswith("SET_MODE refused")
    assert kept[3][1].startswith(f"cmd {mav.MAV_CMD_NAV_TAKEOFF} refused")
    # the queue holds the newest texts: the last one is the flood's last
    assert ap.texts[-1][1] == kept[-1][1][:50]


def test_link_events_of_a_flapping_link_stay_bounded(paper_scenario):
    """GIVEN the real firmware WHEN a neighbour's link flaps fresh <-> stale 100,000 times
    THEN the firmware holds 2 x LINK_EVENTS_KEPT transitions, counted exactly per state."""
    core = VehicleCore(paper_scenario, 1, firmware_kernel(False), noise=False)
    fw = core.firmware
    z3 = np.zeros(3)
    est = Estimate(0.0, fw.dt_nominal, False, z3, z3, z3, z3, z3, z3)
    zero = (0.0, 0.0, 0.0)
    for k in range(N_FLOOD):
        fw.k = (10 * k + 10) * fw.pos_div      # bus_seq = 10 k + 10
        age = 1 if k % 2 == 0 else STALE_PERIODS + 1      # fresh, then stale, ...
        nb = NeighbourState(0, fw.bus_seq - age, 0.0, zero, zero, zero, zero, 1)
        fw.take_neighbours({0: nb}, est)
    ev = fw.link_events
    assert len(ev) == 2 * LINK_EVENTS_KEPT
    # the first step is fresh (the initial state): no event; then each step flips the state
    assert ev.summary()["by_kind"] == {"stale": N_FLOOD // 2, "fresh": N_FLOOD // 2 - 1}
    assert ev.total == N_FLOOD - 1 and ev.dropped == N_FLOOD - 1 - 2 * LINK_EVENTS_KEPT
    assert list(ev)[-1]["seq"] == 10 * (N_FLOOD - 1) + 10


def _exact(arrive: np.ndarray, done: np.ndarray, period_s: float) -> dict:
    """The figures computed from every step's times (as the vehicle did before, in O(steps))."""
    busy = done - arrive
    jitter = np.abs(np.diff(arrive) - period_s)
    return {"overrun_ratio": float(np.mean(busy > period_s)),
            "jitter_p99_us": float(np.percentile(jitter, 99) * 1e6),
            "jitter_p50_us": float(np.percentile(jitter, 50) * 1e6),
            "compute_p50_us": float(np.percentile(busy, 50) * 1e6),
            "compute_p99_us": float(np.percentile(busy, 99) * 1e6)}


@pytest.mark.parametrize("n", [2, 3, 101, 5000])
def test_loop_timing_agrees_with_the_exact_figures(n):
    """GIVEN step times with the spread of a loaded machine (and stalls of tens of ms)
    THEN the streaming figures equal the exact ones to the documented resolution: half a bin
    (0.5 us below 10 ms, 0.05 % above), the overrun ratio exactly."""
    period = 0.002
    rng = np.random.default_rng(n)
    gaps = period + rng.normal(0.0, 2e-4, n) + (rng.random(n) < 0.02) * rng.uniform(0, 0.05, n)
    arrive = 100.0 + np.cumsum(gaps)
    done = arrive + rng.lognormal(math.log(4e-4), 0.8, n)
    timing = LoopTiming(period)
    for a, d in zip(arrive, done, strict=True):
        timing.add(float(a), float(d))
    got, want = timing.stats(), _exact(arrive, done, period)
    assert got["steps"] == n and got["rate_hz"] == 500.0
    assert got["overrun_ratio"] == want["overrun_ratio"]
    for key in ("jitter_p99_us", "jitter_p50_us", "compute_p50_us", "compute_p99_us"):
        tol_us = max(0.5, 5e-4 * want[key]) + 1e-6
        assert abs(got[key] - want[key]) <= tol_us, (key, got[key], want[key])


def test_loop_timing_memory_does_not_grow_with_steps():
    """GIVEN 300,000 steps (10 minutes at 500 Hz) THEN the timing holds the same
    arrays as after one step, and the figures are still those of every step (count exact)."""
    timing = LoopTiming(0.002)
    timing.add(0.0, 0.0003)
    sizes = (timing.jitter.counts.nbytes, timing.compute.counts.nbytes)
    arrive = np.arange(1, 300_000) * 0.002
    for a in arrive:
        timing.add(a, a + 0.0003)
    assert (timing.jitter.counts.nbytes, timing.compute.counts.nbytes) == sizes
    assert sizes[0] < 200_000
    s = timing.stats()
    assert s["steps"] == 300_000 and s["overrun_ratio"] == 0.0
    assert abs(s["compute_p50_us"] - 300.0) <= 0.5 + 1e-6 and s["jitter_p99_us"] <= 1.0


def test_histogram_edges_and_empty():
    """GIVEN no duration THEN no percentile; GIVEN 0, a negative and a NaN duration THEN the
    first bin; GIVEN a duration past the last bin THEN the last bin."""
    h = DurationHistogram()
    assert h.percentile(50) is None
    for x in (0.0, -1.0, float("nan")):
        assert h.bin_of(x) == 0
    assert h.bin_of(1e6) == len(h.counts) - 1
    h.add(2.5e-6)
    assert h.percentile(99) == pytest.approx(2.5e-6)
