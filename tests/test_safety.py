"""Tests of flightstack.safety: Extension S (braking-aware safety filter) and D (escape)."""

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.safety import (
    TRANSIT_CLEAR_M,
    TRANSIT_MPS,
    SafetyParams,
    barrier_row,
    blocking_direction,
    brake_speed,
    escape_acceleration,
    projected_slot,
    qp_halfspaces,
    safe_acceleration,
    transit_bodies,
)

SP = SafetyParams(True, 3.0, 0.3, 2.0, 0.3, 0.0, 10.0, 1.0, 0.5, 2.0, 200, 0.0, 0.0, 0.0, 0.0,
                  0.0, 0.0)
#: Extension P on, its shell CLEAR = 2.8 m beyond an obstacle's surface
SPP = SP._replace(p_slack=0.1, p_bias=0.5, p_rate_max=1e9)
CLEAR = 2.8
Z3 = np.zeros(3)


@given(gap=st.floats(0.0, 50.0), a_b=st.floats(0.5, 10.0), t_r=st.floats(0.01, 1.0))
def test_brake_speed_stops_exactly_in_the_gap(gap, a_b, t_r):
    """GIVEN a gap, braking and reaction WHEN c = c_max(gap) THEN reacting for t_r at speed c
    and braking at a_b covers exactly the gap; the derivative matches a finite difference."""
    c, dc = brake_speed(gap, a_b, t_r)
    assert c >= 0.0
    np.testing.assert_allclose(c * t_r + c * c / (2.0 * a_b), gap, rtol=1e-9, atol=1e-12)
    # central difference (second-order accurate) away from the C^1 joint at gap = 0
    h = 1e-7
    g = max(gap, 2 * h)
    _, dc_g = brake_speed(g, a_b, t_r)
    c_p, _ = brake_speed(g + h, a_b, t_r)
    c_m, _ = brake_speed(g - h, a_b, t_r)
    np.testing.assert_allclose((c_p - c_m) / (2 * h), dc_g, rtol=1e-5, atol=1e-6)


def test_brake_speed_is_c1_through_zero_gap():
    c_m, d_m = brake_speed(-1e-9, 3.0, 0.3)
    c_p, d_p = brake_speed(1e-9, 3.0, 0.3)
    assert abs(c_m - c_p) < 1e-8 and abs(d_m - d_p) < 1e-6
    assert brake_speed(-0.3, 3.0, 0.3)[0] == -1.0


def _qp_brute(a_nom, A, b):
    """Exact QP by enumerating active sets (3-D, few rows): the independent reference."""
    best, best_cost = None, np.inf
    rows = range(A.shape[0])
    for k in range(0, min(3, A.shape[0]) + 1):
        for act in itertools.combinations(rows, k):
            if k == 0:
                a = a_nom.copy()
            else:
                Aa, ba = A[list(act)], b[list(act)]
                if np.linalg.matrix_rank(Aa) < k:
                    continue
                lam = np.linalg.solve(Aa @ Aa.T, ba - Aa @ a_nom)
                if np.any(lam < -1e-12):
                    continue
                a = a_nom + Aa.T @ lam
            if np.all(A @ a >= b - 1e-9):
                cost = float(np.sum((a - a_nom) ** 2))
                if cost < best_cost:
                    best, best_cost = a, cost
    return best


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 10**6), m=st.integers(1, 4))
def test_hildreth_equals_brute_force_qp(seed, m):
    """GIVEN random feasible half-space sets (a known feasible point) WHEN solved by Hildreth
    THEN the result equals the exact QP by active-set enumeration."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, 3))
    A /= np.linalg.norm(A, axis=1)[:, None]
    x_feas = rng.normal(size=3)
    b = A @ x_feas - rng.uniform(0.0, 2.0, m)
    a_nom = rng.normal(scale=3.0, size=3)
    a, _ = qp_halfspaces(a_nom, A, b, m, 5000)
    ref = _qp_brute(a_nom, A, b)
    assert np.all(A @ a >= b - 1e-6)
    np.testing.assert_allclose(a, ref, atol=1e-5)


def test_barrier_rate_matches_finite_difference():
    """GIVEN two bodies with constant accelerations WHEN h(t) is differenced numerically
    THEN h_dot = n . a_rel + |v_perp|^2 / r + c_max'(gap) r_dot (the row's linear form)."""
    p, v, a = np.array([3.0, 1.0, -0.5]), np.array([-2.0, 0.3, 0.4]), np.array([0.5, -1.0, 2.0])

    def h_at(t):
        e = p + v * t + 0.5 * a * t * t
        return barrier_row(e, v + a * t, 0.0, 1.3, 3.0, 0.3, 2.0, 0.0)[2]

    dt = 1e-6
    h_dot = (h_at(dt) - h_at(-dt)) / (2 * dt)
    n, beta, h = barrier_row(p, v, 0.0, 1.3, 3.0, 0.3, 2.0, 0.0)
    # beta = -gamma h - (h_dot - n . a): so h_dot = n . a - beta - gamma h
    np.testing.assert_allclose(h_dot, n @ a - beta - 2.0 * h, rtol=1e-6)


def _fly_point_masses(p0, v_nom_dir, n_steps, dt, a_cap, obs, sp, p_t=None):
    """Double integrators, each vehicle's law asking for 20 m/s^2 along its direction, the
    filter on top, the result clipped to the real limit a_cap; returns min distances."""
    p = p0.copy()
    v = np.zeros_like(p)
    far = np.array([1e6, 1e6, 1e6]) if p_t is None else p_t
    d_min_uav, d_min_obs, d_min_lead = np.inf, np.inf, np.inf
    for _ in range(n_steps):
        acc = np.zeros_like(p)
        for i in range(p.shape[0]):
            a_nom = 20.0 * v_nom_dir[i]
            a, _, _ = safe_acceleration(i, a_nom, p, v, far, np.zeros(3), np.zeros(3), obs,
                                        1.0, 1.0, 1.0, sp)
            nrm = np.linalg.norm(a)
            acc[i] = a if nrm <= a_cap else a * a_cap / nrm
        v = v + acc * dt
        p = p + v * dt
        if p.shape[0] > 1:
            d_min_uav = min(d_min_uav, float(np.linalg.norm(p[0] - p[1])))
        for m in range(obs.shape[0]):
            d_min_obs = min(d_min_obs,
                            float(np.min(np.linalg.norm(p - obs[m, :3], axis=1)) - obs[m, 3]))
        d_min_lead = min(d_min_lead, float(np.min(np.linalg.norm(p - far, axis=1))))
    return d_min_uav, d_min_obs, d_min_lead, v


def test_head_on_pair_and_obstacle_stay_out_of_the_danger_radius():
    """GIVEN two UAVs driven head-on at full demand and one driven into a sphere, the real
    acceleration limited to 2 a_brake WHEN the filter runs at 500 Hz THEN nobody comes within
    the 1 m danger radius (without the filter they collide: checked)."""
    p0 = np.array([[-10.0, 0.0, 0.0], [10.0, 0.1, 0.0]])
    dirs = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    none = np.zeros((0, 4))
    d_uav, _, _, _ = _fly_point_masses(p0, dirs, 3000, 0.002, 6.0, none, SP)
    assert d_uav > 1.0
    off = SP._replace(enabled=False, margin=-1e9)
    d_off, _, _, _ = _fly_point_masses(p0, dirs, 3000, 0.002, 6.0, none, off)
    assert d_off < 1.0
    obs = np.array([[0.0, 0.0, 0.0, 2.0]])
    _, d_obs, _, _ = _fly_point_masses(np.array([[-15.0, 0.05, 0.0]]), dirs[:1], 3000, 0.002,
                                       6.0, obs, SP)
    assert d_obs > 1.0


def test_filter_leaves_a_safe_demand_unchanged():
    p = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    a_nom = np.array([1.0, 2.0, -0.5])
    a, n_active, h_min = safe_acceleration(0, a_nom, p, np.zeros((2, 3)), np.full(3, 1e6),
                                           np.zeros(3), np.zeros(3), np.zeros((0, 4)), 1.0,
                                           1.0, 1.0, SP)
    np.testing.assert_array_equal(a, a_nom)
    assert n_active == 0 and h_min > 0


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(2, 6))
def test_filter_output_finite_and_bounded(seed, n):
    """GIVEN random states (bodies overlapping, huge demands, fast closing) WHEN filtered
    THEN the acceleration is finite and within 2 a_max."""
    rng = np.random.default_rng(seed)
    p = rng.normal(scale=rng.choice([0.3, 2.0, 10.0]), size=(n, 3))
    v = rng.normal(scale=rng.choice([0.1, 5.0, 30.0]), size=(n, 3))
    obs = np.column_stack([rng.normal(scale=3.0, size=(2, 3)), rng.uniform(0.5, 3.0, 2)])
    a_nom = rng.normal(scale=rng.choice([1.0, 1e3, 1e8]), size=3)
    a, _, _ = safe_acceleration(0, a_nom, p, v, rng.normal(size=3), rng.normal(size=3),
                                rng.normal(size=3), obs, 1.0, 1.0, 1.0, SP)
    assert np.all(np.isfinite(a)) and np.linalg.norm(a) <= 2.0 * SP.a_max * (1 + 1e-12)


def _esc(p_i, v_i, slot, v_slot, grad, in_any, a_nom, sp):
    """Extension D's correction on a first engagement (no committed axis yet)."""
    return escape_acceleration(p_i, v_i, slot, v_slot, grad, in_any, a_nom, Z3, sp)[0]


def test_escape_slides_round_a_body_straight_ahead():
    """GIVEN a UAV at rest, its slot straight behind the leader (gradient along the slot
    direction) WHEN the escape is evaluated THEN it pushes perpendicular to the gradient; it is
    zero outside a field, near the slot, or when the slot lies away from the body."""
    p_i, slot = np.zeros(3), np.array([0.0, 0.0, 6.0])
    grad = np.array([0.0, 0.0, 1.0])            # the body above, between UAV and slot
    a = _esc(p_i, np.zeros(3), slot, np.zeros(3), grad, 1.0, Z3, SP)
    assert np.linalg.norm(a) > 0.5 and abs(a @ grad) < 1e-12
    assert np.all(_esc(p_i, np.zeros(3), slot, np.zeros(3), grad, 0.0, Z3,
                                      SP) == 0)
    assert np.all(_esc(p_i, np.zeros(3), np.array([0, 0, 0.3]), np.zeros(3),
                                      grad, 1.0, Z3, SP) == 0)
    assert np.all(_esc(p_i, np.zeros(3), -slot, np.zeros(3), grad, 1.0, Z3,
                                      SP) == 0)
    # an oblique slot: the push has the slot's tangential direction
    a2 = _esc(p_i, np.zeros(3), np.array([3.0, 0.0, 3.0]), np.zeros(3), grad,
                             1.0, Z3, SP)
    assert a2[0] > 0.5 and abs(a2[2]) < 1e-12


def test_escape_owns_the_tangent_plane_of_a_stuck_vehicle():
    """GIVEN a UAV at rest in a field whose law damps it tangentially (a_nom with a component
    against the slide) WHEN the escape is added THEN the tangential part of the sum is the
    tracking command alone (w = 1 at rest), the part along the gradient is the law's; closing
    on the slot at 2 v_slide (w = 0) the law's acceleration is left unchanged; held back while
    the slot runs away (receding) the escape acts in full."""
    p_i, slot = np.zeros(3), np.array([3.0, 0.0, 3.0])
    grad = np.array([0.0, 0.0, 1.0])
    a_nom = np.array([-1.5, 0.4, -2.0])
    free = _esc(p_i, np.zeros(3), slot, np.zeros(3), grad, 1.0, Z3, SP)
    a = a_nom + _esc(p_i, np.zeros(3), slot, np.zeros(3), grad, 1.0, a_nom, SP)
    np.testing.assert_allclose(a[:2], free[:2], atol=1e-12)     # tangent plane: the slide only
    assert a[2] == a_nom[2]                                     # along the gradient: the law's
    closing = 2.0 * SP.v_slide * slot / np.linalg.norm(slot)
    d = _esc(p_i, closing, slot, np.zeros(3), grad, 1.0, a_nom, SP)
    assert np.all(d == 0.0)
    # the slot runs away at 3 m/s while the body holds the vehicle: w = 1, the slide owns the
    # tangent plane (tracking the slide relative to the slot's tangential motion)
    v_slot = np.array([3.0, 0.0, 0.0])
    a_run = a_nom + _esc(p_i, np.zeros(3), slot, v_slot, grad, 1.0, a_nom, SP)
    free_run = _esc(p_i, np.zeros(3), slot, v_slot, grad, 1.0, Z3, SP)
    np.testing.assert_allclose(a_run[:2], free_run[:2], atol=1e-12)
    assert np.linalg.norm(free_run) > 0.5


def test_blocking_direction_finds_the_body_across_the_path_to_the_slot():
    """GIVEN a UAV 8 m below its slot and a 2 m obstacle on the straight path, 2.7 m from the
    UAV's surface (outside the 2.5 m APF field, inside the filter's reach)
    THEN the blocking direction points at the obstacle; a body beside the path (clearance ball
    missed), behind the UAV, beyond the slot, or farther than the reach is not blocking; another
    UAV or the leader across the path is."""
    p_W = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    slot = np.array([0.0, 0.0, 8.0])
    far = np.array([100.0, 100.0, 100.0])
    obs = np.array([[0.0, 0.2, 4.7, 2.0]])          # surface 2.7 m above the UAV
    n, hit = blocking_direction(0, p_W, slot, far, obs, 1.0, 1.0, 1.0, 2.5, SP)
    assert hit == 1.0
    np.testing.assert_allclose(n, obs[0, :3] / np.linalg.norm(obs[0, :3]))
    for centre in ([4.0, 0.0, 4.0], [0.0, 0.0, -4.7], [0.0, 0.0, 14.0], [0.0, 0.0, 12.0]):
        o = np.array([[*centre, 2.0]])
        assert blocking_direction(0, p_W, slot, far, o, 1.0, 1.0, 1.0, 2.5, SP)[1] == 0.0, centre
    none = np.zeros((0, 4))
    p_W2 = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 3.0]])     # a UAV in the way
    n2, hit2 = blocking_direction(0, p_W2, slot, far, none, 1.0, 1.0, 1.0, 2.5, SP)
    assert hit2 == 1.0 and n2[2] > 0.99
    n3, hit3 = blocking_direction(0, p_W, slot, np.array([0.0, 0.5, 3.0]), none, 1.0, 1.0,
                                  1.0, 2.5, SP)
    assert hit3 == 1.0 and n3[2] > 0.98


def test_escape_axis_is_committed_under_a_body_its_slot_passes_through():
    """GIVEN a UAV under a body whose slot lies nearly straight behind it, the slot's small
    sideways offset flipping sign from step to step (a slot passing through the body) WHEN the
    escape is iterated carrying its axis THEN the slide keeps one side (the push's x component
    never changes sign); evaluated afresh each step (no axis carried) it flips with the offset,
    the dithering the committed axis removes. A slot well to the other side turns the axis."""
    p_i, grad = np.zeros(3), np.array([0.0, 0.0, 1.0])
    axis = Z3
    carried, fresh = [], []
    for k in range(20):
        slot = np.array([1.5 * (-1.0) ** k, 0.0, 6.0])     # sine ~ 0.24
        a, axis = escape_acceleration(p_i, np.zeros(3), slot, np.zeros(3), grad, 1.0, Z3,
                                      axis, SP)
        carried.append(np.sign(a[0]))
        fresh.append(np.sign(_esc(p_i, np.zeros(3), slot, np.zeros(3), grad, 1.0, Z3, SP)[0]))
        assert abs(a @ grad) < 1e-12 and np.linalg.norm(a) > 0.5
        assert abs(np.linalg.norm(axis) - 1.0) < 1e-12
    assert len(set(carried)) == 1 and len(set(fresh)) == 2
    # the slot far to the other side (sine ~0.7): the axis follows the geometry
    slot = np.array([-carried[0] * 6.0, 0.0, 6.0])
    for _ in range(3):
        a, axis = escape_acceleration(p_i, np.zeros(3), slot, np.zeros(3), grad, 1.0, Z3,
                                      axis, SP)
    assert np.sign(a[0]) == -carried[0]
    # outside a field or at the slot the axis is dropped
    _, gone = escape_acceleration(p_i, np.zeros(3), slot, np.zeros(3), grad, 0.0, Z3, axis, SP)
    assert np.all(gone == 0.0)


def _unit(v):
    return v / np.linalg.norm(v)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_projected_slot_lies_on_the_shell_and_is_the_slot_outside(seed):
    """GIVEN a random obstacle, slot, slot velocity and vehicle WHEN the slot is projected
    THEN inside the shell the projected slot is on it (|s' - c| = r + clear), outside it is
    the slot itself (shift and rate 0); everything finite."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-5, 5, 3)
    r = rng.uniform(0.5, 2.5)
    big_r = r + CLEAR
    s = c + _unit(rng.normal(size=3)) * rng.uniform(0.0, 1.5) * big_r
    v_s = rng.normal(size=3) * rng.choice([0.0, 0.1, 2.0])
    p_i = c + _unit(rng.normal(size=3)) * rng.uniform(0.0, 2.0) * big_r
    obs = np.array([[*c, r]])
    shift, rate = projected_slot(p_i, rng.normal(size=3), s, v_s, rng.normal(size=3), obs, CLEAR,
                                 SPP)
    assert np.all(np.isfinite(shift)) and np.all(np.isfinite(rate))
    if np.linalg.norm(s - c) >= big_r:
        assert not shift.any() and not rate.any()
    else:
        np.testing.assert_allclose(np.linalg.norm(s + shift - c), big_r, rtol=1e-9)


def test_projected_slot_is_continuous_and_keeps_one_side_through_the_centre():
    """GIVEN a slot running straight through a static sphere's centre at 2 m/s, its vehicle
    on the shell beside it WHEN the projected slot is followed along the pass THEN it starts
    and ends at the slot; no step jumps across the body: each moves it by at most the circle's
    own steepest rise at the entry, sqrt(2 R |v| dt) + |v| dt (0.44 m at 10 ms, where a flip
    to the other side would move it 2R = 9.6 m); it stays on the vehicle's side with a peak
    shift of R (the slot at the centre); inside, the rate is the derivative of the shift."""
    c = np.array([0.0, 0.0, 5.0])
    obs = np.array([[*c, 2.0]])
    big_r = 2.0 + CLEAR
    v_s = np.array([2.0, 0.0, 0.0])
    dt = 0.01
    t = np.arange(-1.6 * big_r / 2.0, 1.6 * big_r / 2.0, dt)
    side = np.array([0.0, 1.0, 0.0])
    p_i = c + big_r * side
    out = [projected_slot(p_i, Z3, c + v_s * tk, v_s, side, obs, CLEAR, SPP) for tk in t]
    shifts = np.array([o[0] for o in out])
    rates = np.array([o[1] for o in out])
    sp = c + v_s * t[:, None] + shifts
    assert not shifts[0].any() and not shifts[-1].any()
    assert np.all(np.linalg.norm(sp - c, axis=1) >= big_r - 1e-9)
    step = np.linalg.norm(np.diff(sp, axis=0), axis=1)
    assert step.max() <= np.sqrt(2 * big_r * 2.0 * dt) + 2.0 * dt
    moved = np.linalg.norm(shifts, axis=1) > 0
    assert np.all(shifts[moved] @ side > 0.0)
    np.testing.assert_allclose(np.linalg.norm(shifts, axis=1).max(), big_r, rtol=1e-3)
    # the rate against a central difference of the shifts where the profile is smooth
    inner = np.flatnonzero(np.abs(2.0 * t) < 0.8 * big_r)[1:-1]
    central = (shifts[inner + 1] - shifts[inner - 1]) / (2 * dt)
    np.testing.assert_allclose(rates[inner], central, atol=0.05)


def test_projected_slot_goes_round_the_outside_when_everything_is_on_one_line():
    """GIVEN a slot climbing straight through a sphere's centre with its vehicle right below
    on the same line, the slot 3 m out of the leader along +x WHEN it is projected THEN it goes
    round on the +x side (the outside of the formation), whatever tiny offset the vehicle has."""
    c = np.array([0.0, 0.0, 10.0])
    obs = np.array([[*c, 1.0]])
    v_s = np.array([0.0, 0.0, 1.5])
    h_i = np.array([3.0, 0.0, 0.0])
    for wobble in (np.zeros(3), np.array([-0.05, 0.03, 0.0]), np.array([0.02, -0.04, 0.0])):
        for dz in (-2.5, -1.0, 0.0, 1.0):
            p_i = c + np.array([0.0, 0.0, -3.0]) + wobble
            shift, _ = projected_slot(p_i, Z3, c + np.array([0.0, 0.0, dz]), v_s, h_i, obs,
                                      CLEAR, SPP)
            assert shift[0] > 0.9 * np.linalg.norm(shift) > 0.0


def test_projected_slot_looks_ahead_by_the_horizon_and_peaks_the_same():
    """GIVEN a slot closing on a static sphere at 2 m/s, 0.5 m off its centre line WHEN it is
    projected with a 1.5 s look-ahead THEN it is pushed out as soon as its closest approach
    within 1.5 s lies inside the shell (with none, only once the slot itself is inside), by
    at least as much as without, outside the shell, never more than the peak R - 0.5 m."""
    c = np.array([0.0, 0.0, 5.0])
    obs = np.array([[*c, 1.0]])
    big_r = 1.0 + CLEAR
    v_s = np.array([2.0, 0.0, 0.0])
    side = np.array([0.0, 1.0, 0.0])
    ahead = SPP._replace(p_horizon=1.5)
    first_now = first_ahead = None
    for tk in np.arange(-4.0, 0.01, 0.01):
        s = c + 0.5 * side + v_s * tk
        p_i = s.copy()
        now, _ = projected_slot(p_i, v_s, s, v_s, side, obs, CLEAR, SPP)
        la, _ = projected_slot(p_i, v_s, s, v_s, side, obs, CLEAR, ahead)
        assert np.linalg.norm(la) >= np.linalg.norm(now) - 1e-12
        assert np.linalg.norm(la) <= big_r - 0.5 + 1e-9
        if la.any():
            assert np.linalg.norm(s + la - c) >= big_r - 1e-9
            first_ahead = tk if first_ahead is None else first_ahead
        if now.any() and first_now is None:
            first_now = tk
    # the slot enters the shell where |x| = sqrt(R^2 - 0.5^2), its look-ahead 1.5 s (3 m) sooner
    x_in = np.sqrt(big_r**2 - 0.25)
    np.testing.assert_allclose(first_now, -x_in / 2.0, atol=0.011)
    np.testing.assert_allclose(first_ahead, -x_in / 2.0 - 1.5, atol=0.011)


def test_obstacle_rows_use_the_estimated_velocity():
    """GIVEN a UAV at rest 0.6 m outside an obstacle's danger radius + margin WHEN the obstacle
    row carries its estimated velocity (at rest) THEN the filter leaves the UAV's demand alone,
    while an obstacle of unknown velocity (taken as closing at sqrt(3) chi) pushes it away; and
    GIVEN the obstacle coming at it at 1 m/s, the row carrying that estimate, THEN the UAV
    (asking for nothing) is driven off and never within the 1 m danger radius."""
    sp = SP._replace(chi_obs=np.sqrt(3.0) * 1.0, v_obs_margin=0.3)
    p = np.array([[0.0, 0.0, 0.0]])
    far = np.full(3, 1e6)
    centre = np.array([2.0 + 1.3 + 0.6, 0.0, 0.0])
    at_rest = np.array([[*centre, 2.0, 0.0, 0.0, 0.0]])
    a, _, _ = safe_acceleration(0, Z3, p, np.zeros((1, 3)), far, Z3, Z3, at_rest, 1.0, 1.0,
                                1.0, sp)
    np.testing.assert_array_equal(a, Z3)
    a, _, _ = safe_acceleration(0, Z3, p, np.zeros((1, 3)), far, Z3, Z3, at_rest[:, :4], 1.0,
                                1.0, 1.0, sp)
    assert a[0] < -0.1
    v_o = np.array([-1.0, 0.0, 0.0])
    p_i, v_i, d_min = p[0].copy(), np.zeros(3), np.inf
    for k in range(4000):
        c = centre + 4.0 * np.array([1.0, 0.0, 0.0]) + v_o * (k * 0.002)
        row = np.array([[*c, 2.0, *v_o]])
        a, _, _ = safe_acceleration(0, Z3, p_i[None, :], v_i[None, :], far, Z3, Z3, row, 1.0,
                                    1.0, 1.0, sp)
        nrm = np.linalg.norm(a)
        a = a if nrm <= 6.0 else a * 6.0 / nrm
        v_i = v_i + a * 0.002
        p_i = p_i + v_i * 0.002
        d_min = min(d_min, float(np.linalg.norm(p_i - c)) - 2.0)
    assert d_min > 1.0 and p_i[0] < -1.0


def test_projected_slot_goes_round_its_own_side_when_clearly_off_the_line():
    """GIVEN a slot passing a static sphere 0.3 m off its centre on the formation's inner side
    (-x; the outside is +x), its vehicle on it WHEN it is projected THEN it goes round its own,
    nearer side (the lean is only a tie-break within LEAN_M of the line): the peak shift is
    R - 0.3 m, not the R + 0.3 m of the far side."""
    c = np.array([0.0, 0.0, 10.0])
    obs = np.array([[*c, 1.0]])
    big_r = 1.0 + CLEAR
    v_s = np.array([0.0, 1.5, 0.0])
    h_i = np.array([3.0, 0.0, 0.0])
    peak = 0.0
    for y in np.arange(-3.0, 3.01, 0.05):
        s = c + np.array([-0.3, y, 0.0])
        shift, _ = projected_slot(s, Z3, s, v_s, h_i, obs, CLEAR, SPP)
        if shift.any():
            assert shift[0] < 0.0
        peak = max(peak, np.linalg.norm(shift))
    np.testing.assert_allclose(peak, big_r - 0.3, atol=0.02)


def test_transit_bodies_shell_grows_with_the_crossing_speed():
    """GIVEN vehicle 0 and two neighbours, one holding its slot (moving with the leader), one
    crossing at speed u relative to the leader WHEN the bodies are built THEN the obstacle rows
    come first, unchanged; the own vehicle and the slot holder (a zero shell) have no row; the
    crossing one has a row once it is in transit, its shell clip(u - TRANSIT_MPS, 0, 1)
    (d_uav + TRANSIT_CLEAR_M), continuous in u, with its own position and velocity."""
    v_t = np.array([1.0, 0.0, 0.5])
    p_W = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    obs = np.array([[9.0, 9.0, 9.0, 1.5, 0.1, 0.0, 0.0]])
    full = 1.0 + TRANSIT_CLEAR_M
    last = 0.0
    for u in np.arange(0.0, 3.0, 0.01):
        v_W = np.array([v_t, v_t, v_t + np.array([0.0, -u, 0.0])])
        bodies, m_o = transit_bodies(0, p_W, v_W, v_t, obs, 1.0, CLEAR)
        np.testing.assert_array_equal(bodies[0], obs[0])
        in_transit = np.linalg.norm(v_W[2] - v_t) > 1.0
        assert m_o == 1 and bodies.shape == ((2, 7) if in_transit else (1, 7))
        shell = bodies[1, 3] + CLEAR if in_transit else 0.0
        np.testing.assert_allclose(shell, np.clip(u - 1.0, 0.0, 1.0) * full, atol=1e-12)
        assert abs(shell - last) <= 0.01 * full + 1e-12
        last = shell
        if in_transit:
            np.testing.assert_array_equal(bodies[1, :3], p_W[2])
            np.testing.assert_array_equal(bodies[1, 4:], v_W[2])


def _transit_bodies_every_vehicle(i, p_W, v_W, v_t, obs, d_uav, clear):  # noqa: N803
    """transit_bodies as it was: a row for every vehicle, zero shells included."""
    m_o, n = obs.shape[0], p_W.shape[0]
    bodies = np.zeros((m_o + n, 7))
    bodies[:m_o, :obs.shape[1]] = obs
    for j in range(n):
        bodies[m_o + j, 3] = -clear
        if j == i:
            continue
        dv = v_W[j] - v_t
        w_j = min(1.0, max(0.0, np.sqrt(dv[0] ** 2 + dv[1] ** 2 + dv[2] ** 2) - TRANSIT_MPS))
        bodies[m_o + j, :3] = p_W[j]
        bodies[m_o + j, 4:] = v_W[j]
        bodies[m_o + j, 3] = w_j * (d_uav + TRANSIT_CLEAR_M) - clear
    return bodies, m_o


def test_zero_shells_left_out_move_no_slot():
    """GIVEN random swarms (up to 12 vehicles, some holding their slots, some crossing, some
    with unknown (NaN) states) and obstacles WHEN the slot is projected off the bodies
    transit_bodies gives (no rows for zero shells) and off a row for every vehicle THEN the
    shift and its rate are the same, bit for bit."""
    rng = np.random.default_rng(31)
    sp = SPP._replace(p_horizon=1.5)
    compared = 0
    for trial in range(300):
        n = 1 + trial % 12
        v_t = rng.normal(size=3)
        p_W = rng.uniform(-5.0, 5.0, (n, 3))
        v_W = v_t + rng.normal(size=(n, 3)) * rng.choice([0.0, 0.3, 2.0, 4.0], (n, 1))
        if trial % 7 == 0 and n > 1:
            p_W[n - 1] = np.nan
        obs = np.zeros((trial % 3, 7))
        obs[:, :3] = rng.uniform(-5.0, 5.0, (obs.shape[0], 3))
        obs[:, 3] = rng.uniform(0.2, 1.5, obs.shape[0])
        obs[:, 4:] = rng.normal(size=(obs.shape[0], 3))
        i = trial % n
        slot = p_W[i] + rng.normal(size=3) if np.all(np.isfinite(p_W[i])) else rng.normal(size=3)
        h_i = rng.normal(size=3)
        got = projected_slot(p_W[i], v_W[i], slot, v_t, h_i,
                             *transit_bodies(i, p_W, v_W, v_t, obs, 1.0, CLEAR)[:1], CLEAR, sp,
                             obs.shape[0])
        ref = projected_slot(p_W[i], v_W[i], slot, v_t, h_i,
                             *_transit_bodies_every_vehicle(i, p_W, v_W, v_t, obs, 1.0,
                                                            CLEAR)[:1], CLEAR, sp, obs.shape[0])
        for a, b in zip(got, ref, strict=True):
            assert a.tobytes() == b.tobytes(), trial
        compared += 1
    assert compared == 300


def test_slot_steps_aside_of_a_neighbour_crossing_the_formation():
    """GIVEN a vehicle holding its slot and a neighbour coming straight at it along -x at
    4 m/s relative to the leader (on its way to a slot beyond) WHEN the slot is projected off
    the bodies THEN it moves across the neighbour's path, not along it, by the full shell
    once the neighbour's closest approach lies within the look-ahead, and not at all while
    that approach is beyond it; a neighbour moving with the leader moves no slot; an obstacle
    row's velocity is still clipped to chi while the neighbour's is not."""
    sp = SPP._replace(p_horizon=1.5, chi_obs=np.sqrt(3.0) * 0.5)
    v_t = np.array([0.0, 0.0, 2.0])
    slot = np.array([0.0, 0.0, 10.0])
    full = 1.0 + TRANSIT_CLEAR_M
    h_i = np.array([0.0, 3.0, 0.0])
    for x_j, expect in ((12.0, 0.0), (5.0, full), (1.0, full)):
        p_W = np.array([slot, slot + np.array([x_j, 0.0, 0.0])])
        v_W = np.array([v_t, v_t + np.array([-4.0, 0.0, 0.0])])
        bodies, m_o = transit_bodies(0, p_W, v_W, v_t, np.zeros((0, 4)), 1.0, CLEAR)
        shift, rate = projected_slot(slot, v_t, slot, v_t, h_i, bodies, CLEAR, sp, m_o)
        assert np.all(np.isfinite(rate))
        np.testing.assert_allclose(np.linalg.norm(shift), expect, atol=1e-9)
        assert abs(shift[0]) <= 1e-9
    v_W = np.array([v_t, v_t])
    bodies, m_o = transit_bodies(0, p_W, v_W, v_t, np.zeros((0, 4)), 1.0, CLEAR)
    shift, _ = projected_slot(slot, v_t, slot, v_t, h_i, bodies, CLEAR, sp, m_o)
    assert not shift.any()
    # the same body as an obstacle row of radius 0: its velocity clipped to chi = 0.5 m/s per
    # component, its closest approach within the look-ahead stays 4.7 m off (shell 2.8 m)
    obs_row = np.array([[*(slot + np.array([5.0, 0.0, 0.0])), 0.0, -4.0, 0.0, 2.0]])
    shift_obs, _ = projected_slot(slot, v_t, slot, v_t, h_i, obs_row, CLEAR, sp)
    assert not shift_obs.any()


def test_every_engineered_key_reaches_its_safety_field(paper_scenario):
    """GIVEN the paper scenario with every [engineered] key of Extensions S, D and P set to a
    value of its own WHEN the vehicle's safety parameters are built THEN each lands in the
    field it names (the parameters were once passed by position in the wrong order: the
    band went to the rate bound and the rate bound to the side bias), and the constants
    sit where docs/equations.md section 5 says."""
    import dataclasses
    import math

    from flightstack import setup

    en = dataclasses.replace(paper_scenario.engineered, t_react_s=0.37, gamma=2.9,
                             safety_margin_m=0.41, slide_mps=1.7, escape_error_m=0.63,
                             escape_gain=2.3, obstacle_band_m=0.27, projection_horizon_s=1.1)
    scn = dataclasses.replace(paper_scenario, engineered=en)
    sp = setup.vehicle_setup(scn).saf
    assert (sp.t_react, sp.gamma, sp.margin) == (0.37, 2.9, 0.41)
    assert (sp.v_slide, sp.e_escape, sp.k_escape) == (1.7, 0.63, 2.3)
    assert (sp.p_band, sp.p_horizon) == (0.27, 1.1)
    assert sp.p_slack == setup.PROJECTION_SLACK_M and sp.p_bias == setup.PROJECTION_BIAS
    assert sp.p_rate_max == setup.PROJECTION_RATE_MAX_MPS
    assert sp.v_obs_margin == setup.OBSTACLE_SPEED_MARGIN_MPS
    assert math.isclose(sp.chi_obs, math.sqrt(3.0) * setup.obstacle_speed_bound(scn))
