"""Per-vehicle state estimator: GPS/IMU position-velocity Kalman filter and attitude filter.

The control laws of Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking
control with collision avoidance for quadrotor UAVs", J. Franklin Inst. (2020),
doi:10.1016/j.jfranklin.2020.01.014, need each vehicle's position X_i, velocity V_i (Eq. (2)),
attitude Theta_i (Eq. (1)) and Euler rates Theta_dot_i (Eq. (3)). The paper assumes them measured;
this module estimates them from the sensors a real vehicle has (all in the paper's frames,
W = ENU z up, B = FLU):

- :class:`PositionVelocityKF` -- a linear Kalman filter (``filterpy.kalman.KalmanFilter``) on
  ``x = [p_W, v_W]``, driven by the kinematic acceleration of Eq. (2),
  ``a_W = R_WB f_B - g z_W`` (:func:`kinematic_acceleration`), corrected by GPS position and
  (optionally) velocity.
- :class:`AttitudeFilter` -- a Mahony-style nonlinear complementary filter on SO(3) (R. Mahony,
  T. Hamel, J.-M. Pflimlin, "Nonlinear complementary filters on the special orthogonal group",
  IEEE TAC 53(5), 2008, the "explicit complementary filter" with bias): gyro integration
  corrected by the accelerometer's gravity direction (gated when ``|f_B|`` departs from g) and
  the magnetometer's horizontal direction (yaw only).
- :func:`euler_rates_from_gyro` -- ``Theta_dot`` from ``w_B = W(Theta) Theta_dot``.

This is firmware, not a kernel module: it keeps mutable state in objects and is not compiled by
``flightstack.accel``. It imports no I/O itself (numpy, filterpy, math and ``flightstack.euler``),
but note that importing ``filterpy.kalman`` imports scipy, which pulls in ``socket`` and
``threading`` and costs ~0.6 s; the vehicle process imports the same ``KalmanFilter`` (filterpy's
``kalman_filter.py``) without scipy, its packages' ``__init__`` files deferred
(:mod:`flightstack.leanimports`).

Symbol table (paper / literature -> code)
=========================================
==============================================  =================================================
paper / literature                              code
==============================================  =================================================
X_i, V_i = X_dot_i (Eq. (2))                    ``p_W``, ``v_W`` (3,) m, m/s, ENU
g, z_I = [0, 0, 1] (Eq. (2))                    ``g`` m/s^2, ``z_W``
R_i(Theta_i) (Eq. (1))                          ``R_WB`` (body FLU -> world ENU)
Theta_i = [phi, theta, psi] (ZYX)               ``Theta`` (3,) rad
Theta_dot_i                                     ``Theta_dot`` (3,) rad/s
W(Theta), w_B = W Theta_dot (underlies Eq. (4)) ``flightstack.euler.euler_rate_matrix``
specific force (accelerometer)                  ``f_B`` (3,) m/s^2, +g on z at rest level
gyro, body rate                                 ``w_B`` (3,) rad/s
magnetometer, Earth field                       ``m_B`` (3,) gauss, ``mag_ref_W`` (3,) gauss ENU
KF: x, P, F, B, u, Q, H, R, z                   ``[p_W, v_W]``, ``P``, ``F``, ``B``, ``a_W``, ...
Mahony: R_hat, b_hat, k_P, k_I, omega_mes       ``R_WB``, ``gyro_bias_B``, ``kp``, ``ki``, ``e_B``
==============================================  =================================================
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from flightstack.euler import euler_rate_matrix, solve3

#: A change of ``dt`` above this (s) rebuilds the KF's F, B and Q.
DT_REBUILD_TOL = 1e-9

#: Below this body-rate magnitude (rad/s) the quaternion exponential uses its Taylor series.
SMALL_ANGLE_RATE = 1e-9

#: Horizontal magnetometer field below this (gauss) carries no usable heading; the update skips it.
MAG_HORIZONTAL_MIN = 1e-6


def _check_std(name: str, value: float, allow_zero: bool) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return value


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    return dt


def _vec3(name: str, v) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {np.shape(v)}")
    return a


def kinematic_acceleration(R_WB, f_B, g):  # noqa: N803 - monogram name
    """Eq. (2) with the accelerometer: ``a_W = R_WB f_B - g z_W``.

    Eq. (2), ``m X_ddot = u - m g z_I + d`` with ``u = R U`` (Eq. (7)); an accelerometer measures
    the specific force ``f_B = R^T (u + d) / m`` (non-gravitational acceleration, body frame), so
    ``X_ddot = R f_B - g z_I``.
    """
    f = np.asarray(f_B, dtype=float)
    R = np.asarray(R_WB, dtype=float)  # noqa: N806
    # a_W = R_WB f_B - g z_W
    a_W = R @ f  # noqa: N806
    a_W[2] -= g
    return a_W


def euler_rates_from_gyro(Theta, w_B):  # noqa: N803
    """``Theta_dot`` from the body rate: solves ``w_B = W(Theta) Theta_dot`` (ZYX, Eq. (4)'s W).

    Singular at ``cos(theta) = 0`` (Remark 1): there :func:`flightstack.euler.solve3` floors the
    pivot, so the result is huge but finite rather than an exception.
    """
    W = euler_rate_matrix(np.asarray(Theta, dtype=float))  # noqa: N806
    # W(Theta) Theta_dot = w_B
    return solve3(W, np.asarray(w_B, dtype=float))


class PositionVelocityKF:
    """Linear Kalman filter on ``x = [p_W, v_W]`` (6 states) with a kinematic-acceleration input.

    Model (constant acceleration over one step, white-noise acceleration input)::

        x_k+1 = F x_k + B (a_W + n_a),  F = [[I, dt I], [0, I]],  B = [[dt^2/2 I], [dt I]]
        Q = B B^T accel_noise_std^2
        z = [p_W, v_W] + n_gps  (or z = p_W + n_p for a position-only fix)

    ``accel_noise_std`` is the standard deviation of one accelerometer-derived sample of
    ``a_W`` (m/s^2), including whatever attitude error leaks gravity into it. F, B and Q are
    built once per ``dt`` (rebuilt only when dt changes by more than :data:`DT_REBUILD_TOL`).
    Deterministic: no random numbers, same inputs -> same outputs.
    """

    def __init__(self, p0_W, v0_W, accel_noise_std, gps_pos_std, gps_vel_std,  # noqa: N803
                 p0_std=0.1, v0_std=0.1):
        p0 = _vec3("p0_W", p0_W)
        v0 = _vec3("v0_W", v0_W)
        self._accel_var = _check_std("accel_noise_std", accel_noise_std, True) ** 2
        pos_var = _check_std("gps_pos_std", gps_pos_std, False) ** 2
        vel_var = _check_std("gps_vel_std", gps_vel_std, False) ** 2
        p0_var = _check_std("p0_std", p0_std, True) ** 2
        v0_var = _check_std("v0_std", v0_std, True) ** 2
        if not (np.isfinite(p0).all() and np.isfinite(v0).all()):
            raise ValueError("p0_W and v0_W must be finite")

        kf = KalmanFilter(dim_x=6, dim_z=6, dim_u=3)
        kf.x = np.concatenate((p0, v0)).reshape(6, 1)
        kf.P = np.diag([p0_var] * 3 + [v0_var] * 3)
        # z = H x + n: full fix (p, v) and position-only fix
        kf.H = np.eye(6)
        kf.R = np.diag([pos_var] * 3 + [vel_var] * 3)
        self._H_pos = np.hstack((np.eye(3), np.zeros((3, 3))))  # noqa: N815
        self._R_pos = np.eye(3) * pos_var  # noqa: N815
        self._kf = kf
        self._dt = -1.0
        self._u = np.zeros((3, 1))
        self._z6 = np.zeros((6, 1))
        self._z3 = np.zeros((3, 1))

    def _build(self, dt: float) -> None:
        """F, B, Q of the constant-acceleration-input model for one step of ``dt``."""
        eye3 = np.eye(3)
        F = np.eye(6)  # noqa: N806
        # F = [[I, dt I], [0, I]]
        F[0:3, 3:6] = dt * eye3
        B = np.zeros((6, 3))  # noqa: N806
        # B = [[dt^2/2 I], [dt I]]
        B[0:3, :] = (0.5 * dt * dt) * eye3
        B[3:6, :] = dt * eye3
        # Q = B B^T sigma_a^2 (acceleration noise entering through B)
        Q = (B @ B.T) * self._accel_var  # noqa: N806
        self._kf.F = F
        self._kf.B = B
        self._kf.Q = Q
        self._dt = dt

    def predict(self, a_W, dt):  # noqa: N803
        """Propagate one step: ``x = F x + B a_W``, ``P = F P F^T + Q``.

        ``a_W`` is the kinematic acceleration (:func:`kinematic_acceleration`), m/s^2, ENU.
        Raises ``ValueError`` for a non-positive or non-finite ``dt`` (the loop clamps dt).
        A non-finite ``a_W`` propagates with zero input (the covariance still grows).
        """
        if abs(dt - self._dt) > DT_REBUILD_TOL:
            self._build(_check_dt(dt))
        u = self._u
        u[0, 0] = a_W[0]
        u[1, 0] = a_W[1]
        u[2, 0] = a_W[2]
        if not np.isfinite(u).all():
            u[:, 0] = 0.0
        # x = F x + B u;  P = F P F^T + Q
        self._kf.predict(u=u)

    def propagation_dt(self, dt: float) -> float:
        """The period the next propagation uses: F, B and Q are rebuilt for ``dt`` when it
        differs by more than :data:`DT_REBUILD_TOL` from the period they were built for (as
        :meth:`predict` does), and that period is returned. For a propagation outside filterpy
        (:func:`flightstack.fwcore.kf_predict`) on :meth:`arrays`."""
        if abs(dt - self._dt) > DT_REBUILD_TOL:
            self._build(_check_dt(dt))
        return self._dt

    @property
    def accel_var(self) -> float:
        """Variance of the acceleration input, (m/s^2)^2 (Q = B B^T accel_var)."""
        return self._accel_var

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """filterpy's own state ``x`` (6, 1) and covariance ``P`` (6, 6), not copies: a
        propagation outside filterpy updates them in place (filterpy's update rebinds them, so
        take them again after an update)."""
        return self._kf.x, self._kf.P

    def update_gps(self, p_W, v_W=None):  # noqa: N803
        """GPS correction with ``z = [p_W, v_W]`` (``v_W=None``: position only, ``z = p_W``).

        Returns True when applied, False (state unchanged) when the fix is not finite.
        The covariance is symmetrised after the (Joseph-form) update.
        """
        kf = self._kf
        if v_W is None:
            z = self._z3
            z[0, 0] = p_W[0]
            z[1, 0] = p_W[1]
            z[2, 0] = p_W[2]
            if not np.isfinite(z).all():
                return False
            # K = P H^T (H P H^T + R)^-1, x += K (z - H x), H = [I 0]
            kf.update(z, R=self._R_pos, H=self._H_pos)
        else:
            z = self._z6
            z[0, 0] = p_W[0]
            z[1, 0] = p_W[1]
            z[2, 0] = p_W[2]
            z[3, 0] = v_W[0]
            z[4, 0] = v_W[1]
            z[5, 0] = v_W[2]
            if not np.isfinite(z).all():
                return False
            # K = P (P + R)^-1, x += K (z - x), H = I
            kf.update(z)
        P = kf.P  # noqa: N806
        # P = (P + P^T) / 2 (remove round-off asymmetry)
        kf.P = 0.5 * (P + P.T)
        return True

    @property
    def p_W(self):  # noqa: N802
        """Estimated position (3,), m, ENU (a copy)."""
        return self._kf.x[0:3, 0].copy()

    @property
    def v_W(self):  # noqa: N802
        """Estimated velocity (3,), m/s, ENU (a copy)."""
        return self._kf.x[3:6, 0].copy()

    @property
    def P(self):  # noqa: N802
        """State covariance (6, 6) of ``[p_W, v_W]`` (a copy)."""
        return self._kf.P.copy()


def _quat_from_euler(phi: float, theta: float, psi: float):
    """Unit quaternion (w, x, y, z) of Eq. (1)'s ``R_WB = Rz(psi) Ry(theta) Rx(phi)``."""
    cr = math.cos(0.5 * phi)
    sr = math.sin(0.5 * phi)
    cp = math.cos(0.5 * theta)
    sp = math.sin(0.5 * theta)
    cy = math.cos(0.5 * psi)
    sy = math.sin(0.5 * psi)
    # q = q_z(psi) q_y(theta) q_x(phi)
    return (cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr)


def _quat_to_rot(qw: float, qx: float, qy: float, qz: float):
    """Rows of ``R_WB`` (body -> world) of the unit quaternion (w, x, y, z), as 9 floats."""
    # R = I + 2 w [v]x + 2 [v]x^2, v = (x, y, z)
    return (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy),
            2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx),
            2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy))


def _quat_step(q, ox: float, oy: float, oz: float, dt: float):
    """``q (x) exp(omega dt / 2)``: exact rotation by a body rate ``omega`` held for ``dt``.

    Renormalised (round-off) and returned with ``w >= 0`` (``q`` and ``-q`` are one rotation).
    """
    qw, qx, qy, qz = q
    on = math.sqrt(ox * ox + oy * oy + oz * oz)
    half = 0.5 * on * dt
    if on > SMALL_ANGLE_RATE:
        # dq = (cos(|omega| dt/2), sin(|omega| dt/2) omega/|omega|)
        dw = math.cos(half)
        s = math.sin(half) / on
    else:
        # cos(h) ~ 1 - h^2/2, sin(h)/|omega| ~ dt/2 (1 - h^2/6)
        dw = 1.0 - 0.5 * half * half
        s = 0.5 * dt * (1.0 - half * half / 6.0)
    dx = s * ox
    dy = s * oy
    dz = s * oz
    # q (x) dq (Hamilton product)
    nw = qw * dw - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * dw
    # q <- q / |q|
    qn = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    if nw < 0.0:
        qn = -qn
    return (nw / qn, nx / qn, ny / qn, nz / qn)


class AttitudeFilter:
    """Mahony explicit complementary filter on SO(3), state a unit quaternion ``R_WB``.

    Each :meth:`update` (Mahony et al. 2008, explicit complementary filter with bias, written
    predict-then-correct so that the correction compares the samples of time t_k with the
    attitude propagated to t_k, not the one of t_k-1)::

        q <- q (x) exp((w_B - b) dt / 2)                        (exact for a constant rate)
        e_B = w_a (f_B/|f_B| x R^T z_W) + k_m R^T (h_meas x h_ref)     (omega_mes)
        b <- b - ki e_B dt                                      (b_dot = -ki omega_mes)
        q <- q (x) exp(kp e_B dt / 2)

    To first order in dt this is Mahony's ``R_dot = R [w_B - b + kp omega_mes]x``; correcting
    with the previous-step attitude instead biases the estimate by about ``|w| dt`` (0.1 deg at
    1 rad/s, 500 Hz).

    - Accelerometer gate: ``w_a = clip(1 - | |f_B|/g - 1 | / accel_gate, 0, 1)``, so the gravity
      correction fades out linearly and is off once ``|f_B|`` departs from g by ``accel_gate``
      (fraction of g) -- accelerating flight, where f_B is no longer gravity.
    - Magnetometer: ``h_meas`` and ``h_ref`` are the *horizontal* (world x-y) parts of
      ``R_WB m_B`` and ``mag_ref_W``, normalised, so the magnetometer corrects yaw only and its
      inclination (or a vertical disturbance) never tilts roll/pitch. ``k_m = mag_weight``.
    - Gains: ``kp`` (1/s) is the correction bandwidth; ``ki`` (1/s^2) > 0 estimates a constant
      gyro bias.

    ``Theta`` follows :func:`flightstack.euler.rotation_matrix`; ``Theta_dot`` solves
    ``w_B - b = W(Theta) Theta_dot`` with the latest bias-corrected gyro (no correction term).
    """

    def __init__(self, Theta0, kp=1.0, ki=0.0, mag_ref_W=(0.0, 0.21, -0.42), g=9.81,  # noqa: N803
                 accel_gate=0.1, mag_weight=1.0, gyro_bias0_B=(0.0, 0.0, 0.0)):  # noqa: N803
        self.kp = _check_std("kp", kp, True)
        self.ki = _check_std("ki", ki, True)
        self.g = _check_std("g", g, False)
        self.accel_gate = _check_std("accel_gate", accel_gate, False)
        self.mag_weight = _check_std("mag_weight", mag_weight, True)
        m = _vec3("mag_ref_W", mag_ref_W)
        hn = math.hypot(m[0], m[1])
        if not hn > MAG_HORIZONTAL_MIN:
            raise ValueError(f"mag_ref_W needs a horizontal component, got {tuple(m)}")
        self.mag_ref_W = m
        self._href = (m[0] / hn, m[1] / hn)
        self._w_corr = (0.0, 0.0, 0.0)
        self.accel_weight = 0.0
        self.reset(Theta0, gyro_bias0_B)

    def reset(self, Theta, gyro_bias_B=(0.0, 0.0, 0.0)):  # noqa: N803
        """Set the attitude to Euler ``Theta`` (e.g. ground truth) and the gyro bias estimate."""
        t = _vec3("Theta", Theta)
        b = _vec3("gyro_bias_B", gyro_bias_B)
        if not (np.isfinite(t).all() and np.isfinite(b).all()):
            raise ValueError("Theta and gyro_bias_B must be finite")
        self._q = _quat_from_euler(float(t[0]), float(t[1]), float(t[2]))
        self._b = (float(b[0]), float(b[1]), float(b[2]))

    def update(self, w_B, f_B, m_B, dt):  # noqa: N803
        """One filter step from gyro ``w_B`` (rad/s), accelerometer ``f_B`` (m/s^2) and
        magnetometer ``m_B`` (any unit; only its direction is used), all FLU.

        ``m_B=None``, a non-finite field or one with no horizontal part skips the yaw correction;
        a non-finite or zero ``f_B`` skips the gravity correction. Returns False (state unchanged)
        for a non-finite gyro sample, True otherwise. Raises ``ValueError`` for a bad ``dt``.
        """
        dt = _check_dt(dt)
        wx = float(w_B[0])
        wy = float(w_B[1])
        wz = float(w_B[2])
        if not (math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wz)):
            return False
        # --- predict: q <- q (x) exp((w_B - b) dt / 2) ----------------------------------------
        bx, by, bz = self._b
        cx = wx - bx
        cy = wy - by
        cz = wz - bz
        self._w_corr = (cx, cy, cz)
        qw, qx, qy, qz = _quat_step(self._q, cx, cy, cz, dt)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _quat_to_rot(qw, qx, qy, qz)
        ex = 0.0
        ey = 0.0
        ez = 0.0

        # --- accelerometer: gravity direction, gated by | |f|/g - 1 | ---------------------
        fx = float(f_B[0])
        fy = float(f_B[1])
        fz = float(f_B[2])
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        wa = 0.0
        if math.isfinite(fn) and fn > 0.0:
            # w_a = clip(1 - | |f|/g - 1 | / gate, 0, 1)
            wa = 1.0 - abs(fn / self.g - 1.0) / self.accel_gate
            wa = min(1.0, max(0.0, wa))
        self.accel_weight = wa
        if wa > 0.0:
            ax = fx / fn
            ay = fy / fn
            az = fz / fn
            # v_hat_B = R^T z_W = third row of R
            gx = r20
            gy = r21
            gz = r22
            # e_B += w_a (v_meas x v_hat)
            ex += wa * (ay * gz - az * gy)
            ey += wa * (az * gx - ax * gz)
            ez += wa * (ax * gy - ay * gx)

        # --- magnetometer: horizontal direction only (yaw) --------------------------------
        if m_B is not None and self.mag_weight > 0.0:
            mx = float(m_B[0])
            my = float(m_B[1])
            mz = float(m_B[2])
            # h_W = R_WB m_B (world x-y components)
            hx = r00 * mx + r01 * my + r02 * mz
            hy = r10 * mx + r11 * my + r12 * mz
            hn = math.hypot(hx, hy)
            if math.isfinite(hn) and hn > MAG_HORIZONTAL_MIN:
                # e_W = (h_meas x h_ref) along z_W, both horizontal unit vectors
                e_wz = self.mag_weight * (hx * self._href[1] - hy * self._href[0]) / hn
                # e_B += R^T e_W = e_wz * (third row of R)
                ex += e_wz * r20
                ey += e_wz * r21
                ez += e_wz * r22

        # --- correct: b_dot = -ki e_B;  q <- q (x) exp(kp e_B dt / 2) -----------------------
        if self.ki > 0.0:
            # b <- b - ki e_B dt
            self._b = (bx - self.ki * ex * dt, by - self.ki * ey * dt, bz - self.ki * ez * dt)
        if self.kp > 0.0 and (ex != 0.0 or ey != 0.0 or ez != 0.0):
            qw, qx, qy, qz = _quat_step((qw, qx, qy, qz), self.kp * ex, self.kp * ey,
                                        self.kp * ez, dt)
        self._q = (qw, qx, qy, qz)
        return True

    @property
    def q_WB(self):  # noqa: N802
        """Attitude as a unit quaternion (w, x, y, z), body -> world, w >= 0 (a (4,) array)."""
        return np.array(self._q)

    @property
    def R_WB(self):  # noqa: N802
        """Estimated ``R_WB`` (3, 3), maps body FLU vectors to world ENU (Eq. (1))."""
        return np.array(_quat_to_rot(*self._q)).reshape(3, 3)

    @property
    def Theta(self):  # noqa: N802
        """ZYX Euler angles ``[phi, theta, psi]`` (rad) of ``R_WB`` (Eq. (1) conventions).

        ``phi, psi`` in (-pi, pi], ``theta`` in [-pi/2, pi/2].
        """
        r00, _, _, r10, _, _, r20, r21, r22 = _quat_to_rot(*self._q)
        # r31 = -S theta, r32 = C theta S phi, r33 = C theta C phi, r21/r11 = tan psi
        phi = math.atan2(r21, r22)
        theta = -math.asin(min(1.0, max(-1.0, r20)))
        psi = math.atan2(r10, r00)
        return np.array([phi, theta, psi])

    @property
    def Theta_dot(self):  # noqa: N802
        """Euler rates (rad/s): ``w_B - b = W(Theta) Theta_dot`` with the latest gyro sample."""
        return euler_rates_from_gyro(self.Theta, np.array(self._w_corr))

    @property
    def w_B(self):  # noqa: N802
        """Latest bias-corrected gyro rate (3,), rad/s, FLU."""
        return np.array(self._w_corr)

    @property
    def gyro_bias_B(self):  # noqa: N802
        """Gyro bias estimate (3,), rad/s, FLU (stays at its initial value when ``ki = 0``)."""
        return np.array(self._b)
