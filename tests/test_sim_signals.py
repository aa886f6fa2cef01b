"""Stop signals sent to a real ``flightstack sim`` process (flightstack.record.CommandSignals).

Before: SIGINT while the compiled flight ran crashed the process (exit -11 in the numba
dispatcher, no metrics.json); SIGTERM during a cold compile killed it silently (exit -15); the
firmware replay left no metrics.json. Now the flight (1 s chunks of simulated time) ends after
the chunk the signal arrived in, the run folder holds what was flown, and the exit status is
128 + the signal's number (docs/reliability.md).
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

pytestmark = pytest.mark.slow


class _Sim:
    """``python -P -m flightstack sim ...`` with its stderr read line by line (``\\r`` too)."""

    def __init__(self, repo_root: Path, args: list[str], env: dict[str, str] | None = None):
        env = dict(env if env is not None else os.environ)
        env["PYTHONPATH"] = str(repo_root)
        self.proc = subprocess.Popen([sys.executable, "-P", "-m", "flightstack", "sim", *args],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, env=env, text=True)
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.err.extend(part for part in line.split("\r") if part.strip())

    def wait_for(self, text: str, timeout_s: float) -> None:
        """Wait until a stderr line contains ``text``; fail if the process ends first."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in ln for ln in self.err):
                return
            if self.proc.poll() is not None:
                pytest.fail(f"sim ended ({self.proc.returncode}) before {text!r}:\n"
                            + "\n".join(self.err))
            time.sleep(0.05)
        pytest.fail(f"no {text!r} within {timeout_s:g} s:\n" + "\n".join(self.err))

    def __enter__(self) -> _Sim:
        return self

    def __exit__(self, *_exc) -> bool:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        return False

    def stop(self, names: list[str], timeout_s: float) -> tuple[int, str, str, float]:
        """Send the signals ``names`` (0.1 s apart) and wait for the end: exit status, stdout,
        stderr and the seconds from the first signal to the end."""
        t_sig = time.monotonic()
        for i, name in enumerate(names):
            if i:
                time.sleep(0.1)
            self.proc.send_signal(getattr(signal, name))
        code, stdout, err = self.finish(timeout_s)
        return code, stdout, err, time.monotonic() - t_sig

    def finish(self, timeout_s: float) -> tuple[int, str, str]:
        """Exit status, stdout and stderr (the process is killed if it has not ended)."""
        try:
            self.proc.wait(timeout=timeout_s)   # (stdout is a few lines: the pipe cannot fill)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5.0)
        return self.proc.returncode, self.proc.stdout.read(), "\n".join(self.err)


@pytest.fixture(scope="module")
def warm_kernels(paper_scenario):
    """The chain and the firmware kernels in numba's disk cache (the processes load them)."""
    from flightstack.replay import replay
    from flightstack.sim import fly_scenario

    fly_scenario(paper_scenario, duration_s=0.01)
    replay(paper_scenario, duration_s=0.01)


def _assert_interrupted_folder(out: Path, signame: str, full_s: float) -> dict:
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["completed"] is False
    assert metrics["stop_reason"] == f"interrupted ({signame})"
    assert 0.0 < metrics["duration_s"] < full_s
    meta = json.loads((out / "meta.json").read_text())
    assert meta["stop_reason"] == metrics["stop_reason"]
    with np.load(out / "telemetry.npz") as z:
        t = z["t"]
        assert len(t) > 10 and t[-1] == pytest.approx(metrics["duration_s"])
        assert all(len(z[k]) == len(t) for k in z.files)
    return metrics


@pytest.mark.parametrize("signals", [["SIGINT"], ["SIGINT", "SIGINT"], ["SIGTERM"]],
                         ids=["sigint", "sigint_twice", "sigterm"])
def test_signal_in_flight_ends_sim_and_keeps_what_was_flown(tmp_path, repo_root, warm_kernels,
                                                            signals):
    """GIVEN `sim` flying a 300 s paper flight (compiled, in 1 s chunks) WHEN SIGINT (once or
    twice, 0.1 s apart) or SIGTERM arrives 1 s into the flight THEN it exits 130 / 143 within
    3 s, with telemetry.npz, meta.json and metrics.json (completed false, stop_reason
    "interrupted (SIG...)") of what was flown, no plots and no traceback."""
    out = tmp_path / "run"
    with _Sim(repo_root, ["--scenario", "paper", "--duration", "300", "--out", str(out)]) as sim:
        sim.wait_for("flying 300 s of simulated time", 120.0)
        time.sleep(1.0)
        code, stdout, err, took = sim.stop(signals, 30.0)
    assert code == 128 + getattr(signal, signals[0]), err
    assert took < 3.0, err
    assert "Traceback" not in err + stdout
    assert f"interrupted ({signals[0]}): the flight stopped at t = " in err
    _assert_interrupted_folder(out, signals[0], 300.0)
    assert not list(out.glob("*.png"))


def test_sigint_ends_the_firmware_replay_with_metrics(tmp_path, repo_root, warm_kernels):
    """GIVEN `sim --firmware` replaying 60 s WHEN SIGINT arrives once the flight reports its
    progress THEN it exits 130 within 3 s with the run folder of what was flown (metrics.json
    included: before, none)."""
    out = tmp_path / "fw"
    with _Sim(repo_root, ["--firmware", "--scenario", "paper", "--duration", "60",
                          "--no-plots", "--out", str(out)]) as sim:
        sim.wait_for("t =   0.00 s", 120.0)
        time.sleep(1.0)
        code, stdout, err, took = sim.stop(["SIGINT"], 30.0)
    assert code == 130, err
    assert took < 3.0, err
    assert "Traceback" not in err + stdout
    _assert_interrupted_folder(out, "SIGINT", 60.0)


def test_sigterm_during_a_cold_compile_exits_143_with_one_line(tmp_path, repo_root):
    """GIVEN `sim` with an empty numba cache WHEN SIGTERM arrives while the kernels compile
    THEN it exits 143 within 30 s, saying in one line what it was doing, no traceback (before:
    killed by the signal, exit -15, no message)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("FLIGHTSTACK_CACHE_DIR", "NUMBA_CACHE_DIR")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    with _Sim(repo_root, ["--scenario", "paper", "--duration", "5", "--no-plots", "--out",
                          str(tmp_path / "run")], env) as sim:
        sim.wait_for("compiling kernels: 3/", 120.0)
        code, stdout, err, took = sim.stop(["SIGTERM"], 60.0)
    assert code == 143, err
    assert took < 30.0, err
    assert "Traceback" not in err + stdout
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted (SIGTERM) while compiling kernels (")
    assert last.endswith("; nothing was flown")
    assert "compiled " not in err   # no summary as if the compilation had finished
