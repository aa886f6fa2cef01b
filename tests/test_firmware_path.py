"""The firmware path flies: the paper scenario through the SITL and vehicle cores, their MAVLink
and bus codecs and the KF estimator, with sensor noise (``flightstack sim --firmware``, the
oracle `run` is compared with in tests/test_run.py).

`run == replay` proves that the transports lose nothing; this proves that what they carry flies:
a sign error anywhere in ``Firmware.step`` (estimation, observers, laws, mixer, output stage)
fails it. The paper's claims (docs/results.md): formation within 0.1 m in under 15 s, every
distance above its 1 m danger radius, observers converged.
"""

from __future__ import annotations

import json

import pytest

from flightstack.replay import run_replay
from flightstack.scenario import load_scenario

pytestmark = pytest.mark.slow

FLIGHT_S = 16.0


@pytest.fixture(scope="module")
def firmware_flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("fw_paper")
    run_replay(load_scenario("paper"), out, duration_s=FLIGHT_S, noise=True, progress=False,
               plots=False)
    return json.loads((out / "metrics.json").read_text())


def test_firmware_path_reaches_formation_in_15_s(firmware_flight):
    """GIVEN the paper scenario flown through the firmware path with sensor noise for 16 s
    THEN every UAV is within 0.1 m of its slot from some time before 15 s to the end."""
    m = firmware_flight
    assert m["completed"] and m["all_finite"]
    t_form = m["formation_time_s"]["0.1"]
    assert t_form is not None and t_form < 15.0, m["formation_time_s"]
    assert m["final_formation_error_m"] < 0.1


def test_firmware_path_keeps_every_distance(firmware_flight):
    """THEN no UAV comes within its 1 m danger radius of another UAV or of the leader."""
    m = firmware_flight
    assert m["collision"] is False
    assert m["min_distance_m"]["uav_uav"] > 1.0 and m["min_distance_m"]["uav_leader"] > 1.0


def test_firmware_path_observers_converge(firmware_flight):
    """THEN both disturbance observers track the true disturbances after 5 s: RMS error below
    0.15 N (the force disturbance reaches ~2 N) and 0.05 N m (the torque ~0.2 N m), with the
    estimator's noisy velocity and attitude as their inputs (measured: 0.041 N, 0.011 N m)."""
    rms = firmware_flight["observer_rms"]
    assert rms["force_N"] is not None and rms["force_N"] < 0.15, rms
    assert rms["torque_Nm"] is not None and rms["torque_Nm"] < 0.05, rms
