"""Tests of mixers.allocation (Eq. (6) of Huang et al. 2020) and mixers.vehicle."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.errors import ConfigError
from mixers.allocation import (
    allocation_matrix,
    speeds_from_wrench,
    squared_speeds_from_wrench,
    wrench_from_speeds,
)
from mixers.vehicle import AIRFRAME_KEYS, Airframe, load_vehicle

VEHICLE = Path(__file__).resolve().parents[1] / "scenarios" / "quad_1200g.toml"
AF = load_vehicle(VEHICLE)
KF, KTAU, L = AF.kf, AF.ktau, AF.arm_l
WMIN, WMAX = AF.omega_min, AF.omega_max
S_MIN, S_MAX = WMIN**2, WMAX**2
M_G = 1.2 * 9.80665  # hover thrust of the paper's 1.2 kg vehicle, N


def mix(wrench):
    return speeds_from_wrench(np.asarray(wrench, dtype=float), KF, KTAU, L, WMIN, WMAX)


# --- Eq. (6) forward ----------------------------------------------------------------------

def test_allocation_matrix_matches_rotor_geometry():
    """GIVEN the plus frame of docs/architecture.md (rotor 1 +y_B, 2 -x_B, 3 -y_B, 4 +x_B;
    rotors 1, 3 react +z) WHEN each rotor's column of Eq. (6) is compared with r_j x F_j and
    the reaction torque THEN they agree exactly (the geometry the plant and the laws assume)."""
    A = allocation_matrix(KF, KTAU, L)  # noqa: N806
    arms = np.array([[0, L, 0], [-L, 0, 0], [0, -L, 0], [L, 0, 0]])
    spin = np.array([1.0, -1.0, 1.0, -1.0])
    for j in range(4):
        force = np.array([0.0, 0.0, KF])  # thrust per unit w_j^2
        tau = np.cross(arms[j], force) + np.array([0.0, 0.0, spin[j] * KTAU])
        assert A[0, j] == KF
        assert np.allclose(A[1:, j], tau, rtol=1e-15, atol=0.0)


@given(st.lists(st.floats(0.0, 900.0), min_size=4, max_size=4))
def test_wrench_from_speeds_is_matrix_product(omega):
    """GIVEN any rotor speeds WHEN the wrench is computed THEN it is A w^2 (1e-12 relative)."""
    w = np.array(omega)
    assert np.allclose(wrench_from_speeds(w, KF, KTAU, L),
                       allocation_matrix(KF, KTAU, L) @ (w * w), rtol=1e-12, atol=1e-15)


# --- inverse without limits -----------------------------------------------------------------

interior = st.floats(S_MIN * (1 + 1e-6), S_MAX * (1 - 1e-6))


@given(st.lists(interior, min_size=4, max_size=4))
def test_round_trip_inside_feasible_set(s_list):
    """GIVEN speeds strictly inside the limits WHEN their wrench is mixed back THEN the same
    speeds come out, nothing is flagged saturated and the achieved wrench is the demand.

    Tolerance 1e-9 relative: a few float64 operations on values ~1e5 with cancellation.
    """
    s = np.array(s_list)
    wrench = allocation_matrix(KF, KTAU, L) @ s
    omega, saturated, achieved = mix(wrench)
    assert np.allclose(omega, np.sqrt(s), rtol=1e-9)
    assert not saturated.any()
    assert np.allclose(achieved, wrench, rtol=1e-9, atol=1e-12)


@given(st.lists(st.floats(-1e6, 1e6), min_size=4, max_size=4))
def test_squared_speeds_inverts_allocation_matrix(s_list):
    """GIVEN any w^2 vector (even negative) WHEN A s is inverted in closed form THEN it equals
    numpy.linalg.solve(A, A s) (1e-9 relative to the largest entry)."""
    s = np.array(s_list)
    A = allocation_matrix(KF, KTAU, L)  # noqa: N806
    got = squared_speeds_from_wrench(A @ s, KF, KTAU, L)
    assert np.allclose(got, s, atol=1e-9 * max(1.0, np.max(np.abs(s))))


# --- saturation ---------------------------------------------------------------------------

wrenches = st.tuples(st.floats(-10.0, 60.0), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0),
                     st.floats(-1.0, 1.0)).map(np.array)


def lp_alpha_beta(wrench):
    """Independent oracle (scipy linprog) for the priority of step 2 and 3.

    Variables (alpha, y): the rotors' w^2 = mean +- y +- alpha c/2 must lie in [s_min, s_max],
    0 <= alpha <= 1 and y between 0 and the demanded y_d. First alpha is maximised, then,
    with alpha fixed, y is pushed towards y_d. Returns (alpha, y) or None if c = d = 0.
    """
    from scipy.optimize import linprog

    T = min(max(wrench[0], 4 * KF * S_MIN), 4 * KF * S_MAX)  # noqa: N806
    mean = T / (4 * KF)
    c = wrench[1] / (KF * L)
    d = wrench[2] / (KF * L)
    y_d = wrench[3] / (4 * KTAU)
    # rows: s_j = mean + sy_j y + alpha sc_j  with (sy, sc) = (1, c/2), (-1, d/2), (1, -c/2),
    # (-1, -d/2); bounds s_min <= s_j <= s_max
    rows = np.array([[c / 2, 1.0], [d / 2, -1.0], [-c / 2, 1.0], [-d / 2, -1.0]])
    a_ub = np.vstack([rows, -rows])
    b_ub = np.concatenate([np.full(4, S_MAX - mean), np.full(4, mean - S_MIN)])
    ybounds = (min(0.0, y_d), max(0.0, y_d))
    r1 = linprog([-1.0, 0.0], A_ub=a_ub, b_ub=b_ub, bounds=[(0.0, 1.0), ybounds],
                 method="highs")
    assert r1.status == 0
    alpha = r1.x[0]
    r2 = linprog([0.0, -np.sign(y_d)], A_ub=a_ub, b_ub=b_ub,
                 bounds=[(alpha, alpha), ybounds], method="highs")
    if r2.status != 0:  # alpha at the LP's rounding edge: relax by 1e-9
        r2 = linprog([0.0, -np.sign(y_d)], A_ub=a_ub, b_ub=b_ub,
                     bounds=[(alpha * (1 - 1e-9), alpha * (1 - 1e-9)), ybounds], method="highs")
    assert r2.status == 0
    return alpha, r2.x[1]


@settings(max_examples=300, deadline=None)
@given(wrenches)
def test_saturation_priority_thrust_then_roll_pitch_then_yaw(wrench):
    """GIVEN any demand WHEN mixed THEN (1) T is the demand clamped to [4 kf w_min^2,
    4 kf w_max^2]; (2) (tau1, tau2) = alpha (demand), one alpha in [0, 1], the largest any yaw
    between 0 and the demand allows; (3) tau3 = beta demand, beta in [0, 1], the largest that
    fits with that alpha. (2) and (3) are checked against a linear-programming oracle.

    Tolerances: 1e-9 relative on T and on the parallelism of (tau1, tau2) (rounding of w^2 ~ 1e5
    through sqrt and back); the LP (HiGHS, feasibility tol ~1e-7 on w^2 ~ 5e5) agrees on
    alpha to 1e-6 and on the yaw offset to 1 (rad/s)^2, i.e. 1e-6 N m of yaw.
    """
    T, tau1, tau2, tau3 = wrench  # noqa: N806
    _, _, got = mix(wrench)
    t_lo, t_hi = 4 * KF * S_MIN, 4 * KF * S_MAX
    t_exp = min(max(T, t_lo), t_hi)
    assert got[0] == pytest.approx(t_exp, rel=1e-9)

    alpha_lp, y_lp = lp_alpha_beta(wrench)
    rp = np.hypot(tau1, tau2)
    tol = 1e-9 * t_hi * L
    if rp > 1e-6:
        alpha = (got[1] * tau1 + got[2] * tau2) / rp**2
        assert -1e-9 <= alpha <= 1 + 1e-9
        assert abs(got[1] * tau2 - got[2] * tau1) <= tol * rp  # parallel to the demand
        assert alpha == pytest.approx(alpha_lp, abs=1e-6)
    else:  # a negligible demand: never exceeded
        assert abs(got[1]) <= abs(tau1) + tol and abs(got[2]) <= abs(tau2) + tol

    if abs(tau3) > 1e-6:
        beta = got[3] / tau3
        assert -1e-9 <= beta <= 1 + 1e-9
        assert got[3] / (4 * KTAU) == pytest.approx(y_lp, abs=1.0)
    else:
        assert abs(got[3]) <= abs(tau3) + 1e-9


def test_priority_uses_demanded_yaw_room_not_opposite_yaw():
    """GIVEN low thrust, a pitch demand that fits only together with some yaw, WHEN the yaw
    demand points the helpful way THEN pitch is met in full; WHEN there is no yaw demand THEN
    pitch is scaled down and no yaw is produced (the mixer never invents yaw).

    By hand: w^2 = (s_min+1, s_min+1, s_min+1, s_min+6) has tau2 = -5 kf l and yaw -5 ktau;
    with zero yaw the mean s_min + 2.25 leaves only 2.25 of room for |d|/2 = 2.5.
    """
    s = np.array([S_MIN + 1, S_MIN + 1, S_MIN + 1, S_MIN + 6])
    wrench = allocation_matrix(KF, KTAU, L) @ s
    _, _, got = mix(wrench)
    assert np.allclose(got, wrench, rtol=1e-9)
    no_yaw = wrench.copy()
    no_yaw[3] = 0.0
    _, _, got0 = mix(no_yaw)
    assert got0[2] == pytest.approx(wrench[2] * 2.25 / 2.5, rel=1e-6)
    assert abs(got0[3]) < 1e-12


def test_golden_yaw_demand_too_big_keeps_thrust_and_roll_pitch():
    """GIVEN hover thrust m g, a small roll/pitch demand (0.2, -0.1) N m and a 1 N m yaw
    demand WHEN mixed THEN T, tau1, tau2 are exact and tau3 is the largest feasible yaw.

    By hand: mean w^2 = m g / (4 kf) = 207 183 (rad/s)^2, c = 0.2/(kf l) = 62 598,
    d = -31 299. Rotors 2, 4 carry mean - y +- d/2, so y <= mean - |d|/2 - w_min^2 and
    rotors 1, 3 need y <= w_max^2 - mean - |c|/2: y_max = min(181 533, 324 018) = 181 533
    -> tau3 = 4 ktau y_max = 0.61866 N m (ktau = 8.52e-7).
    Rotor 2 (mean - y + d/2, d < 0) sits at w_min.
    """
    mean = M_G / (4 * KF)
    c = 0.2 / (KF * L)
    d = -0.1 / (KF * L)
    y_max = min(mean - abs(d) / 2 - S_MIN, S_MAX - mean - abs(c) / 2)
    assert y_max == pytest.approx(181_533, abs=1)  # the hand figure above
    omega, saturated, got = mix([M_G, 0.2, -0.1, 1.0])
    assert got[0] == pytest.approx(M_G, rel=1e-12)
    assert got[1] == pytest.approx(0.2, rel=1e-9)
    assert got[2] == pytest.approx(-0.1, rel=1e-9)
    assert got[3] == pytest.approx(4 * KTAU * y_max, rel=1e-9)
    assert got[3] == pytest.approx(0.61866, abs=1e-5)
    assert omega[1] == pytest.approx(WMIN, rel=1e-9)
    # unconstrained: y = tau3 / (4 ktau) = 293 427 keeps rotors 1, 3 at mean + y +- c/2
    # <= 531 909 < w_max^2 = 562 500 and puts rotors 2, 4 at mean - y +- d/2 < w_min^2
    assert saturated.tolist() == [False, True, False, True]


def test_golden_roll_demand_too_big_keeps_thrust_and_direction():
    """GIVEN hover thrust and a roll/pitch demand (3, 1.5) N m far beyond authority WHEN mixed
    THEN T is exact, (tau1, tau2) keeps its 2:1 direction, yaw stays 0, and rotor 3 (the one
    driven lowest by +tau1) sits at w_min. Unconstrained, rotors 1 (mean + c/2 = 676 667) and
    3, 4 (mean - c/2, mean - d/2 < 0) are out of range; rotor 2 (441 925) is not.

    By hand: room = min(mean - w_min^2, w_max^2 - mean) = 197 183 (rad/s)^2; tau1 limits
    (|c| > |d|): alpha c / 2 = room -> tau1 = 2 kf l room = 1.2600 N m, tau2 = 0.6300 N m.
    """
    room = min(M_G / (4 * KF) - S_MIN, S_MAX - M_G / (4 * KF))
    assert room == pytest.approx(197_183, abs=1)
    omega, saturated, got = mix([M_G, 3.0, 1.5, 0.0])
    assert got[0] == pytest.approx(M_G, rel=1e-12)
    assert got[1] == pytest.approx(2 * KF * L * room, rel=1e-9)
    assert got[1] == pytest.approx(1.2600, abs=1e-4)
    assert got[2] == pytest.approx(got[1] / 2, rel=1e-9)
    assert abs(got[3]) < 1e-12
    assert omega[2] == pytest.approx(WMIN, rel=1e-9)
    assert saturated.tolist() == [True, False, True, True]


def test_golden_thrust_beyond_limits():
    """GIVEN T = 50 N (> 4 kf w_max^2 = 31.95 N) with torque demands, and T = -5 N WHEN mixed
    THEN all rotors sit at w_max (no torque left) resp. w_min, and the torques are zero."""
    omega, saturated, got = mix([50.0, 0.3, 0.3, 0.05])
    assert np.allclose(omega, WMAX, rtol=1e-15)
    assert got[0] == pytest.approx(4 * KF * S_MAX, rel=1e-12)
    assert np.allclose(got[1:], 0.0, atol=1e-12)
    assert saturated.all()
    omega, saturated, got = mix([-5.0, 0.0, 0.0, 0.0])
    assert np.allclose(omega, WMIN, rtol=1e-15)
    assert saturated.all()


def test_compiled_mixer_equals_python():
    """GIVEN mixers.allocation compiled by flightstack.accel WHEN mixing a few demands (inside,
    roll-saturated, yaw-saturated) THEN the compiled outputs equal the CPython ones (1e-12)."""
    from flightstack.accel import compile_modules

    fns = compile_modules(["mixers.allocation"])
    for wrench in ([M_G, 0.1, -0.2, 0.01], [M_G, 3.0, 1.5, 0.0], [M_G, 0.2, -0.1, 1.0],
                   [50.0, 0.0, 0.0, 0.0]):
        w = np.array(wrench)
        ref = speeds_from_wrench(w, KF, KTAU, L, WMIN, WMAX)
        got = fns["speeds_from_wrench"](w, KF, KTAU, L, WMIN, WMAX)
        for a, b in zip(got, ref, strict=True):
            assert np.allclose(a, b, rtol=1e-12, atol=1e-15)
        assert np.allclose(fns["wrench_from_speeds"](ref[0], KF, KTAU, L), ref[2], rtol=1e-12)


# --- vehicle file -----------------------------------------------------------------------------

def test_vehicle_file_values_are_plausible():
    """GIVEN scenarios/quad_1200g.toml WHEN loaded THEN the thrust-to-weight of the 1.2 kg
    vehicle is 2.5-3, ktau/kf is 0.01-0.06 m (prop data .. PX4 iris momentConstant),
    the motor lag 0.02-0.04 s, idle > 0, PWM 1000-2000,
    and hover needs < 70 % of w_max (roll/pitch authority left at hover)."""
    assert isinstance(AF, Airframe)
    assert 2.5 <= AF.thrust_max / M_G <= 3.0
    assert 0.01 <= AF.ktau / AF.kf <= 0.06
    assert 0.02 <= AF.tau_motor <= 0.04
    assert 0.0 < AF.omega_min < AF.omega_max
    assert (AF.pwm_min_us, AF.pwm_max_us) == (1000.0, 2000.0)
    assert np.sqrt(M_G / (4 * AF.kf)) < 0.7 * AF.omega_max
    assert AF.source == str(VEHICLE)


GOOD = {"kf": 1.42e-5, "ktau": 2.34e-7, "arm_l": 0.225, "omega_min": 100.0, "omega_max": 750.0,
        "tau_motor": 0.025, "pwm_min_us": 1000, "pwm_max_us": 2000}


def write_vehicle(tmp_path, table, extra=""):
    body = "[airframe]\n" + "".join(f"{k} = {v}\n" for k, v in table.items()) + extra
    p = tmp_path / "v.toml"
    p.write_text(body)
    return p


def test_load_vehicle_accepts_good_file(tmp_path):
    """GIVEN a complete file WHEN loaded THEN every value arrives as a float."""
    af = load_vehicle(write_vehicle(tmp_path, GOOD))
    assert af.pwm_max_us == 2000.0 and isinstance(af.pwm_max_us, float)
    assert set(AIRFRAME_KEYS) == set(GOOD)


@pytest.mark.parametrize(("key", "value", "reason"), [
    ("kf", "0.0", "> 0"),
    ("ktau", "-1e-7", "> 0"),
    ("arm_l", "0", "> 0"),
    ("omega_max", "-5.0", "> 0"),
    ("tau_motor", "0.0", "> 0"),
    ("omega_min", "-1.0", ">= 0"),
    ("omega_min", "750.0", "< omega_max"),
    ("pwm_min_us", "2500", "< pwm_max_us"),
    ("kf", "nan", "finite"),
    ("kf", "true", "number"),
    ("arm_l", '"0.2"', "number"),
])
def test_load_vehicle_rejects_bad_values(tmp_path, key, value, reason):
    """GIVEN one bad value WHEN loaded THEN ConfigError names the file, the key and the rule."""
    table = {k: str(v) for k, v in GOOD.items()}
    table[key] = value
    p = write_vehicle(tmp_path, table)
    with pytest.raises(ConfigError) as ei:
        load_vehicle(p)
    assert ei.value.file == str(p)
    assert ei.value.key == f"airframe.{key}"
    assert reason in ei.value.reason


def test_load_vehicle_rejects_missing_and_unknown_keys(tmp_path):
    """GIVEN a file missing kf, one with a typo'd key, one with a stray table and one that is
    not TOML WHEN loaded THEN each raises ConfigError naming the offending key."""
    table = dict(GOOD)
    del table["kf"]
    with pytest.raises(ConfigError, match="missing") as ei:
        load_vehicle(write_vehicle(tmp_path, table))
    assert ei.value.key == "airframe.kf"

    with pytest.raises(ConfigError, match="unknown") as ei:
        load_vehicle(write_vehicle(tmp_path, {**GOOD, "k_f": 1.0}))
    assert ei.value.key == "airframe.k_f"

    with pytest.raises(ConfigError, match="unknown") as ei:
        load_vehicle(write_vehicle(tmp_path, GOOD, extra="[motors]\nn = 4\n"))
    assert ei.value.key == "motors"

    bad = tmp_path / "bad.toml"
    bad.write_text("[airframe\nkf = 1\n")
    with pytest.raises(ConfigError, match="TOML"):
        load_vehicle(bad)

    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(ConfigError, match="missing") as ei:
        load_vehicle(empty)
    assert ei.value.key == "airframe"

    with pytest.raises(ConfigError, match="not found"):
        load_vehicle(tmp_path / "nope.toml")
