"""Helpers the flight tests share: a paper scenario on test ports or with its obstacle beside
the start, a plan of mode changes for in-process flights, stopping every process a flight
started (by PID), and waiting for a `flightstack run` to end."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest


def pid_alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie child of ours answers kill(0): read its state)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


def kill_pids(pids) -> None:
    """SIGKILL every PID of ``pids`` that still runs."""
    for pid in pids:
        if pid_alive(pid):
            os.kill(pid, signal.SIGKILL)


def paper_on_ports(d: Path, repo_root: Path, hil: int, bus: int, gcs: int,
                   router: int | None = None) -> Path:
    """Write the paper scenario (and its vehicle file) into ``d`` with the ports moved."""
    src = repo_root / "scenarios"
    shutil.copy(src / "quad_1200g.toml", d / "quad_1200g.toml")
    text = (src / "paper.toml").read_text()
    text += (f"\n[firmware]\nhil_base_port = {hil}\nbus_base_port = {bus}\n"
             f"gcs_base_port = {gcs}\ngcs_stream_port = 0\n")
    if router is not None:
        text += f"router_port = {router}\n"
    (d / "paper.toml").write_text(text)
    return d / "paper.toml"


def finish(proc: subprocess.Popen, out: Path, timeout_s: float = 400.0) -> tuple[int, str]:
    """Wait for a `flightstack run` to end; kill it and every child in ``out/pids.json`` if
    it has not (always, so no test leaves a process behind). Returns (exit status, stdout)."""
    try:
        stdout, _ = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        pids = out / "pids.json"
        if pids.is_file():
            kill_pids(json.loads(pids.read_text()).values())
    return proc.returncode, stdout


def wait_in_flight(proc: subprocess.Popen, out: Path, t_min: float = 0.5,
                   timeout_s: float = 300.0) -> dict:
    """Wait until the SITL of the `flightstack run` ``proc`` reports t > ``t_min``; return the
    processes' PIDs. Fails at once, with what `run` printed, if ``proc`` ends first."""
    deadline = time.monotonic() + timeout_s
    status = out / "status.json"
    while time.monotonic() < deadline:
        try:
            if json.loads(status.read_text())["t_s"] > t_min:
                return json.loads((out / "pids.json").read_text())
        except (OSError, ValueError, KeyError):   # not there yet, or caught mid-write
            pass
        if proc.poll() is not None:
            stdout = proc.stdout.read() if proc.stdout else ""
            pytest.fail(f"`run` ended (status {proc.returncode}) before the flight reached "
                        f"t = {t_min} s:\n{stdout}")
        time.sleep(0.1)
    pytest.fail(f"the flight did not reach t = {t_min} s within {timeout_s:g} s")


def assert_records_cover_the_flight(out: Path, n: int = 4, within_s: float = 0.1) -> None:
    """Every record of the run folder ``out`` is there and readable: ``sitl_truth.npz``,
    ``sitl.json``, each ``vehicle_<i>.npz`` and ``vehicle_<i>.json``, ``telemetry.npz``, no
    ``.rec`` left unconverted; and they cover the same flight: every vehicle's first and last
    sample within ``within_s`` of the SITL's."""
    import numpy as np

    assert not list(out.glob("*.rec")), sorted(p.name for p in out.glob("*.rec"))
    t_sitl = np.load(out / "sitl_truth.npz")["t"]
    assert len(t_sitl) > 1
    json.loads((out / "sitl.json").read_text())
    for i in range(n):
        with np.load(out / f"vehicle_{i}.npz") as rec:
            arrays = {k: rec[k] for k in rec.files}       # every array readable
        t_i = arrays["t"]
        assert all(len(v) == len(t_i) for v in arrays.values()), i
        json.loads((out / f"vehicle_{i}.json").read_text())
        assert abs(t_i[0] - t_sitl[0]) <= within_s + 1e-9, (i, t_i[0], t_sitl[0])
        assert abs(t_i[-1] - t_sitl[-1]) <= within_s + 1e-9, (i, t_i[-1], t_sitl[-1])
    tel = np.load(out / "telemetry.npz")
    assert abs(tel["t"][-1] - t_sitl[-1]) <= within_s + 1e-9


def near_obstacle_scenario(d: Path, repo_root: Path) -> Path:
    """paper.toml with its sphere moved beside the start (0.4 m radius at [1, 1.5, 0.8]: inside
    vehicle 3's sensing radius from t = 0), and its vehicle file, in ``d``."""
    text = (repo_root / "scenarios" / "paper.toml").read_text()
    start = text.index("[obstacle]")
    end = text.index("[apf]")
    text = text[:start] + ('[obstacle]\nradius_m = 0.4\nposition_m = ["1.0", "1.5", "0.8"]\n'
                           'chi_mps = 0.4\n\n') + text[end:]
    shutil.copy(repo_root / "scenarios" / "quad_1200g.toml", d / "quad_1200g.toml")
    (d / "near.toml").write_text(text)
    return d / "near.toml"


def mode_plan(plan, skip: int = 3):
    """A ``lockstep(before=...)`` hook: at each ``(t_s, mode)`` of ``plan`` every vehicle but
    ``skip`` is switched to ``mode`` by its autopilot."""
    def before(i, v, imu):
        t = imu.t_usec * 1e-6
        for t_m, mode in plan:
            if abs(t - t_m) < 1e-4 and i != skip:
                v.autopilot.set_mode(t, mode)
    return before
