"""The compiled firmware core (flightstack.fwcore) against its references: filterpy's Kalman
propagation, the output stage of mixers.output, and the Python stages of the firmware step
flown on the same inputs (modes, a lost neighbour, obstacles, noisy sensors)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from flights import mode_plan, near_obstacle_scenario

from flightstack import fwcore
from flightstack.autopilot import Mode
from flightstack.estimator import PositionVelocityKF
from flightstack.kernels import entry_point, firmware_kernel
from flightstack.scenario import load_scenario
from mixers.output import OutputParams, OutputState, output_step

REPO = Path(__file__).resolve().parents[1]
KERNELS = [pytest.param(False, id="python"), pytest.param(True, id="compiled")]


def _filterpy_predict(x, P, a, dt, var):  # noqa: N803
    """filterpy's KalmanFilter.predict on the model PositionVelocityKF builds."""
    kf = KalmanFilter(dim_x=6, dim_z=6, dim_u=3)
    kf.x, kf.P = x.copy(), P.copy()
    F = np.eye(6)  # noqa: N806
    F[0:3, 3:6] = dt * np.eye(3)
    B = np.zeros((6, 3))  # noqa: N806
    B[0:3, :] = 0.5 * dt * dt * np.eye(3)
    B[3:6, :] = dt * np.eye(3)
    kf.F, kf.B, kf.Q = F, B, (B @ B.T) * var
    u = np.asarray(a, dtype=float).reshape(3, 1)
    if not np.all(np.isfinite(u)):
        u = np.zeros((3, 1))
    kf.predict(u=u)
    return kf.x, kf.P


@pytest.mark.parametrize("compiled", KERNELS)
def test_kf_predict_equals_filterpy(compiled):
    kern = firmware_kernel(compiled)
    rng = np.random.default_rng(12)
    worst = 0.0
    for k in range(300):
        A = rng.normal(size=(6, 6))  # noqa: N806
        P = A @ A.T * rng.uniform(1e-4, 10.0) + 1e-6 * np.eye(6)  # noqa: N806
        x = rng.normal(scale=20.0, size=(6, 1))
        a = rng.normal(scale=5.0, size=3)
        if k % 25 == 0:
            a[k % 3] = [np.nan, np.inf, -np.inf][k % 3]
        dt = rng.uniform(0.0002, 0.02)
        var = rng.uniform(0.0, 4.0)
        xr, Pr = _filterpy_predict(x, P, a, dt, var)  # noqa: N806
        kern.kf_predict(x, P, a, dt, var)
        scale_x = max(1.0, float(np.max(np.abs(xr))))
        scale_p = max(1.0, float(np.max(np.abs(Pr))))
        worst = max(worst, float(np.max(np.abs(x - xr))) / scale_x,
                    float(np.max(np.abs(P - Pr))) / scale_p)
    assert worst <= 1e-12, worst


def test_kf_arrays_propagated_in_place_then_corrected_by_filterpy():
    """The firmware's use: the core propagates filterpy's own arrays, filterpy corrects them;
    the same sequence through PositionVelocityKF.predict agrees to 1e-12."""
    kern = firmware_kernel(True)
    ref = PositionVelocityKF([1.0, 2.0, 3.0], [0.1, 0.0, -0.2], 0.3, 0.5, 0.1)
    kf = PositionVelocityKF([1.0, 2.0, 3.0], [0.1, 0.0, -0.2], 0.3, 0.5, 0.1)
    rng = np.random.default_rng(3)
    for k in range(400):
        a = rng.normal(size=3)
        dt = 0.002 if k % 7 else 0.0021
        ref.predict(a, dt)
        x, P = kf.arrays()  # noqa: N806
        kern.kf_predict(x, P, a, kf.propagation_dt(dt), kf.accel_var)
        if k % 50 == 49:
            fix_p, fix_v = rng.normal(size=3), rng.normal(size=3)
            ref.update_gps(fix_p, fix_v)
            kf.update_gps(fix_p, fix_v)
    assert np.max(np.abs(kf.p_W - ref.p_W)) <= 1e-12
    assert np.max(np.abs(kf.v_W - ref.v_W)) <= 1e-12
    assert np.max(np.abs(kf.P - ref.P)) <= 1e-12 * max(1.0, float(np.max(np.abs(ref.P))))


@pytest.mark.parametrize("compiled", KERNELS)
def test_output_stage_equals_output_step(compiled):
    kern = firmware_kernel(compiled)
    rng = np.random.default_rng(5)
    for k in range(400):
        w_min = rng.uniform(0.0, 300.0)
        p = OutputParams(w_min, w_min + rng.uniform(100.0, 900.0), 1000.0,
                         rng.uniform(1800.0, 2000.0), rng.uniform(0.0, 0.3),
                         [0.0, 1.0, rng.uniform(0.0, 1.0)][k % 3],
                         [0.0, rng.uniform(0.5, 20.0)][k % 2])
        prev = rng.uniform(0.0, 1.0, size=4)
        omega = rng.uniform(p.omega_min - 100.0, p.omega_max + 100.0, size=4)
        if k % 10 == 0:
            omega[k % 4] = [np.nan, np.inf, -np.inf, 0.0][k % 4]
        armed = k % 9 != 0
        dt = rng.uniform(0.0, 0.02)
        st_ref, out_ref, pwm_ref = output_step(OutputState(prev.copy()), omega, armed, p, dt)
        state = prev.copy()
        out, pwm = np.empty(4), np.empty(4)
        kern.output_stage(state, omega, armed, p.omega_min, p.omega_max, p.pwm_min_us,
                          p.pwm_max_us, p.spin_min, p.thrust_expo, p.slew_rate, dt, out, pwm)
        assert np.array_equal(out, out_ref), k
        assert np.array_equal(pwm, pwm_ref), k
        assert np.array_equal(state, st_ref.out), k


def _flight(scn, duration, stages, before=None):
    from flightstack.firmware import VehicleCore
    from flightstack.replay import lockstep
    from sitl.core import SitlCore
    kern = firmware_kernel(True)
    sitl = SitlCore(scn, duration_s=duration, noise=True)
    vs = [VehicleCore(scn, i, kern, duration_s=duration, noise=True, stages=stages)
          for i in range(sitl.n)]
    lockstep(sitl, vs, before=before)
    return vs


def _assert_close(a_vs, b_vs, tol):
    for a, b in zip(a_vs, b_vs, strict=True):
        la, lb = a.firmware.firmware_log(), b.firmware.firmware_log()
        assert la["t"].size > 0
        for k in la:
            assert la[k].shape == lb[k].shape, k
            assert np.allclose(la[k], lb[k], rtol=0.0, atol=tol), (k, np.max(np.abs(la[k] - lb[k])))


def test_core_flies_the_stages_flight_with_noise(tmp_path):
    """The paper flight with noisy sensors (KF, GPS updates, low-passed observers) and its
    obstacle sensed, 2 s: the core's log equals the stages' to rounding."""
    scn = load_scenario(near_obstacle_scenario(tmp_path, REPO))
    a, b = _flight(scn, 2.0, True), _flight(scn, 2.0, False)
    assert any((v.firmware.obstacle_t >= 0.0).any() for v in b)   # the obstacle was sensed
    assert all(v.firmware.last_gps is not None for v in b)        # GPS fixes were taken
    _assert_close(a, b, 1e-9)


def test_core_flies_the_stages_modes_and_a_lost_neighbour():
    """HOLD, TAKEOFF, LAND and back to FORMATION, with vehicle 3's bus messages frozen
    after 0.3 s (stale, then lost): both paths fly the same."""
    scn = load_scenario("paper")
    before = mode_plan([(0.2, Mode.HOLD), (0.5, Mode.TAKEOFF), (0.9, Mode.LAND),
                        (1.3, Mode.FORMATION)])

    def flight(stages):
        from flightstack.firmware import VehicleCore
        from flightstack.replay import lockstep
        from sitl.core import SitlCore
        kern = firmware_kernel(True)
        sitl = SitlCore(scn, duration_s=1.8, noise=True)
        vs = [VehicleCore(scn, i, kern, duration_s=1.8, noise=True, stages=stages)
              for i in range(sitl.n)]
        real = [v.step for v in vs]

        held: dict[int, object] = {}

        def silent_after(i):
            def step(imu, neighbours):
                if 3 in neighbours:
                    if imu.t_usec * 1e-6 <= 0.3:
                        held[i] = neighbours[3]
                    elif i in held:   # vehicle 3's last message before 0.3 s, ageing
                        neighbours = dict(neighbours)
                        neighbours[3] = held[i]
                return real[i](imu, neighbours)
            return step
        for i, v in enumerate(vs):
            v.step = silent_after(i)
        lockstep(sitl, vs, before=before)
        return vs

    a, b = flight(True), flight(False)
    modes = set(np.unique(a[0].firmware.firmware_log()["mode"]).astype(int))
    assert {Mode.HOLD, Mode.TAKEOFF, Mode.LAND, Mode.FORMATION} <= modes
    assert a[0].firmware.counters.neighbour_lost > 0
    assert a[0].firmware.counters.neighbour_lost == b[0].firmware.counters.neighbour_lost
    _assert_close(a, b, 1e-9)


def test_stage_methods_and_core_steps_mix():
    """A stage method that rebinds the state (as tests do) is taken up by the next core step."""
    scn = load_scenario("paper")
    vs = _flight(scn, 0.2, False)
    fw = vs[0].firmware
    fw.d_hat = np.full(3, 2.0)          # rebound, as a stage would
    fw.omega_cmd = np.full(4, 123.0)
    fw._core_in()
    assert np.array_equal(fw.core.d_hat, np.full(3, 2.0))
    assert fw.d_hat is fw.core.d_hat and fw.omega_cmd is fw.core.omega_cmd


def test_entry_point_of_a_plain_function_is_itself():
    kern = firmware_kernel(False)
    assert entry_point(kern.kf_predict, ()) is kern.kf_predict
    compiled = firmware_kernel(True)
    x, P = np.zeros((6, 1)), np.eye(6)  # noqa: N806
    ep = entry_point(compiled.kf_predict, (x, P, np.ones(3), 0.01, 1.0))
    ep(x, P, np.ones(3), 0.01, 1.0)
    assert x[3, 0] == pytest.approx(0.01)


def test_core_state_fields_match_flag_and_scalar_tables():
    assert fwcore.N_FLAGS == max(v for k, v in vars(fwcore).items()
                                 if k.startswith("F_")) + 1
    assert fwcore.N_SCAL == max(v for k, v in vars(fwcore).items()
                                if k.startswith("S_")) + 1


WARM_UP_CHECK = """
from flightstack import kernels
from flightstack.replay import replay
from flightstack.scenario import load_scenario

def loaded():
    return {(key, name) for key, k in kernels._COMPILED.items()
            for name, f in k.functions().items() if getattr(f, "overloads", None)}

scn = load_scenario("paper")
replay(scn, duration_s=0.01)      # run's warm-up flight
after_warm_up = loaded()
replay(scn, duration_s=0.5)       # GPS fixes, position steps, the leader, 250 steps
missing = sorted(name for _key, name in loaded() - after_warm_up)
print("MISSING", missing)
"""


def test_run_warm_up_loads_every_kernel_a_flight_calls():
    """`run` compiles (or loads) the kernels in a 0.01 s replay before the vehicles start; a
    kernel first called later (the Kalman propagation at the first GPS fix did) compiles in
    the vehicle mid-flight and stalls the lockstep. In a fresh process: a 0.5 s flight after
    the warm-up calls no kernel the warm-up did not load."""
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-c", WARM_UP_CHECK], capture_output=True,
                          text=True, timeout=600, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "MISSING []" in proc.stdout, proc.stdout[-2000:]


def test_core_outputs_in_the_chosen_motor_order():
    """MOT_ORDER set in flight (PARAM_SET's path) reorders the core's outputs as it reorders the
    stages' (mixers.output.ORDERINGS): the logs agree, and differ from the paper order's."""
    scn = load_scenario("paper")

    def order(value):
        def before(i, v, imu):
            if imu.t_usec * 1e-6 >= 0.1 and v.firmware.params.value_of("mot.order") != value:
                v.firmware.params.set("MOT_ORDER", value)
        return before

    a = _flight(scn, 0.4, True, before=order(1))
    b = _flight(scn, 0.4, False, before=order(1))
    _assert_close(a, b, 1e-9)
    paper = _flight(scn, 0.4, False)
    pwm_plus = b[0].firmware.firmware_log()["pwm_us"]
    pwm_paper = paper[0].firmware.firmware_log()["pwm_us"]
    late = pwm_plus.shape[0] // 2
    assert np.allclose(pwm_plus[late:], pwm_paper[late:][:, [2, 0, 3, 1]], atol=1e-9)
    assert not np.allclose(pwm_plus[late:], pwm_paper[late:], atol=1e-6)
