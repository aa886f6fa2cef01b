# ruff: noqa: N802, N803, N806 - monogram names carry frames (p_W, R_NF, w_F; STYLE.md point 6)
"""The one conversion between flightstack's frames and MAVLink's; no other module flips a sign.

The control core follows Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation
tracking control with collision avoidance for quadrotor UAVs", J. Franklin Inst. (2020),
doi:10.1016/j.jfranklin.2020.01.014. Its inertial frame has z up and its Eq. (1) rotation is
``R_i = Rz(psi) Ry(theta) Rx(phi)`` (body -> inertial); flightstack reads these as ENU world ``W``
and FLU body ``B`` (docs/architecture.md). MAVLink uses local NED ``N`` and body FRD ``F``.

Conventions
===========
=================  ==========================  =====================================================
symbol             flightstack (paper)         MAVLink
=================  ==========================  =====================================================
world frame        ``W`` ENU: x E, y N, z up   ``N`` local NED: x N, y E, z down
body frame         ``B`` FLU: x fwd, y left,   ``F`` FRD: x fwd, y right, z down
                   z up (along thrust)
attitude           ``R_WB`` (B -> W)           ``R_NF`` (F -> N); quaternion ``q_NF`` = [w, x, y, z]
Euler angles       ``Theta`` = [phi, theta,    (roll, pitch, yaw), ZYX, ``R_NF = Rz(yaw) Ry(pitch)
                   psi], Eq. (1) ZYX           Rx(roll)``; yaw from north towards east
body rates         ``w_B`` FLU rad/s           ``w_F`` FRD rad/s (ATTITUDE rollspeed...)
position           ``p_W`` m from home, ENU    ``p_N`` m (LOCAL_POSITION_NED);
                                               lat/lon deg or ``lat_e7``; alt m AMSL or ``alt_mm``
velocity           ``v_W`` m/s ENU             ``v_N`` m/s, or ``(vn, ve, vd)`` int cm/s
acceleration       ``a_B`` / specific force    ``a_F`` m/s^2 (HIL_SENSOR) or int mG
                   ``f_B`` m/s^2 FLU           (HIL_STATE_QUATERNION xacc...)
=================  ==========================  =====================================================

Vector maps (each is its own inverse)::

    v_N = P v_W,  P = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]   (swap x, y; negate z)
    v_F = Q v_B,  Q = diag(1, -1, -1)                      (negate y, z)
    R_NF = P R_WB Q,  R_WB = P R_NF Q                        (P = P^T = P^-1, Q likewise)

The defining identity is ``R_WB v_B == ned_to_enu(R_NF flu_to_frd(v_B))`` for every body vector.

Euler angles across the conventions (derived, exact; tests check it through matrices). With
``P Q = Rz(pi/2)`` and conjugation by ``P`` (a half turn about the horizontal axis (1, 1, 0)/sqrt 2)
sending a rotation about ``e_x, e_y, e_z`` to one about ``e_y, e_x, -e_z``::

    R_NF = P Rz(psi) Ry(theta) Rx(phi) Q
         = Rz(-psi) Rx(theta) Ry(phi) Rz(pi/2)
         = Rz(pi/2 - psi) Ry(-theta) Rx(phi)

so ``roll = phi``, ``pitch = -theta``, ``yaw = pi/2 - psi`` (wrapped). Physically: ``phi > 0``
lifts the left wing (``Rx(phi) (0, 1, 0) = (0, cos phi, sin phi)`` with z up), i.e. right wing
down, which is MAVLink's positive roll; ``theta > 0`` lowers the nose (body x has world
z = ``-sin theta``), MAVLink's pitch is positive nose up; ``psi`` is counted from east towards
north, MAVLink's yaw from north towards east.

Geodetic positions use the azimuthal equidistant projection on a sphere of radius
:data:`EARTH_RADIUS_M` about the home point, the projection PX4's ``map_projection`` uses;
altitude is home altitude plus ``p_W[2]`` (no curvature drop, as PX4). The formulas here are
rearranged to avoid the cancellation of PX4's ``acos`` (see :class:`LocalTangent`).

Symbol table (paper -> code)
============================
================================  ==============================================
paper                             code
================================  ==============================================
inertial frame (z up)             ``W`` (ENU); MAVLink twin ``N`` (NED)
body frame of U_i (z along T)     ``B`` (FLU); MAVLink twin ``F`` (FRD)
R_i(Theta_i), Eq. (1)             ``R_WB`` (:func:`flightstack.euler.rotation_matrix`)
Theta_i = [phi, theta, psi]       ``Theta`` (3,) rad
X_i (position)                    ``p_W`` (3,) m
================================  ==============================================

Performance: single vectors and matrices use scalar ``math`` (these run per message at 500 Hz);
the vector and matrix flips also accept stacks ``(..., 3)`` / ``(..., 3, 3)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Sphere radius of PX4's ``map_projection`` (``CONSTANTS_RADIUS_OF_EARTH``), m.
EARTH_RADIUS_M = 6371000.0
#: Standard gravity for milli-g fields (CONSTANTS_ONE_G in PX4, MAVLink "mG"), m/s^2.
STANDARD_GRAVITY = 9.80665
#: MAVLink int16 velocity fields (GLOBAL_POSITION_INT vx, HIL_GPS vn ...) saturate here, cm/s.
INT16_MAX = 32767
INT16_MIN = -32768

_SWAP_XY = np.array([1, 0, 2])
_TWO_PI = 2.0 * math.pi


# ---------------------------------------------------------------------------------------------
# Scalar helpers
# ---------------------------------------------------------------------------------------------
def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi] (rad)."""
    a = math.fmod(a, _TWO_PI)
    if a > math.pi:
        a -= _TWO_PI
    elif a <= -math.pi:
        a += _TWO_PI
    return a


def _wrap_deg(a: float) -> float:
    """Wrap an angle to (-180, 180] (deg)."""
    a = math.fmod(a, 360.0)
    if a > 180.0:
        a -= 360.0
    elif a <= -180.0:
        a += 360.0
    return a


# ---------------------------------------------------------------------------------------------
# Vectors
# ---------------------------------------------------------------------------------------------
def enu_to_ned(v_W):
    """World vector ENU -> NED: ``v_N = (v_W[1], v_W[0], -v_W[2])``. Shape (3,) or (..., 3)."""
    v = np.asarray(v_W, dtype=float)
    # v_N = P v_W, P = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]
    v_N = v[..., _SWAP_XY]
    v_N[..., 2] = -v_N[..., 2]
    return v_N


def ned_to_enu(v_N):
    """World vector NED -> ENU: ``v_W = (v_N[1], v_N[0], -v_N[2])``. Shape (3,) or (..., 3)."""
    v = np.asarray(v_N, dtype=float)
    # v_W = P v_N (P is its own inverse)
    v_W = v[..., _SWAP_XY]
    v_W[..., 2] = -v_W[..., 2]
    return v_W


def flu_to_frd(v_B):
    """Body vector FLU -> FRD: ``v_F = (v_B[0], -v_B[1], -v_B[2])``. Shape (3,) or (..., 3)."""
    v = np.array(v_B, dtype=float)  # copy
    # v_F = Q v_B, Q = diag(1, -1, -1)
    v[..., 1:] = -v[..., 1:]
    return v


def frd_to_flu(v_F):
    """Body vector FRD -> FLU: ``v_B = (v_F[0], -v_F[1], -v_F[2])``. Shape (3,) or (..., 3)."""
    v = np.array(v_F, dtype=float)  # copy
    # v_B = Q v_F (Q is its own inverse)
    v[..., 1:] = -v[..., 1:]
    return v


def w_F_from_w_B(w_B):
    """Body rates FLU -> FRD (rollspeed, pitchspeed, yawspeed of MAVLink ATTITUDE), rad/s."""
    return flu_to_frd(w_B)


def w_B_from_w_F(w_F):
    """Body rates FRD (MAVLink) -> FLU, rad/s."""
    return frd_to_flu(w_F)


# ---------------------------------------------------------------------------------------------
# Rotation matrices and quaternions
# ---------------------------------------------------------------------------------------------
def R_NF_from_R_WB(R_WB):
    """``R_NF = P R_WB Q`` (FRD -> NED) from ``R_WB`` (FLU -> ENU). Shape (3, 3) or (..., 3, 3)."""
    R = np.asarray(R_WB, dtype=float)
    # P on the left: swap rows 0 and 1, negate row 2
    R_NF = R[..., _SWAP_XY, :]
    R_NF[..., 2, :] = -R_NF[..., 2, :]
    # Q on the right: negate columns 1 and 2
    R_NF[..., :, 1:] = -R_NF[..., :, 1:]
    return R_NF


def R_WB_from_R_NF(R_NF):
    """``R_WB = P R_NF Q`` (FLU -> ENU) from ``R_NF`` (FRD -> NED). Shape (3, 3) or (..., 3, 3)."""
    R = np.asarray(R_NF, dtype=float)
    # P = P^-1 and Q = Q^-1, so the same flips invert the map
    R_WB = R[..., _SWAP_XY, :]
    R_WB[..., 2, :] = -R_WB[..., 2, :]
    R_WB[..., :, 1:] = -R_WB[..., :, 1:]
    return R_WB


def quat_from_R(R):
    """Unit quaternion ``[w, x, y, z]`` (``w >= 0``) of a rotation matrix (Shepperd's method).

    The same convention as MAVLink: ``R`` maps the rotated (body) frame into the reference frame,
    ``v_ref = R v_body``. Shepperd: solve from the largest of ``trace, R00, R11, R22`` so the
    divisor is at least 1/2, which is robust near 180-degree rotations.
    """
    r00 = float(R[0][0])
    r01 = float(R[0][1])
    r02 = float(R[0][2])
    r10 = float(R[1][0])
    r11 = float(R[1][1])
    r12 = float(R[1][2])
    r20 = float(R[2][0])
    r21 = float(R[2][1])
    r22 = float(R[2][2])
    tr = r00 + r11 + r22
    if tr >= r00 and tr >= r11 and tr >= r22:
        # 4 w^2 = 1 + trace
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        w = 0.25 * s
        x = (r21 - r12) / s
        y = (r02 - r20) / s
        z = (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        # 4 x^2 = 1 + R00 - R11 - R22
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w = (r21 - r12) / s
        x = 0.25 * s
        y = (r01 + r10) / s
        z = (r02 + r20) / s
    elif r11 >= r22:
        # 4 y^2 = 1 - R00 + R11 - R22
        s = 2.0 * math.sqrt(max(1.0 - r00 + r11 - r22, 0.0))
        w = (r02 - r20) / s
        x = (r01 + r10) / s
        y = 0.25 * s
        z = (r12 + r21) / s
    else:
        # 4 z^2 = 1 - R00 - R11 + R22
        s = 2.0 * math.sqrt(max(1.0 - r00 - r11 + r22, 0.0))
        w = (r10 - r01) / s
        x = (r02 + r20) / s
        y = (r12 + r21) / s
        z = 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return np.array((w / n, x / n, y / n, z / n))


def _quat_parts(q):
    """``(w, x, y, z, 2 / |q|^2)`` of ``q = [w, x, y, z]`` as floats (what :func:`R_from_quat`
    and :func:`euler_from_quat_NF` build the rotation from); ValueError for a zero quaternion."""
    w = float(q[0])
    x = float(q[1])
    y = float(q[2])
    z = float(q[3])
    n2 = w * w + x * x + y * y + z * z
    if not n2 > 0.0:
        raise ValueError(f"quaternion {q!r} has no direction")
    return w, x, y, z, 2.0 / n2


def R_from_quat(q):
    """Rotation matrix of ``q = [w, x, y, z]`` (normalised here): ``v_ref = R v_body``."""
    w, x, y, z, s = _quat_parts(q)
    R = np.empty((3, 3))
    # R = I + 2 w [v]x + 2 [v]x^2 for unit q (here divided by |q|^2)
    R[0, 0] = 1.0 - s * (y * y + z * z)
    R[0, 1] = s * (x * y - w * z)
    R[0, 2] = s * (x * z + w * y)
    R[1, 0] = s * (x * y + w * z)
    R[1, 1] = 1.0 - s * (x * x + z * z)
    R[1, 2] = s * (y * z - w * x)
    R[2, 0] = s * (x * z - w * y)
    R[2, 1] = s * (y * z + w * x)
    R[2, 2] = 1.0 - s * (x * x + y * y)
    return R


def quat_NF_from_R_WB(R_WB):
    """MAVLink attitude quaternion ``q_NF`` (FRD -> NED, [w, x, y, z], w >= 0) from ``R_WB``."""
    return quat_from_R(R_NF_from_R_WB(R_WB))


def R_WB_from_quat_NF(q_NF):
    """``R_WB`` (FLU -> ENU) from a MAVLink attitude quaternion ``q_NF`` (FRD -> NED)."""
    return R_WB_from_R_NF(R_from_quat(q_NF))


def euler_from_R_WB(R_WB):
    """Paper Euler angles ``Theta = [phi, theta, psi]`` (Eq. (1), ZYX) of ``R_WB``.

    Inverts ``R_WB = Rz(psi) Ry(theta) Rx(phi)``: ``r31 = -S theta``, ``r32 = C theta S phi``,
    ``r33 = C theta C phi``, ``r11 = C psi C theta``, ``r21 = S psi C theta``.
    ``theta`` in [-pi/2, pi/2], ``phi`` and ``psi`` in (-pi, pi]; at gimbal lock (``C theta = 0``)
    the split between phi and psi is arbitrary.
    """
    r11 = float(R_WB[0][0])
    r21 = float(R_WB[1][0])
    r31 = float(R_WB[2][0])
    r32 = float(R_WB[2][1])
    r33 = float(R_WB[2][2])
    # phi = atan2(r32, r33)
    phi = math.atan2(r32, r33)
    # theta = atan2(-r31, C theta), C theta = sqrt(r11^2 + r21^2) >= 0
    theta = math.atan2(-r31, math.hypot(r11, r21))
    # psi = atan2(r21, r11)
    psi = math.atan2(r21, r11)
    return np.array((wrap_angle(phi), theta, wrap_angle(psi)))


def quat_NF_from_euler(Theta):
    """MAVLink attitude quaternion ``q_NF`` (FRD -> NED, [w, x, y, z], w >= 0) from paper ``Theta``.

    ``q_NF = quat(P R_WB(Theta) Q)`` with ``R_WB`` of Eq. (1); computed in closed form as the
    ZYX product ``q_z(yaw) q_y(pitch) q_x(roll)`` of the MAVLink angles ``roll = phi``,
    ``pitch = -theta``, ``yaw = pi/2 - psi`` (the relation the tests prove through matrices),
    which is ~10x cheaper than building the matrices (it runs per HIL_STATE_QUATERNION).
    """
    return np.array(quat_NF_tuple(Theta))


def quat_NF_tuple(Theta):
    """:func:`quat_NF_from_euler` as a tuple of Python floats ``(w, x, y, z)`` (the HIL
    encoder's form: no array to build and take apart per message)."""
    phi, theta, psi = float(Theta[0]), float(Theta[1]), float(Theta[2])
    hr, hp, hy = 0.5 * phi, -0.5 * theta, 0.5 * (0.5 * math.pi - psi)
    cr, sr = math.cos(hr), math.sin(hr)
    cp, sp = math.cos(hp), math.sin(hp)
    cy, sy = math.cos(hy), math.sin(hy)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return w, x, y, z


def euler_from_quat_NF(q_NF):
    """Paper ``Theta = [phi, theta, psi]`` (psi in (-pi, pi]) from a MAVLink quaternion ``q_NF``.

    ``euler_from_R_WB(R_WB_from_R_NF(R_from_quat(q_NF)))`` on the five entries of ``R_WB`` it
    reads, each computed as :func:`R_from_quat` computes it and flipped as
    :func:`R_WB_from_R_NF` flips it (``R_WB = P R_NF Q``: r11 = R_NF[1, 0], r21 = R_NF[0, 0],
    r31 = -R_NF[2, 0], r32 = R_NF[2, 1], r33 = R_NF[2, 2]), without the matrices: the same
    floats (tests/test_frames.py), a few microseconds less per HIL_STATE_QUATERNION.
    """
    w, x, y, z, s = _quat_parts(q_NF)
    r11 = s * (x * y + w * z)
    r21 = 1.0 - s * (y * y + z * z)
    r31 = -(s * (x * z - w * y))
    r32 = s * (y * z + w * x)
    r33 = 1.0 - s * (x * x + y * y)
    # as euler_from_R_WB: phi = atan2(r32, r33), theta = atan2(-r31, C theta), psi = atan2(r21, r11)
    phi = math.atan2(r32, r33)
    theta = math.atan2(-r31, math.hypot(r11, r21))
    psi = math.atan2(r21, r11)
    return np.array((wrap_angle(phi), theta, wrap_angle(psi)))


# ---------------------------------------------------------------------------------------------
# MAVLink Euler angles (ATTITUDE, HIL_STATE, SET_ATTITUDE_TARGET ...)
# ---------------------------------------------------------------------------------------------
def yaw_ned_from_psi(psi: float) -> float:
    """MAVLink yaw (from north towards east, (-pi, pi]) from paper yaw ``psi`` (from east)."""
    # yaw = pi/2 - psi
    return wrap_angle(0.5 * math.pi - psi)


def psi_from_yaw_ned(yaw: float) -> float:
    """Paper yaw ``psi`` (from east towards north, (-pi, pi]) from MAVLink yaw (from north)."""
    # psi = pi/2 - yaw
    return wrap_angle(0.5 * math.pi - yaw)


def mavlink_rpy_from_euler(Theta):
    """``(roll, pitch, yaw)`` as MAVLink reports them, from paper ``Theta``.

    Radians; roll and yaw wrapped to (-pi, pi].

    ``R_NF = P Rz(psi) Ry(theta) Rx(phi) Q = Rz(pi/2 - psi) Ry(-theta) Rx(phi)`` (module docstring),
    hence ``roll = phi, pitch = -theta, yaw = pi/2 - psi``.
    """
    phi = float(Theta[0])
    theta = float(Theta[1])
    psi = float(Theta[2])
    # roll = phi, pitch = -theta, yaw = pi/2 - psi
    return wrap_angle(phi), -theta, yaw_ned_from_psi(psi)


def euler_from_mavlink_rpy(roll: float, pitch: float, yaw: float):
    """Paper ``Theta = [phi, theta, psi]`` (phi, psi in (-pi, pi]) from MAVLink roll/pitch/yaw."""
    # phi = roll, theta = -pitch, psi = pi/2 - yaw
    return np.array((wrap_angle(float(roll)), -float(pitch), psi_from_yaw_ned(float(yaw))))


def heading_cdeg_from_psi(psi: float) -> int:
    """Compass heading in centidegrees [0, 35999] (GLOBAL_POSITION_INT.hdg) from paper ``psi``."""
    # hdg = (pi/2 - psi) in degrees, in [0, 360)
    hdg = round(math.degrees(yaw_ned_from_psi(psi)) * 100.0) % 36000
    return int(hdg)


def psi_from_heading_cdeg(hdg_cdeg: int) -> float:
    """Paper ``psi`` from a compass heading in centidegrees."""
    return psi_from_yaw_ned(math.radians(hdg_cdeg / 100.0))


# ---------------------------------------------------------------------------------------------
# Integer wire units
# ---------------------------------------------------------------------------------------------
def deg_to_e7(deg: float) -> int:
    """Degrees -> int degE7 (round to nearest)."""
    return int(round(deg * 1e7))


def e7_to_deg(i: int) -> float:
    """int degE7 -> degrees."""
    return i * 1e-7


def m_to_mm(alt_m: float) -> int:
    """Metres -> int millimetres (round to nearest)."""
    return int(round(alt_m * 1000.0))


def mm_to_m(i: int) -> float:
    """int millimetres -> metres."""
    return i * 1e-3


def _int16_round(x: float) -> int:
    """Round to nearest and saturate to the int16 range of MAVLink velocity fields."""
    i = int(round(x))
    return INT16_MAX if i > INT16_MAX else INT16_MIN if i < INT16_MIN else i


def velocity_ned_cm_s(v_W):
    """``(vn, ve, vd)`` int cm/s (rounded, saturated to int16) from ``v_W`` (ENU m/s)."""
    # vn = 100 v_W[1], ve = 100 v_W[0], vd = -100 v_W[2]
    return (
        _int16_round(float(v_W[1]) * 100.0),
        _int16_round(float(v_W[0]) * 100.0),
        _int16_round(-float(v_W[2]) * 100.0),
    )


def v_W_from_velocity_ned_cm_s(vn: int, ve: int, vd: int):
    """``v_W`` (ENU m/s) from int cm/s ``(vn, ve, vd)``."""
    return np.array((ve * 0.01, vn * 0.01, -vd * 0.01))


def accel_mg_from_a_B(a_B):
    """FRD milli-g ints (HIL_STATE_QUATERNION xacc, yacc, zacc; rounded, int16) from FLU m/s^2."""
    k = 1000.0 / STANDARD_GRAVITY
    # a_F = Q a_B, then mG = 1000 a / g
    return (
        _int16_round(float(a_B[0]) * k),
        _int16_round(-float(a_B[1]) * k),
        _int16_round(-float(a_B[2]) * k),
    )


def a_B_from_accel_mg(xacc: int, yacc: int, zacc: int):
    """FLU m/s^2 from FRD milli-g ints."""
    k = STANDARD_GRAVITY * 1e-3
    return np.array((xacc * k, -yacc * k, -zacc * k))


# ---------------------------------------------------------------------------------------------
# Geodetic
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LocalTangent:
    """Home point and the azimuthal equidistant projection (sphere R = 6371 km) about it.

    ``p_W`` is ENU metres from home: east and north are the projection's plane coordinates (PX4
    ``map_projection``: x north, y east), ``p_W[2] = alt - alt0``.

    Projection (c = angular distance from home, on the unit sphere)::

        cos c = S lat0 S lat + C lat0 C lat C dlon
        n     = C lat0 S lat - S lat0 C lat C dlon  = S(lat - lat0) + S lat0 C lat (1 - C dlon)
        e     = C lat S dlon
        north = R (c / sin c) n,   east = R (c / sin c) e,   sin c = sqrt(n^2 + e^2)

    PX4 takes ``c = acos(cos c)``, which loses ~1e-4 m near home; here
    ``c = atan2(sqrt(n^2 + e^2), cos c)`` and ``n`` in the cancellation-free form, the same map.
    Inverse: the unit vector ``up0 C c + north0 (n_s) + east0 (e_s)``, with ``(n_s, e_s) =
    (sin c / c) (north, east) / R``, gives ``lat = atan2(z, hypot(x, y))`` and
    ``dlon = atan2(y, x)`` in the frame where home is at longitude 0.
    """

    lat0_deg: float
    lon0_deg: float
    alt0_m: float
    _lat0: float = field(init=False, repr=False, compare=False)
    _sin_lat0: float = field(init=False, repr=False, compare=False)
    _cos_lat0: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("lat0_deg", "lon0_deg", "alt0_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"LocalTangent: {name} = {getattr(self, name)!r} is not finite")
        if not -90.0 < self.lat0_deg < 90.0:
            raise ValueError(f"LocalTangent: lat0_deg = {self.lat0_deg!r} must be in (-90, 90)")
        if not -180.0 <= self.lon0_deg <= 180.0:
            raise ValueError(f"LocalTangent: lon0_deg = {self.lon0_deg!r} must be in [-180, 180]")
        lat0 = math.radians(self.lat0_deg)
        object.__setattr__(self, "_lat0", lat0)
        object.__setattr__(self, "_sin_lat0", math.sin(lat0))
        object.__setattr__(self, "_cos_lat0", math.cos(lat0))

    def W_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float):
        """``p_W`` (ENU m from home) of a geodetic point (deg, deg, m AMSL)."""
        lat = math.radians(lat_deg)
        dlon = math.radians(_wrap_deg(lon_deg - self.lon0_deg))
        s_lat = math.sin(lat)
        c_lat = math.cos(lat)
        c_dlon = math.cos(dlon)
        # cos c = S lat0 S lat + C lat0 C lat C dlon
        cos_c = self._sin_lat0 * s_lat + self._cos_lat0 * c_lat * c_dlon
        # n = S(lat - lat0) + S lat0 C lat (1 - C dlon), with 1 - C dlon = 2 S^2(dlon / 2)
        s_half = math.sin(0.5 * dlon)
        n = math.sin(lat - self._lat0) + self._sin_lat0 * c_lat * 2.0 * s_half * s_half
        # e = C lat S dlon
        e = c_lat * math.sin(dlon)
        sin_c = math.hypot(n, e)
        # c = atan2(sin c, cos c); k = c / sin c (-> 1 as c -> 0)
        c = math.atan2(sin_c, cos_c)
        k = c / sin_c if sin_c > 1e-12 else 1.0 + c * c / 6.0
        # east = R k e, north = R k n, up = alt - alt0
        return np.array((EARTH_RADIUS_M * k * e, EARTH_RADIUS_M * k * n, alt_m - self.alt0_m))

    def geodetic_from_W(self, p_W):
        """``(lat_deg, lon_deg, alt_m)`` of ``p_W`` (ENU m from home); lon in (-180, 180]."""
        x_n = float(p_W[1]) / EARTH_RADIUS_M
        y_e = float(p_W[0]) / EARTH_RADIUS_M
        c = math.hypot(x_n, y_e)
        # sin c / c (-> 1 - c^2 / 6 as c -> 0)
        k = math.sin(c) / c if c > 1e-8 else 1.0 - c * c / 6.0
        n_s = k * x_n
        e_s = k * y_e
        cos_c = math.cos(c)
        # unit vector up0 C c + north0 n_s + east0 e_s in Earth axes with home at lon 0:
        # up0 = (C lat0, 0, S lat0), north0 = (-S lat0, 0, C lat0), east0 = (0, 1, 0)
        ux = self._cos_lat0 * cos_c - self._sin_lat0 * n_s
        uy = e_s
        uz = self._sin_lat0 * cos_c + self._cos_lat0 * n_s
        # lat = atan2(z, hypot(x, y)), dlon = atan2(y, x)
        lat = math.atan2(uz, math.hypot(ux, uy))
        dlon = math.atan2(uy, ux)
        lon_deg = _wrap_deg(self.lon0_deg + math.degrees(dlon))
        return math.degrees(lat), lon_deg, self.alt0_m + float(p_W[2])

    def geodetic_e7_from_W(self, p_W):
        """``(lat_e7, lon_e7, alt_mm)`` ints (GLOBAL_POSITION_INT, HIL_GPS) of ``p_W``."""
        lat_deg, lon_deg, alt_m = self.geodetic_from_W(p_W)
        return deg_to_e7(lat_deg), deg_to_e7(lon_deg), m_to_mm(alt_m)

    def W_from_geodetic_e7(self, lat_e7: int, lon_e7: int, alt_mm: int):
        """``p_W`` (ENU m from home) from ``(lat_e7, lon_e7, alt_mm)`` ints."""
        return self.W_from_geodetic(e7_to_deg(lat_e7), e7_to_deg(lon_e7), mm_to_m(alt_mm))
