"""Stop signals and kill -9 sent to a real `flightstack run` outside its flight: while its
parent compiles the kernels, while the children start, and the recovery after kill -9.

Before: an interrupted compile printed "compiled 3 of 88 ..." and "stopping every process" with
none started; children stopped while importing logged a KeyboardInterrupt traceback (or died
silently of SIGTERM) and the console blamed the SITL; kill -9 of `run` left no metrics.json and
no way to make one. Ports are moved (HIL 13560+i, bus 13760+i, GCS 13970+i); run inside a
private network namespace (tests/test_run.py); every process is stopped by PID.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from flights import kill_pids, paper_on_ports, pid_alive, wait_in_flight

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh, pytest.mark.slow]

HIL_PORT, BUS_PORT, GCS_PORT = 13560, 13760, 13970
CHILDREN = ["sitl", "vehicle_0", "vehicle_1", "vehicle_2", "vehicle_3"]


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory, repo_root) -> Path:
    return paper_on_ports(tmp_path_factory.mktemp("scn"), repo_root, HIL_PORT, BUS_PORT,
                          GCS_PORT)


class _Run:
    """`python -m flightstack run ...` with its console (stdout + stderr) read line by line."""

    def __init__(self, repo_root: Path, args: list[str], env: dict[str, str] | None = None):
        env = dict(env if env is not None else os.environ)
        env["PYTHONPATH"] = str(repo_root)
        self.proc = subprocess.Popen([sys.executable, "-P", "-m", "flightstack", "run", *args],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, env=env, text=True,
                                     start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.extend(part for part in line.split("\r") if part.strip())

    def wait_for(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in ln for ln in self.lines):
                return
            if self.proc.poll() is not None:
                pytest.fail(f"run ended ({self.proc.returncode}) before {text!r}:\n"
                            + "\n".join(self.lines))
            time.sleep(0.05)
        pytest.fail(f"no {text!r} within {timeout_s:g} s:\n" + "\n".join(self.lines))

    def finish(self, out: Path, timeout_s: float = 60.0) -> tuple[int, str]:
        """Exit status and console; kills `run` and every child in pids.json if still there."""
        try:
            self.proc.wait(timeout=timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            if (out / "pids.json").is_file():
                kill_pids(json.loads((out / "pids.json").read_text()).values())
        self._reader.join(timeout=5.0)
        return self.proc.returncode, "\n".join(self.lines)


def _wait_file(path: Path, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.is_file():
        if proc.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"{path} did not appear (run status {proc.poll()})")
        time.sleep(0.02)


def test_signal_while_the_parent_compiles_starts_no_process(scenario_file, tmp_path,
                                                            repo_root):
    """GIVEN `run` with an empty numba cache WHEN SIGINT arrives while its warm-up compiles the
    kernels (deferred: a signal raises only inside numba's compiler, never in a compiled call)
    THEN it exits 130 with one truthful line (what it was compiling, no process started), no
    "compiled N of M" summary, no "stopping every process", no traceback, no child."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("FLIGHTSTACK_CACHE_DIR", "NUMBA_CACHE_DIR")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    out = tmp_path / "run"
    run = _Run(repo_root, ["--scenario", str(scenario_file), "--out", str(out),
                           "--duration", "2"], env)
    try:
        run.wait_for("compiling kernels: 3/", 120.0)
        run.proc.send_signal(signal.SIGINT)
        code, console = run.finish(out, 60.0)
    finally:
        run.finish(out, 1.0)
    assert code == 130, console
    assert "Traceback" not in console
    assert any(ln.startswith("interrupted (SIGINT) while compiling kernels (")
               and ln.endswith("; no process was started") for ln in console.splitlines())
    assert "compiled " not in console and "stopping every process" not in console
    assert not (out / "pids.json").exists()


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_children_stopped_while_starting_leave_one_line_each(scenario_file, tmp_path,
                                                             signame):
    """GIVEN `run` whose children have just been started (still importing numba and Zenoh)
    WHEN `run` gets SIGINT or SIGTERM THEN it exits 130 / 143, each child's log ends in one
    line naming the signal (no traceback) and the console says the run was stopped before the
    flight started instead of blaming the SITL."""
    out = tmp_path / "run"
    run = _Run(Path(__file__).resolve().parents[1],
               ["--scenario", str(scenario_file), "--out", str(out), "--duration", "5",
                "--no-progress"])
    try:
        _wait_file(out / "pids.json", run.proc, 120.0)
        time.sleep(0.3)
        run.proc.send_signal(getattr(signal, signame))
        code, console = run.finish(out, 60.0)
    finally:
        run.finish(out, 1.0)
    assert code == 128 + getattr(signal, signame), console
    assert "Traceback" not in console
    assert "SITL left no truth record" not in console
    starting = 0
    for name in CHILDREN:
        log = (out / f"{name}.log").read_text()
        assert "Traceback" not in log, (name, log)
        lines = [ln for ln in log.splitlines() if ln.strip()]
        assert lines, name
        starting += "while starting, before the flight" in lines[-1]
        assert signame in lines[-1] or "stopped" in lines[-1], (name, lines[-1])
    if starting == len(CHILDREN):   # nothing flown: the console says so
        assert f"the run was stopped ({signame}) before the flight started" in console
    assert starting, "no child was caught starting: the signal came too late"


def test_report_recovers_a_run_whose_parent_was_killed(scenario_file, tmp_path):
    """GIVEN a run in flight WHEN `run` is killed (SIGKILL: the children end through
    PR_SET_PDEATHSIG, nobody gathers) THEN run.json says how to recover, and `flightstack
    report DIR` writes metrics.json (recovered, completed false) and telemetry.npz from the
    records left, then the plots; no traceback."""
    out = tmp_path / "run"
    run = _Run(Path(__file__).resolve().parents[1],
               ["--scenario", str(scenario_file), "--out", str(out), "--duration", "30",
                "--no-progress"])
    pids: dict = {}
    try:
        pids = wait_in_flight(run.proc, out, t_min=1.0)
        run.proc.kill()
        run.proc.wait()
        deadline = time.monotonic() + 10.0
        while any(pid_alive(p) for p in pids.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(pid_alive(p) for p in pids.values())
        assert not (out / "metrics.json").exists()
        assert "flightstack report DIR" in json.loads((out / "run.json").read_text())["recover"]
        rep = subprocess.run([sys.executable, "-P", "-m", "flightstack", "report", str(out)],
                             stdin=subprocess.DEVNULL, capture_output=True, text=True,
                             timeout=300)
    finally:
        run.finish(out, 1.0)
        kill_pids(pids.values())
    assert rep.returncode == 0, rep.stderr
    assert "Traceback" not in rep.stdout + rep.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and "recovered" in m
    with np.load(out / "telemetry.npz") as z:
        assert len(z["t"]) > 50 and z["t"][-1] >= 1.0
    assert list(out.glob("*.png"))
    assert not list(out.glob("*.rec"))


def test_a_stop_wrapped_while_a_class_is_made_is_still_a_stop():
    """GIVEN a KeyboardInterrupt raised inside a class attribute's ``__set_name__`` (where a stop
    signal can land while a child imports a module of dataclasses) WHEN it surfaces (Python
    3.11: as ``RuntimeError: Error calling __set_name__``, the interrupt its cause) THEN the
    child's start-up handling (cli.stop_in_chain) takes it for a stop, one line and no
    traceback; a RuntimeError of its own, or one raised from a ValueError, is no stop."""
    from flightstack.cli import stop_in_chain

    class Interrupting:
        def __set_name__(self, owner, name):
            raise KeyboardInterrupt

    caught = None
    try:
        class Made:   # noqa: F841 - made to raise
            field = Interrupting()
    except BaseException as exc:  # noqa: BLE001 - the point of the test
        caught = exc
    assert caught is not None
    assert stop_in_chain(caught)
    assert not stop_in_chain(RuntimeError("of its own"))
    try:
        try:
            raise ValueError("bad value")
        except ValueError as inner:
            raise RuntimeError("wrapped") from inner
    except RuntimeError as exc:
        assert not stop_in_chain(exc)
