"""Braking-aware safety filter and deadlock escape: extensions beyond Huang et al. 2020.

The paper (doi:10.1016/j.jfranklin.2020.01.014, Section 2.4 and Theorem 2) proves collision
avoidance for its unbounded APF law. Once the force is bounded by real actuators (tilt and thrust
limits, a finite attitude response) the proof no longer holds: a UAV that reaches a 1.5 m APF band
at 10 m/s cannot brake in it. This module adds two named extensions to the engineered variant
(docs/equations.md, "Extension S" and "Extension D"); the paper's APF stays the base of the law
and the literal variant does not call them. numpy only, kernel-compatible (docs/architecture.md).

**Extension S, braking-aware safety filter.** For every hazard k of vehicle i (another UAV, the
leader, an obstacle's surface) with centre distance ``r``, gap ``gap = r - r_body - (d + margin)``
to its danger radius ``d`` (plus a margin), outward unit vector ``n`` and range rate
``r_dot = n . (v_i - v_k)``, the largest closing speed from which the vehicle can still stop in
the gap, reacting after ``t_react`` and then braking at ``a_b``, solves
``c t_react + c^2 / (2 a_b) = gap``:

    c_max(gap) = a_b (sqrt(t_react^2 + 2 gap / a_b) - t_react),   gap >= 0
    c_max(gap) = gap / t_react,                                   gap < 0  (C^1 continuation)

The barrier ``h = r_dot + c_max(gap) >= 0`` says "the closing speed is one the vehicle can brake
from". A control-barrier-function condition ``h_dot >= -gamma h`` with
``r_ddot = n . a_rel + (|v_rel|^2 - r_dot^2) / r`` is linear in the vehicle's acceleration:

    n . a_rel >= -gamma h - c_max'(gap) r_dot - (|v_rel|^2 - r_dot^2) / r.

A UAV pair shares it (each vehicle takes half, both braking: ``a_b = 2 a_brake``), the leader's
acceleration is known (``a_rel = a_i - a_t``), and an obstacle of unknown velocity is taken as
approaching at its bound ``chi_obs`` (``r_dot = n . v_i - chi_obs``). The filtered acceleration is
the one closest to the law's (a quadratic programme, :func:`qp_halfspaces`, Hildreth's method).
It runs per vehicle on what that vehicle knows: its estimate, its neighbours' bus states, the
leader and the obstacles it senses.

**Extension D, deadlock escape.** Inside an APF field Eq. (42) switches the formation term off
(sigma = 0): the vehicle only matches the leader's velocity and is repelled, so a slot behind the
repelling body (a UAV under the leader, a formation under an obstacle) is never reached (a local
minimum of the potential). :func:`escape_acceleration` adds, inside a field and far from the slot,
a bounded velocity command tangential to the field's gradient, towards the slot: the vehicle
slides around the blocking body. When the slot lies exactly behind it, a fixed perpendicular
(``n x z``, else ``n x x``) breaks the symmetry deterministically.
"""

from typing import NamedTuple

import numpy as np


class SafetyParams(NamedTuple):
    """Parameters of Extensions S and D (docs/equations.md); ``enabled`` False = paper's law."""

    enabled: bool
    #: braking acceleration one vehicle can count on, m/s^2 (a fraction of its real limits)
    a_brake: float
    #: time before the commanded acceleration is there (command filter + attitude loop), s
    t_react: float
    #: class-K gain of the barrier condition h_dot >= -gamma h, 1/s
    gamma: float
    #: kept beyond every danger radius, m
    margin: float
    #: bound on an obstacle's speed (norm), m/s: sqrt(3) chi of Eq. (38)
    chi_obs: float
    #: bound on the norm of the law's acceleration before the filter, m/s^2
    a_max: float
    #: Extension D: tangential slide speed, m/s (0 = off)
    v_slide: float
    #: Extension D: formation error above which the escape acts, m
    e_escape: float
    #: Extension D: gain of the tangential velocity command, 1/s
    k_escape: float
    #: Hildreth sweeps of the quadratic programme
    iters: int
    #: Extension P: the projected slot lies this far beyond an obstacle's field and the
    #: switch's hysteresis, m (<= 0 = off)
    p_slack: float
    #: Extension P: the obstacle field's reach beyond its danger radius while P is on, m
    #: (capped at the sensing radius; <= 0 = the sensing radius)
    p_band: float
    #: Extension P: weight of the vehicle's own side in the push-out direction
    p_bias: float
    #: Extension P: bound on the projected slot's speed relative to the slot, m/s
    p_rate_max: float
    #: Extension P: look-ahead, s: the slot is pushed out for its closest approach this soon
    p_horizon: float
    #: Extension S: closing speed added to an obstacle's estimated velocity (obs columns 4:7)
    #: for the estimate's error, m/s
    v_obs_margin: float


def safety_params_off():
    """Extensions S and D disabled (the literal variant)."""
    return SafetyParams(False, 1.0, 0.1, 1.0, 0.0, 0.0, np.inf, 0.0, 0.5, 0.0, 1, 0.0, 0.0, 0.0,
                        0.0, 0.0, 0.0)


def brake_speed(gap, a_b, t_react):
    """Largest closing speed stoppable in ``gap`` (m), and its derivative d c_max / d gap.

    ``c t_react + c^2 / (2 a_b) = gap`` for ``gap >= 0``; linear (slope 1/t_react, the value
    and slope at gap = 0 continue) below, so an intruded barrier asks for separation.
    """
    if gap >= 0.0:
        root = np.sqrt(t_react * t_react + 2.0 * gap / a_b)
        # c_max = a_b (sqrt(t^2 + 2 gap / a_b) - t)
        return a_b * (root - t_react), 1.0 / root
    # c_max = gap / t (C^1 continuation below the gap)
    return gap / t_react, 1.0 / t_react


def barrier_row(e_W, v_rel_W, r_body, d_safe, a_b, t_react, gamma, closing_bias):
    """One hazard's half-space ``n . a_rel >= beta``: returns ``(n (3,), beta, h)``.

    ``e_W`` = X_i - X_k, ``v_rel_W`` = v_i - v_k, ``r_body`` the hazard's radius (0 for a
    point), ``d_safe`` the danger radius plus margin, ``closing_bias`` a closing speed added to
    the measured one (an obstacle's unknown speed bound). Coincident points give a zero row.
    """
    n = np.zeros(3)
    r = np.sqrt(e_W[0] * e_W[0] + e_W[1] * e_W[1] + e_W[2] * e_W[2])
    if r < 1e-9:
        return n, -np.inf, np.inf
    for k in range(3):
        n[k] = e_W[k] / r
    gap = r - r_body - d_safe
    r_dot = n[0] * v_rel_W[0] + n[1] * v_rel_W[1] + n[2] * v_rel_W[2]
    v2 = v_rel_W[0] * v_rel_W[0] + v_rel_W[1] * v_rel_W[1] + v_rel_W[2] * v_rel_W[2]
    perp2 = max(v2 - r_dot * r_dot, 0.0)
    r_dot = r_dot - closing_bias
    c_max, dc = brake_speed(gap, a_b, t_react)
    # h = r_dot + c_max(gap)
    h = r_dot + c_max
    # n . a_rel >= -gamma h - c_max'(gap) r_dot - (|v_rel|^2 - r_dot^2) / r
    beta = -gamma * h - dc * r_dot - perp2 / r
    return n, beta, h


def barrier_row_tuple(e0, e1, e2, vr0, vr1, vr2, r_body, d_safe, a_b, t_react, gamma,
                      closing_bias):
    """:func:`barrier_row` on the components of ``e_W`` and ``v_rel_W``:
    ``(n0, n1, n2, beta, h)``, no array.

    Hot-loop twin of the array form, kept because :func:`safe_acceleration` builds one row per
    other vehicle in every position step, and the (3,) ``n`` per pair made the 64-vehicle
    ``sim`` O(N^2) in allocations (docs/performance.md); the same operations in the same order,
    equal to the array form (tests/test_kernel_forms.py).
    """
    r = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if r < 1e-9:
        return 0.0, 0.0, 0.0, -np.inf, np.inf
    n0 = e0 / r
    n1 = e1 / r
    n2 = e2 / r
    gap = r - r_body - d_safe
    r_dot = n0 * vr0 + n1 * vr1 + n2 * vr2
    v2 = vr0 * vr0 + vr1 * vr1 + vr2 * vr2
    perp2 = max(v2 - r_dot * r_dot, 0.0)
    r_dot = r_dot - closing_bias
    c_max, dc = brake_speed(gap, a_b, t_react)
    # h = r_dot + c_max(gap)
    h = r_dot + c_max
    # n . a_rel >= -gamma h - c_max'(gap) r_dot - (|v_rel|^2 - r_dot^2) / r
    beta = -gamma * h - dc * r_dot - perp2 / r
    return n0, n1, n2, beta, h


def qp_halfspaces(a_nom, A, b, n_rows, iters):
    """``argmin ||a - a_nom||^2`` subject to ``A[k] . a >= b[k]``, k < n_rows (Hildreth).

    Dual coordinate ascent on the multipliers: exact at convergence for a feasible problem;
    bounded (the last iterate) for an infeasible one. Returns ``(a, n_active)``.
    """
    a0, a1, a2, n_active = qp_halfspaces_tuple(a_nom[0], a_nom[1], a_nom[2], A, b, n_rows,
                                               iters)
    return np.array([a0, a1, a2]), n_active


def qp_halfspaces_tuple(a0, a1, a2, A, b, n_rows, iters):  # noqa: N803
    """:func:`qp_halfspaces` on the components of ``a_nom``: ``(a0, a1, a2, n_active)``.

    Hot-loop twin of the array form, kept because :func:`safe_acceleration_tuple` runs it in
    every position step of every vehicle (the copy of ``a_nom`` and the returned (3,) cost an
    allocation each); the same operations in the same order (tests/test_kernel_forms.py).
    """
    lam = np.zeros(n_rows)
    for _ in range(iters):
        moved = 0.0
        for k in range(n_rows):
            nk2 = A[k, 0] * A[k, 0] + A[k, 1] * A[k, 1] + A[k, 2] * A[k, 2]
            if nk2 <= 0.0:
                continue
            viol = b[k] - (A[k, 0] * a0 + A[k, 1] * a1 + A[k, 2] * a2)
            # lambda_k <- max(0, lambda_k + (b_k - A_k . a) / |A_k|^2)
            new = max(0.0, lam[k] + viol / nk2)
            dl = new - lam[k]
            if dl != 0.0:
                a0 += dl * A[k, 0]
                a1 += dl * A[k, 1]
                a2 += dl * A[k, 2]
                lam[k] = new
                moved = max(moved, abs(dl))
        if moved < 1e-10:
            break
    n_active = 0
    for k in range(n_rows):
        if lam[k] > 0.0:
            n_active += 1
    return a0, a1, a2, n_active


def safe_acceleration(i, a_nom, p_W, v_W, p_t, v_t, a_t, obs, d_uav, d_leader, d_obs, sp):
    """Extension S: vehicle i's acceleration closest to ``a_nom`` that keeps every barrier.

    ``p_W``/``v_W`` (N, 3): the states vehicle i knows (its own in row i; non-finite rows are
    skipped); ``obs`` (M, 4) obstacle centres and radii, or (M, 7) with the velocities the
    vehicle estimates (then each is taken as moving at its estimate, clipped to chi per
    component, and closing faster by ``sp.v_obs_margin``; without them as closing at
    ``sp.chi_obs``); ``d_*`` the danger radii.
    Returns ``(a (3,), n_active, h_min)``: the filtered acceleration (``a_nom`` bounded to
    ``a_max`` before the filter, the result to ``2 a_max``), how many barriers bind, and the
    smallest barrier value (m/s).
    """
    a0, a1, a2, n_active, h_min = safe_acceleration_tuple(i, a_nom[0], a_nom[1], a_nom[2], p_W,
                                                          v_W, p_t, v_t, a_t, obs, d_uav,
                                                          d_leader, d_obs, sp)
    return np.array([a0, a1, a2]), n_active, h_min


def safe_acceleration_tuple(i, an0, an1, an2, p_W, v_W, p_t, v_t, a_t, obs, d_uav,  # noqa: N803
                            d_leader, d_obs, sp):
    """:func:`safe_acceleration` on the components of ``a_nom``: ``(a0, a1, a2, n_active,
    h_min)``.

    Hot-loop twin of the array form, kept because the position step runs it for every vehicle
    in every step (the (3,) copies of ``a_nom`` and of the result cost an allocation each);
    the same operations in the same order (tests/test_kernel_forms.py). ``p_t``, ``v_t``,
    ``a_t`` may be 3-tuples.
    """
    n = p_W.shape[0]
    nrm = np.sqrt(an0 * an0 + an1 * an1 + an2 * an2)
    if nrm > sp.a_max:
        an0 *= sp.a_max / nrm
        an1 *= sp.a_max / nrm
        an2 *= sp.a_max / nrm
    rows = n + obs.shape[0]
    A = np.zeros((rows, 3))
    b = np.zeros(rows)
    h_min = np.inf
    k = 0
    for j in range(n):
        if j == i or not (np.isfinite(p_W[j, 0]) and np.isfinite(p_W[j, 1])
                          and np.isfinite(p_W[j, 2]) and np.isfinite(v_W[j, 0])
                          and np.isfinite(v_W[j, 1]) and np.isfinite(v_W[j, 2])):
            continue
        n0, n1, n2, beta, h = barrier_row_tuple(
            p_W[i, 0] - p_W[j, 0], p_W[i, 1] - p_W[j, 1], p_W[i, 2] - p_W[j, 2],
            v_W[i, 0] - v_W[j, 0], v_W[i, 1] - v_W[j, 1], v_W[i, 2] - v_W[j, 2], 0.0,
            d_uav + sp.margin, 2.0 * sp.a_brake, sp.t_react, sp.gamma, 0.0)
        # each of the pair takes half: n . a_i >= beta / 2 (and n_ji . a_j >= beta / 2)
        A[k, 0] = n0
        A[k, 1] = n1
        A[k, 2] = n2
        b[k] = 0.5 * beta
        h_min = min(h_min, h)
        k += 1
    n0, n1, n2, beta, h = barrier_row_tuple(
        p_W[i, 0] - p_t[0], p_W[i, 1] - p_t[1], p_W[i, 2] - p_t[2], v_W[i, 0] - v_t[0],
        v_W[i, 1] - v_t[1], v_W[i, 2] - v_t[2], 0.0, d_leader + sp.margin, sp.a_brake,
        sp.t_react, sp.gamma, 0.0)
    # n . (a_i - a_t) >= beta
    A[k, 0] = n0
    A[k, 1] = n1
    A[k, 2] = n2
    b[k] = beta + n0 * a_t[0] + n1 * a_t[1] + n2 * a_t[2]
    h_min = min(h_min, h)
    k += 1
    known = obs.shape[1] >= 7
    for m in range(obs.shape[0]):
        vo0, vo1, vo2 = _obstacle_velocity_tuple(obs, m, sp.chi_obs / np.sqrt(3.0))
        # an estimated velocity is trusted to sp.v_obs_margin; an unknown one is taken as
        # closing at its bound
        bias = sp.v_obs_margin if known else sp.chi_obs
        n0, n1, n2, beta, h = barrier_row_tuple(
            p_W[i, 0] - obs[m, 0], p_W[i, 1] - obs[m, 1], p_W[i, 2] - obs[m, 2],
            v_W[i, 0] - vo0, v_W[i, 1] - vo1, v_W[i, 2] - vo2, obs[m, 3], d_obs + sp.margin,
            sp.a_brake, sp.t_react, sp.gamma, bias)
        A[k, 0] = n0
        A[k, 1] = n1
        A[k, 2] = n2
        b[k] = beta
        h_min = min(h_min, h)
        k += 1
    a0, a1, a2, n_active = qp_halfspaces_tuple(an0, an1, an2, A, b, k, sp.iters)
    # an infeasible set (boxed in from opposite sides) leaves Hildreth's last iterate: bound it
    nrm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if nrm > 2.0 * sp.a_max:
        a0 *= 2.0 * sp.a_max / nrm
        a1 *= 2.0 * sp.a_max / nrm
        a2 *= 2.0 * sp.a_max / nrm
    return a0, a1, a2, n_active, h_min


def _block_gap(p_i, sh, e_n, c, clear, reach):
    """Gap (m) from vehicle ``p_i`` to the clearance ball (centre ``c``, radius ``clear``) when
    that ball lies across the straight path to the slot (unit ``sh``, length ``e_n``) and
    within ``reach``; ``inf`` otherwise."""
    return _block_gap_tuple(p_i[0], p_i[1], p_i[2], sh[0], sh[1], sh[2], e_n, c[0], c[1], c[2],
                            clear, reach)


def _block_gap_tuple(p0, p1, p2, sh0, sh1, sh2, e_n, c0, c1, c2, clear, reach):
    """:func:`_block_gap` on the components of ``p_i``, ``sh`` and ``c``.

    Hot-loop twin of the array form, kept because :func:`blocking_direction_tuple` asks it of
    every other vehicle, the leader and every obstacle in each position step outside the
    fields (the array form's (3,) temporaries and arguments cost allocations and reference
    counts per body); the same operations in the same order (tests/test_kernel_forms.py).
    """
    d0 = c0 - p0
    d1 = c1 - p1
    d2 = c2 - p2
    along = d0 * sh0 + d1 * sh1 + d2 * sh2
    if along <= 0.0 or along >= e_n + clear:
        return np.inf
    # q = d - (d . s) s: the ball's offset from the path
    q0 = d0 - along * sh0
    q1 = d1 - along * sh1
    q2 = d2 - along * sh2
    if q0 * q0 + q1 * q1 + q2 * q2 >= clear * clear:
        return np.inf
    gap = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - clear
    if gap > reach:
        return np.inf
    return gap


def blocking_direction(i, p_W, p_slot, p_t, obs, d_uav, d_leader, d_obs, reach, sp):
    """Extension D's blocking test: the unit direction from vehicle ``i`` to the nearest body
    whose clearance ball (its danger radius plus ``sp.margin``, plus the radius of an obstacle)
    lies across the straight path to the slot and within ``reach`` (m) of the vehicle; and 1.0,
    or zeros and 0.0 when the path is clear. Bodies: the other vehicles (rows of ``p_W``), the
    leader ``p_t`` and the obstacles ``obs`` (M, 4: centre, radius).

    The APF's fields end at the sensing radius, but the safety filter (Extension S) holds a
    vehicle off a body from farther away (braking distance); a slot behind a body then stalls the
    vehicle outside every field, where Eq. (42)'s switch does not see it. This finds that body.
    """
    n0, n1, n2, engaged = blocking_direction_tuple(i, p_W, p_slot[0], p_slot[1], p_slot[2],
                                                   p_t, obs, d_uav, d_leader, d_obs, reach, sp)
    return np.array([n0, n1, n2]), engaged


def blocking_direction_tuple(i, p_W, ps0, ps1, ps2, p_t, obs, d_uav, d_leader, d_obs,  # noqa: N803
                             reach, sp):
    """:func:`blocking_direction` with the slot's components: ``(n0, n1, n2, engaged)``.

    Hot-loop twin of the array form, kept because the position step asks it of every vehicle
    outside the fields (most of a flight) in every step, and the array form's temporaries (the
    path's unit, a copy per nearer body) and :func:`_block_gap`'s array arguments cost
    allocations and reference counts per body; the same operations in the same order
    (tests/test_kernel_forms.py). ``p_t`` may be a 3-tuple.
    """
    p0 = p_W[i, 0]
    p1 = p_W[i, 1]
    p2 = p_W[i, 2]
    e0 = ps0 - p0
    e1 = ps1 - p1
    e2 = ps2 - p2
    e_n = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if e_n <= sp.e_escape:
        return 0.0, 0.0, 0.0, 0.0
    sh0 = e0 / e_n
    sh1 = e1 / e_n
    sh2 = e2 / e_n
    best = np.inf
    c0 = 0.0
    c1 = 0.0
    c2 = 0.0
    for j in range(p_W.shape[0]):
        if j != i:
            g = _block_gap_tuple(p0, p1, p2, sh0, sh1, sh2, e_n, p_W[j, 0], p_W[j, 1],
                                 p_W[j, 2], d_uav + sp.margin, reach)
            if g < best:
                best = g
                c0, c1, c2 = p_W[j, 0], p_W[j, 1], p_W[j, 2]
    g = _block_gap_tuple(p0, p1, p2, sh0, sh1, sh2, e_n, p_t[0], p_t[1], p_t[2],
                         d_leader + sp.margin, reach)
    if g < best:
        best = g
        c0, c1, c2 = p_t[0], p_t[1], p_t[2]
    for m in range(obs.shape[0]):
        g = _block_gap_tuple(p0, p1, p2, sh0, sh1, sh2, e_n, obs[m, 0], obs[m, 1], obs[m, 2],
                             obs[m, 3] + d_obs + sp.margin, reach)
        if g < best:
            best = g
            c0, c1, c2 = obs[m, 0], obs[m, 1], obs[m, 2]
    if best == np.inf:
        return 0.0, 0.0, 0.0, 0.0
    d0 = c0 - p0
    d1 = c1 - p1
    d2 = c2 - p2
    d_n = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if d_n < 1e-9:
        return 0.0, 0.0, 0.0, 0.0
    return d0 / d_n, d1 / d_n, d2 / d_n, 1.0


def escape_acceleration(p_i, v_i, p_slot, v_slot, grad_U_i, in_any_i, a_nom, axis_prev, sp):
    """Extension D: a tangential slide towards the slot while inside an APF field, or while a
    body across the path to the slot holds the vehicle off outside every field.

    ``grad_U_i`` (3,) is vehicle i's APF gradient (it points towards the repelling bodies:
    g < 0 inside the sensing radius, Eq. (15)), or outside the fields the unit direction of
    :func:`blocking_direction`; ``in_any_i`` says whether either applies. Zero when neither
    does, near the slot (``|X_i - slot| <= e_escape``) or when the slot lies away from the
    bodies. In the switch's hysteresis band (sigma = 0 but no gradient) t is the slot direction.

    The slide turns about an axis ``a`` (unit, normal to the plane of body, vehicle and slot):
    ``t = a x g`` is the unit tangent towards the slot, ``a`` the direction of ``g x s`` (``g``
    the unit gradient, ``s`` the unit slot direction). The axis is *committed*: it is carried
    from step to step (``axis_prev``, zeros when the escape was not acting) and turned by
    ``g x s``, whose length is the sine of the angle between body and slot. Where the slot
    lies nearly straight behind the body that sine is small and the axis holds, so the vehicle
    keeps sliding round one side instead of dithering between sides (a vehicle under a body
    its slot climbs through); elsewhere the axis follows the geometry within a few steps. A
    first engagement with the slot exactly behind the body takes a fixed perpendicular
    (``g x z``, else ``g x x``): deterministic.

    The velocity command ``v_slide t`` is tracked with gain ``k_escape`` in the tangent plane,
    weighted by ``w = clip(1 - c / (2 v_slide), 0, 1)`` with ``c = v_rel . s`` the speed at
    which the vehicle closes on its slot: it acts on a vehicle that makes no headway (stuck, or
    held back by a body while its slot runs away), not on one the formation law is bringing
    in. With weight w it *owns* the tangent plane: the returned correction replaces w of the
    tangential part of ``a_nom`` (the law's acceleration, which inside a field damps the
    velocity relative to the leader and so holds the vehicle back) by the tracking command;
    the component along the gradient (repulsion) is left to the law.

    Returns ``(correction (3,), axis (3,))``: the correction to add to ``a_nom`` and the axis
    to pass back as ``axis_prev`` next step (zeros when the escape is off).
    """
    o, ax = escape_acceleration_tuple((p_i[0], p_i[1], p_i[2]), (v_i[0], v_i[1], v_i[2]),
                                      (p_slot[0], p_slot[1], p_slot[2]),
                                      (v_slot[0], v_slot[1], v_slot[2]),
                                      (grad_U_i[0], grad_U_i[1], grad_U_i[2]), in_any_i,
                                      (a_nom[0], a_nom[1], a_nom[2]),
                                      (axis_prev[0], axis_prev[1], axis_prev[2]), sp)
    return np.array([o[0], o[1], o[2]]), np.array([ax[0], ax[1], ax[2]])


def _cross_tuple(a, b):
    """``a x b`` of two 3-tuples, as numpy's and numba's ``np.cross`` compute it."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def escape_acceleration_tuple(p_i, v_i, p_slot, v_slot, grad_U_i, in_any_i, a_nom,  # noqa: N803
                              axis_prev, sp):
    """:func:`escape_acceleration` on 3-tuples: ``(correction, axis)``, two 3-tuples.

    Hot-loop twin of the array form, kept because the position step calls it for every vehicle
    in every step and the array form's (3,) temporaries (the slot direction, the unit
    gradient, the axis, the tangent, three cross products) and its seven array arguments cost
    allocations and reference counts even where it returns at once; the same operations in
    the same order (tests/test_kernel_forms.py).
    """
    zero = (0.0, 0.0, 0.0)
    if in_any_i < 0.5 or sp.v_slide <= 0.0:
        return zero, zero
    e = (p_slot[0] - p_i[0], p_slot[1] - p_i[1], p_slot[2] - p_i[2])
    e_n = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    g_n = np.sqrt(grad_U_i[0] ** 2 + grad_U_i[1] ** 2 + grad_U_i[2] ** 2)
    if e_n <= sp.e_escape:
        return zero, zero
    sh = (e[0] / e_n, e[1] / e_n, e[2] / e_n)
    gh = zero
    along = 0.0
    if g_n > 1e-12:
        gh = (grad_U_i[0] / g_n, grad_U_i[1] / g_n, grad_U_i[2] / g_n)
        along = sh[0] * gh[0] + sh[1] * gh[1] + sh[2] * gh[2]
    if along < 0.0:
        # the slot lies away from the bodies: repulsion and the field's exit lead there
        return zero, axis_prev
    # (no gradient: the hysteresis band of Eq. (42)'s switch, sigma = 0 with no field; the
    # slot direction itself is free, and the axis is kept for the next engagement)
    t = sh
    axis = axis_prev
    if g_n > 1e-12:
        # c = g x s, |c| = sin(angle between body and slot)
        cr = _cross_tuple(gh, sh)
        # a = (a_prev + g x s) / |.|   (committed axis, turned by the geometry)
        a = (axis_prev[0] + cr[0], axis_prev[1] + cr[1], axis_prev[2] + cr[2])
        a_n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if a_n < 0.5:
            # no axis yet, or the slot swung to the other side: the geometry's own axis
            a = cr
            a_n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if a_n < 0.2:
            # first engagement, slot straight behind the body: t = g x z (else g x x)
            t = (gh[1], -gh[0], 0.0)
            if t[0] * t[0] + t[1] * t[1] < 0.04:
                t = (0.0, gh[2], -gh[1])
            a = _cross_tuple(gh, t)
            a_n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        axis = (a[0] / a_n, a[1] / a_n, a[2] / a_n)
        # t = a x g: the tangent of the slide about the axis
        t = _cross_tuple(axis, gh)
    t_n = np.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
    if t_n < 1e-9:
        return zero, axis
    t = (t[0] / t_n, t[1] / t_n, t[2] / t_n)
    speed = sp.v_slide * min(1.0, e_n / (4.0 * sp.e_escape))
    v_rel = (v_i[0] - v_slot[0], v_i[1] - v_slot[1], v_i[2] - v_slot[2])
    # engaged while the vehicle makes no headway towards its slot (stuck, or held back while
    # the slot runs away), not while the formation law is closing on it: the closing speed
    closing = v_rel[0] * sh[0] + v_rel[1] * sh[1] + v_rel[2] * sh[2]
    w = min(1.0, max(0.0, 1.0 - closing / (2.0 * sp.v_slide)))
    v_t_along = v_rel[0] * gh[0] + v_rel[1] * gh[1] + v_rel[2] * gh[2]
    a_along = a_nom[0] * gh[0] + a_nom[1] * gh[1] + a_nom[2] * gh[2]
    # a_D = w (k (v_slide t - (I - g g^T) v_rel) - (I - g g^T) a_nom),
    # w = clip(1 - (v_rel . s) / (2 v_slide), 0, 1)
    out = (w * (sp.k_escape * (speed * t[0] - (v_rel[0] - v_t_along * gh[0]))
                - (a_nom[0] - a_along * gh[0])),
           w * (sp.k_escape * (speed * t[1] - (v_rel[1] - v_t_along * gh[1]))
                - (a_nom[1] - a_along * gh[1])),
           w * (sp.k_escape * (speed * t[2] - (v_rel[2] - v_t_along * gh[2]))
                - (a_nom[2] - a_along * gh[2])))
    return out, axis


def _push_out(s, p_i, v_rel, c, big_r, bias, lean, horizon):
    """The slot ``s`` moved out of one obstacle's shell (centre ``c``, radius ``big_r``) along
    a direction normal to its motion ``v_rel`` relative to the body, far enough for where the
    slot will be at its closest approach within ``horizon`` s (Extension P,
    :func:`projected_slot`); ``s`` itself when neither is inside. ``lean`` (3,): the side
    taken when neither the slot nor the vehicle is off the line of motion through the centre."""
    d = s - c
    v_n = np.sqrt(v_rel[0] ** 2 + v_rel[1] ** 2 + v_rel[2] ** 2)
    v_hat = v_rel / max(v_n, 0.5)
    # the look-ahead: d* = d + t* v_rel, t* = clip(-(d . v_rel) / |v_rel|^2, 0, horizon)
    t_la = 0.0
    if v_n > 1e-6:
        t_la = min(max(-(d[0] * v_rel[0] + d[1] * v_rel[1] + d[2] * v_rel[2]) / (v_n * v_n),
                       0.0), horizon)
    d_la = d + t_la * v_rel
    la_n = np.sqrt(d_la[0] ** 2 + d_la[1] ** 2 + d_la[2] ** 2)
    if la_n >= big_r:
        return s.copy()
    d_n = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    # d_perp = d - (d . v) v: the slot's offset across its motion relative to the body
    a = d[0] * v_hat[0] + d[1] * v_hat[1] + d[2] * v_hat[2]
    w = d - a * v_hat
    x = p_i - c
    ax = x[0] * v_hat[0] + x[1] * v_hat[1] + x[2] * v_hat[2]
    x_perp = x - ax * v_hat
    al = lean[0] * v_hat[0] + lean[1] * v_hat[1] + lean[2] * v_hat[2]
    l_perp = lean - al * v_hat
    l_n = np.sqrt(l_perp[0] ** 2 + l_perp[1] ** 2 + l_perp[2] ** 2)
    x_n = np.sqrt(x_perp[0] ** 2 + x_perp[1] ** 2 + x_perp[2] ** 2)
    if l_n > 1e-9 and x_n < LEAN_M:
        # the vehicle's side, leaning towards the outside of the formation by what it lacks
        # of LEAN_M: a tie-break while the vehicle is within LEAN_M of the line, none beyond
        # (a vehicle clearly on one side keeps it: the nearer way round)
        x_perp = x_perp + ((LEAN_M - x_n) / l_n) * l_perp
        x_n = np.sqrt(x_perp[0] ** 2 + x_perp[1] ** 2 + x_perp[2] ** 2)
    if x_n > 1e-9:
        # the vehicle's own side, fading out at the shell: w = d_perp + b (R - |d*|) x_perp/|.|
        w = w + bias * (big_r - la_n) / x_n * x_perp
    w_n = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if w_n < 1e-9 and x_n > 1e-9:
        # slot on the line of motion through the centre: the vehicle's side
        w = x_perp.copy()
        w_n = x_n
    if w_n < 1e-9:
        # and the vehicle on that line too: a fixed perpendicular
        w = np.array([v_hat[1], -v_hat[0], 0.0])
        if w[0] * w[0] + w[1] * w[1] < 1e-6:
            w = np.array([1.0, 0.0, 0.0])
        w_n = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    nh = w / w_n
    # k >= 0 with |d* + k n| = R:  k = -p + sqrt(R^2 - |d*|^2 + p^2),  p = d* . n
    p = d_la[0] * nh[0] + d_la[1] * nh[1] + d_la[2] * nh[2]
    k = -p + np.sqrt(big_r * big_r - la_n * la_n + p * p)
    if d_n < big_r:
        # and at least out of the shell now
        p = d[0] * nh[0] + d[1] * nh[1] + d[2] * nh[2]
        k = max(k, -p + np.sqrt(big_r * big_r - d_n * d_n + p * p))
    return s + k * nh


def _push_out_tuple(s0, s1, s2, p_i, vr0, vr1, vr2, c0, c1, c2, big_r, bias, lean, horizon):
    """:func:`_push_out` on the components of ``s``, ``v_rel`` and ``c``: a 3-tuple.

    Hot-loop twin of the array form, kept because :func:`_projected_tuple` calls it for every
    row of :func:`transit_bodies` (M obstacles + N vehicles) in each of its two sweeps, for
    the shift and again for its rate, in every position step, and the slot is outside nearly
    all of those shells (a neighbour not in transit has a zero one): the look-ahead test that
    decides it runs here on scalars, with the array form's operations in its order, and only
    a slot inside the shell goes through the array form (which repeats the test and pushes it
    out). Equal to the array form (tests/test_kernel_forms.py).
    """
    if _outside_shell(s0, s1, s2, vr0, vr1, vr2, c0, c1, c2, big_r, horizon):
        return s0, s1, s2
    out = _push_out(np.array([s0, s1, s2]), p_i, np.array([vr0, vr1, vr2]),
                    np.array([c0, c1, c2]), big_r, bias, lean, horizon)
    return out[0], out[1], out[2]


def _outside_shell(s0, s1, s2, vr0, vr1, vr2, c0, c1, c2, big_r, horizon):
    """:func:`_push_out`'s early exit on scalars: True when neither the slot ``s`` nor where
    it will be at its closest approach to the centre ``c`` within ``horizon`` s (moving at
    ``v_rel``) is inside the shell of radius ``big_r`` (the array form's operations in order).

    Scalars only (no array argument, so no reference counting per body): what
    :func:`_projected_tuple` asks of every body first.
    """
    d0 = s0 - c0
    d1 = s1 - c1
    d2 = s2 - c2
    v_n = np.sqrt(vr0 ** 2 + vr1 ** 2 + vr2 ** 2)
    # the look-ahead: d* = d + t* v_rel, t* = clip(-(d . v_rel) / |v_rel|^2, 0, horizon)
    t_la = 0.0
    if v_n > 1e-6:
        t_la = min(max(-(d0 * vr0 + d1 * vr1 + d2 * vr2) / (v_n * v_n), 0.0), horizon)
    la0 = d0 + t_la * vr0
    la1 = d1 + t_la * vr1
    la2 = d2 + t_la * vr2
    la_n = np.sqrt(la0 ** 2 + la1 ** 2 + la2 ** 2)
    return la_n >= big_r


#: Extension P: the lean of the vehicle's side towards the outside of the formation, m
LEAN_M = 0.5


def _obstacle_velocity(obs, m, v_max):
    """Obstacle m's velocity: columns 4:7 of ``obs`` when it has them (the vehicle's estimate),
    each component clipped to ``v_max`` (Eq. (38): |X_o,k-dot| <= chi), else at rest."""
    v = np.zeros(3)
    if obs.shape[1] >= 7:
        for c in range(3):
            v[c] = min(max(obs[m, 4 + c], -v_max), v_max)
    return v


def _obstacle_velocity_tuple(obs, m, v_max):
    """:func:`_obstacle_velocity` as a 3-tuple, no array.

    Hot-loop twin of the array form, kept because :func:`_projected_tuple` reads one body's
    velocity per row of :func:`transit_bodies` (every other vehicle) in each of its sweeps
    (docs/performance.md); equal to the array form (tests/test_kernel_forms.py).
    """
    if obs.shape[1] >= 7:
        return (min(max(obs[m, 4], -v_max), v_max), min(max(obs[m, 5], -v_max), v_max),
                min(max(obs[m, 6], -v_max), v_max))
    return 0.0, 0.0, 0.0


def _projected(s, v_s, p_i, obs, dt, clear, bias, lean, horizon, v_max, n_clip):
    """The slot ``s`` (velocity ``v_s``) pushed out of every shell, the bodies advanced by
    ``dt`` along their velocities (those of the first ``n_clip`` rows, the obstacles, clipped to
    ``v_max``)."""
    out = s.copy()
    for _sweep in range(2):
        for m in range(obs.shape[0]):
            v_o = _obstacle_velocity(obs, m, v_max if m < n_clip else np.inf)
            out = _push_out(out, p_i, v_s - v_o, obs[m, :3] + dt * v_o, obs[m, 3] + clear,
                            bias, lean, horizon)
    return out


def _projected_tuple(s0, s1, s2, v_s0, v_s1, v_s2, p_i, obs, dt, clear, bias, lean, horizon,
                     v_max, n_clip):
    """:func:`_projected` on the components of ``s`` and ``v_s``: a 3-tuple.

    Hot-loop twin of the array form, kept because it visits every row of
    :func:`transit_bodies` (every other vehicle) in two sweeps, twice per
    :func:`projected_slot`, and the array form allocated nine (3,) arrays per row even where
    the slot stays (docs/performance.md): here a row allocates nothing unless its shell holds
    the slot (:func:`_push_out_tuple`). The same operations in the same order, equal to the
    array form (tests/test_kernel_forms.py).
    """
    o0 = s0
    o1 = s1
    o2 = s2
    for _sweep in range(2):
        for m in range(obs.shape[0]):
            vo0, vo1, vo2 = _obstacle_velocity_tuple(obs, m, v_max if m < n_clip else np.inf)
            vr0, vr1, vr2 = v_s0 - vo0, v_s1 - vo1, v_s2 - vo2
            c0, c1, c2 = obs[m, 0] + dt * vo0, obs[m, 1] + dt * vo1, obs[m, 2] + dt * vo2
            big_r = obs[m, 3] + clear
            if _outside_shell(o0, o1, o2, vr0, vr1, vr2, c0, c1, c2, big_r, horizon):
                continue   # _push_out leaves the slot where it is
            o0, o1, o2 = _push_out_tuple(o0, o1, o2, p_i, vr0, vr1, vr2, c0, c1, c2, big_r,
                                         bias, lean, horizon)
    return o0, o1, o2


#: Extension P for neighbours: a neighbour moving faster than this relative to the leader
#: (m/s) is in transit, and its shell grows from 0 to full over the next 1 m/s
TRANSIT_MPS = 1.0
#: Extension P for neighbours: the full shell of a neighbour in transit reaches this far
#: beyond the UAV danger radius, m (measured: battery-s1-093 2.72 m beyond the initial error
#: with 0.8 m, 3.00 m with 0.5 m)
TRANSIT_CLEAR_M = 0.8


def transit_bodies(i, p_W, v_W, v_t, obs, d_uav, clear):
    """Extension P's bodies for vehicle ``i``: the obstacles ``obs`` (M, 4 or 7) as rows
    ``[centre, radius, velocity]`` (at rest without velocity columns), then one row per
    neighbour ``j`` in transit (``p_W``/``v_W`` (N, 3), the states vehicle i knows): a
    neighbour crossing the formation on its way to its slot, whose path a slot in its way is
    moved off.

    The shell of neighbour j has radius ``w_j (d_uav + TRANSIT_CLEAR_M)``,
    ``w_j = clip(|v_j - v_t| - TRANSIT_MPS, 0, 1)``: 0 for a vehicle holding its slot (it
    moves with the leader) and for vehicle i itself, so formation neighbours never push each
    other's slots; growing continuously with the speed at which j crosses the formation. The
    row's radius is that shell minus ``clear`` (:func:`projected_slot` adds it back). A zero
    shell holds no slot (:func:`projected_slot` passes such a row by: the slot stays), so
    neighbours with ``w_j = 0`` and finite states, and vehicle i, get no row: at N vehicles
    holding their slots the sweeps are O(M), not O(N). Returns ``(bodies (M + K, 7), M)``, K
    the neighbours with a row: M is the ``n_clip`` of :func:`projected_slot` (the obstacles'
    velocities are clipped to chi, the neighbours' are their own).
    """
    m_o = obs.shape[0]
    n = p_W.shape[0]
    bodies = np.zeros((m_o + n, 7))
    for m in range(m_o):
        for c in range(obs.shape[1]):
            bodies[m, c] = obs[m, c]
    k = m_o
    for j in range(n):
        if j == i:
            continue
        dv0 = v_W[j, 0] - v_t[0]
        dv1 = v_W[j, 1] - v_t[1]
        dv2 = v_W[j, 2] - v_t[2]
        # w_j = clip(|v_j - v_t| - TRANSIT_MPS, 0, 1)
        w_j = min(1.0, max(0.0, np.sqrt(dv0 ** 2 + dv1 ** 2 + dv2 ** 2) - TRANSIT_MPS))
        if w_j == 0.0 and (np.isfinite(p_W[j, 0]) and np.isfinite(p_W[j, 1])
                           and np.isfinite(p_W[j, 2]) and np.isfinite(v_W[j, 0])
                           and np.isfinite(v_W[j, 1]) and np.isfinite(v_W[j, 2])):
            # a zero shell (R = 0) holds no slot: :func:`projected_slot` would pass it by (its
            # state finite: written out here, a call passing the arrays costs their reference
            # counts per neighbour)
            continue
        for c in range(3):
            bodies[k, c] = p_W[j, c]
            bodies[k, 4 + c] = v_W[j, c]
        # r_j = w_j (d_uav + TRANSIT_CLEAR_M) - clear
        bodies[k, 3] = w_j * (d_uav + TRANSIT_CLEAR_M) - clear
        k += 1
    return bodies[:k], m_o


def projected_slot(p_i, v_i, p_slot, v_slot, h_i, obs, clear, sp, n_clip=-1):
    """Extension P: the slot a vehicle tracks, moved out of every obstacle's field before the
    obstacle reaches it (docs/equations.md, section 5).

    Where the slot ``p_slot`` lies inside the shell of radius ``r_m + clear`` round
    obstacle m (``obs`` (M, 4) or (M, 7): centre, radius, and the velocity the vehicle
    estimates, at rest without it), it is pushed out along a direction ``n`` across its motion
    relative to the body: ``s' = s + k n``, ``|s' - c| = R``, ``k = -p + sqrt(R^2 - |d|^2 +
    p^2)`` (``d = s - c``, ``p = d . n``); ``n`` is the unit of the slot's offset across that
    motion ``d - (d . v) v`` (``v = (v_slot - v_o) / max(|v_slot - v_o|, 0.5)``) plus
    ``sp.p_bias (R - |d|)`` towards the vehicle's own side, which leans towards the outside of
    the formation (``h_i``, the slot's offset from the leader, across the motion) by what the
    vehicle's offset from the line lacks of ``LEAN_M``: a slot running straight through the
    centre under a vehicle on the same line goes round on the outside, not on whichever side
    noise puts the vehicle, while a vehicle clearly off the line goes round its own, nearer,
    side. Rows from ``n_clip`` on (default: none) are bodies whose velocities are not clipped
    to chi: the neighbours in transit of :func:`transit_bodies`. ``k = 0`` on the
    shell, so ``s'`` is continuous where the slot enters, and sliding over the shell on one side
    it never jumps to the other (a nearest-point projection flips across the body when the
    slot runs through its centre). ``s' = s`` where no shell holds the slot, and when
    ``clear <= 0``.

    Returns ``(shift (3,), shift_rate (3,))``: ``s' - s`` and its rate along the slot's, the
    vehicle's and the obstacles' motion (a forward difference over 10 ms, bounded to
    ``sp.p_rate_max``).
    """
    sh, rate = projected_slot_tuple(p_i, v_i, p_slot[0], p_slot[1], p_slot[2], v_slot[0],
                                    v_slot[1], v_slot[2], h_i, obs, clear, sp, n_clip)
    return np.array([sh[0], sh[1], sh[2]]), np.array([rate[0], rate[1], rate[2]])


def projected_slot_tuple(p_i, v_i, ps0, ps1, ps2, vs0, vs1, vs2, h_i, obs, clear, sp,
                         n_clip=-1):
    """:func:`projected_slot` with the slot's position and velocity as components:
    ``(shift, shift_rate)``, two 3-tuples.

    Hot-loop twin of the array form, kept because the position step asks it of every vehicle
    in every step (Extension P) and the slot stays where it is nearly always: here that costs
    no array (the array form allocated the two results, and the vehicle's slot and its sums);
    the same operations in the same order (tests/test_kernel_forms.py).
    """
    zero = (0.0, 0.0, 0.0)
    if clear <= 0.0 or obs.shape[0] == 0:
        return zero, zero
    v_max = sp.chi_obs / np.sqrt(3.0)
    if n_clip < 0:
        n_clip = obs.shape[0]
    o0, o1, o2 = _projected_tuple(ps0, ps1, ps2, vs0, vs1, vs2, p_i, obs, 0.0, clear,
                                  sp.p_bias, h_i, sp.p_horizon, v_max, n_clip)
    sh0 = o0 - ps0
    sh1 = o1 - ps1
    sh2 = o2 - ps2
    if sh0 == 0.0 and sh1 == 0.0 and sh2 == 0.0:
        return (sh0, sh1, sh2), zero
    eps = 0.01
    s2_0 = ps0 + eps * vs0
    s2_1 = ps1 + eps * vs1
    s2_2 = ps2 + eps * vs2
    # d(s' - s)/dt ~ ((s' - s)(t + eps) - (s' - s)(t)) / eps, slot, vehicle and bodies moved
    o0, o1, o2 = _projected_tuple(s2_0, s2_1, s2_2, vs0, vs1, vs2, p_i + eps * v_i, obs, eps,
                                  clear, sp.p_bias, h_i, sp.p_horizon, v_max, n_clip)
    r0 = ((o0 - s2_0) - sh0) / eps
    r1 = ((o1 - s2_1) - sh1) / eps
    r2 = ((o2 - s2_2) - sh2) / eps
    r_n = np.sqrt(r0 ** 2 + r1 ** 2 + r2 ** 2)
    if r_n > sp.p_rate_max:
        r0 = r0 * (sp.p_rate_max / r_n)
        r1 = r1 * (sp.p_rate_max / r_n)
        r2 = r2 * (sp.p_rate_max / r_n)
    return (sh0, sh1, sh2), (r0, r1, r2)
