"""flightstack.accel: the kernels' LLVM optimisation level (1 unless $NUMBA_OPT says) and its
place in the cache digest."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from flightstack import accel

pytestmark = pytest.mark.skipif(not accel.available(), reason="numba not installed")

ROOT = Path(__file__).resolve().parent.parent
PROBE = ("import numba, flightstack.accel as a, flightstack.mathutil as m; "
         "print(int(numba.config.OPT), a.source_digest([m]))")


def _probe(env_opt: str | None, numba_first: bool = False) -> tuple[int, str]:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_OPT"}
    env["PYTHONPATH"] = str(ROOT)
    if env_opt is not None:
        env["NUMBA_OPT"] = env_opt
    code = ("import numba; " if numba_first else "") + PROBE
    out = subprocess.run([sys.executable, "-P", "-c", code], env=env, capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()
    return int(out[0]), out[1]


def test_level_2_unless_numba_opt_is_set_and_the_level_keys_the_cache():
    """GIVEN no NUMBA_OPT WHEN accel is imported (before or after numba itself) THEN numba
    optimises at accel.OPT_LEVEL; GIVEN NUMBA_OPT=3 THEN 3, and the cache digest of the same
    sources differs between the two levels (no cache compiled at one level is read at the
    other)."""
    lvl, digest = _probe(None)
    assert lvl == int(accel.OPT_LEVEL) == 1
    assert _probe(None, numba_first=True) == (lvl, digest)
    lvl3, digest3 = _probe("3")
    assert lvl3 == 3
    assert digest3 != digest
