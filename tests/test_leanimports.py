"""flightstack.leanimports: the vehicle and SITL processes import filterpy's Kalman filter and
numba's BLAS without scipy's packages (docs/performance.md, "Memory of the `run` processes").

Each import check runs in a fresh interpreter (``python -P -c``, this tree on PYTHONPATH): the
test process itself has filterpy and scipy imported as they are, and keeps them so.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from flights import finish, paper_on_ports

REPO = Path(__file__).resolve().parents[1]

#: What a vehicle loads of filterpy: the deferred packages and the two modules it uses.
VEHICLE_FILTERPY = ["filterpy", "filterpy.common", "filterpy.common.helpers", "filterpy.kalman",
                    "filterpy.kalman.kalman_filter", "filterpy.stats"]
FILTERPY_DEFERRED = ["filterpy", "filterpy.common", "filterpy.kalman", "filterpy.stats"]

#: What may stay of scipy besides its top package: the deferred scipy.linalg and the BLAS
#: (and LAPACK) extension modules numba calls.
SCIPY_EXTRA = {"scipy.linalg", "scipy.linalg.cython_blas", "scipy.linalg.cython_lapack"}

HIL_PORT, BUS_PORT, GCS_PORT = 25760, 26660, 29870


def _python(code: str, *args: str, timeout: float = 300.0) -> str:
    """Run ``code`` in a fresh ``python -P`` with this tree first on the path; its stdout."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-P", "-c", code, *args], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=timeout, check=False)
    assert res.returncode == 0, res.stderr
    return res.stdout


def _json_line(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def scipy_top() -> set[str]:
    """The modules ``import scipy`` alone loads (numba's own import does this much)."""
    return set(_json_line(_python(
        "import sys, json, scipy\n"
        "print(json.dumps(sorted(n for n in sys.modules if n.split('.')[0] == 'scipy')))")))


_VEHICLE_IMPORTS = """
import importlib, json, sys
from flightstack.leanimports import install, deferred_packages
done = install(filterpy=True)
import flightstack.vehicle            # what `flightstack vehicle` imports
from flightstack.kernels import firmware_kernel
firmware_kernel(True)                 # its compiled kernels, as the process loads them
from filterpy.kalman import KalmanFilter
mod = sys.modules[KalmanFilter.__module__]
print(json.dumps({"done": done, "module": KalmanFilter.__module__, "file": mod.__file__,
                  "filterpy_dir": importlib.util.find_spec(
                      "filterpy").submodule_search_locations[0],
                  "scipy": sorted(n for n in sys.modules if n.split(".")[0] == "scipy"),
                  "filterpy": sorted(n for n in sys.modules if n.split(".")[0] == "filterpy"),
                  "matplotlib": [n for n in sys.modules if n.split(".")[0] == "matplotlib"],
                  "deferred": deferred_packages()}))
"""


def test_vehicle_imports_give_filterpys_own_kalman_filter_without_scipys_packages(scipy_top):
    """GIVEN a fresh interpreter WHEN it imports as `flightstack vehicle` does (install, then
    flightstack.vehicle, its kernels) THEN KalmanFilter is filterpy's class from filterpy's
    kalman_filter.py, and of scipy only its top package and the deferred scipy.linalg are
    loaded (no scipy.stats, no scipy.linalg __init__), no matplotlib."""
    r = _json_line(_python(_VEHICLE_IMPORTS))
    assert r["done"] == {"scipy_linalg": True, "filterpy": True}
    assert r["module"] == "filterpy.kalman.kalman_filter"
    assert Path(r["file"]) == Path(r["filterpy_dir"]) / "kalman" / "kalman_filter.py"
    assert set(r["scipy"]) <= scipy_top | SCIPY_EXTRA, sorted(set(r["scipy"]) - scipy_top)
    assert not any(n.startswith(("scipy.stats", "scipy.sparse", "scipy.linalg._"))
                   for n in r["scipy"])
    assert r["filterpy"] == VEHICLE_FILTERPY
    assert r["matplotlib"] == []
    assert r["deferred"] == sorted(FILTERPY_DEFERRED + ["scipy.linalg"])


def test_importing_the_estimator_or_calling_cli_main_defers_nothing():
    """GIVEN a fresh interpreter WHEN it imports flightstack.estimator and calls
    cli.main(argv) for a vehicle (as tests do) THEN filterpy and scipy are imported as they are:
    nothing deferred, filterpy.kalman's own __init__ run (scipy.stats loaded)."""
    r = _json_line(_python(
        "import json, sys, tempfile\n"
        "import flightstack.estimator\n"
        "from flightstack import cli\n"
        "from flightstack.leanimports import deferred_packages\n"
        "code = cli.main(['vehicle', '--id', '0', '--out', tempfile.mkdtemp()])\n"
        "print(json.dumps({'code': code, 'deferred': deferred_packages(), 'ukf': hasattr("
        "sys.modules['filterpy.kalman'], 'UnscentedKalmanFilter'), 'stats': 'scipy.stats' in "
        "sys.modules}))"))
    assert r == {"code": 2, "deferred": [], "ukf": True, "stats": True}


def test_deferred_packages_still_give_everything_on_demand():
    """GIVEN filterpy and scipy.linalg deferred WHEN a name their light modules do not define
    is asked for THEN the real package __init__ runs then and serves it."""
    r = _json_line(_python(
        "import json, sys\n"
        "from flightstack.leanimports import install, deferred_packages\n"
        "install()\n"
        "import numpy as np\n"
        "import filterpy, filterpy.kalman, scipy.linalg\n"
        "from filterpy.common import Q_discrete_white_noise\n"
        "from filterpy.kalman import UnscentedKalmanFilter\n"
        "x = scipy.linalg.solve(np.eye(2) * 2.0, np.ones(2))\n"
        "print(json.dumps({'version': filterpy.__version__,"
        " 'ukf': UnscentedKalmanFilter.__module__,"
        " 'q': Q_discrete_white_noise(2, 0.1, 1.0).shape, 'x': x.tolist(),"
        " 'left': deferred_packages()}))"))
    import filterpy

    assert r["version"] == filterpy.__version__
    assert r["ukf"] == "filterpy.kalman.UKF"
    assert r["q"] == [2, 2]
    assert r["x"] == [0.5, 0.5]
    assert "scipy.linalg" not in r["left"]
    assert "filterpy.kalman" not in r["left"] and "filterpy.common" not in r["left"]


_KF_STEPS = """
import json, sys
import numpy as np
from flightstack.leanimports import install
install()
from filterpy.kalman import KalmanFilter
from flightstack.estimator import PositionVelocityKF
sys.path.insert(0, {tests!r})
from test_leanimports import kf_sequence
out = kf_sequence(KalmanFilter, PositionVelocityKF, scipy_before=lambda: sorted(
    n for n in sys.modules if n.startswith(("scipy.stats", "filterpy.stats.stats"))))
np.savez(sys.argv[1], **out)
print(json.dumps({{"module": KalmanFilter.__module__,
                   "stats_after": "scipy.stats" in sys.modules}}))
"""


def kf_sequence(kf_class, pv_class, steps: int = 300, scipy_before=None) -> dict[str, np.ndarray]:
    """``steps`` seeded random predict/update steps of a 6-state ``kf_class`` (full and
    position-only updates, as the estimator makes them) and of the estimator's
    ``pv_class``; every x and P, and the log-likelihoods at the end. ``scipy_before``: called
    just before the first log-likelihood, its result kept (as a string array)."""
    rng = np.random.default_rng(20260514)
    kf = kf_class(dim_x=6, dim_z=6, dim_u=3)
    kf.x = rng.normal(size=(6, 1))
    kf.P = np.diag(rng.uniform(0.1, 2.0, 6))
    A = rng.normal(scale=0.1, size=(6, 6))  # noqa: N806
    kf.F = np.eye(6) + A
    kf.B = rng.normal(size=(6, 3))
    Q = rng.normal(scale=0.05, size=(6, 6))  # noqa: N806
    kf.Q = Q @ Q.T
    kf.H = np.eye(6)
    kf.R = np.diag(rng.uniform(0.01, 0.5, 6))
    H3 = np.hstack((np.eye(3), np.zeros((3, 3))))  # noqa: N806
    R3 = np.eye(3) * 0.2  # noqa: N806
    pv = pv_class(rng.normal(size=3), rng.normal(size=3), 0.3, 0.5, 0.1)
    xs, Ps, pvx, pvP = [], [], [], []  # noqa: N806
    for k in range(steps):
        kf.predict(u=rng.normal(size=(3, 1)))
        pv.predict(rng.normal(size=3), 0.002 * (1 + k % 3))
        if k % 2 == 0:
            kf.update(rng.normal(size=(6, 1)))
            pv.update_gps(rng.normal(size=3), rng.normal(size=3))
        else:
            kf.update(rng.normal(size=(3, 1)), R=R3, H=H3)
            pv.update_gps(rng.normal(size=3))
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
        pvx.append(np.concatenate((pv.p_W, pv.v_W)))
        pvP.append(pv.P)
    seen = scipy_before() if scipy_before is not None else []
    return {"x": np.array(xs), "P": np.array(Ps), "pv_x": np.array(pvx), "pv_P": np.array(pvP),
            "loglik": np.array([kf.log_likelihood, kf.likelihood, kf.mahalanobis]),
            "scipy_before": np.array(seen, dtype=str)}


def test_kf_through_the_vehicles_path_is_bit_identical_and_log_likelihood_works(tmp_path):
    """GIVEN the KF of the deferred path (a fresh interpreter) and filterpy.kalman's KalmanFilter
    imported as usual (here) WHEN both run the same 300 seeded predict/update steps (and the
    estimator's PositionVelocityKF on each) THEN every x and P is bit-identical, and
    log_likelihood / likelihood work there, importing scipy.stats only when first asked."""
    npz = tmp_path / "deferred.npz"
    r = _json_line(_python(_KF_STEPS.format(tests=str(REPO / "tests")), str(npz)))
    assert r == {"module": "filterpy.kalman.kalman_filter", "stats_after": True}
    from flightstack.estimator import PositionVelocityKF

    mine = kf_sequence(KalmanFilter, PositionVelocityKF)
    got = np.load(npz)
    assert list(got["scipy_before"]) == []   # no scipy.stats before the first log-likelihood
    for key in ("x", "P", "pv_x", "pv_P", "loglik"):
        assert got[key].shape == mine[key].shape
        assert got[key].tobytes() == mine[key].tobytes(), key
    assert np.isfinite(got["loglik"]).all()


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_run_children_have_no_matplotlib_and_only_scipys_top_and_blas(tmp_path, scipy_top):
    """GIVEN a real 1 s `flightstack run` (paper scenario, moved ports) WHEN its SITL and
    vehicle processes end THEN each one's own record of sys.modules (sitl.json,
    vehicle_<i>.json) shows no matplotlib, of scipy only its top package, the deferred
    scipy.linalg (its __init__ not run) and the BLAS extension numba calls; of filterpy (the
    vehicles) the deferred packages, kalman_filter.py and helpers.py only; the vehicles fly
    the core built ahead of time and import neither numba nor llvmlite."""
    scn = paper_on_ports(tmp_path, REPO, HIL_PORT, BUS_PORT, GCS_PORT)
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "flightstack", "run", "--scenario", str(scn),
                             "--out", str(out), "--duration", "1", "--no-plots",
                             "--no-progress"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    code, stdout = finish(proc, out, 400.0)
    assert code == 0, stdout
    infos = {"sitl": json.loads((out / "sitl.json").read_text())}
    for i in range(4):
        infos[f"vehicle {i}"] = json.loads((out / f"vehicle_{i}.json").read_text())
    for who, info in infos.items():
        m = info["modules"]
        assert info["pid"] != os.getpid()
        assert m["matplotlib"] == 0, who
        scipy_names = set(m["scipy_modules"])
        assert m["scipy"] == len(scipy_names), who
        assert scipy_names <= scipy_top | SCIPY_EXTRA, (who, sorted(scipy_names - scipy_top))
        assert "scipy.linalg" in m["deferred"], who
        if who == "sitl":
            assert m["filterpy"] == 0
        else:
            assert m["filterpy_modules"] == VEHICLE_FILTERPY, who
            assert set(FILTERPY_DEFERRED) <= set(m["deferred"]), who
            # the core built ahead of time (flightstack.aot): no numba, no LLVM
            assert info["core"].startswith("ahead of time"), who
            assert m["numba"] == 0 and m["llvmlite"] == 0, who
