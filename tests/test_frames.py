# ruff: noqa: N802, N803, N806 - monogram names carry frames (R_NF, p_W, Theta; STYLE.md 6)
"""Tests of comms/frames.py: flightstack (ENU/FLU, paper Euler ZYX) <-> MAVLink (NED/FRD).

THE definition every attitude test rests on: a body vector maps to the same physical world
direction whichever convention computes it, ``R_WB v_B == ned_to_enu(R_NF flu_to_frd(v_B))``.
MAVLink's side is checked against matrices built here from elementary rotations and against
pymavlink's own ``Quaternion`` (an independent implementation of MAVLink's NED/FRD convention).
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from pymavlink.quaternion import Quaternion

from comms import frames as fr
from flightstack.euler import rotation_matrix

# Rounding tolerance for a handful of float64 operations on O(1) values (eps ~ 2.2e-16).
TOL_FLOP = 1e-12

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
vec_stack = arrays(np.float64, st.tuples(st.integers(1, 4), st.just(3)), elements=finite)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
# Away from gimbal lock: |theta| < 85 deg.
theta_ok = st.floats(-math.radians(85.0), math.radians(85.0), allow_nan=False)
Theta_ok = st.tuples(angle, theta_ok, angle).map(np.array)


def Rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def Ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def angle_diff(a, b):
    """Difference of angles modulo 2 pi, in [-pi, pi]."""
    return abs(math.remainder(a - b, 2.0 * math.pi))


def axis_angle_R(axis, ang):
    """Rodrigues' formula, written independently of the module under test."""
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(ang) * K + (1.0 - math.cos(ang)) * (K @ K)


axis = arrays(np.float64, 3, elements=st.floats(-1.0, 1.0)).filter(
    lambda a: np.linalg.norm(a) > 1e-3
)


# ------------------------------------------------------------------------------------------
# Vectors
# ------------------------------------------------------------------------------------------
def test_vector_flips_golden():
    """GIVEN east 1, north 2, up 3 and body forward 1, left 2, up 3
    WHEN converted to MAVLink
    THEN NED is (north 2, east 1, down -3) and FRD is (forward 1, right -2, down -3)."""
    np.testing.assert_array_equal(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(fr.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.frd_to_flu([1.0, -2.0, -3.0]), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(fr.w_F_from_w_B([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3])
    np.testing.assert_array_equal(fr.w_B_from_w_F([0.1, -0.2, -0.3]), [0.1, 0.2, 0.3])


@given(v=st.one_of(vec3, vec_stack))
def test_vector_flips_twice_are_identity_and_return_new_arrays(v):
    """GIVEN any vector or stack of vectors
    WHEN each conversion is followed by its inverse (and applied twice)
    THEN the input comes back exactly (sign flips and swaps are exact) and is not mutated."""
    v0 = v.copy()
    for there, back in (
        (fr.enu_to_ned, fr.ned_to_enu),
        (fr.flu_to_frd, fr.frd_to_flu),
        (fr.w_F_from_w_B, fr.w_B_from_w_F),
    ):
        out = there(v)
        assert out is not v and not np.shares_memory(out, v)
        np.testing.assert_array_equal(back(out), v)
        np.testing.assert_array_equal(there(there(v)), v)
    np.testing.assert_array_equal(v, v0)


# ------------------------------------------------------------------------------------------
# Rotation matrices: the defining identity
# ------------------------------------------------------------------------------------------
@given(Theta=st.tuples(angle, angle, angle).map(np.array), v_B=vec3)
def test_same_physical_direction_in_both_conventions(Theta, v_B):
    """GIVEN any attitude and body vector
    WHEN the vector goes to the world in the paper's frames and in MAVLink's
    THEN both give the same physical vector: R_WB v_B == ned_to_enu(R_NF flu_to_frd(v_B))."""
    R_WB = rotation_matrix(Theta)
    R_NF = fr.R_NF_from_R_WB(R_WB)
    lhs = R_WB @ v_B
    rhs = fr.ned_to_enu(R_NF @ fr.flu_to_frd(v_B))
    # |v_B| <= 1.8e3: a 3x3 product carries a few eps times that
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=TOL_FLOP * (1.0 + np.linalg.norm(v_B)))


@given(Theta=st.tuples(angle, angle, angle).map(np.array))
def test_R_NF_orthonormal_and_round_trip(Theta):
    """GIVEN any paper attitude
    WHEN R_NF is formed
    THEN it is orthonormal with det +1 (a rotation, not a reflection); R_WB comes back exactly."""
    R_WB = rotation_matrix(Theta)
    R_NF = fr.R_NF_from_R_WB(R_WB)
    np.testing.assert_allclose(R_NF.T @ R_NF, np.eye(3), atol=TOL_FLOP)
    assert abs(np.linalg.det(R_NF) - 1.0) < TOL_FLOP
    np.testing.assert_array_equal(fr.R_WB_from_R_NF(R_NF), R_WB)
    np.testing.assert_array_equal(fr.R_NF_from_R_WB(fr.R_WB_from_R_NF(R_NF)), R_NF)


def test_R_NF_stack_matches_single():
    """GIVEN a stack of three attitudes
    WHEN converted at once
    THEN each slice equals the single-matrix conversion."""
    Rs = np.stack(
        [rotation_matrix(np.array(t)) for t in ((0.1, 0.2, 0.3), (-1, 0.5, 3), (2, -1, -2))]
    )
    out = fr.R_NF_from_R_WB(Rs)
    for k in range(3):
        np.testing.assert_array_equal(out[k], fr.R_NF_from_R_WB(Rs[k]))
    np.testing.assert_array_equal(fr.R_WB_from_R_NF(out), Rs)


# ------------------------------------------------------------------------------------------
# Quaternions
# ------------------------------------------------------------------------------------------
@settings(max_examples=300)
@given(
    ax=axis,
    ang=st.one_of(
        angle,
        st.floats(math.pi - 1e-6, math.pi),  # near-180-degree rotations
        st.just(math.pi),
    ),
)
def test_quat_R_round_trip_including_near_half_turns(ax, ang):
    """GIVEN a rotation about any axis by any angle, including at and near 180 degrees
    WHEN R -> q -> R
    THEN R comes back, q is a unit quaternion with w >= 0, and q -> R -> q gives q again."""
    R = axis_angle_R(ax, ang)
    q = fr.quat_from_R(R)
    assert q.shape == (4,)
    assert q[0] >= 0.0
    assert abs(np.linalg.norm(q) - 1.0) < TOL_FLOP
    np.testing.assert_allclose(fr.R_from_quat(q), R, atol=1e-12)
    q2 = fr.quat_from_R(fr.R_from_quat(q))
    # q and -q are one rotation; at w ~ 0 either sign may come out
    err = min(np.linalg.norm(q2 - q), np.linalg.norm(q2 + q))
    assert err < 1e-12
    if q[0] > 1e-6:
        np.testing.assert_allclose(q2, q, atol=1e-12)


def test_quat_golden_and_convention():
    """GIVEN a 90-degree rotation about +z (x -> y)
    WHEN converted
    THEN q = (cos 45, 0, 0, sin 45) in [w, x, y, z] order, and R_from_quat inverts it; a
    non-unit quaternion is normalised and a zero one is rejected."""
    q = fr.quat_from_R(Rz(math.pi / 2))
    h = math.sqrt(0.5)
    np.testing.assert_allclose(q, [h, 0.0, 0.0, h], atol=TOL_FLOP)
    np.testing.assert_allclose(fr.R_from_quat([2 * h, 0, 0, 2 * h]), Rz(math.pi / 2), atol=TOL_FLOP)
    # A half turn about x: w = 0, x = +-1
    q = fr.quat_from_R(Rx(math.pi))
    np.testing.assert_allclose(np.abs(q), [0.0, 1.0, 0.0, 0.0], atol=TOL_FLOP)
    with pytest.raises(ValueError):
        fr.R_from_quat([0.0, 0.0, 0.0, 0.0])


@given(Theta=Theta_ok)
def test_quat_NF_agrees_with_pymavlink(Theta):
    """GIVEN a paper attitude
    WHEN the MAVLink quaternion is built here and, from mavlink_rpy_from_euler, by pymavlink
    THEN both are the same rotation (up to the sign of q) and both rotate FRD into NED."""
    q = fr.quat_NF_from_euler(Theta)
    roll, pitch, yaw = fr.mavlink_rpy_from_euler(Theta)
    q_ref = np.array(Quaternion([roll, pitch, yaw]).q)
    assert min(np.linalg.norm(q - q_ref), np.linalg.norm(q + q_ref)) < 1e-12
    m = Quaternion([roll, pitch, yaw]).dcm
    R_ref = np.array([[r.x, r.y, r.z] for r in (m.a, m.b, m.c)])
    np.testing.assert_allclose(R_ref, fr.R_NF_from_R_WB(rotation_matrix(Theta)), atol=1e-12)


@given(Theta=Theta_ok)
def test_euler_quat_round_trip(Theta):
    """GIVEN paper Euler angles away from gimbal lock (|theta| < 85 deg)
    WHEN Theta -> q_NF -> Theta
    THEN the angles come back (phi, psi modulo 2 pi; tolerance: rounding amplified by
    1/cos(85 deg) ~ 11), psi lies in (-pi, pi], and q_NF -> Theta -> q_NF returns q_NF."""
    q = fr.quat_NF_from_euler(Theta)
    T2 = fr.euler_from_quat_NF(q)
    assert angle_diff(T2[0], Theta[0]) < 1e-10
    assert abs(T2[1] - Theta[1]) < 1e-10
    assert angle_diff(T2[2], Theta[2]) < 1e-10
    assert -math.pi < T2[2] <= math.pi
    assert -math.pi < T2[0] <= math.pi
    q2 = fr.quat_NF_from_euler(T2)
    # q and -q are one rotation; at w ~ 0 (a half turn) either sign may come out
    assert min(np.linalg.norm(q2 - q), np.linalg.norm(q2 + q)) < 1e-12
    # the same through the matrix helpers
    np.testing.assert_allclose(fr.R_WB_from_quat_NF(q), rotation_matrix(Theta), atol=1e-12)
    # the closed-form Euler product and the matrix route agree to rounding (two computations)
    qm = fr.quat_NF_from_R_WB(rotation_matrix(Theta))
    assert min(np.abs(qm - q).max(), np.abs(qm + q).max()) < 1e-14


quat_any = arrays(np.float64, 4, elements=st.floats(-2.0, 2.0)).filter(
    lambda q: float(q @ q) > 1e-6
)


@given(q=quat_any)
def test_euler_from_quat_is_the_matrix_route_bit_for_bit(q):
    """GIVEN any quaternion (not unit, either sign of w)
    WHEN Theta comes from the closed form (five entries of R_WB) or from the matrix route
    THEN the two are the same floats, and quat_NF_tuple is quat_NF_from_euler's floats."""
    ref = fr.euler_from_R_WB(fr.R_WB_from_R_NF(fr.R_from_quat(q)))
    got = fr.euler_from_quat_NF(q)
    assert got.tobytes() == ref.tobytes()
    assert fr.euler_from_quat_NF(list(q)).tobytes() == ref.tobytes()
    assert np.array(fr.quat_NF_tuple(ref)).tobytes() == fr.quat_NF_from_euler(ref).tobytes()


def test_euler_from_quat_refuses_a_zero_quaternion():
    with pytest.raises(ValueError):
        fr.euler_from_quat_NF([0.0, 0.0, 0.0, 0.0])


def test_euler_from_quat_psi_wrapped_at_pi():
    """GIVEN the vehicle nose west (psi = pi, or its twin -pi)
    WHEN Theta comes back from the quaternion
    THEN psi is reported in (-pi, pi], i.e. as +pi (not -pi)."""
    for psi in (math.pi, -math.pi):
        T = fr.euler_from_quat_NF(fr.quat_NF_from_euler(np.array([0.0, 0.0, psi])))
        assert abs(T[2] - math.pi) < 1e-12
    assert fr.wrap_angle(-math.pi) == math.pi
    assert fr.wrap_angle(3 * math.pi) == pytest.approx(math.pi)


# ------------------------------------------------------------------------------------------
# MAVLink Euler angles
# ------------------------------------------------------------------------------------------
@given(Theta=st.tuples(angle, angle, angle).map(np.array))
def test_mavlink_rpy_is_ZYX_of_R_NF(Theta):
    """GIVEN any paper attitude
    WHEN roll, pitch, yaw are reported for MAVLink
    THEN Rz(yaw) Ry(pitch) Rx(roll), built here from elementary rotations, equals
    R_NF = P R_WB Q, and yaw, roll lie in (-pi, pi]."""
    roll, pitch, yaw = fr.mavlink_rpy_from_euler(Theta)
    R_NF = fr.R_NF_from_R_WB(rotation_matrix(Theta))
    np.testing.assert_allclose(Rz(yaw) @ Ry(pitch) @ Rx(roll), R_NF, atol=TOL_FLOP)
    assert -math.pi < yaw <= math.pi
    assert -math.pi < roll <= math.pi


@given(Theta=Theta_ok)
def test_mavlink_rpy_round_trip(Theta):
    """GIVEN paper Euler angles
    WHEN Theta -> (roll, pitch, yaw) -> Theta
    THEN they come back (modulo 2 pi for phi, psi; a few roundings)."""
    T2 = fr.euler_from_mavlink_rpy(*fr.mavlink_rpy_from_euler(Theta))
    assert angle_diff(T2[0], Theta[0]) < TOL_FLOP
    assert T2[1] == Theta[1]  # pitch = -theta and back: exact
    assert angle_diff(T2[2], Theta[2]) < TOL_FLOP
    assert -math.pi < T2[2] <= math.pi


def test_golden_headings():
    """GIVEN a level vehicle
    WHEN its nose points north (paper psi = +pi/2), east (psi = 0), south (psi = -pi/2), west (pi)
    THEN MAVLink yaw is 0, +pi/2, pi, -pi/2, heading 0, 90, 180, 270 deg, and in NED the
    body x axis points north / east as the matrix says."""
    cases = [
        (math.pi / 2, 0.0, 0),
        (0.0, math.pi / 2, 9000),
        (-math.pi / 2, math.pi, 18000),
        (math.pi, -math.pi / 2, 27000),
    ]
    for psi, yaw_expected, hdg in cases:
        Theta = np.array([0.0, 0.0, psi])
        roll, pitch, yaw = fr.mavlink_rpy_from_euler(Theta)
        assert roll == 0.0 and pitch == 0.0
        assert abs(yaw - yaw_expected) < TOL_FLOP
        assert fr.heading_cdeg_from_psi(psi) == hdg
        assert angle_diff(fr.psi_from_heading_cdeg(hdg), psi) < TOL_FLOP
        # body x in NED from the quaternion: (cos yaw, sin yaw, 0)
        x_N = fr.R_from_quat(fr.quat_NF_from_euler(Theta)) @ np.array([1.0, 0.0, 0.0])
        np.testing.assert_allclose(
            x_N, [math.cos(yaw_expected), math.sin(yaw_expected), 0.0], atol=TOL_FLOP
        )
    # nose north: body x is north in ENU too
    np.testing.assert_allclose(
        rotation_matrix(np.array([0.0, 0.0, math.pi / 2])) @ [1, 0, 0],
        [0.0, 1.0, 0.0],
        atol=TOL_FLOP,
    )


def test_golden_positive_roll_is_right_wing_down():
    """GIVEN a positive paper roll phi = 0.3 rad, level otherwise, nose east
    WHEN the left wing (0, 1, 0)_FLU and right wing (0, 1, 0)_FRD are mapped to the world
    THEN the left wing goes up in ENU (z > 0), the right wing goes down in NED (d > 0),
    these are the same physical motion, and MAVLink reports roll = +0.3 (right wing down)."""
    Theta = np.array([0.3, 0.0, 0.0])
    R_WB = rotation_matrix(Theta)
    R_NF = fr.R_from_quat(fr.quat_NF_from_euler(Theta))
    left_W = R_WB @ np.array([0.0, 1.0, 0.0])
    assert left_W[2] == pytest.approx(math.sin(0.3))
    right_N = R_NF @ np.array([0.0, 1.0, 0.0])
    assert right_N[2] == pytest.approx(math.sin(0.3))
    np.testing.assert_allclose(
        left_W, fr.ned_to_enu(R_NF @ fr.flu_to_frd([0, 1, 0])), atol=TOL_FLOP
    )
    roll, pitch, yaw = fr.mavlink_rpy_from_euler(Theta)
    assert roll == pytest.approx(0.3) and pitch == 0.0


def test_golden_negative_paper_pitch_is_nose_up():
    """GIVEN paper theta = -0.2 rad (Eq. (1): body x has world z = -sin theta > 0, nose up)
    WHEN reported to MAVLink
    THEN pitch = +0.2 (MAVLink: positive nose up) and in NED the nose has negative down."""
    Theta = np.array([0.0, -0.2, 0.4])
    assert (rotation_matrix(Theta) @ [1, 0, 0])[2] > 0.0
    _, pitch, _ = fr.mavlink_rpy_from_euler(Theta)
    assert pitch == pytest.approx(0.2)
    assert (fr.R_from_quat(fr.quat_NF_from_euler(Theta)) @ [1, 0, 0])[2] < 0.0


# ------------------------------------------------------------------------------------------
# Geodetic
# ------------------------------------------------------------------------------------------
HOME = fr.LocalTangent(47.397742, 8.545594, 488.0)  # PX4 SITL default home (Zurich)

homes = st.builds(
    fr.LocalTangent,
    st.floats(-80.0, 80.0),
    st.floats(-180.0, 180.0),
    st.floats(-100.0, 4000.0),
)
p_10km = arrays(np.float64, 3, elements=st.floats(-7000.0, 7000.0))  # |horizontal| < 10 km


def test_north_and_east_golden():
    """GIVEN home in Zurich
    WHEN a point is 100 m north, 100 m east, 10 m up
    THEN north raises latitude only (by exactly 100 m / R on the meridian), east raises longitude,
    up raises altitude."""
    lat, lon, alt = HOME.geodetic_from_W([0.0, 100.0, 0.0])
    assert lat > HOME.lat0_deg and lon == pytest.approx(HOME.lon0_deg, abs=1e-12)
    # the projection keeps distances along meridians exact: 100 m is 100 / R rad of latitude
    assert lat - HOME.lat0_deg == pytest.approx(math.degrees(100.0 / fr.EARTH_RADIUS_M), rel=1e-9)
    lat, lon, alt = HOME.geodetic_from_W([100.0, 0.0, 0.0])
    assert lon > HOME.lon0_deg
    assert abs(lat - HOME.lat0_deg) < 1e-5  # a great circle east bends slightly south of lat0
    _, _, alt = HOME.geodetic_from_W([0.0, 0.0, 10.0])
    assert alt == pytest.approx(498.0)
    np.testing.assert_array_equal(HOME.W_from_geodetic(47.397742, 8.545594, 488.0), [0, 0, 0])


def _px4_project(home, lat_deg, lon_deg):
    """PX4 map_projection_project as written there (acos form), returning (east, north)."""
    lat0 = math.radians(home.lat0_deg)
    lat = math.radians(lat_deg)
    dlon = math.radians(lon_deg - home.lon0_deg)
    arg = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(dlon)
    c = math.acos(max(-1.0, min(1.0, arg)))
    k = 1.0 if abs(c) < 1e-300 else c / math.sin(c)
    x = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(dlon))
    y = k * math.cos(lat) * math.sin(dlon)
    return y * fr.EARTH_RADIUS_M, x * fr.EARTH_RADIUS_M


@settings(max_examples=300)
@given(home=homes, p_W=p_10km)
def test_geodetic_round_trip_within_10km(home, p_W):
    """GIVEN any home (|lat| <= 80 deg, any longitude incl. the antimeridian) and a point within
    10 km
    WHEN W -> geodetic -> W
    THEN the point comes back within 1e-6 m; the forward map equals PX4's acos formula within
    1 mm (PX4's acos loses ~1e-4 m near home; that is why it is not used here)."""
    lat, lon, alt = home.geodetic_from_W(p_W)
    assert -180.0 < lon <= 180.0
    back = home.W_from_geodetic(lat, lon, alt)
    assert np.linalg.norm(back - p_W) < 1e-6
    e_px4, n_px4 = _px4_project(
        home,
        lat,
        lon if abs(lon - home.lon0_deg) < 180 else lon - math.copysign(360.0, lon - home.lon0_deg),
    )
    assert abs(e_px4 - p_W[0]) < 1e-3 and abs(n_px4 - p_W[1]) < 1e-3


@given(home=homes, p_W=p_10km)
def test_e7_quantisation(home, p_W):
    """GIVEN any point within 10 km
    WHEN sent as int degE7 / mm and read back
    THEN north error <= 0.6 cm (half of 1e-7 deg of arc, 0.56 cm), east error <= 0.6 cm,
    up error <= 0.5 mm."""
    lat_e7, lon_e7, alt_mm = home.geodetic_e7_from_W(p_W)
    assert all(isinstance(i, int) for i in (lat_e7, lon_e7, alt_mm))
    back = home.W_from_geodetic_e7(lat_e7, lon_e7, alt_mm)
    assert abs(back[1] - p_W[1]) <= 0.006
    assert abs(back[0] - p_W[0]) <= 0.006
    assert abs(back[2] - p_W[2]) <= 0.0005 + 1e-9


def test_integer_helpers():
    """GIVEN degrees and metres
    WHEN turned into wire ints and back
    THEN they round to nearest and invert to within half a unit."""
    assert fr.deg_to_e7(47.3977419) == 473977419
    assert fr.deg_to_e7(-8.54559449) == -85455945
    assert fr.e7_to_deg(473977419) == pytest.approx(47.3977419, abs=1e-12)
    assert fr.m_to_mm(488.1236) == 488124 and fr.m_to_mm(-0.0004) == 0
    assert fr.mm_to_m(488124) == pytest.approx(488.124)


def test_local_tangent_validates_and_is_frozen():
    """GIVEN a bad home
    WHEN a LocalTangent is made
    THEN it raises ValueError; a good one cannot be changed."""
    for bad in ((90.0, 0.0, 0.0), (0.0, 181.0, 0.0), (float("nan"), 0.0, 0.0)):
        with pytest.raises(ValueError):
            fr.LocalTangent(*bad)
    with pytest.raises(AttributeError):
        HOME.lat0_deg = 1.0  # type: ignore[misc]
    assert HOME == fr.LocalTangent(47.397742, 8.545594, 488.0)


# ------------------------------------------------------------------------------------------
# Velocity and acceleration ints
# ------------------------------------------------------------------------------------------
def test_velocity_cm_s_golden_and_saturation():
    """GIVEN v_W = 1 m/s east, 2 m/s north, 0.5 m/s up
    WHEN encoded
    THEN (vn, ve, vd) = (200, 100, -50) cm/s; values beyond int16 saturate."""
    assert fr.velocity_ned_cm_s([1.0, 2.0, 0.5]) == (200, 100, -50)
    np.testing.assert_allclose(fr.v_W_from_velocity_ned_cm_s(200, 100, -50), [1.0, 2.0, 0.5])
    assert fr.velocity_ned_cm_s([0.0, 1e4, -1e4]) == (32767, 0, 32767)


@given(v_W=arrays(np.float64, 3, elements=st.floats(-300.0, 300.0)))
def test_velocity_cm_s_round_trip(v_W):
    """GIVEN any velocity under 300 m/s
    WHEN encoded to int cm/s and decoded
    THEN each component is within half a cm/s (rounding)."""
    vn, ve, vd = fr.velocity_ned_cm_s(v_W)
    assert all(isinstance(i, int) for i in (vn, ve, vd))
    np.testing.assert_allclose(fr.v_W_from_velocity_ned_cm_s(vn, ve, vd), v_W, atol=0.005 + 1e-12)


def test_accel_mg_at_rest():
    """GIVEN a level vehicle at rest: specific force +g along FLU z (up)
    WHEN encoded for HIL_STATE_QUATERNION (FRD milli-g)
    THEN zacc = -1000 mG (FRD z points down) and it decodes back."""
    assert fr.accel_mg_from_a_B([0.0, 0.0, fr.STANDARD_GRAVITY]) == (0, 0, -1000)
    np.testing.assert_allclose(fr.a_B_from_accel_mg(0, 0, -1000), [0, 0, fr.STANDARD_GRAVITY])
    assert fr.accel_mg_from_a_B([1.0, 1.0, 0.0])[1] == -102
