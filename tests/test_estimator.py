"""Tests of flightstack.estimator: GPS/IMU position-velocity KF and Mahony attitude filter."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.estimator import (
    AttitudeFilter,
    PositionVelocityKF,
    euler_rates_from_gyro,
    kinematic_acceleration,
)
from flightstack.euler import euler_rate_matrix, rotation_matrix

G = 9.81
Z_W = np.array([0.0, 0.0, 1.0])
MAG_W = np.array([0.0, 0.21, -0.42])  # ENU gauss, the filter's default reference
DT = 0.002  # 500 Hz firmware loop
GPS_EVERY = 50  # 10 Hz GPS at 500 Hz

angle = st.floats(-3.1, 3.1)
pitch = st.floats(-1.4, 1.4)  # away from the W(Theta) singularity at |theta| = pi/2
small = st.floats(-5.0, 5.0)


def vec3(elem):
    return st.tuples(elem, elem, elem).map(np.array)


attitudes = st.tuples(angle, pitch, angle).map(np.array)


def rot_angle_deg(R_a, R_b):  # noqa: N803
    """Angle (deg) of the rotation R_a^T R_b."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def expm_so3(w, t):
    """exp([w]x t) by Rodrigues' formula (the oracle for constant-rate integration)."""
    th = np.linalg.norm(w) * t
    if th == 0.0:
        return np.eye(3)
    k = w / np.linalg.norm(w)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])  # noqa: N806
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def sensors(R_WB, a_W=None):  # noqa: N803
    """Exact accelerometer and magnetometer readings for attitude R_WB and acceleration a_W."""
    a_W = np.zeros(3) if a_W is None else a_W  # noqa: N806
    return R_WB.T @ (a_W + G * Z_W), R_WB.T @ MAG_W


# ---------------------------------------------------------------- PositionVelocityKF


@settings(max_examples=60, deadline=None)
@given(p=vec3(st.floats(-100, 100)), v=vec3(small), a=vec3(small),
       dt=st.floats(1e-4, 0.05))
def test_predict_equals_kinematic_step_without_noise(p, v, a, dt):
    """GIVEN a KF with zero accelerometer noise (Q = 0) WHEN predict(a, dt) runs once
    THEN x equals the hand-written step p + v dt + a dt^2/2, v + a dt, and P = F P F^T.
    Tolerance 1e-12 (relative to the magnitudes): numpy's matrix product may fuse or reorder
    the multiply-adds; an error in F or B is of order dt * |v| or dt^2 |a|, far larger."""
    kf = PositionVelocityKF(p, v, 0.0, 0.02, 0.01, p0_std=0.3, v0_std=0.2)
    P0 = kf.P  # noqa: N806
    kf.predict(a, dt)
    scale = 1.0 + np.abs(p).max() + np.abs(v).max() + np.abs(a).max()
    np.testing.assert_allclose(kf.p_W, p + v * dt + a * (0.5 * dt * dt), rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(kf.v_W, v + a * dt, rtol=0, atol=1e-12 * scale)
    F = np.eye(6)  # noqa: N806
    F[0:3, 3:6] = dt * np.eye(3)
    np.testing.assert_allclose(kf.P, F @ P0 @ F.T, rtol=1e-12, atol=0)


def test_predict_rebuilds_model_when_dt_changes():
    """GIVEN a KF with Q = 0 WHEN predict runs with dt = 2 ms, then 5 ms, then 2 ms again
    THEN each step is the kinematic step of its own dt (a stale F/B would be off by |v| * 3 ms).
    Tolerance 1e-12 m: round-off of three steps."""
    p = np.array([1.0, 2.0, 3.0])
    v = np.array([0.5, -1.0, 2.0])
    a = np.array([0.3, 0.2, -0.1])
    kf = PositionVelocityKF(p, v, 0.0, 0.02, 0.01)
    # the last step changes dt by 5e-10 s (< DT_REBUILD_TOL): the 2 ms model is kept
    for dt, dt_model in ((0.002, 0.002), (0.005, 0.005), (0.002, 0.002), (0.002 + 5e-10, 0.002)):
        p = p + v * dt_model + a * (0.5 * dt_model * dt_model)
        v = v + a * dt_model
        kf.predict(a, dt)
        np.testing.assert_allclose(kf.p_W, p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(kf.v_W, v, rtol=0, atol=1e-12)


def _fly_kf(kf, a_true, n_steps, rng=None, accel_std=0.0, pos_std=0.0, vel_std=0.0,
            use_vel=True):
    """Constant-acceleration truth from rest at the origin; returns position errors and raw
    GPS errors. Predict every step (500 Hz), GPS update every GPS_EVERY steps (10 Hz)."""
    p = np.zeros(3)
    v = np.zeros(3)
    errs = []
    gps_errs = []
    for k in range(1, n_steps + 1):
        a_meas = a_true if rng is None else a_true + rng.normal(0.0, accel_std, 3)
        kf.predict(a_meas, DT)
        p = p + v * DT + a_true * (0.5 * DT * DT)
        v = v + a_true * DT
        if k % GPS_EVERY == 0:
            if rng is None:
                zp, zv = p, v
            else:
                zp = p + rng.normal(0.0, pos_std, 3)
                zv = v + rng.normal(0.0, vel_std, 3)
            kf.update_gps(zp, zv if use_vel else None)
            gps_errs.append(zp - p)
        errs.append(kf.p_W - p)
    return np.array(errs), np.array(gps_errs), p, v


def test_exact_gps_converges_to_truth():
    """GIVEN a constant acceleration, exact accelerometer and exact 10 Hz GPS, and an initial
    estimate 1 m and 0.5 m/s off WHEN the KF runs 20 s at 500 Hz THEN p and v converge to truth
    (< 1 mm, < 1 mm/s; the initial error is 1000x that)."""
    a = np.array([0.3, -0.2, 0.1])
    kf = PositionVelocityKF([1.0, -1.0, 1.0], [0.5, 0.5, -0.5], 0.05, 0.02, 0.01,
                            p0_std=1.0, v0_std=0.5)
    _, _, p, v = _fly_kf(kf, a, 10_000)
    assert np.abs(kf.p_W - p).max() < 1e-3
    assert np.abs(kf.v_W - v).max() < 1e-3


def test_noisy_position_rms_below_gps_noise():
    """GIVEN seeded accelerometer noise (0.05 m/s^2 per sample) and GPS noise (0.02 m, 0.01 m/s)
    WHEN the KF runs 20 s at 500 Hz predict / 10 Hz update THEN the position RMS error after the
    first second is below half the GPS noise std (filtering helps) and below the raw GPS RMS.
    (Seeded: the measured values are about 0.005 m vs 0.02 m.)"""
    rng = np.random.default_rng(12345)
    a = np.array([0.3, -0.2, 0.1])
    kf = PositionVelocityKF(np.zeros(3), np.zeros(3), 0.05, 0.02, 0.01)
    errs, gps_errs, _, _ = _fly_kf(kf, a, 10_000, rng, 0.05, 0.02, 0.01)
    rms = float(np.sqrt(np.mean(errs[500:] ** 2)))
    gps_rms = float(np.sqrt(np.mean(gps_errs ** 2)))
    assert 0.015 < gps_rms < 0.025  # sanity: the GPS noise is what it claims
    assert rms < 0.5 * 0.02
    assert rms < 0.5 * gps_rms


def test_position_only_fixes_recover_velocity():
    """GIVEN position-only GPS fixes (exact) and an initial velocity error of 1 m/s
    WHEN the KF runs 20 s THEN the velocity converges through the p-v correlation (< 1 cm/s)."""
    a = np.array([0.0, 0.5, -0.2])
    kf = PositionVelocityKF(np.zeros(3), [1.0, -1.0, 1.0], 0.05, 0.02, 0.01, v0_std=1.0)
    _, _, _, v = _fly_kf(kf, a, 10_000, use_vel=False)
    assert np.abs(kf.v_W - v).max() < 0.01


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), accel_std=st.floats(0.0, 1.0),
       pos_std=st.floats(1e-3, 1.0), vel_std=st.floats(1e-3, 1.0),
       dts=st.lists(st.floats(1e-4, 0.02), min_size=1, max_size=4))
def test_covariance_stays_symmetric_positive_definite(seed, accel_std, pos_std, vel_std, dts):
    """GIVEN any noise levels and a mix of dt values WHEN 400 predicts with full and
    position-only GPS updates run THEN P stays symmetric (to 1e-12 of its largest entry:
    round-off of F P F^T; updates symmetrise exactly) and positive definite."""
    rng = np.random.default_rng(seed)
    kf = PositionVelocityKF(np.zeros(3), np.zeros(3), accel_std, pos_std, vel_std)
    for k in range(400):
        kf.predict(rng.normal(0.0, 1.0, 3), dts[k % len(dts)])
        if k % 20 == 0:
            kf.update_gps(rng.normal(0.0, 1.0, 3), rng.normal(0.0, 1.0, 3))
        elif k % 20 == 10:
            kf.update_gps(rng.normal(0.0, 1.0, 3))
        P = kf.P  # noqa: N806
        assert np.abs(P - P.T).max() <= 1e-12 * np.abs(P).max()
        assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0.0


def test_kf_is_deterministic_and_returns_copies():
    """GIVEN two KFs fed the same inputs WHEN they run THEN their states are bit-identical, and
    mutating a returned p_W / P does not change the filter."""
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(7)
        kf = PositionVelocityKF(np.zeros(3), np.zeros(3), 0.1, 0.02, 0.01)
        _fly_kf(kf, np.array([0.1, 0.2, 0.3]), 500, rng, 0.1, 0.02, 0.01)
        runs.append((kf.p_W, kf.v_W, kf.P))
    for x, y in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(x, y)
    p = kf.p_W
    p[:] = 99.0
    P = kf.P  # noqa: N806
    P[:] = 0.0
    assert not np.array_equal(kf.p_W, p)
    assert not np.array_equal(kf.P, P)


def test_kf_rejects_bad_input():
    """GIVEN a KF WHEN a non-finite GPS fix arrives THEN update_gps returns False and nothing
    changes; a non-positive dt or a negative/zero GPS std raises ValueError."""
    kf = PositionVelocityKF(np.zeros(3), np.zeros(3), 0.1, 0.02, 0.01)
    kf.predict(np.ones(3), DT)
    before = (kf.p_W, kf.v_W, kf.P)
    assert kf.update_gps([np.nan, 0.0, 0.0], [0.0, 0.0, 0.0]) is False
    assert kf.update_gps([0.0, np.inf, 0.0]) is False
    for x, y in zip(before, (kf.p_W, kf.v_W, kf.P), strict=True):
        assert np.array_equal(x, y)
    assert kf.update_gps(np.zeros(3), np.zeros(3)) is True
    with pytest.raises(ValueError):
        kf.predict(np.zeros(3), 0.0)
    with pytest.raises(ValueError):
        PositionVelocityKF(np.zeros(3), np.zeros(3), 0.1, 0.0, 0.01)
    with pytest.raises(ValueError):
        PositionVelocityKF(np.zeros(3), np.zeros(3), -0.1, 0.02, 0.01)


@settings(max_examples=50, deadline=None)
@given(Theta=attitudes, a_W=vec3(small))
def test_kinematic_acceleration_inverts_specific_force(Theta, a_W):  # noqa: N803
    """GIVEN any attitude and acceleration WHEN the accelerometer reads f_B = R^T (a + g z)
    THEN kinematic_acceleration returns a (1e-12: round-off of two rotations)."""
    R = rotation_matrix(Theta)  # noqa: N806
    f_B, _ = sensors(R, a_W)  # noqa: N806
    np.testing.assert_allclose(kinematic_acceleration(R, f_B, G), a_W, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- AttitudeFilter


def test_roll_error_decays_at_rest():
    """GIVEN the vehicle at rest at Theta = (0, 0, 0.3) with exact accelerometer and
    magnetometer and a filter started 10 deg off in roll WHEN it runs 10 s at 500 Hz (kp = 1)
    THEN the attitude error is below 0.5 deg (and was 10 deg at the start)."""
    Theta = np.array([0.0, 0.0, 0.3])  # noqa: N806
    R = rotation_matrix(Theta)  # noqa: N806
    f_B, m_B = sensors(R)  # noqa: N806
    af = AttitudeFilter(Theta + [math.radians(10.0), 0.0, 0.0])
    assert rot_angle_deg(af.R_WB, R) == pytest.approx(10.0, abs=1e-9)
    for _ in range(5000):
        af.update(np.zeros(3), f_B, m_B, DT)
    assert rot_angle_deg(af.R_WB, R) < 0.5


@pytest.mark.parametrize("kp", [0.0, 1.0])
def test_constant_rotation_rate_tracks_truth(kp):
    """GIVEN a constant body rate (0.5, -0.3, 0.8) rad/s from Theta0 = (0.1, -0.2, 0.5) and
    exact gyro, accelerometer (rotation about the CoM) and magnetometer WHEN the filter runs
    5 s at 500 Hz THEN it tracks the exact rotation exp([w]x t) to < 0.1 deg."""
    Theta0 = np.array([0.1, -0.2, 0.5])  # noqa: N806
    w_B = np.array([0.5, -0.3, 0.8])  # noqa: N806
    R0 = rotation_matrix(Theta0)  # noqa: N806
    af = AttitudeFilter(Theta0, kp=kp)
    worst = 0.0
    for k in range(1, 2501):
        R = R0 @ expm_so3(w_B, k * DT)  # noqa: N806
        f_B, m_B = sensors(R)  # noqa: N806
        af.update(w_B, f_B, m_B, DT)
        worst = max(worst, rot_angle_deg(af.R_WB, R))
    assert worst < 0.1


def test_accelerometer_is_gated_in_accelerating_flight():
    """GIVEN level flight with a sustained 5 m/s^2 horizontal acceleration (|f_B| = 1.12 g) and
    exact sensors WHEN the gated filter (accel_gate = 0.1) runs 5 s THEN its attitude stays
    within 0.01 deg of truth and its accel weight is 0, while an ungated filter tilts by more
    than 20 deg towards the false gravity (atan(5/9.81) = 27 deg)."""
    Theta = np.array([0.0, 0.0, 0.7])  # noqa: N806
    R = rotation_matrix(Theta)  # noqa: N806
    f_B, m_B = sensors(R, np.array([5.0, 0.0, 0.0]))  # noqa: N806
    gated = AttitudeFilter(Theta)
    ungated = AttitudeFilter(Theta, accel_gate=1e9)
    for _ in range(2500):
        gated.update(np.zeros(3), f_B, m_B, DT)
        ungated.update(np.zeros(3), f_B, m_B, DT)
    assert gated.accel_weight == 0.0
    assert rot_angle_deg(gated.R_WB, R) < 0.01
    assert rot_angle_deg(ungated.R_WB, R) > 20.0


def test_accelerometer_weight_fades_linearly():
    """GIVEN |f_B| = g (1 + 0.05) with accel_gate = 0.1 WHEN one update runs THEN the gravity
    correction weight is 0.5 (1e-12: round-off of the norm)."""
    af = AttitudeFilter(np.zeros(3))
    af.update(np.zeros(3), [0.0, 0.0, 1.05 * G], None, DT)
    assert af.accel_weight == pytest.approx(0.5, abs=1e-12)
    af.update(np.zeros(3), [0.0, 0.0, G], None, DT)
    assert af.accel_weight == pytest.approx(1.0, abs=1e-12)


def test_magnetometer_corrects_yaw_only():
    """GIVEN a tilted vehicle at rest (0.2, -0.1, 1.0) and a filter with the right roll/pitch but
    a 30 deg yaw error, and a magnetometer with an extra vertical disturbance of 0.3 gauss
    WHEN it runs 10 s THEN roll and pitch never move (< 1e-9 rad: the correction is a rotation
    about z_W, which leaves ZYX roll/pitch exactly unchanged) and the yaw error is < 0.5 deg."""
    Theta = np.array([0.2, -0.1, 1.0])  # noqa: N806
    R = rotation_matrix(Theta)  # noqa: N806
    f_B, _ = sensors(R)  # noqa: N806
    m_B = R.T @ (MAG_W + np.array([0.0, 0.0, 0.3]))  # noqa: N806
    af = AttitudeFilter(Theta + [0.0, 0.0, math.radians(30.0)])
    worst_tilt = 0.0
    for _ in range(5000):
        af.update(np.zeros(3), f_B, m_B, DT)
        worst_tilt = max(worst_tilt, np.abs(af.Theta[:2] - Theta[:2]).max())
    assert worst_tilt < 1e-9
    assert abs(math.degrees(af.Theta[2] - Theta[2])) < 0.5


def test_integral_gain_estimates_gyro_bias():
    """GIVEN a gyro bias (0.02, -0.01, 0.03) rad/s at rest with exact accel/mag WHEN the filter
    runs 60 s at 100 Hz with ki = 0.1 THEN the bias estimate is within 2e-4 rad/s of the truth
    and the attitude error is < 0.05 deg, while without ki the error settles near
    |b|/kp = 2.1 deg (> 1 deg)."""
    Theta = np.array([0.1, 0.05, -0.4])  # noqa: N806
    R = rotation_matrix(Theta)  # noqa: N806
    f_B, m_B = sensors(R)  # noqa: N806
    b = np.array([0.02, -0.01, 0.03])
    with_i = AttitudeFilter(Theta, ki=0.1)
    without_i = AttitudeFilter(Theta)
    for _ in range(6000):
        with_i.update(b, f_B, m_B, 0.01)
        without_i.update(b, f_B, m_B, 0.01)
    assert np.abs(with_i.gyro_bias_B - b).max() < 2e-4
    assert rot_angle_deg(with_i.R_WB, R) < 0.05
    assert rot_angle_deg(without_i.R_WB, R) > 1.0
    np.testing.assert_array_equal(without_i.gyro_bias_B, np.zeros(3))


@settings(max_examples=80, deadline=None)
@given(Theta=attitudes)
def test_theta_round_trip_and_rotation_matrix(Theta):  # noqa: N803
    """GIVEN any attitude away from |theta| = pi/2 WHEN a filter starts there THEN R_WB equals
    euler.rotation_matrix(Theta) and Theta reads back the same angles (1e-9 rad: asin/atan2
    round-off, amplified near |theta| = 1.4)."""
    af = AttitudeFilter(Theta)
    np.testing.assert_allclose(af.R_WB, rotation_matrix(Theta), rtol=0, atol=1e-12)
    np.testing.assert_allclose(af.Theta, Theta, rtol=0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(Theta=attitudes, seed=st.integers(0, 2**32 - 1))
def test_rotation_stays_orthonormal_under_random_inputs(Theta, seed):  # noqa: N803
    """GIVEN random gyro (up to 10 rad/s), accelerometer and magnetometer samples WHEN 300
    updates run THEN R_WB stays a rotation: R^T R = I and det R = 1 to 1e-12."""
    rng = np.random.default_rng(seed)
    af = AttitudeFilter(Theta, kp=2.0, ki=0.1)
    for _ in range(300):
        af.update(rng.uniform(-10, 10, 3), rng.normal(0, 10, 3), rng.normal(0, 0.5, 3), DT)
    R = af.R_WB  # noqa: N806
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_attitude_filter_skips_bad_samples():
    """GIVEN a filter WHEN the gyro sample is NaN THEN update returns False and the state is
    unchanged; a NaN accelerometer or missing magnetometer only drops that correction."""
    af = AttitudeFilter([0.1, 0.2, 0.3])
    R0 = af.R_WB  # noqa: N806
    assert af.update([np.nan, 0.0, 0.0], [0.0, 0.0, G], MAG_W, DT) is False
    assert np.array_equal(af.R_WB, R0)
    assert af.update([0.0, 0.0, 0.0], [np.nan, 0.0, G], None, DT) is True
    assert af.accel_weight == 0.0
    assert np.array_equal(af.R_WB, R0)  # zero rate, no correction: exactly unchanged
    with pytest.raises(ValueError):
        af.update(np.zeros(3), [0.0, 0.0, G], MAG_W, -DT)


# ---------------------------------------------------------------- Euler rates


@settings(max_examples=100, deadline=None)
@given(Theta=attitudes, Theta_dot=vec3(small))
def test_euler_rates_from_gyro_inverts_w_matrix(Theta, Theta_dot):  # noqa: N803
    """GIVEN any attitude (|theta| <= 1.4) and Euler rates WHEN w_B = W(Theta) Theta_dot is
    mapped back THEN euler_rates_from_gyro returns Theta_dot (1e-9: cond(W) <= ~12 here)."""
    w_B = euler_rate_matrix(Theta) @ Theta_dot  # noqa: N806
    np.testing.assert_allclose(euler_rates_from_gyro(Theta, w_B), Theta_dot, rtol=0, atol=1e-9)


def test_theta_dot_uses_bias_corrected_gyro():
    """GIVEN a filter with a bias estimate b WHEN it gets gyro w THEN Theta_dot solves
    W(Theta) Theta_dot = w - b at the filter's Theta (1e-12: round-off)."""
    af = AttitudeFilter([0.2, -0.3, 1.0], gyro_bias0_B=[0.01, -0.02, 0.03])
    w = np.array([0.4, 0.1, -0.2])
    af.update(w, [0.0, 0.0, 0.0], None, DT)  # no corrections: only the gyro
    expected = np.linalg.solve(euler_rate_matrix(af.Theta), w - af.gyro_bias_B)
    np.testing.assert_allclose(af.Theta_dot, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(af.w_B, w - [0.01, -0.02, 0.03], rtol=0, atol=1e-15)
