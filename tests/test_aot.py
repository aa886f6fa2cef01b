"""The firmware core built ahead of time (flightstack.aot) against numba's JIT core: the type
fingerprint against numba's own typing, a flight's firmware logs bit for bit, and the refusals
(a module built for other types, a file that is not a module)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from flights import mode_plan, near_obstacle_scenario

from flightstack import aot, kcache
from flightstack.autopilot import Mode
from flightstack.kernels import firmware_kernel
from flightstack.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]


class _P(NamedTuple):
    a: float
    b: np.ndarray


class _Q(NamedTuple):
    a: float
    b: np.ndarray


def _values() -> list:
    """Values of many numba types, some pairs alike, some alike but for one property."""
    base = np.zeros((3, 4))
    ro = np.zeros(3)
    ro.flags.writeable = False
    raw = np.zeros(3 * 8 + 1, dtype=np.uint8)
    unaligned = raw[1:].view(np.float64)
    return [np.zeros(3), np.ones(3), np.zeros(3, dtype=np.float32), np.zeros(3, dtype=np.int64),
            np.zeros((3, 1)), base, base.T, base[:, ::2], np.asfortranarray(np.zeros((2, 2))),
            ro, unaligned, np.zeros(0), 1.0, 2.5, 1, 7, True, False, np.float64(1.0),
            np.float32(1.0), np.int64(3), np.bool_(True), (1.0, 2.0), (1.0, 2), (np.zeros(3),),
            _P(1.0, np.zeros(3)), _Q(1.0, np.zeros(3)), _P(1.0, np.zeros(2, dtype=np.int64)),
            _P(2.0, np.zeros(5))]


def test_fingerprint_equal_exactly_when_numba_types_are():
    """GIVEN values of arrays (dtypes, dimensions, C / F / any layout, read-only, unaligned),
    scalars, tuples and two NamedTuple classes of equal fields THEN for every pair the
    fingerprints are equal exactly when numba types the two values alike."""
    import numba

    vals = _values()
    for x, y in itertools.combinations_with_replacement(vals, 2):
        same = numba.typeof(x) == numba.typeof(y)
        assert (aot.type_fingerprint(x) == aot.type_fingerprint(y)) == same, (
            numba.typeof(x), numba.typeof(y))


@pytest.mark.parametrize("value", [2 ** 63, "text", None, [1.0], {"a": 1}])
def test_fingerprint_refuses_what_the_core_does_not_take(value):
    with pytest.raises(TypeError):
        aot.type_fingerprint(value)


def _flight(scn, duration: float, core_module):
    """The firmware path in one process (noisy sensors), vehicles 0-2 through HOLD,
    TAKEOFF, LAND and back to FORMATION."""
    from flightstack.firmware import VehicleCore
    from flightstack.replay import lockstep
    from sitl.core import SitlCore

    before = mode_plan([(0.2, Mode.HOLD), (0.5, Mode.TAKEOFF), (0.9, Mode.LAND),
                        (1.3, Mode.FORMATION)])
    sitl = SitlCore(scn, duration_s=duration, noise=True)
    vs = [VehicleCore(scn, i, firmware_kernel(True), duration_s=duration, noise=True,
                      core_module=core_module) for i in range(sitl.n)]
    lockstep(sitl, vs, before=before)
    return vs


@pytest.fixture(scope="module")
def core_module(tmp_path_factory):
    """The module built for the paper scenario's vehicle 0 (from the cache when built)."""
    from flightstack.firmware import Firmware

    fw = Firmware(load_scenario("paper"), 0, firmware_kernel(True), noise=True,
                  duration_s=0.01, stages=True)
    return aot.build(fw.kern, *fw.core_arguments())


@pytest.mark.slow
def test_ahead_of_time_core_flies_the_jit_flight_bit_for_bit(tmp_path, core_module):
    """GIVEN the paper flight with noisy sensors (KF, GPS updates, low-passed observers), an
    obstacle sensed from the start and mode changes, 1.8 s, flown once by numba's JIT core and
    once by the module built ahead of time
    THEN every vehicle flew the module, and every array of every firmware log is equal bit for
    bit (NaN where NaN)."""
    scn = load_scenario(near_obstacle_scenario(tmp_path, REPO))
    jit, pre = _flight(scn, 1.8, None), _flight(scn, 1.8, core_module)
    assert all(v.firmware.core_source == "jit" for v in jit)
    assert all(v.firmware.core_source.startswith("ahead of time") for v in pre)
    assert any((v.firmware.obstacle_t >= 0.0).any() for v in pre)   # the obstacle was sensed
    assert all(v.firmware.last_gps is not None for v in pre)        # GPS fixes were taken
    modes = set(np.unique(pre[0].firmware.firmware_log()["mode"]).astype(int))
    assert {Mode.HOLD, Mode.TAKEOFF, Mode.LAND, Mode.FORMATION} <= modes
    for a, b in zip(jit, pre, strict=True):
        la, lb = a.firmware.firmware_log(), b.firmware.firmware_log()
        assert la["t"].size > 0
        for k in la:
            assert la[k].tobytes() == lb[k].tobytes(), k


@pytest.mark.slow
def test_module_is_found_again_and_sidecar_says_what_it_is(core_module):
    """GIVEN the built module THEN the cache gives it back for the same argument types, under
    the firmware kernels' source digest, with a sidecar naming its fingerprint and exports; a
    firmware given no kernel set and no module (a vehicle started by hand) flies it."""
    from flightstack.firmware import Firmware

    fw = Firmware(load_scenario("paper"), 2, None, noise=True, duration_s=0.01, stages=True)
    found = aot.find(*fw.core_arguments())
    assert found is not None and found.path == core_module.path
    fw2 = Firmware(load_scenario("paper"), 1, None, noise=True, duration_s=0.01)
    assert fw2.core_source == f"ahead of time ({core_module.path.name})"
    assert fw2._kern is None   # numba's kernels never asked for
    assert core_module.path.is_relative_to(kcache.cache_base() / aot.firmware_digest())
    side = json.loads(aot.sidecar(core_module.path).read_text())
    assert side["fingerprint"] == core_module.fingerprint
    assert side["exports"] == list(aot.EXPORTS)


def test_module_built_for_other_types_is_refused():
    """GIVEN a core module whose fingerprint is not the firmware's arguments' THEN the firmware
    does not call it: numba's JIT core flies, and the refusal is told."""
    from flightstack.firmware import Firmware

    def never(*_args):
        raise AssertionError("called a module built for other types")

    other = aot.CoreModule(Path("fwcore_other.so"), "other types", never, never)
    fw = Firmware(load_scenario("paper"), 0, firmware_kernel(True), noise=False,
                  duration_s=0.01, core_module=other)
    assert fw.core_source == "jit"
    assert "fwcore_other.so was built for other argument types" in fw.core_module_refused


def test_plain_kernels_keep_the_python_core_even_with_a_module():
    """GIVEN the plain (Python) kernel set and a module THEN the Python core runs: the
    reference path stays the reference."""
    from flightstack.firmware import Firmware

    def never(*_args):
        raise AssertionError("called the module")

    fw = Firmware(load_scenario("paper"), 0, firmware_kernel(False), noise=False,
                  duration_s=0.01)
    core_args, kf_args = fw.core_arguments()
    mod = aot.CoreModule(Path("fwcore_x.so"), aot.core_fingerprint(core_args, kf_args),
                         never, never)
    fw2 = Firmware(load_scenario("paper"), 0, firmware_kernel(False), noise=False,
                   duration_s=0.01, core_module=mod)
    assert fw.core_source == fw2.core_source == "python"


def test_load_refuses_what_is_not_a_built_module(tmp_path, monkeypatch):
    """GIVEN no file, a file without its sidecar, and a sidecar beside a file that is not an
    extension module THEN load raises (ValueError / ImportError or OSError) and find, pointed
    at a cache holding only the broken file, finds nothing."""
    with pytest.raises(ValueError, match="sidecar"):
        aot.load(tmp_path / "fwcore_missing.so")
    bad = tmp_path / "fwcore_bad.cpython-311-x86_64-linux-gnu.so"
    bad.write_bytes(b"not an ELF file")
    with pytest.raises(ValueError, match="sidecar"):
        aot.load(bad)
    (tmp_path / "fwcore_bad.json").write_text(json.dumps({"fingerprint": "x"}))
    with pytest.raises((ImportError, OSError)):
        aot.load(bad)
    from flightstack.firmware import Firmware

    monkeypatch.setenv("FLIGHTSTACK_CACHE_DIR", str(tmp_path / "cache"))
    fw = Firmware(load_scenario("paper"), 0, firmware_kernel(False), noise=False,
                  duration_s=0.01)
    core_args, kf_args = fw.core_arguments()
    fp = aot.core_fingerprint(core_args, kf_args)
    path = aot.module_path(fp)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not an ELF file")
    aot.sidecar(path).write_text(json.dumps({"fingerprint": fp}))
    assert aot.find(core_args, kf_args) is None


@pytest.mark.slow
def test_environment_turns_it_off(core_module, monkeypatch):
    """GIVEN the built module and FLIGHTSTACK_AOT=0 THEN nothing finds it and a firmware given
    no kernel set flies numba's JIT core."""
    from flightstack.firmware import Firmware

    monkeypatch.setenv(aot.AOT_ENV, "0")
    fw = Firmware(load_scenario("paper"), 1, None, noise=True, duration_s=0.01)
    assert aot.find(*fw.core_arguments()) is None
    assert fw.core_source == "jit"


def test_no_c_compiler_is_a_clear_refusal(tmp_path, monkeypatch):
    """GIVEN an empty cache and a C compiler that does not exist (CC) THEN build refuses with
    the reason before compiling anything (`run` then says so and flies numba's JIT core)."""
    from flightstack.firmware import Firmware

    _, probe = aot._import_pycc()
    monkeypatch.setenv("FLIGHTSTACK_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    fw = Firmware(load_scenario("paper"), 0, firmware_kernel(False), noise=False,
                  duration_s=0.01)
    probe.cache_clear()   # numba keeps the probe's first answer for the process
    try:
        with pytest.raises(RuntimeError, match="no working C compiler"):
            aot.build(fw.kern, *fw.core_arguments())
    finally:
        probe.cache_clear()
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("*.so"))


@pytest.mark.slow
def test_traced_callee_types_are_the_ones_numba_infers_in_the_core():
    """GIVEN the core's direct callees traced from the plain core (what `run`'s second process
    compiles ahead of the core) THEN every traced signature is among the call signatures numba
    infers compiling the core itself: compiled aside, they are the core's, found in the cache."""
    import numba

    from flightstack.firmware import Firmware

    kern = firmware_kernel(True)
    fw = Firmware(load_scenario("paper"), 0, kern, noise=True, duration_s=0.01, stages=True)
    core_args, _ = fw.core_arguments()
    traced = aot.traced_callees(core_args)
    assert set(aot.ASIDE_CALLEES) <= set(traced)
    assert len(traced) >= 10   # the stages: kinematics, observers, laws, outputs, ...
    fresh = numba.njit(kern.firmware_core_step.py_func)   # not from the cache: typed here
    fresh.compile(tuple(fresh.typeof_pyval(a) for a in core_args))
    cres = next(iter(fresh.overloads.values()))
    calls = {tuple(s.args) for s in cres.fndesc.calltypes.values() if s is not None}
    for name, values in traced.items():
        disp = getattr(kern, name)
        for args in values:
            assert tuple(disp.typeof_pyval(a) for a in args) in calls, name
