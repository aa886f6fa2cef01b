"""run's first-run warm-up: the simulator's kernels compile in a second process
(flightstack.run._compile_aside) while the parent compiles the firmware's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from flightstack import accel

pytestmark = pytest.mark.skipif(not accel.available(), reason="numba not installed")

ROOT = Path(__file__).resolve().parent.parent

FLY_SITL = """
import io, sys
from flightstack import accel
from flightstack.scenario import load_scenario
from sitl.core import SitlCore
sitl = SitlCore(load_scenario("paper"), duration_s=0.05, noise=True)
out = io.StringIO()
with accel.compile_progress(stream=out):
    for k in range(20):
        sitl.begin_step()
        sitl.armed[:] = k > 2
        sitl.omega_cmd[:] = 400.0 if k > 2 else 0.0
        assert sitl.end_step()
print(repr(out.getvalue()))
"""


def _py(args: list[str], cache: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, FLIGHTSTACK_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-P", *args], env=env, capture_output=True,
                          text=True, timeout=600, check=False)


def test_the_aside_warm_up_compiles_what_the_sitl_flies(tmp_path):
    """GIVEN an empty numba cache WHEN the aside warm-up runs THEN it says what it compiled;
    WHEN it runs again THEN it prints nothing (all from the cache); WHEN a SITL then flies 20
    steps, disarmed and armed, with noise THEN numba compiles nothing more."""
    cache = tmp_path / "cache"
    entry = ["-c", "from flightstack.run import _warm_simulator_main; _warm_simulator_main()",
             "paper", "-"]
    first = _py(entry, cache)
    assert first.returncode == 0, first.stderr
    assert first.stdout.startswith("compiled "), first.stdout
    again = _py(entry, cache)
    assert again.returncode == 0, again.stderr
    assert again.stdout == ""
    fly = _py(["-c", FLY_SITL], cache)
    assert fly.returncode == 0, fly.stderr
    assert fly.stdout.strip() == "''", fly.stdout
