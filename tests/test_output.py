"""Tests of mixers.output: rotor speeds (Eq. (6), Huang et al. 2020) -> normalised -> PWM."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mixers.allocation import speeds_from_wrench
from mixers.output import (
    ORDERINGS,
    YAW_MIRRORED,
    OutputParams,
    OutputState,
    initial_output_state,
    normalised_from_pwm,
    normalised_from_speed,
    output_params_from_airframe,
    output_step,
    pwm_from_normalised,
    reorder,
    servo_raw_from_pwm,
    speed_from_normalised,
    speed_from_thrust_fraction,
    thrust_curve,
    thrust_curve_inverse,
    thrust_fraction,
    unorder,
    validate_output_params,
)
from mixers.vehicle import load_vehicle

VEHICLE = Path(__file__).resolve().parents[1] / "scenarios" / "quad_1200g.toml"
AF = load_vehicle(VEHICLE)
P0 = output_params_from_airframe(AF)  # spin_min 0.1, linear curve, no slew
EPS = np.finfo(float).eps

# Rounding budget of a chain of a few float64 operations on values of order 1 (normalised
# outputs, thrust fractions): 64 ulp covers every step below with room to spare.
TOL_UNIT = 64 * EPS

expo = st.floats(0.0, 1.0)
spin = st.floats(0.0, 0.9)
unit = st.floats(0.0, 1.0)


def params(spin_min=0.1, k=0.0, slew=0.0):
    return OutputParams(AF.omega_min, AF.omega_max, AF.pwm_min_us, AF.pwm_max_us, spin_min, k,
                        slew)


# --- golden: hand-computed PWM for one demand ---------------------------------------------

@pytest.mark.parametrize("k, pwm_expected", [
    (0.0, [1456.3125, 1398.9548, 1405.3279, 1424.4471]),
    (0.65, [1600.7057, 1545.1881, 1551.5761, 1570.3967]),
])
def test_golden_pwm_for_hover_thrust_and_torque(k, pwm_expected):
    """GIVEN the vehicle file (kf 1.42e-5, ktau 8.52e-7, l 0.225 m, omega 100..750 rad/s,
    PWM 1000..2000 us), spin_min 0.1 and MOT_THST_EXPO k
    WHEN T = 11.77 N, tau_B = (0.1, -0.05, 0.02) N m go through Eq. (6) and output_step
    THEN each channel's PWM equals the hand formula and the hand-computed numbers.

    Hand arithmetic (Eq. (6) inverse, all rotors feasible so no saturation):
      a = T/kf = 828873.24, b = tau3/ktau = 23474.18, c = tau1/(kf l) = 31298.90,
      d = tau2/(kf l) = -15649.45;
      w1^2 = (a+b)/4 + c/2 = 228736.31, w2^2 = (a-b)/4 + d/2 = 193525.04,
      w3^2 = (a+b)/4 - c/2 = 197437.40, w4^2 = (a-b)/4 - d/2 = 209174.49 (rad/s)^2;
      t_j = (w_j^2 - 100^2) / (750^2 - 100^2) = (w_j^2 - 10000) / 552500
          = 0.395903, 0.332172, 0.339253, 0.360497;
      k = 0:    c_j = t_j;  k = 0.65: c_j = (-0.35 + sqrt(0.1225 + 2.6 t_j)) / 1.3
                                          = 0.556340, 0.494653, 0.501751, 0.522663;
      out_j = 0.1 + 0.9 c_j;  pwm_j = 1000 + 1000 out_j
          k = 0:    1456.31, 1398.95, 1405.33, 1424.45 us
          k = 0.65: 1600.71, 1545.19, 1551.58, 1570.40 us.
    Tolerances: formula vs code 1e-9 us (float64 rounding on ~1e3 us); vs the printed
    numbers 1e-3 us (they are rounded to 4 decimals)."""
    p = output_params_from_airframe(AF, spin_min=0.1, thrust_expo=k)
    omega, saturated, _ = speeds_from_wrench(np.array([11.77, 0.1, -0.05, 0.02]), AF.kf,
                                             AF.ktau, AF.arm_l, AF.omega_min, AF.omega_max)
    assert not saturated.any()
    _, out, pwm = output_step(initial_output_state(), omega, True, p, 0.01)

    # independent hand formula, written from the brief's equations (textbook root for k > 0)
    t = (omega**2 - 100.0**2) / (750.0**2 - 100.0**2)
    c = t if k == 0.0 else (-(1.0 - k) + np.sqrt((1.0 - k) ** 2 + 4.0 * k * t)) / (2.0 * k)
    pwm_hand = 1000.0 + (0.1 + 0.9 * c) * (2000.0 - 1000.0)
    np.testing.assert_allclose(pwm, pwm_hand, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(pwm, pwm_expected, rtol=0.0, atol=1e-3)
    np.testing.assert_allclose(out, (pwm_hand - 1000.0) / 1000.0, rtol=0.0, atol=1e-12)
    # SERVO_OUTPUT_RAW carries whole microseconds
    assert servo_raw_from_pwm(pwm).tolist() == [int(np.floor(x + 0.5)) for x in pwm_expected]


def test_endpoints_and_disarmed_exact():
    """GIVEN the vehicle file's output params WHEN omega_min, omega_max are commanded armed and
    anything disarmed THEN out is spin_min, 1 and exactly 0, PWM 1100, 2000 and exactly 1000."""
    for k in (0.0, 0.65, 1.0):
        p = params(k=k)
        _, out, pwm = output_step(initial_output_state(), [100.0, 750.0, 100.0, 750.0], True, p,
                                  0.01)
        np.testing.assert_allclose(out, [0.1, 1.0, 0.1, 1.0], rtol=0.0, atol=TOL_UNIT)
        np.testing.assert_allclose(pwm, [1100.0, 2000.0, 1100.0, 2000.0], rtol=0.0, atol=1e-9)
        state, out, pwm = output_step(OutputState(np.full(4, 0.7)), [500.0] * 4, False, p, 0.01)
        assert out.tolist() == [0.0] * 4 and state.out.tolist() == [0.0] * 4
        assert pwm.tolist() == [1000.0] * 4


# --- thrust curve ---------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(c=unit, k=expo)
def test_thrust_curve_inverse_is_exact_inverse(c, k):
    """GIVEN c in [0, 1], k in [0, 1] WHEN t = thrust_curve(c, k) is inverted THEN c comes back
    to within 64 ulp (the rationalised root has no cancellation; near k = 1, t = 0 the root is
    sqrt(t), whose relative error is still ~ulp) and t = (1-k) c + k c^2 holds."""
    t = thrust_curve(c, k)
    assert abs(t - ((1.0 - k) * c + k * c * c)) <= TOL_UNIT
    assert abs(thrust_curve_inverse(t, k) - c) <= TOL_UNIT * max(1.0, 1.0 / np.sqrt(max(t, EPS)))


def test_thrust_curve_inverse_limits_and_small_k():
    """GIVEN k = 0, k = 1 and k -> 0 WHEN t is inverted THEN c = t, c = sqrt(t), and the root
    agrees with the series c = t - k (t^2 - t) / (1-k)... to O(k^2), where the textbook
    formula (-(1-k) + sqrt(...)) / (2k) loses ~eps/k of its digits."""
    t = np.linspace(0.0, 1.0, 101)
    assert np.array_equal(thrust_curve_inverse(t, 0.0), t)
    np.testing.assert_allclose(thrust_curve_inverse(t, 1.0), np.sqrt(t), rtol=0, atol=TOL_UNIT)
    assert thrust_curve_inverse(0.0, 1.0) == 0.0  # the one 0/0 point of the rationalised root
    k = 1e-12
    # first-order series of the root in k: c = t + k (t - t^2) + O(k^2); |O(k^2)| < 1e-23
    np.testing.assert_allclose(thrust_curve_inverse(t, k), t + k * (t - t * t), rtol=0,
                               atol=4 * EPS)


# --- properties -----------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(omega=st.lists(st.floats(100.0, 750.0), min_size=4, max_size=4), k=expo, s=spin)
def test_round_trip_speed_out_speed(omega, k, s):
    """GIVEN armed rotor speeds in [omega_min, omega_max], any k and spin_min in [0, 0.9]
    WHEN omega -> out -> omega THEN omega^2 comes back to within 64 eps x 10 x 2 x omega_max^2
    (out carries ~ulp error, amplified by 1/(1 - spin_min) <= 10 and the curve slope <= 2,
    then scaled by the omega^2 span)."""
    p = params(spin_min=s, k=k)
    w = np.array(omega)
    back = speed_from_normalised(normalised_from_speed(w, True, p), p)
    tol = TOL_UNIT * 10.0 * 2.0 * AF.omega_max**2
    assert np.max(np.abs(back**2 - w**2)) <= tol


@settings(max_examples=200, deadline=None)
@given(pwm=st.lists(st.floats(1000.0, 2000.0), min_size=4, max_size=4))
def test_round_trip_pwm_out_pwm(pwm):
    """GIVEN pulse widths in [pwm_min, pwm_max] WHEN pwm -> out -> pwm THEN they come back to
    1e-9 us (a few ulp of 2000 us is 1e-12 us)."""
    x = np.array(pwm)
    np.testing.assert_allclose(pwm_from_normalised(normalised_from_pwm(x, P0), P0), x, rtol=0,
                               atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(k=expo, s=spin)
def test_monotonic_in_speed(k, s):
    """GIVEN any k, spin_min WHEN speeds sweep omega_min..omega_max THEN out and PWM never
    decrease, and rise by (1 - spin_min) overall (so the map is not constant)."""
    p = params(spin_min=s, k=k)
    w = np.linspace(AF.omega_min, AF.omega_max, 2001)
    out = normalised_from_speed(w, True, p)
    pwm = pwm_from_normalised(out, p)
    assert np.all(np.diff(out) >= 0.0) and np.all(np.diff(pwm) >= 0.0)
    assert out[-1] - out[0] == pytest.approx(1.0 - s, abs=TOL_UNIT)


@settings(max_examples=300, deadline=None)
@given(omega=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
       k=expo, s=spin, armed=st.booleans())
def test_bounds_for_any_command(omega, k, s, armed):
    """GIVEN any float speeds (negative, huge, inf, NaN) WHEN output_step runs THEN armed out is
    in [spin_min, 1], disarmed exactly 0, PWM finite in [pwm_min, pwm_max] (exactly pwm_min
    disarmed): no command can leave the ESC range."""
    p = params(spin_min=s, k=k)
    _, out, pwm = output_step(initial_output_state(), omega, armed, p, 0.01)
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(pwm))
    if armed:
        assert np.all(out >= s) and np.all(out <= 1.0)
    else:
        assert np.all(out == 0.0) and np.all(pwm == AF.pwm_min_us)
    assert np.all(pwm >= AF.pwm_min_us) and np.all(pwm <= AF.pwm_max_us)


@settings(max_examples=100, deadline=None)
@given(cmds=st.lists(st.lists(st.floats(0.0, 900.0), min_size=4, max_size=4), min_size=2,
                     max_size=30),
       rate=st.floats(1.0, 50.0), dt=st.floats(1e-3, 0.05), k=expo)
def test_slew_bound_held(cmds, rate, dt, k):
    """GIVEN random speed commands, slew rate r and step dt WHEN output_step runs armed THEN
    consecutive outputs differ by at most r dt (+ 64 ulp of rounding), stay in [spin_min, 1],
    and a constant command is reached once enough steps have passed."""
    p = params(k=k, slew=rate)
    state = initial_output_state()
    prev = None
    for w in cmds:
        state, out, _ = output_step(state, w, True, p, dt)
        assert np.all(out >= 0.1) and np.all(out <= 1.0)
        if prev is not None:
            assert np.max(np.abs(out - prev)) <= rate * dt + TOL_UNIT
        prev = out
    target = normalised_from_speed(cmds[-1], True, p)
    for _ in range(int(np.ceil(np.max(np.abs(target - out)) / (rate * dt))) + 1):
        state, out, _ = output_step(state, cmds[-1], True, p, dt)
    np.testing.assert_allclose(out, target, rtol=0, atol=TOL_UNIT)


def test_slew_starts_at_idle_and_disarm_is_immediate():
    """GIVEN slew 1/s, dt 0.01 s WHEN arming with full command, then disarming THEN the first
    armed output is spin_min + 0.01 (idle then one slew step), the disarm step is 0 at once."""
    p = params(slew=1.0)
    state, out, _ = output_step(initial_output_state(), [750.0] * 4, True, p, 0.01)
    np.testing.assert_allclose(out, 0.11, rtol=0, atol=TOL_UNIT)
    state, out, pwm = output_step(state, [750.0] * 4, False, p, 0.01)
    assert out.tolist() == [0.0] * 4 and pwm.tolist() == [1000.0] * 4


# --- orderings --------------------------------------------------------------------------------

# Paper rotors (docs/architecture.md), FLU (x forward, y left): 1 left, 2 rear, 3 right, 4 front.
PAPER_POS_FLU = np.array([[0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0]])
# Spin seen from above, +1 = counter-clockwise: rotors 1, 3 clockwise (react +z), 2, 4 CCW.
PAPER_SPIN = np.array([-1.0, 1.0, -1.0, 1.0])
# PX4 src/lib/mixer/geometries/quad_plus.toml, FRD positions of rotors 1..4 and directions.
PX4_POS_FRD = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])
PX4_SPIN = np.array([1.0, 1.0, -1.0, -1.0])  # CCW, CCW, CW, CW
# ArduPilot AP_MotorsMatrix.cpp QUAD PLUS: add_motor angles (deg clockwise from the nose) and
# yaw factors (CCW = +1) of motors 1..4.
AP_ANGLE_DEG = np.array([90.0, -90.0, 0.0, 180.0])
AP_SPIN = np.array([1.0, 1.0, -1.0, -1.0])


def test_orderings_match_cited_motor_positions():
    """GIVEN the cited PX4 and ArduPilot plus-frame geometries WHEN the paper's rotor positions
    are reordered THEN channel j holds the paper rotor at autopilot motor j+1's position."""
    px4_flu = PX4_POS_FRD * np.array([1.0, -1.0])  # FRD -> FLU: y flips
    ang = np.radians(AP_ANGLE_DEG)
    ap_flu = np.stack([np.cos(ang), -np.sin(ang)], axis=1)  # clockwise angle -> FLU
    np.testing.assert_allclose(reorder(PAPER_POS_FLU.T, "px4_plus").T, px4_flu, atol=1e-12)
    np.testing.assert_allclose(reorder(PAPER_POS_FLU.T, "ardupilot_plus").T, ap_flu, atol=1e-12)
    np.testing.assert_array_equal(reorder(PAPER_POS_FLU.T, "paper").T, PAPER_POS_FLU)


def test_autopilot_plus_frames_spin_mirrored():
    """GIVEN the cited spin directions WHEN the paper's spins are reordered THEN they are the
    exact opposite of PX4's and ArduPilot's (yaw row of Eq. (6) reversed on those frames),
    as YAW_MIRRORED records."""
    np.testing.assert_array_equal(reorder(PAPER_SPIN, "px4_plus"), -PX4_SPIN)
    np.testing.assert_array_equal(reorder(PAPER_SPIN, "ardupilot_plus"), -AP_SPIN)
    assert YAW_MIRRORED == {"paper": False, "px4_plus": True, "ardupilot_plus": True}


@settings(max_examples=100, deadline=None)
@given(v=st.lists(st.floats(-1e6, 1e6), min_size=4, max_size=4),
       frame=st.sampled_from(sorted(ORDERINGS)))
def test_reorder_unorder_inverse_permutation(v, frame):
    """GIVEN any four values and frame WHEN reordered and unordered THEN both compositions are
    the identity and reorder only permutes (ORDERINGS entries are permutations of 0..3)."""
    x = np.array(v)
    assert sorted(ORDERINGS[frame]) == [0, 1, 2, 3]
    np.testing.assert_array_equal(unorder(reorder(x, frame), frame), x)
    np.testing.assert_array_equal(reorder(unorder(x, frame), frame), x)
    np.testing.assert_array_equal(np.sort(reorder(x, frame)), np.sort(x))
    np.testing.assert_array_equal(reorder(x, frame), x[list(ORDERINGS[frame])])


def test_reorder_works_on_logs_and_rejects_bad_input():
    """GIVEN a (samples, vehicles, 4) log WHEN reordered THEN the last axis is permuted; an
    unknown frame or a wrong rotor axis raises ValueError."""
    log = np.arange(24.0).reshape(2, 3, 4)
    np.testing.assert_array_equal(reorder(log, "px4_plus"), log[..., [2, 0, 3, 1]])
    with pytest.raises(ValueError, match="unknown"):
        reorder(np.zeros(4), "px4_x")
    with pytest.raises(ValueError, match="4 rotors"):
        unorder(np.zeros(3), "paper")


# --- validation -------------------------------------------------------------------------------

@pytest.mark.parametrize("change, field", [
    ({"pwm_min_us": 2000.0}, "pwm_min_us"),
    ({"spin_min": 1.0}, "spin_min"),
    ({"spin_min": -0.01}, "spin_min"),
    ({"thrust_expo": 1.01}, "thrust_expo"),
    ({"thrust_expo": -0.1}, "thrust_expo"),
    ({"slew_rate": -1.0}, "slew_rate"),
    ({"omega_min": 750.0}, "omega_min"),
    ({"omega_max": float("nan")}, "omega_max"),
])
def test_invalid_params_raise(change, field):
    """GIVEN one bad field WHEN validated (directly, through the airframe helper and in
    output_step) THEN ValueError names that field."""
    p = P0._replace(**change)
    with pytest.raises(ValueError, match=field):
        validate_output_params(p)
    with pytest.raises(ValueError, match=field):
        output_step(initial_output_state(), [300.0] * 4, True, p, 0.01)
    if field in ("spin_min", "thrust_expo", "slew_rate"):
        with pytest.raises(ValueError, match=field):
            output_params_from_airframe(AF, **{"spin_min": 0.1, "thrust_expo": 0.0,
                                               "slew_rate": 0.0, **change})
    with pytest.raises(ValueError, match="dt"):
        output_step(initial_output_state(), [300.0] * 4, True, P0, -0.01)


def test_fraction_helpers_clip_and_invert():
    """GIVEN speeds outside the rotor range and NaN WHEN converted to thrust fractions THEN they
    clip to 0 / 1 (NaN -> 0, idle), and speed_from_thrust_fraction inverts O1 (1e-9 rad/s)."""
    np.testing.assert_array_equal(thrust_fraction([0.0, 1e4, np.nan, -800.0], P0),
                                  [0.0, 1.0, 0.0, 1.0])
    w = np.array([100.0, 333.3, 455.0, 750.0])
    np.testing.assert_allclose(speed_from_thrust_fraction(thrust_fraction(w, P0), P0), w,
                               rtol=0, atol=1e-9)


# --- replay of a flown scenario ----------------------------------------------------------------

def test_replay_paper_scenario_commands(paper_scenario):
    """GIVEN the rotor commands of the paper scenario flown for 3 s (4 vehicles) WHEN every
    vehicle's commands pass through output_step at dt = 0.01 s (k = 0 and 0.65, slew off, then
    slew 5/s) THEN every PWM is in [1000, 2000] us, speed_from_normalised(out) reproduces the
    commands to 1e-9 rad/s with slew off (float64 round trip on omega^2 ~ 5e5 is ~1e-10), and
    with slew on consecutive outputs differ by <= 5 x 0.01 (+ 64 ulp)."""
    from flightstack.sim import fly_scenario

    tel, _ = fly_scenario(paper_scenario, duration_s=3.0)
    cmd = tel["omega_cmd"]
    n_samples, n_vehicles, n_rotors = cmd.shape
    assert n_samples > 100 and n_rotors == 4
    for k in (0.0, 0.65):
        p = params(k=k)
        for i in range(n_vehicles):
            state = initial_output_state()
            for s in range(n_samples):
                state, out, pwm = output_step(state, cmd[s, i], True, p, 0.01)
                assert np.all(pwm >= 1000.0) and np.all(pwm <= 2000.0)
                err = np.max(np.abs(speed_from_normalised(out, p) - cmd[s, i]))
                assert err <= 1e-9, (k, i, s, err)
    p = params(k=0.65, slew=5.0)
    for i in range(n_vehicles):
        state = initial_output_state()
        prev = None
        for s in range(n_samples):
            state, out, pwm = output_step(state, cmd[s, i], True, p, 0.01)
            assert np.all(pwm >= 1000.0) and np.all(pwm <= 2000.0)
            if prev is not None:
                assert np.max(np.abs(out - prev)) <= 5.0 * 0.01 + TOL_UNIT
            prev = out
