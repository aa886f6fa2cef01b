"""Eq. (6) control allocation, both ways, with rotor limits (numpy only, kernel-compatible).

Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking control with
collision avoidance for quadrotor UAVs", J. Franklin Inst. (2020),
doi:10.1016/j.jfranklin.2020.01.014, Eq. (6):

    T      = kf (w1^2 + w2^2 + w3^2 + w4^2)
    tau_B1 = kf l (w1^2 - w3^2)
    tau_B2 = kf l (w2^2 - w4^2)
    tau_B3 = ktau (w1^2 - w2^2 + w3^2 - w4^2)

With FLU body axes this is a plus frame: rotor 1 on +y_B, 2 on -x_B, 3 on -y_B, 4 on +x_B;
rotors 1 and 3 give +z reaction torque (docs/architecture.md).

Saturation priority (DESIGN.md "Mixer and motors"): thrust first, then roll/pitch, then yaw.
Roll/pitch keep their direction and may use any yaw between zero and the demanded yaw (never
an opposite or larger yaw torque); yaw then gets the most of its demand that still fits.

Symbol table (paper -> code)
============================
=======================  ==============================================
paper                    code
=======================  ==============================================
w_i1 .. w_i4             ``omega`` (4,) rad/s
k_if                     ``kf`` N/(rad/s)^2
k_itau                   ``ktau`` N m/(rad/s)^2
l_i                      ``arm_l`` m (rotor to centre of mass)
T_i                      ``wrench[0]`` N (along z_B)
tau_i1..tau_i3           ``wrench[1:4]`` = tau_B N m (FLU body frame)
(not in the paper)       ``omega_min``, ``omega_max`` rad/s rotor limits
=======================  ==============================================
"""

import numpy as np


def allocation_matrix(kf, ktau, arm_l):
    """Eq. (6): the 4x4 matrix ``A`` with ``[T, tau_B1, tau_B2, tau_B3] = A [w1^2 .. w4^2]``."""
    A = np.zeros((4, 4))  # noqa: N806 - paper symbol
    # T row: [kf, kf, kf, kf]
    A[0, 0] = kf
    A[0, 1] = kf
    A[0, 2] = kf
    A[0, 3] = kf
    # tau_B1 row: [kf l, 0, -kf l, 0]
    A[1, 0] = kf * arm_l
    A[1, 2] = -kf * arm_l
    # tau_B2 row: [0, kf l, 0, -kf l]
    A[2, 1] = kf * arm_l
    A[2, 3] = -kf * arm_l
    # tau_B3 row: [ktau, -ktau, ktau, -ktau]
    A[3, 0] = ktau
    A[3, 1] = -ktau
    A[3, 2] = ktau
    A[3, 3] = -ktau
    return A


def wrench_from_speeds(omega, kf, ktau, arm_l):
    """Eq. (6) forward: rotor speeds ``omega`` (4,) rad/s -> ``[T, tau_B1, tau_B2, tau_B3]``."""
    thrust, tau1, tau2, tau3 = wrench_tuple_from_speeds(omega, kf, ktau, arm_l)
    wrench = np.zeros(4)
    wrench[0] = thrust
    wrench[1] = tau1
    wrench[2] = tau2
    wrench[3] = tau3
    return wrench


def wrench_tuple_from_speeds(omega, kf, ktau, arm_l):
    """Eq. (6) forward as a tuple ``(T, tau_B1, tau_B2, tau_B3)`` (no array: hot-loop form).

    Hot-loop twin of the array form, kept because it is measured faster: the scalar plant
    forms took the 90 s paper flight from 5.33 s to 3.16 s (docs/performance.md, "Gains
    measured cumulatively"); equal to the array form (tests/test_kernel_forms.py).
    """
    s1 = omega[0] * omega[0]
    s2 = omega[1] * omega[1]
    s3 = omega[2] * omega[2]
    s4 = omega[3] * omega[3]
    # T = kf (w1^2 + w2^2 + w3^2 + w4^2)
    thrust = kf * (s1 + s2 + s3 + s4)
    # tau_B1 = kf l (w1^2 - w3^2)
    tau1 = kf * arm_l * (s1 - s3)
    # tau_B2 = kf l (w2^2 - w4^2)
    tau2 = kf * arm_l * (s2 - s4)
    # tau_B3 = ktau (w1^2 - w2^2 + w3^2 - w4^2)
    tau3 = ktau * (s1 - s2 + s3 - s4)
    return thrust, tau1, tau2, tau3


def squared_speeds_from_wrench(wrench, kf, ktau, arm_l):
    """Eq. (6) inverted exactly (no limits): ``[w1^2 .. w4^2]`` from ``[T, tau_B]``.

    With ``a = T/kf``, ``b = tau_B3/ktau``, ``c = tau_B1/(kf l)``, ``d = tau_B2/(kf l)``:
    ``w1^2 = (a+b)/4 + c/2``, ``w3^2 = (a+b)/4 - c/2``, ``w2^2 = (a-b)/4 + d/2``,
    ``w4^2 = (a-b)/4 - d/2``. Entries may be negative (infeasible demand).
    """
    s0, s1, s2, s3 = squared_speeds_tuple_from_wrench(wrench[0], wrench[1], wrench[2],
                                                      wrench[3], kf, ktau, arm_l)
    s = np.zeros(4)
    s[0] = s0
    s[1] = s1
    s[2] = s2
    s[3] = s3
    return s


def squared_speeds_tuple_from_wrench(thrust, tau1, tau2, tau3, kf, ktau, arm_l):
    """:func:`squared_speeds_from_wrench` on the wrench's components: ``(w1^2 .. w4^2)``.

    Hot-loop twin of the array form (for :func:`speeds_tuple_from_wrench`, once per vehicle
    and control step); the same operations in the same order (tests/test_kernel_forms.py).
    """
    a = thrust / kf
    b = tau3 / ktau
    c = tau1 / (kf * arm_l)
    d = tau2 / (kf * arm_l)
    # w1^2 = (a + b)/4 + c/2,  w3^2 = (a + b)/4 - c/2
    s0 = 0.25 * (a + b) + 0.5 * c
    s2 = 0.25 * (a + b) - 0.5 * c
    # w2^2 = (a - b)/4 + d/2,  w4^2 = (a - b)/4 - d/2
    s1 = 0.25 * (a - b) + 0.5 * d
    s3 = 0.25 * (a - b) - 0.5 * d
    return s0, s1, s2, s3


def speeds_from_wrench(wrench, kf, ktau, arm_l, omega_min, omega_max):
    """Eq. (6) inverted on ``w^2`` with rotor limits and priority thrust > roll/pitch > yaw.

    Closed form, no iteration. Write every rotor as ``w_j^2 = a/4 +- y +- c/2`` (rotors 1, 3:
    ``+y +- c/2``; rotors 2, 4: ``-y +- d/2``) with ``a = T/kf``, ``y = tau_B3/(4 ktau)``,
    ``c = tau_B1/(kf l)``, ``d = tau_B2/(kf l)``, and ``s_min <= w_j^2 <= s_max``:

    1. ``T`` is clamped into ``[4 kf omega_min^2, 4 kf omega_max^2]`` (fixes ``a``).
    2. Roll/pitch ``(c, d)`` are scaled by one factor ``alpha`` in [0, 1] (direction kept), the
       largest for which *some* yaw ``y`` between 0 and the demanded ``y_d`` makes every rotor
       feasible. (Yaw is never pushed opposite to, or beyond, its demand to buy roll/pitch; a
       feasible demand therefore comes back unchanged.) Every feasibility condition is
       ``alpha k <= R`` with ``k, R >= 0``, so ``alpha = min(1, R/k)`` over them.
    3. Yaw: the ``y`` closest to ``y_d`` among those feasible with that ``alpha`` (an interval
       that meets ``[min(0, y_d), max(0, y_d)]`` by step 2), i.e. ``tau_B3`` scaled by the
       largest feasible factor in [0, 1].

    Returns ``(omega (4,), saturated (4,) bool, achieved (4,))``: ``saturated[j]`` is True when
    rotor j's unconstrained Eq. (6) solution lay outside ``[omega_min^2, omega_max^2]``;
    ``achieved`` is the wrench Eq. (6) gives for the returned speeds.
    """
    omega_t, sat_t, ach_t = speeds_tuple_from_wrench(wrench[0], wrench[1], wrench[2], wrench[3],
                                                     kf, ktau, arm_l, omega_min, omega_max)
    omega = np.zeros(4)
    saturated = np.zeros(4, dtype=np.bool_)
    achieved = np.zeros(4)
    for j in range(4):
        omega[j] = omega_t[j]
        saturated[j] = sat_t[j]
        achieved[j] = ach_t[j]
    return omega, saturated, achieved


def speeds_tuple_from_wrench(thrust, tau1, tau2, tau3, kf, ktau, arm_l, omega_min,
                             omega_max):
    """:func:`speeds_from_wrench` on the wrench's components: ``(omega, saturated,
    achieved)``, three 4-tuples.

    Hot-loop twin of the array form, kept because the attitude step runs it for every vehicle
    in every control step and the array form's five small arrays (the unconstrained and the
    limited squares, the flags, the speeds, the achieved wrench) cost an allocation each
    (docs/performance.md); the same operations in the same order (tests/test_kernel_forms.py).
    """
    s_min = omega_min * omega_min
    s_max = omega_max * omega_max
    # unconstrained solution, for the saturation flags
    f0, f1, f2, f3 = squared_speeds_tuple_from_wrench(thrust, tau1, tau2, tau3, kf, ktau,
                                                      arm_l)
    saturated = (f0 < s_min or f0 > s_max, f1 < s_min or f1 > s_max,
                 f2 < s_min or f2 > s_max, f3 < s_min or f3 > s_max)

    # 1. thrust: a = T / kf clamped to [4 s_min, 4 s_max]; mean = a / 4
    a = thrust / kf
    a = min(max(a, 4.0 * s_min), 4.0 * s_max)
    mean = 0.25 * a
    lo_room = max(mean - s_min, 0.0)  # room below the mean
    hi_room = max(s_max - mean, 0.0)  # room above the mean

    # demanded yaw offset y_d = tau_B3 / (4 ktau) and the segment [seg_lo, seg_hi] it spans with 0
    y_d = 0.25 * tau3 / ktau
    seg_lo = min(y_d, 0.0)
    seg_hi = max(y_d, 0.0)

    # 2. roll/pitch: largest alpha in [0, 1] with a feasible y in the segment. With
    #    kc = |c|/2, kd = |d|/2 the conditions are (each alpha k <= R, k >= 0, R >= 0):
    #    rotors 1, 3 alone: 2 kc <= s_max - s_min;  rotors 2, 4 alone: 2 kd <= s_max - s_min;
    #    1, 3 against 2, 4: kc + kd <= 2 lo_room and kc + kd <= 2 hi_room;
    #    against the segment: kc <= seg_hi + lo_room, kd <= seg_hi + hi_room,
    #                         kc <= hi_room - seg_lo, kd <= lo_room - seg_lo.
    kc = 0.5 * abs(tau1 / (kf * arm_l))
    kd = 0.5 * abs(tau2 / (kf * arm_l))
    span = s_max - s_min
    alpha = 1.0
    if 2.0 * kc > span:
        alpha = min(alpha, span / (2.0 * kc))
    if 2.0 * kd > span:
        alpha = min(alpha, span / (2.0 * kd))
    if kc + kd > 2.0 * lo_room:
        alpha = min(alpha, 2.0 * lo_room / (kc + kd))
    if kc + kd > 2.0 * hi_room:
        alpha = min(alpha, 2.0 * hi_room / (kc + kd))
    if kc > seg_hi + lo_room:
        alpha = min(alpha, (seg_hi + lo_room) / kc)
    if kd > seg_hi + hi_room:
        alpha = min(alpha, (seg_hi + hi_room) / kd)
    if kc > hi_room - seg_lo:
        alpha = min(alpha, (hi_room - seg_lo) / kc)
    if kd > lo_room - seg_lo:
        alpha = min(alpha, (lo_room - seg_lo) / kd)
    c = alpha * tau1 / (kf * arm_l)
    d = alpha * tau2 / (kf * arm_l)

    # 3. yaw: rotors 1, 3 need s_min <= mean + y +- c/2 <= s_max, rotors 2, 4 need
    #    s_min <= mean - y +- d/2 <= s_max; take the feasible y closest to y_d in the segment
    y_lo = max(s_min - mean + 0.5 * abs(c), -(s_max - mean - 0.5 * abs(d)))
    y_hi = min(s_max - mean - 0.5 * abs(c), -(s_min - mean + 0.5 * abs(d)))
    y_lo = max(y_lo, seg_lo)
    y_hi = min(y_hi, seg_hi)
    y = min(max(y_d, y_lo), y_hi)

    # w1^2 = a/4 + y + c/2, w3^2 = a/4 + y - c/2, w2^2 = a/4 - y + d/2, w4^2 = a/4 - y - d/2
    s0 = mean + y + 0.5 * c
    s2 = mean + y - 0.5 * c
    s1 = mean - y + 0.5 * d
    s3 = mean - y - 0.5 * d
    # rounding only: the construction keeps s_j inside [s_min, s_max]
    omega = (np.sqrt(min(max(s0, s_min), s_max)), np.sqrt(min(max(s1, s_min), s_max)),
             np.sqrt(min(max(s2, s_min), s_max)), np.sqrt(min(max(s3, s_min), s_max)))
    achieved = wrench_tuple_from_speeds(omega, kf, ktau, arm_l)
    return omega, saturated, achieved
