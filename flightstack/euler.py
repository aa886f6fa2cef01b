"""Euler-angle rigid-body kinematics and dynamics of one quadrotor (numpy only, kernel-compatible).

Implements Eqs. (1), (3), (4) and (5) of Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao,
"Finite-time formation tracking control with collision avoidance for quadrotor UAVs",
J. Franklin Inst. (2020), doi:10.1016/j.jfranklin.2020.01.014, read as recorded in
docs/equations.md §2:

- Eq. (4)'s printed ``J33 = ... + I33`` lost a factor; with ``J = W^T I W`` it is
  ``J33 = I11 S^2(theta) + I22 S^2(phi) C^2(theta) + I33 C^2(phi) C^2(theta)``, which gives
  ``det J = I11 I22 I33 cos^2(theta)`` (Remark 1).
- Eq. (5) is the Lagrangian Coriolis matrix
  ``C_kj = sum_i dJ_kj/dTheta_i Theta_dot_i - 1/2 sum_i Theta_dot_i dJ_ij/dTheta_k``,
  i.e. ``C Theta_dot = J_dot Theta_dot - 1/2 grad_Theta(Theta_dot^T J Theta_dot)``.
- Eq. (3)'s torque is the generalised torque of the Euler coordinates, ``tau_Theta = W^T tau_B``.
  With it Eq. (3) is exactly Euler's rigid-body equation ``I w_dot + w x I w = tau_B``
  (tests/test_euler.py checks this).
- The text calls R_i the rotation "from F_I to F_B", but its printed entries (r31 = -S theta,
  r13 = C psi S theta C phi + S psi S phi) are those of Rz Ry Rx, which maps body vectors to
  inertial ones; Eq. (7) ``u = R U`` uses it that way. Code: ``R_WB``.

Per-vehicle functions on ``(3,)`` arrays. Every function is kernel-compatible
(docs/architecture.md): it runs in CPython and compiled by ``flightstack.accel``.

Symbol table (paper -> code)
============================
=====================================  ==========================================
paper                                  code
=====================================  ==========================================
Theta_i = [phi, theta, psi] (ZYX)      ``Theta`` (3,) rad
Theta_dot_i                            ``Theta_dot`` (3,) rad/s
R_i(Theta_i), Eq. (1)                  ``R_WB`` = :func:`rotation_matrix` (body -> world)
w_B = W(Theta) Theta_dot (not printed) ``W`` = :func:`euler_rate_matrix`
I = diag(I11, I22, I33)                ``I_diag`` (3,) kg m^2
J_i(Theta_i), Eq. (4)                  :func:`inertia_matrix`
J_dot_i                                :func:`inertia_matrix_dot`
C_i(Theta_i, Theta_dot_i), Eq. (5)     :func:`coriolis_matrix`
p (Eq. (32): C Theta_dot - J_dot ...)  :func:`coriolis_p_term`
tau_i in Eq. (3)                       ``tau_Theta`` (3,) N m (Euler coordinates)
body torque of Eq. (6)                 ``tau_B`` (3,) N m (FLU body frame)
=====================================  ==========================================
"""

import numpy as np

#: Pivot floor of :func:`solve3`: a singular matrix gives huge (not raised) results, the same in
#: CPython and compiled code; callers keep J away from theta = +-pi/2 (Remark 1).
SOLVE3_PIVOT_FLOOR = 1e-300


def rotation_matrix(Theta):  # noqa: N803 - paper symbol
    """Eq. (1): ``R_WB(Theta) = Rz(psi) Ry(theta) Rx(phi)``.

    Maps body (FLU) vectors to world (ENU) vectors.
    """
    c_phi = np.cos(Theta[0])
    s_phi = np.sin(Theta[0])
    c_th = np.cos(Theta[1])
    s_th = np.sin(Theta[1])
    c_psi = np.cos(Theta[2])
    s_psi = np.sin(Theta[2])
    R_WB = np.zeros((3, 3))  # noqa: N806 - monogram name
    # r11 = C psi C theta, r12 = C psi S theta S phi - S psi C phi,
    # r13 = C psi S theta C phi + S psi S phi
    R_WB[0, 0] = c_psi * c_th
    R_WB[0, 1] = c_psi * s_th * s_phi - s_psi * c_phi
    R_WB[0, 2] = c_psi * s_th * c_phi + s_psi * s_phi
    # r21 = S psi C theta, r22 = S psi S theta S phi + C psi C phi,
    # r23 = S psi S theta C phi - C psi S phi
    R_WB[1, 0] = s_psi * c_th
    R_WB[1, 1] = s_psi * s_th * s_phi + c_psi * c_phi
    R_WB[1, 2] = s_psi * s_th * c_phi - c_psi * s_phi
    # r31 = -S theta, r32 = C theta S phi, r33 = C theta C phi
    R_WB[2, 0] = -s_th
    R_WB[2, 1] = c_th * s_phi
    R_WB[2, 2] = c_th * c_phi
    return R_WB


def euler_rate_matrix(Theta):  # noqa: N803
    """``W(Theta)`` with ``w_B = W Theta_dot`` (ZYX angles; underlies Eq. (4) ``J = W^T I W``)."""
    c_phi = np.cos(Theta[0])
    s_phi = np.sin(Theta[0])
    c_th = np.cos(Theta[1])
    s_th = np.sin(Theta[1])
    W = np.zeros((3, 3))  # noqa: N806
    # W = [[1, 0, -S theta], [0, C phi, S phi C theta], [0, -S phi, C phi C theta]]
    W[0, 0] = 1.0
    W[0, 2] = -s_th
    W[1, 1] = c_phi
    W[1, 2] = s_phi * c_th
    W[2, 1] = -s_phi
    W[2, 2] = c_phi * c_th
    return W


def inertia_matrix(Theta, I_diag):  # noqa: N803
    """Eq. (4): ``J(Theta) = W^T diag(I) W`` (symmetric; J33 read as in docs/equations.md §2)."""
    c_phi = np.cos(Theta[0])
    s_phi = np.sin(Theta[0])
    c_th = np.cos(Theta[1])
    s_th = np.sin(Theta[1])
    i11 = I_diag[0]
    i22 = I_diag[1]
    i33 = I_diag[2]
    J = np.zeros((3, 3))  # noqa: N806
    # J11 = I11
    J[0, 0] = i11
    # J13 = J31 = -I11 S theta
    J[0, 2] = -i11 * s_th
    J[2, 0] = J[0, 2]
    # J22 = I22 C^2 phi + I33 S^2 phi
    J[1, 1] = i22 * c_phi * c_phi + i33 * s_phi * s_phi
    # J23 = J32 = (I22 - I33) C phi S phi C theta
    J[1, 2] = (i22 - i33) * c_phi * s_phi * c_th
    J[2, 1] = J[1, 2]
    # J33 = I11 S^2 theta + I22 S^2 phi C^2 theta + I33 C^2 phi C^2 theta
    J[2, 2] = i11 * s_th * s_th + (i22 * s_phi * s_phi + i33 * c_phi * c_phi) * c_th * c_th
    return J


def inertia_matrix_partial(Theta, I_diag, k):  # noqa: N803
    """Partial derivative ``dJ/dTheta_k`` of Eq. (4) (k = 0: phi, 1: theta, 2: psi -> zero)."""
    c_phi = np.cos(Theta[0])
    s_phi = np.sin(Theta[0])
    c_th = np.cos(Theta[1])
    s_th = np.sin(Theta[1])
    i11 = I_diag[0]
    i22 = I_diag[1]
    i33 = I_diag[2]
    dJ = np.zeros((3, 3))  # noqa: N806
    if k == 0:
        # dJ22/dphi = 2 (I33 - I22) S phi C phi
        dJ[1, 1] = 2.0 * (i33 - i22) * s_phi * c_phi
        # dJ23/dphi = (I22 - I33) (C^2 phi - S^2 phi) C theta
        dJ[1, 2] = (i22 - i33) * (c_phi * c_phi - s_phi * s_phi) * c_th
        dJ[2, 1] = dJ[1, 2]
        # dJ33/dphi = 2 (I22 - I33) S phi C phi C^2 theta
        dJ[2, 2] = 2.0 * (i22 - i33) * s_phi * c_phi * c_th * c_th
    elif k == 1:
        # dJ13/dtheta = -I11 C theta
        dJ[0, 2] = -i11 * c_th
        dJ[2, 0] = dJ[0, 2]
        # dJ23/dtheta = -(I22 - I33) C phi S phi S theta
        dJ[1, 2] = -(i22 - i33) * c_phi * s_phi * s_th
        dJ[2, 1] = dJ[1, 2]
        # dJ33/dtheta = 2 S theta C theta (I11 - I22 S^2 phi - I33 C^2 phi)
        dJ[2, 2] = 2.0 * s_th * c_th * (i11 - i22 * s_phi * s_phi - i33 * c_phi * c_phi)
    return dJ


def inertia_matrix_dot(Theta, Theta_dot, I_diag):  # noqa: N803
    """Time derivative of Eq. (4): ``J_dot = sum_i dJ/dTheta_i Theta_dot_i`` (J has no psi)."""
    # J_dot = dJ/dphi phi_dot + dJ/dtheta theta_dot
    return (inertia_matrix_partial(Theta, I_diag, 0) * Theta_dot[0]
            + inertia_matrix_partial(Theta, I_diag, 1) * Theta_dot[1])


def coriolis_matrix(Theta, Theta_dot, I_diag):  # noqa: N803
    """Eq. (5), Coriolis/centrifugal matrix of the Euler-angle coordinates (Christoffel form).

    Eq. (5) fixes only ``C Theta_dot = J_dot Theta_dot - 1/2 grad_Theta(Theta_dot^T J Theta_dot)``
    (Lagrange); the matrix itself is not unique. We take the Christoffel-symbol form
    ``C_kj = 1/2 sum_i (dJ_kj/dTheta_i + dJ_ki/dTheta_j - dJ_ij/dTheta_k) Theta_dot_i``, the one
    choice for which ``J_dot - 2C`` is skew-symmetric (the property the Lyapunov analysis of
    FTSM attitude laws relies on). The printed reading
    ``C_kj = sum_i dJ_kj/dTheta_i Theta_dot_i - 1/2 sum_i Theta_dot_i dJ_ij/dTheta_k``
    gives the same ``C Theta_dot`` (tests check both).
    """
    # (the entries of dJ/dphi, dJ/dtheta, dJ/dpsi = 0 as scalars: inertia_partial_entry gives
    # inertia_matrix_partial's values, so no (3, 3) temporary per partial)
    d_phi, d_theta = inertia_partial_entries(np.cos(Theta[0]), np.sin(Theta[0]),
                                             np.cos(Theta[1]), np.sin(Theta[1]), I_diag)
    C = np.zeros((3, 3))  # noqa: N806
    for k in range(3):
        for j in range(3):
            acc = 0.0
            for i in range(3):
                # c_kji = 1/2 (dJ_kj/dTheta_i + dJ_ki/dTheta_j - dJ_ij/dTheta_k)
                acc += 0.5 * (inertia_partial_entry(d_phi, d_theta, i, k, j)
                              + inertia_partial_entry(d_phi, d_theta, j, k, i)
                              - inertia_partial_entry(d_phi, d_theta, k, i, j)) * Theta_dot[i]
            C[k, j] = acc
    return C


def coriolis_p_term(Theta, Theta_dot, I_diag):  # noqa: N803
    """``p = C Theta_dot - J_dot Theta_dot`` (Eqs. (5), (32)).

    Equals ``-1/2 grad_Theta(Theta_dot^T J Theta_dot)``; the torque observer of Eq. (32) uses it.
    """
    C = coriolis_matrix(Theta, Theta_dot, I_diag)  # noqa: N806
    J_dot = inertia_matrix_dot(Theta, Theta_dot, I_diag)  # noqa: N806
    # p = (C - J_dot) Theta_dot
    return euler_matvec3(C - J_dot, Theta_dot)


def euler_torque_from_body(Theta, tau_B):  # noqa: N803
    """Eq. (3)'s torque ``tau_Theta = W(Theta)^T tau_B`` (generalised torque of the angles)."""
    W = euler_rate_matrix(Theta)  # noqa: N806
    # tau_Theta = W^T tau_B
    return euler_matvec3(W.T.copy(), tau_B)


def body_torque_from_euler(Theta, tau_Theta):  # noqa: N803
    """Inverse of :func:`euler_torque_from_body`: ``tau_B = W^-T tau_Theta``.

    Singular at cos(theta) = 0 (Remark 1); see :func:`solve3` for what is returned there.
    """
    b0, b1, b2 = body_torque_tuple_from_euler(Theta, tau_Theta)
    out = np.empty(3)
    out[0] = b0
    out[1] = b1
    out[2] = b2
    return out


def body_torque_tuple_from_euler(Theta, tau_Theta):  # noqa: N803
    """:func:`body_torque_from_euler` as a 3-tuple (``Theta``, ``tau_Theta``: (3,) or 3-tuples).

    Hot-loop twin of the array form, kept because the attitude step runs it for every vehicle
    in every control step (the returned (3,) cost an allocation); the same operations
    (tests/test_kernel_forms.py).
    """
    c_phi = np.cos(Theta[0])
    s_phi = np.sin(Theta[0])
    c_th = np.cos(Theta[1])
    s_th = np.sin(Theta[1])
    # W^T tau_B = tau_Theta, W^T = [[1, 0, 0], [0, C phi, -S phi],
    #                               [-S theta, S phi C theta, C phi C theta]]
    # (the entries of euler_rate_matrix, solved by solve3's operations on scalars)
    return solve3_scalar(1.0, 0.0, 0.0, 0.0, c_phi, -s_phi, -s_th, s_phi * c_th, c_phi * c_th,
                         tau_Theta[0], tau_Theta[1], tau_Theta[2])


def euler_matvec3(A, x):  # noqa: N803
    """``A x`` for a 3x3 ``A`` and a (3,) ``x``, written out (no BLAS in compiled code)."""
    y = np.zeros(3)
    for r in range(3):
        y[r] = A[r, 0] * x[0] + A[r, 1] * x[1] + A[r, 2] * x[2]
    return y


def solve3(A, b):  # noqa: N803
    """Solve ``A x = b`` for a 3x3 ``A``: Gaussian elimination with partial pivoting, no LAPACK.

    A pivot below :data:`SOLVE3_PIVOT_FLOOR` in magnitude is floored (sign kept) instead of
    raising, so CPython and compiled code behave alike on singular input.
    """
    M = np.zeros((3, 4))  # noqa: N806
    for r in range(3):
        for c in range(3):
            M[r, c] = A[r, c]
        M[r, 3] = b[r]
    for col in range(3):
        piv = col
        best = abs(M[col, col])
        for r in range(col + 1, 3):
            if abs(M[r, col]) > best:
                best = abs(M[r, col])
                piv = r
        if piv != col:
            for c in range(4):
                tmp = M[col, c]
                M[col, c] = M[piv, c]
                M[piv, c] = tmp
        p = M[col, col]
        if abs(p) < SOLVE3_PIVOT_FLOOR:
            p = SOLVE3_PIVOT_FLOOR if p >= 0.0 else -SOLVE3_PIVOT_FLOOR
            M[col, col] = p
        for r in range(col + 1, 3):
            f = M[r, col] / p
            for c in range(col, 4):
                M[r, c] = M[r, c] - f * M[col, c]
    x = np.zeros(3)
    for r in range(2, -1, -1):
        acc = M[r, 3]
        for c in range(r + 1, 3):
            acc -= M[r, c] * x[c]
        x[r] = acc / M[r, r]
    return x


# --- allocation-free forms for the compiled hot loop (same arithmetic, same order) ------------
# The functions below take the trigonometric values and return tuples of floats instead of
# small arrays: in compiled code a (3, 3) temporary costs a heap allocation, a tuple does not.
# Each performs the same floating-point operations in the same order as its array twin above,
# so results are bit-identical (zero entries contribute exact zeros).


def inertia_partial_entries(c_phi, s_phi, c_th, s_th, I_diag):  # noqa: N803
    """Nonzero entries of ``dJ/dphi``, ``dJ/dtheta`` of Eq. (4) (as :func:`inertia_matrix_partial`).

    Returns ``((dJ11/dphi, dJ12/dphi, dJ22/dphi), (dJ02/dtheta, dJ12/dtheta, dJ22/dtheta))``
    (0-based indices; the matrices are symmetric, everything else is zero).
    """
    i11 = I_diag[0]
    i22 = I_diag[1]
    i33 = I_diag[2]
    # dJ22/dphi = 2 (I33 - I22) S phi C phi
    a11 = 2.0 * (i33 - i22) * s_phi * c_phi
    # dJ23/dphi = (I22 - I33) (C^2 phi - S^2 phi) C theta
    a12 = (i22 - i33) * (c_phi * c_phi - s_phi * s_phi) * c_th
    # dJ33/dphi = 2 (I22 - I33) S phi C phi C^2 theta
    a22 = 2.0 * (i22 - i33) * s_phi * c_phi * c_th * c_th
    # dJ13/dtheta = -I11 C theta
    b02 = -i11 * c_th
    # dJ23/dtheta = -(I22 - I33) C phi S phi S theta
    b12 = -(i22 - i33) * c_phi * s_phi * s_th
    # dJ33/dtheta = 2 S theta C theta (I11 - I22 S^2 phi - I33 C^2 phi)
    b22 = 2.0 * s_th * c_th * (i11 - i22 * s_phi * s_phi - i33 * c_phi * c_phi)
    return (a11, a12, a22), (b02, b12, b22)


def inertia_partial_entry(d_phi, d_theta, i, r, c):
    """Entry ``[r, c]`` of ``dJ/dTheta_i`` (Eq. (4)) from :func:`inertia_partial_entries`."""
    if i == 0:
        if r == 1 and c == 1:
            return d_phi[0]
        if (r == 1 and c == 2) or (r == 2 and c == 1):
            return d_phi[1]
        if r == 2 and c == 2:
            return d_phi[2]
    elif i == 1:
        if (r == 0 and c == 2) or (r == 2 and c == 0):
            return d_theta[0]
        if (r == 1 and c == 2) or (r == 2 and c == 1):
            return d_theta[1]
        if r == 2 and c == 2:
            return d_theta[2]
    return 0.0


def coriolis_row(d_phi, d_theta, Theta_dot, k):  # noqa: N803
    """Row ``k`` of Eqs. (5), (32): ``((C Theta_dot)_k, ((C - J_dot) Theta_dot)_k)``.

    Same Christoffel form and operation order as :func:`coriolis_matrix`,
    :func:`inertia_matrix_dot` and :func:`coriolis_p_term`, without array temporaries.
    """
    c_row = 0.0
    p_row = 0.0
    for j in range(3):
        acc = 0.0
        for i in range(3):
            # c_kji = 1/2 (dJ_kj/dTheta_i + dJ_ki/dTheta_j - dJ_ij/dTheta_k)
            acc += 0.5 * (inertia_partial_entry(d_phi, d_theta, i, k, j)
                          + inertia_partial_entry(d_phi, d_theta, j, k, i)
                          - inertia_partial_entry(d_phi, d_theta, k, i, j)) * Theta_dot[i]
        # J_dot = dJ/dphi phi_dot + dJ/dtheta theta_dot
        jd = (inertia_partial_entry(d_phi, d_theta, 0, k, j) * Theta_dot[0]
              + inertia_partial_entry(d_phi, d_theta, 1, k, j) * Theta_dot[1])
        if j == 0:
            c_row = acc * Theta_dot[0]
            p_row = (acc - jd) * Theta_dot[0]
        else:
            # (C Theta_dot)_k = sum_j C_kj Theta_dot_j;  p = (C - J_dot) Theta_dot
            c_row = c_row + acc * Theta_dot[j]
            p_row = p_row + (acc - jd) * Theta_dot[j]
    return c_row, p_row


def coriolis_terms(c_phi, s_phi, c_th, s_th, Theta_dot, I_diag):  # noqa: N803
    """Eqs. (5), (32): ``C Theta_dot`` and ``p = (C - J_dot) Theta_dot`` as two 3-tuples.

    Bit-identical to ``euler_matvec3(coriolis_matrix(...), Theta_dot)`` and
    :func:`coriolis_p_term` (see :func:`coriolis_row`).

    Hot-loop twin of the array form, kept because it is measured faster: the scalar plant
    forms took the 90 s paper flight from 5.33 s to 3.16 s (docs/performance.md, "Gains
    measured cumulatively"); equal to the array form (tests/test_kernel_forms.py).
    """
    d_phi, d_theta = inertia_partial_entries(c_phi, s_phi, c_th, s_th, I_diag)
    c0, p0 = coriolis_row(d_phi, d_theta, Theta_dot, 0)
    c1, p1 = coriolis_row(d_phi, d_theta, Theta_dot, 1)
    c2, p2 = coriolis_row(d_phi, d_theta, Theta_dot, 2)
    return (c0, c1, c2), (p0, p1, p2)


def euler_torque_from_body_trig(c_phi, s_phi, c_th, s_th, tau_B):  # noqa: N803
    """Eq. (3)'s torque ``tau_Theta = W(Theta)^T tau_B`` as a 3-tuple, from the trig values."""
    # tau_Theta = W^T tau_B, W = [[1, 0, -S theta], [0, C phi, S phi C theta],
    #                             [0, -S phi, C phi C theta]]
    t0 = 1.0 * tau_B[0] + 0.0 * tau_B[1] + 0.0 * tau_B[2]
    t1 = 0.0 * tau_B[0] + c_phi * tau_B[1] + (-s_phi) * tau_B[2]
    t2 = (-s_th) * tau_B[0] + (s_phi * c_th) * tau_B[1] + (c_phi * c_th) * tau_B[2]
    return t0, t1, t2


def solve3_scalar(a00, a01, a02, a10, a11, a12, a20, a21, a22, b0, b1, b2):
    """:func:`solve3` on scalars: ``A x = b``, partial pivoting, same operations; a 3-tuple.

    Hot-loop twin of the array form, kept because it is measured faster: the scalar plant
    forms took the 90 s paper flight from 5.33 s to 3.16 s (docs/performance.md, "Gains
    measured cumulatively"); equal to the array form (tests/test_kernel_forms.py).
    """
    r0 = (a00, a01, a02, b0)
    r1 = (a10, a11, a12, b1)
    r2 = (a20, a21, a22, b2)
    # column 0: pivot, floor, eliminate
    piv = 0
    best = abs(r0[0])
    if abs(r1[0]) > best:
        best = abs(r1[0])
        piv = 1
    if abs(r2[0]) > best:
        piv = 2
    if piv == 1:
        r0, r1 = r1, r0
    elif piv == 2:
        r0, r2 = r2, r0
    p = r0[0]
    if abs(p) < SOLVE3_PIVOT_FLOOR:
        p = SOLVE3_PIVOT_FLOOR if p >= 0.0 else -SOLVE3_PIVOT_FLOOR
    r0 = (p, r0[1], r0[2], r0[3])
    f = r1[0] / p
    r1 = (r1[0] - f * r0[0], r1[1] - f * r0[1], r1[2] - f * r0[2], r1[3] - f * r0[3])
    f = r2[0] / p
    r2 = (r2[0] - f * r0[0], r2[1] - f * r0[1], r2[2] - f * r0[2], r2[3] - f * r0[3])
    # column 1
    if abs(r2[1]) > abs(r1[1]):
        r1, r2 = r2, r1
    p = r1[1]
    if abs(p) < SOLVE3_PIVOT_FLOOR:
        p = SOLVE3_PIVOT_FLOOR if p >= 0.0 else -SOLVE3_PIVOT_FLOOR
    r1 = (r1[0], p, r1[2], r1[3])
    f = r2[1] / p
    r2 = (r2[0], r2[1] - f * r1[1], r2[2] - f * r1[2], r2[3] - f * r1[3])
    # column 2
    p = r2[2]
    if abs(p) < SOLVE3_PIVOT_FLOOR:
        p = SOLVE3_PIVOT_FLOOR if p >= 0.0 else -SOLVE3_PIVOT_FLOOR
    # back substitution
    x2 = r2[3] / p
    x1 = (r1[3] - r1[2] * x2) / r1[1]
    x0 = (r0[3] - r0[1] * x1 - r0[2] * x2) / r0[0]
    return x0, x1, x2
