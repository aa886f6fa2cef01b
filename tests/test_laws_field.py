"""Position law inside APF fields: the Eq. (42) switches (field_membership), the analytic rate
of q (q_term_rate), the Eq. (69) closed loop with sigma = 0 (which fixes the reading of Eq. (41)),
and the engineered local_apf branch with no field. Huang et al. 2020,
doi:10.1016/j.jfranklin.2020.01.014."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.apf import (
    apf_distances,
    apf_gradient_rates,
    apf_gradients,
    apf_params_paper,
    obstacles_array,
)
from flightstack.mathutil import sig
from flightstack.position_law import (
    FieldGradients,
    LeaderState,
    PositionParams,
    field_membership,
    position_law,
    q_term,
    q_term_rate,
)

INF = math.inf
H_PAPER = np.array([[2, 0, 0, -1], [-1, 1, 0, 0], [-1, -1, 2, 0], [0, -1, -1, 2]], float)
HINV = np.linalg.inv(H_PAPER)
OFFSETS = np.array([[-3, 3, 0], [3, 3, 0], [3, -3, 0], [-3, -3, 0]], float)
LITERAL = PositionParams(10.5, 4.1, 0.6, 50.0, 1.0, 0.1, 0.7, 1e12, 0.4, INF, INF, INF, 0.0, False)
MASS = np.full(4, 1.2)
G = 9.81
Z_I = np.array([0.0, 0.0, 1.0])
R_U, R_T, R_O = 2.5, 2.5, 2.5     # sensing radii of apf_params_paper()


# ---------------------------------------------------------------- 1. field_membership


def _far(n=3):
    """Distances far outside every sensing radius (100 m) for n vehicles."""
    d_uav = np.full((n, n), 100.0)
    np.fill_diagonal(d_uav, 0.0)
    return d_uav, np.full(n, 100.0), np.full(n, 100.0)


def _member(d_uav, d_t, d_o, prev_any, prev_obs, hyst):
    n = d_t.shape[0]
    return field_membership(d_uav, d_t, d_o, R_U, R_T, R_O,
                            np.full(n, prev_any), np.full(n, prev_obs), hyst)


def test_membership_just_inside_outside_each_radius():
    """GIVEN one distance (UAV-UAV, leader or obstacle surface) 1e-9 m inside / outside its
    radius, the rest far, no hysteresis WHEN field_membership THEN in_any follows it, and in_obs
    is set only by the obstacle distance. (1e-9 m is far above float spacing at 2.5 m.)"""
    eps = 1e-9
    for sign, expect in ((-1.0, 1.0), (1.0, 0.0)):
        d_uav, d_t, d_o = _far()
        d_uav[0, 1] = d_uav[1, 0] = R_U + sign * eps
        in_any, in_obs = _member(d_uav, d_t, d_o, 0.0, 0.0, 0.0)
        np.testing.assert_array_equal(in_any, [expect, expect, 0.0])
        np.testing.assert_array_equal(in_obs, [0.0, 0.0, 0.0])

        d_uav, d_t, d_o = _far()
        d_t[2] = R_T + sign * eps
        in_any, in_obs = _member(d_uav, d_t, d_o, 0.0, 0.0, 0.0)
        np.testing.assert_array_equal(in_any, [0.0, 0.0, expect])
        np.testing.assert_array_equal(in_obs, [0.0, 0.0, 0.0])

        d_uav, d_t, d_o = _far()
        d_o[1] = R_O + sign * eps
        in_any, in_obs = _member(d_uav, d_t, d_o, 0.0, 0.0, 0.0)
        np.testing.assert_array_equal(in_any, [0.0, expect, 0.0])
        np.testing.assert_array_equal(in_obs, [0.0, expect, 0.0])


@settings(max_examples=60, deadline=None)
@given(frac=st.floats(0.01, 0.99), which=st.sampled_from(["uav", "leader", "obs"]),
       hyst=st.floats(0.05, 1.0))
def test_membership_hysteresis(frac, which, hyst):
    """GIVEN one distance in the band (radius, radius + hysteresis), the rest far
    WHEN field_membership THEN a vehicle flagged inside before stays inside, one not flagged stays
    outside; beyond radius + hysteresis both are outside; hysteresis = 0 gives the plain switch."""
    def case(dist):
        d_uav, d_t, d_o = _far()
        if which == "uav":
            d_uav[0, 1] = d_uav[1, 0] = dist
        elif which == "leader":
            d_t[0] = dist
        else:
            d_o[0] = dist
        return d_uav, d_t, d_o

    band = case(R_U + frac * hyst)
    beyond = case(R_U + hyst * (1.0 + frac) + 1e-9)
    below = case(R_U - frac * hyst)
    is_obs = 1.0 if which == "obs" else 0.0
    # flagged inside -> stays inside in the band (both flags for the obstacle field)
    in_any, in_obs = _member(*band, 1.0, 1.0, hyst)
    assert in_any[0] == 1.0 and in_obs[0] == is_obs
    # not flagged -> stays outside in the band
    in_any, in_obs = _member(*band, 0.0, 0.0, hyst)
    assert in_any[0] == 0.0 and in_obs[0] == 0.0
    # not flagged -> enters below the radius
    in_any, in_obs = _member(*below, 0.0, 0.0, hyst)
    assert in_any[0] == 1.0 and in_obs[0] == is_obs
    # flagged -> leaves once every distance exceeds radius + hysteresis
    in_any, in_obs = _member(*beyond, 1.0, 1.0, hyst)
    assert in_any[0] == 0.0 and in_obs[0] == 0.0
    # hysteresis 0: the band is outside whatever the previous flag
    in_any, in_obs = _member(*band, 1.0, 1.0, 0.0)
    assert in_any[0] == 0.0 and in_obs[0] == 0.0


def test_membership_hysteresis_needs_every_distance_beyond():
    """GIVEN a flagged vehicle with the leader far beyond its band but a UAV still in its band
    WHEN field_membership THEN it stays inside; moving that UAV beyond the band releases it."""
    hyst = 0.3
    d_uav, d_t, d_o = _far()
    d_t[0] = R_T + 5.0
    d_uav[0, 2] = d_uav[2, 0] = R_U + 0.2
    in_any, _ = _member(d_uav, d_t, d_o, 1.0, 0.0, hyst)
    assert in_any[0] == 1.0 and in_any[2] == 1.0
    d_uav[0, 2] = d_uav[2, 0] = R_U + 0.31
    in_any, _ = _member(d_uav, d_t, d_o, 1.0, 0.0, hyst)
    assert in_any[0] == 0.0 and in_any[2] == 0.0


# ---------------------------------------------------------------- 2. q_term_rate


def _leader(p_t0, v_t0, a_t, t):
    """Leader with constant acceleration: position and velocity at time t."""
    return p_t0 + v_t0 * t + 0.5 * a_t * t * t, v_t0 + a_t * t


def test_q_term_rate_equals_central_difference():
    """GIVEN UAV 0 inside the obstacle and the leader field (ratio grad_O / grad_U != 1), UAV 1
    inside the obstacle field only, UAV 2 outside every field, moving at constant velocity, the
    leader accelerating, the obstacle still, all gradient components away from 0
    WHEN q_term_rate is fed apf_gradient_rates THEN it equals the central difference of q_term
    along the motion; 0 for the vehicle with in_obs = 0.
    Tolerance: h = 1e-5 s, truncation h^2 |q'''| / 6 and rounding eps |q| / h are both < 1e-9
    for |q| ~ 1; rtol 1e-6, atol 1e-8 leaves margin yet catches any missing term (>= 1e-2)."""
    prm = apf_params_paper()
    p_o = obstacles_array(np.array([0.0, 0.0, 0.0]), 2.2)
    # surface distances 1.88 m, 1.74 m (outside the 1.001 m clamp); UAV 0 2.27 m from the leader
    p0 = np.array([[4.0, 0.5, 0.6], [-2.5, -2.8, 1.2], [30.0, 30.0, 30.0]])
    v = np.array([[0.3, -0.2, 0.1], [-0.1, 0.25, -0.15], [0.0, 0.0, 0.0]])
    p_t0, v_t0 = np.array([5.5, 1.8, 1.7]), np.array([0.4, 0.2, -0.1])
    a_t = np.array([0.3, -0.5, 0.2])
    in_obs = np.array([1.0, 1.0, 0.0])
    chi = 0.4

    def q_at(t):
        p = p0 + v * t
        p_t, v_t = _leader(p_t0, v_t0, a_t, t)
        g_f, g_t, g_o = apf_gradients(p, p_t, p_o, prm)
        return q_term(g_o, g_f + g_t + g_o, v_t, chi, in_obs), (g_f, g_t, g_o)

    _, (g_f, g_t, g_o) = q_at(0.0)
    # preconditions: UAV 0 in leader and obstacle fields, UAV 1 in the obstacle field only
    assert np.all(np.abs(g_o[:2]) > 0.05) and np.all(np.abs(g_t[0]) > 0.05)
    assert np.all(g_t[1] == 0.0) and np.all(g_f == 0.0) and np.all(g_o[2] == 0.0)
    assert np.all(np.abs((g_f + g_t + g_o)[:2]) > 0.05)
    dg_f, dg_t, dg_o = apf_gradient_rates(p0, v, p_t0, v_t0, p_o, np.zeros(3), prm)
    dq = q_term_rate(g_o, g_f + g_t + g_o, dg_o, dg_f + dg_t + dg_o, v_t0, a_t, chi, in_obs)
    h = 1e-5
    fd = (q_at(h)[0] - q_at(-h)[0]) / (2.0 * h)
    np.testing.assert_allclose(dq, fd, rtol=1e-6, atol=1e-8)
    assert np.all(dq[2] == 0.0)
    # UAV 0's ratio moves, so its rate is not just a_t (the test sees the quotient rule)
    ratio0 = g_o[0] / (g_f + g_t + g_o)[0]
    assert np.max(np.abs(dq[0] - ratio0 * a_t)) > 1e-2


# ---------------------------------------------------------------- 3. Eq. (69) with sigma = 0


def _field_state():
    """UAVs 0, 1 2.0 m apart (UAV field), UAVs 2, 3 near their slots, leader and obstacle far."""
    rng = np.random.default_rng(7)
    p_t = np.array([1.0, -2.0, 10.0])
    p = p_t + OFFSETS + rng.uniform(-0.4, 0.4, size=(4, 3))
    p[0] = p_t + np.array([-0.9, 3.2, 0.3])
    p[1] = p[0] + np.array([1.8, 0.6, math.sqrt(4.0 - 1.8 ** 2 - 0.6 ** 2)])
    v = rng.uniform(-1.0, 1.0, size=(4, 3))
    v_t, a_t = np.array([0.5, -0.3, 0.2]), np.array([0.2, 0.1, -0.3])
    p_o = obstacles_array(np.array([200.0, 200.0, 200.0]), 2.2)
    d = rng.uniform(-2.0, 2.0, size=(4, 3))
    return p, v, p_t, v_t, a_t, p_o, d


def _surface(p, v, p_t, v_t, p_o, prm, sigma, e_dot_in_sigma):
    """Eq. (41) recomputed: s = sigma (beta1 e + a sig^k(e)) + e_dot + zeta grad U + H Q (Q = 0),
    or with e_dot inside sigma (the alternative reading)."""
    pp = LITERAL
    e_x = H_PAPER @ (p - p_t - OFFSETS)
    de_x = H_PAPER @ (v - v_t)
    g_f, g_t, g_o = apf_gradients(p, p_t, p_o, prm)
    ftsm = pp.beta1 * e_x + pp.a * np.sign(e_x) * np.abs(e_x) ** pp.k
    if e_dot_in_sigma:
        return sigma[:, None] * (ftsm + de_x) + pp.zeta * (g_f + g_t + g_o)
    return sigma[:, None] * ftsm + de_x + pp.zeta * (g_f + g_t + g_o)


def test_eq69_reaching_law_inside_uav_field_and_sigma_reading():
    """GIVEN UAVs 0, 1 2.0 m apart (sigma = 0 for both), UAVs 2, 3 outside every field
    (sigma = 1), literal gains, exact d_hat, a = (u + d)/m - g z_I, leader at constant acceleration
    WHEN s_X of Eq. (41) is followed along p + v t + a t^2/2
    THEN its central difference equals -eta1 s - eta2 sig^alpha1(s) (Eq. (43)); with e_dot_X
    inside sigma the surface's difference misses the reaching law on rows 0, 1.
    Tolerance: |s_dot| ~ 1e3 (zeta grad U ~ 1.1e3 m/s, |a| ~ 1e3 m/s^2); with h = 1e-6 s the
    O(h^2 s''') truncation is ~8e-8 of max|s_dot| (measured: 7.5e-6 at h = 1e-5, scaling as h^2)
    and rounding eps |s| / h ~ 2e-10 of it; rtol 1e-6 of max|s_dot| leaves ~10x margin. The
    alternative reading misses by ~|e_ddot_X| (measured ~4.7 x max|s_dot|); asserted > 1e-2."""
    prm = apf_params_paper()
    p, v, p_t, v_t, a_t, p_o, d = _field_state()
    d_uav, d_t, d_o = apf_distances(p, p_t, p_o)
    assert abs(d_uav[0, 1] - 2.0) < 1e-12
    in_any, in_obs = field_membership(d_uav, d_t, d_o, prm.delta_uav, prm.delta_leader,
                                      prm.delta_obs, np.zeros(4), np.zeros(4), 0.0)
    np.testing.assert_array_equal(in_any, [1.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(in_obs, np.zeros(4))
    g_f, g_t, g_o = apf_gradients(p, p_t, p_o, prm)
    dg_f, dg_t, dg_o = apf_gradient_rates(p, v, p_t, v_t, p_o, np.zeros(3), prm)
    out = position_law(p, v, LeaderState(p_t, v_t, a_t), OFFSETS, H_PAPER, HINV, MASS, G, d,
                       FieldGradients(g_f, g_t, g_o, dg_f, dg_t, dg_o), in_any, in_obs, LITERAL)
    np.testing.assert_array_equal(out.sigma, [0.0, 0.0, 1.0, 1.0])
    acc = (out.u_W + d) / MASS[:, None] - G * Z_I

    def s_at(t, alt):
        pt, vt = _leader(p_t, v_t, a_t, t)
        return _surface(p + v * t + 0.5 * acc * t * t, v + acc * t, pt, vt, p_o, prm,
                        out.sigma, alt)

    s0 = s_at(0.0, False)
    np.testing.assert_allclose(s0, out.s_X, rtol=1e-12, atol=1e-9)
    assert np.all(np.abs(s0) > 1e-2)    # away from the kink of sig^alpha1
    h = 1e-6
    fd = (s_at(h, False) - s_at(-h, False)) / (2.0 * h)
    law = -LITERAL.eta1 * s0 - LITERAL.eta2 * sig(s0, LITERAL.alpha1)
    scale = np.max(np.abs(law))
    np.testing.assert_allclose(fd, law, rtol=0.0, atol=1e-6 * scale)

    s_alt = s_at(0.0, True)
    fd_alt = (s_at(h, True) - s_at(-h, True)) / (2.0 * h)
    law_alt = -LITERAL.eta1 * s_alt - LITERAL.eta2 * sig(s_alt, LITERAL.alpha1)
    np.testing.assert_allclose(s_alt[2:], s0[2:], rtol=1e-12)   # sigma = 1 rows agree
    assert np.max(np.abs(fd_alt[:2] - law_alt[:2])) > 1e-2 * scale


# ---------------------------------------------------------------- 4. local_apf, no field


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_local_apf_equals_literal_without_field(seed):
    """GIVEN UAVs near their slots (>= 2.5 m from each other and the leader), the obstacle far,
    sigma = 1, zero gradients WHEN Eq. (69) runs with local_apf True and False THEN u agrees to
    1e-9 relative: both are -M [H (x) I3]^-1 (formation terms) + M (1 (x) a_t) + M g z - d_hat
    (float reassociation of [H^-1 H] a_t only, ~1e-15)."""
    rng = np.random.default_rng(seed)
    p_t = rng.uniform(-5.0, 5.0, 3)
    p = p_t + OFFSETS + rng.uniform(-0.5, 0.5, size=(4, 3))
    v = rng.uniform(-2.0, 2.0, size=(4, 3))
    v_t, a_t = rng.uniform(-1.0, 1.0, 3), rng.uniform(-1.0, 1.0, 3)
    p_o = obstacles_array(p_t + 100.0, 2.2)
    d = rng.uniform(-2.0, 2.0, size=(4, 3))
    prm = apf_params_paper()
    d_uav, d_t, d_o = apf_distances(p, p_t, p_o)
    in_any, in_obs = field_membership(d_uav, d_t, d_o, prm.delta_uav, prm.delta_leader,
                                      prm.delta_obs, np.zeros(4), np.zeros(4), 0.0)
    assert np.all(in_any == 0.0)
    grads = apf_gradients(p, p_t, p_o, prm)
    rates = apf_gradient_rates(p, v, p_t, v_t, p_o, np.zeros(3), prm)
    assert all(np.all(g == 0.0) for g in grads + rates)
    outs = []
    for local in (False, True):
        prms = LITERAL._replace(local_apf=local)
        outs.append(position_law(p, v, LeaderState(p_t, v_t, a_t), OFFSETS, H_PAPER, HINV,
                                 MASS, G, d, FieldGradients(*grads, *rates), in_any, in_obs,
                                 prms))
    np.testing.assert_array_equal(outs[0].sigma, np.ones(4))
    scale = np.max(np.abs(outs[0].u_W))
    np.testing.assert_allclose(outs[1].u_W, outs[0].u_W, rtol=0.0, atol=1e-9 * scale)
