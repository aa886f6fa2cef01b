"""Acceptance: real MAVSDK-Python (its bundled mavsdk_server) against a vehicle of
`run --realtime --wait-gcs`.

The swarm waits disarmed on the ground (ground plane on) on test ports; MAVSDK connects to
vehicle 0's ground-station link (``udpout://127.0.0.1:<port>``) and flies it: parameters, arm,
takeoff to 3 m, hold, a refused disarm in the air, land. Every action must succeed at the first
try (no TIMEOUT: COMMAND_ACK reaches mavsdk_server) and the link must never drop (the HEARTBEAT
is paced by the wall clock even when the flight runs slower than real time). Run it inside a
private network namespace like every socket test (docs/tutorial.md).
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings

import pytest

from flightstack.params import param_specs
from flightstack.paramtable import ParamTable
from flightstack.scenario import load_scenario

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)   # the 3.x wheel announces its rename
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.action import ActionError, ActionResult
    from mavsdk.param import ParamError
    from mavsdk.telemetry import FlightMode, LandedState

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh, pytest.mark.slow]

HIL_PORT, BUS_PORT, GCS_PORT, GRPC_PORT = 14960, 17760, 18970, 50081


@pytest.fixture()
def realtime_swarm(tmp_path, repo_root):
    src = repo_root / "scenarios"
    shutil.copy(src / "quad_1200g.toml", tmp_path / "quad_1200g.toml")
    (tmp_path / "paper.toml").write_text(
        (src / "paper.toml").read_text()
        + f"\n[firmware]\nhil_base_port = {HIL_PORT}\nbus_base_port = {BUS_PORT}\n"
        f"gcs_base_port = {GCS_PORT}\ngcs_stream_port = 0\n")
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "flightstack", "run", "--scenario",
                             str(tmp_path / "paper.toml"), "--out", str(out), "--duration",
                             "200", "--realtime", "--wait-gcs", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pids: dict = {}
    try:
        deadline = time.monotonic() + 300
        status = out / "status.json"
        while time.monotonic() < deadline:
            try:
                if status.is_file() and json.loads(status.read_text())["t_s"] > 0.2:
                    break
            except ValueError:
                pass
            if proc.poll() is not None:
                pytest.fail(f"run exited early: {proc.stdout.read()}")
            time.sleep(0.2)
        pids = json.loads((out / "pids.json").read_text())
        yield tmp_path, out
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for pid in pids.values():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


async def _first(stream, pred, timeout_s: float):
    """The first item of a MAVSDK stream that satisfies ``pred`` (bounded in time)."""
    async def scan():
        async for x in stream:
            if pred(x):
                return x
    return await asyncio.wait_for(scan(), timeout_s)


async def _fly(n_params: int) -> dict:
    seen: dict = {"losses": []}
    drone = mavsdk.System(port=GRPC_PORT)
    await drone.connect(system_address=f"udpout://127.0.0.1:{GCS_PORT}")
    await _first(drone.core.connection_state(), lambda s: s.is_connected, 60)

    async def watch_link():
        async for s in drone.core.connection_state():
            if not s.is_connected:
                seen["losses"].append(time.monotonic())
    watcher = asyncio.ensure_future(watch_link())
    try:
        params = await drone.param.get_all_params()
        seen["n_params"] = len(params.float_params) + len(params.int_params)
        await drone.param.set_param_float("POS_ETA1", 2.5)
        seen["eta1_set"] = await drone.param.get_param_float("POS_ETA1")
        try:
            await drone.param.set_param_float("POS_ETA1", 1e9)
            seen["bad_set"] = "accepted"
        except ParamError as exc:
            seen["bad_set"] = str(exc._result.result)
        seen["eta1_after_bad"] = await drone.param.get_param_float("POS_ETA1")
        await _first(drone.telemetry.health(), lambda h: h.is_armable, 60)
        seen["mode_ground"] = await _first(drone.telemetry.flight_mode(), lambda m: True, 20)
        await drone.action.arm()
        await drone.action.set_takeoff_altitude(3.0)
        await drone.action.takeoff()
        seen["mode_takeoff"] = await _first(drone.telemetry.flight_mode(),
                                            lambda m: m == FlightMode.TAKEOFF, 30)
        pos = await _first(drone.telemetry.position(), lambda p: p.relative_altitude_m > 2.7,
                           240)
        seen["alt_m"] = pos.relative_altitude_m
        seen["in_air"] = await _first(drone.telemetry.in_air(), lambda x: x, 30)
        await drone.action.hold()
        seen["mode_hold"] = await _first(drone.telemetry.flight_mode(),
                                         lambda m: m == FlightMode.HOLD, 30)
        try:
            await drone.action.disarm()
            seen["disarm_in_air"] = "accepted"
        except ActionError as exc:
            seen["disarm_in_air"] = exc._result.result
        seen["armed_after"] = await _first(drone.telemetry.armed(), lambda a: True, 10)
        await drone.action.land()
        seen["mode_land"] = await _first(drone.telemetry.flight_mode(),
                                         lambda m: m == FlightMode.LAND, 30)
        await _first(drone.telemetry.landed_state(), lambda s: s == LandedState.ON_GROUND, 300)
        await drone.action.disarm()
        seen["armed_end"] = await _first(drone.telemetry.armed(), lambda a: not a, 30)
        seen["gps"] = await _first(drone.telemetry.gps_info(), lambda g: True, 20)
    finally:
        watcher.cancel()
    return seen


def test_mavsdk_flies_a_vehicle(realtime_swarm):
    """GIVEN a swarm waiting on the ground for its ground station (real time, loopback)
    WHEN MAVSDK connects to vehicle 0, reads every parameter, sets one, tries an out-of-range
    value, arms, takes off to 3 m, holds, tries to disarm in the air, lands and disarms
    THEN the link never drops; the parameter count is the table's; the value reads back and the
    bad one is refused VALUE_OUT_OF_RANGE at once (old value kept); every action succeeds (an
    ActionError, TIMEOUT included, fails the test) except the disarm in the air, refused
    COMMAND_DENIED while the vehicle stays armed; the modes are named POSCTL, TAKEOFF, HOLD,
    LAND; GPS shows a 3D fix; and the vehicle counted no retransmitted command and no handling
    error."""
    tmp_path, out = realtime_swarm
    n_params = ParamTable(param_specs(load_scenario(tmp_path / "paper.toml"))).count
    seen = asyncio.run(asyncio.wait_for(_fly(n_params), 600))
    assert seen["losses"] == []
    assert seen["n_params"] == n_params
    assert seen["eta1_set"] == pytest.approx(2.5)
    assert seen["bad_set"] == "VALUE_OUT_OF_RANGE"       # PARAM_ERROR, not a TIMEOUT
    assert seen["eta1_after_bad"] == pytest.approx(2.5)
    assert seen["mode_ground"] == FlightMode.POSCTL
    assert seen["mode_takeoff"] == FlightMode.TAKEOFF and seen["alt_m"] > 2.7
    assert seen["in_air"] and seen["mode_hold"] == FlightMode.HOLD
    assert seen["disarm_in_air"] == ActionResult.Result.COMMAND_DENIED
    assert seen["armed_after"] is True
    assert seen["mode_land"] == FlightMode.LAND and seen["armed_end"] is False
    assert seen["gps"].num_satellites > 0 and str(seen["gps"].fix_type) == "FIX_3D"
    os.kill(json.loads((out / "pids.json").read_text())["vehicle_0"], signal.SIGINT)
    info_path = out / "vehicle_0.json"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not info_path.is_file():
        time.sleep(0.2)
    info = json.loads(info_path.read_text())
    assert info["gcs"]["retries"] == 0 and info["gcs"]["errors"] == 0
    texts = [e[1] for e in info["events"]]
    assert "armed (ground station)" in texts and "disarmed (landed)" in texts
    assert any("disarm in air" in t for t in texts)
