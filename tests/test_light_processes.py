"""The vehicle and SITL processes import only what they use (no matplotlib, no scipy), and the
vehicle's own Kalman filter computes exactly what filterpy's did."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flightstack.estimator import LinearKF, PositionVelocityKF

HEAVY = ("matplotlib", "scipy", "filterpy", "pandas")


@pytest.mark.parametrize("modules", [
    ("flightstack.vehicle", "flightstack.cli"),
    ("sitl.server", "flightstack.cli"),
])
def test_child_main_modules_import_no_heavy_packages(modules):
    """GIVEN a fresh interpreter WHEN it imports what `flightstack vehicle` / `flightstack sitl`
    import (their main modules, numba included) THEN neither matplotlib nor scipy is loaded."""
    code = ("import json, sys\n"
            + "".join(f"import {m}\n" for m in modules)
            + "import flightstack.sim\nflightstack.sim.kernel(True)\n"
            + f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=600)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_scipy_still_imports_after_numba():
    """GIVEN numba imported by flightstack.accel WHEN scipy is imported later THEN it works."""
    code = ("import flightstack.accel, sys\nassert 'scipy' not in sys.modules\n"
            "import scipy.linalg\nprint(scipy.linalg.det([[2.0]]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=300)
    assert out.stdout.strip() == "2.0"


def test_linear_kf_is_bit_identical_to_filterpy():
    """GIVEN the KF of PositionVelocityKF and filterpy's KalmanFilter with the same matrices
    WHEN both run 400 random predict / full and position-only updates THEN x and P are equal
    bit for bit at every step."""
    filterpy_kalman = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(7)
    ours = PositionVelocityKF([1.0, -2.0, 3.0], [0.1, 0.0, -0.2], 0.3, 0.5, 0.1)
    ref = filterpy_kalman.KalmanFilter(dim_x=6, dim_z=6, dim_u=3)
    kf = ours._kf
    assert isinstance(kf, LinearKF)
    ref.x, ref.P, ref.H, ref.R = kf.x.copy(), kf.P.copy(), kf.H.copy(), kf.R.copy()
    for step in range(400):
        dt = 0.002 if step % 50 else 0.002 + 1e-3 * rng.random()
        a = rng.normal(size=3)
        ours.predict(a, dt)
        ref.F, ref.B, ref.Q = kf.F, kf.B, kf.Q
        ref.predict(u=a.reshape(3, 1))
        if step % 5 == 0:
            p, v = rng.normal(size=3), rng.normal(size=3)
            if step % 10 == 0:
                ours.update_gps(p, v)
                ref.update(np.concatenate((p, v)).reshape(6, 1))
            else:
                ours.update_gps(p)
                ref.update(p.reshape(3, 1), R=ours._R_pos, H=ours._H_pos)
            ref.P = 0.5 * (ref.P + ref.P.T)
        assert np.array_equal(kf.x, ref.x), step
        assert np.array_equal(kf.P, ref.P), step
