"""Tests of flightstack.apf: the repulsive APF of Huang et al. 2020, Eqs. (10)-(18), (20), (21)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack import apf as apf_mod
from flightstack.apf import (
    EPS_R_APF,
    APFParams,
    apf_g,
    apf_pair_gradient,
    apf_pair_potential,
    apf_params_paper,
    obstacles_array,
)

PAR = apf_params_paper()
#: The paper's obstacle radius (Section 5); most tests use its single sphere.
R_OBS = 2.2


def _single(fn_table):
    """The APF functions with the paper's single obstacle given by its centre ``p_o`` (3,)."""
    def on(name):
        return fn_table[name] if isinstance(fn_table, dict) else getattr(fn_table, name)

    def potential(p_W, p_t, p_o, par):
        return on("apf_potential")(p_W, p_t, obstacles_array(p_o, R_OBS), par)

    def gradients(p_W, p_t, p_o, par):
        return on("apf_gradients")(p_W, p_t, obstacles_array(p_o, R_OBS), par)

    def leader(p_W, p_t, p_o, par):
        return on("apf_gradient_leader")(p_W, p_t, obstacles_array(p_o, R_OBS), par)

    def obstacle(p_W, p_t, p_o, par):
        return on("apf_gradient_obstacle")(p_W, p_t, obstacles_array(p_o, R_OBS), par)

    def rates(p_W, v_W, p_t, v_t, p_o, v_o, par):
        return on("apf_gradient_rates")(p_W, v_W, p_t, v_t, obstacles_array(p_o, R_OBS), v_o,
                                        par)

    def distances(p_W, p_t, p_o, r_obs):
        return on("apf_distances")(p_W, p_t, obstacles_array(p_o, r_obs))

    return {"apf_potential": potential, "apf_gradients": gradients,
            "apf_gradient_leader": leader, "apf_gradient_obstacle": obstacle,
            "apf_gradient_rates": rates, "apf_distances": distances}


_PLAIN = _single(apf_mod)
apf_potential = _PLAIN["apf_potential"]
apf_gradients = _PLAIN["apf_gradients"]
apf_gradient_leader = _PLAIN["apf_gradient_leader"]
apf_gradient_obstacle = _PLAIN["apf_gradient_obstacle"]
apf_gradient_rates = _PLAIN["apf_gradient_rates"]
apf_distances = _PLAIN["apf_distances"]
FAR = np.array([1e3, 1e3, 1e3])  # a leader / obstacle far outside every field

# Scenes: UAVs and leader on distinct nodes of a 3 x 3 grid of spacing 2 m (z = 0), each moved by
# at most 0.35 m per axis. Axis neighbours are then 1.3-2.7 m apart and diagonal ones 2.13-3.5 m:
# many pairs inside the 2.5 m sensing radius, none within 0.3 m of the 1 m danger radius (the
# clamp). The obstacle centre sits above the grid centre at height 3.9-6 m: its surface is
# >= 1.35 m from every node, and corner nodes fall inside or outside its 2.5 m field.
coord = st.floats(-0.35, 0.35)
jitter = st.lists(st.tuples(coord, coord, coord), min_size=10, max_size=10)


@st.composite
def scenes(draw):
    n = draw(st.integers(2, 8))
    nodes = draw(st.permutations(list(range(9))))[: n + 1]
    jit = np.array(draw(jitter))
    pts = np.array([[2.0 * (k % 3), 2.0 * (k // 3), 0.0] for k in nodes]) + jit[: n + 1]
    p_o = np.array(
        [2.0 + draw(st.floats(-1.0, 1.0)), 2.0 + draw(st.floats(-1.0, 1.0)),
         draw(st.floats(3.9, 6.0))]
    )
    return pts[:n].copy(), pts[n].copy(), p_o


vel = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))


def _fd_grad(fun, x, h):
    """Central differences of the scalar fun over every entry of the array x."""
    g = np.zeros_like(x)
    flat = x.reshape(-1)
    gf = g.reshape(-1)
    for k in range(flat.size):
        xp = flat.copy()
        xm = flat.copy()
        xp[k] += h
        xm[k] -= h
        gf[k] = (fun(xp.reshape(x.shape)) - fun(xm.reshape(x.shape))) / (2.0 * h)
    return g


# FD step 1e-6 m. Error budget: round-off ~ 1e-16 * U / h with U <= ~800 in these scenes (1e-7)
# plus truncation h^2 U''' / 6, and the sensing-radius kink of U'' (U is C^1 there) adds at most
# h * |jump U''| ~ 1e-5. atol 1e-4 covers both with margin; a wrong factor is O(1) or larger.
H_FD = 1e-6
ATOL_FD = 1e-4


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_gradient_matches_finite_differences(scene):
    """GIVEN random scenes with pairs inside the sensing radii (UAV, leader, obstacle surface)
    WHEN the Eq. (16) gradient parts are summed, and Eq. (17)/(18) gradients are formed
    THEN they equal central finite differences of the Eq. (10) potential w.r.t. X_i, X_t, X_o."""
    p_W, p_t, p_o = scene
    gf, gt, go = apf_gradients(p_W, p_t, p_o, PAR)
    fd_i = _fd_grad(lambda x: apf_potential(x, p_t, p_o, PAR), p_W, H_FD)
    fd_t = _fd_grad(lambda x: apf_potential(p_W, x, p_o, PAR), p_t, H_FD)
    fd_o = _fd_grad(lambda x: apf_potential(p_W, p_t, x, PAR), p_o, H_FD)
    np.testing.assert_allclose(gf + gt + go, fd_i, rtol=1e-6, atol=ATOL_FD)
    np.testing.assert_allclose(apf_gradient_leader(p_W, p_t, p_o, PAR), fd_t, rtol=1e-6,
                               atol=ATOL_FD)
    np.testing.assert_allclose(apf_gradient_obstacle(p_W, p_t, p_o, PAR), fd_o, rtol=1e-6,
                               atol=ATOL_FD)


def test_scenes_exercise_every_field():
    """GIVEN a fixed scene of the generator's kind WHEN gradients are formed
    THEN all three parts are nonzero (the FD property test is not vacuous)."""
    p_W = np.array([[0.1, 0.0, 0.0], [2.0, 0.2, 0.0], [4.0, 4.0, 0.0]])
    p_t = np.array([0.0, 2.0, 0.1])
    p_o = np.array([3.0, 3.0, 3.9])
    gf, gt, go = apf_gradients(p_W, p_t, p_o, PAR)
    assert np.abs(gf).max() > 1.0 and np.abs(gt).max() > 1.0 and np.abs(go).max() > 0.1


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_antisymmetry_and_sums(scene):
    """GIVEN random scenes
    WHEN the gradients are formed
    THEN Eq. (13) holds for each pair exactly, Eq. (20) sum_i grad_F = 0, and Eq. (21)
    grad_{X_t} U + grad_{X_o} U = -sum_i grad_{X_i} U (to round-off, 1e-9 on values <~ 1e3)."""
    p_W, p_t, p_o = scene
    for i in range(p_W.shape[0]):
        for j in range(p_W.shape[0]):
            e = p_W[i] - p_W[j]
            g_ij = apf_pair_gradient(e, 0.0, PAR.d_uav, PAR.delta_uav, PAR.kappa_uav)
            g_ji = apf_pair_gradient(-e, 0.0, PAR.d_uav, PAR.delta_uav, PAR.kappa_uav)
            assert np.array_equal(g_ij, -g_ji)
    gf, gt, go = apf_gradients(p_W, p_t, p_o, PAR)
    np.testing.assert_allclose(gf.sum(axis=0), 0.0, atol=1e-9)
    lhs = apf_gradient_leader(p_W, p_t, p_o, PAR) + apf_gradient_obstacle(p_W, p_t, p_o, PAR)
    np.testing.assert_allclose(lhs, -(gf + gt + go).sum(axis=0), atol=1e-9)


def test_zero_outside_every_sensing_radius():
    """GIVEN UAVs 2.6 m apart, leader and obstacle far away
    WHEN potential, gradients and rates are formed
    THEN all are exactly zero (K = 0, Eq. (12))."""
    p_W = np.array([[0.0, 0.0, 0.0], [2.6, 0.0, 0.0], [0.0, 2.6, 0.0]])
    v_W = np.ones((3, 3))
    p_o = np.array([0.0, 0.0, 2.2 + 2.5 + 0.01])
    assert apf_potential(p_W, FAR, p_o, PAR) == 0.0
    for part in apf_gradients(p_W, FAR, p_o, PAR):
        assert np.all(part == 0.0)
    for part in apf_gradient_rates(p_W, v_W, FAR, np.zeros(3), p_o, np.zeros(3), PAR):
        assert np.all(part == 0.0)


@pytest.mark.parametrize("which", ["uav", "leader", "obstacle"])
def test_continuous_at_sensing_radius(which):
    """GIVEN a pair at distance delta -/+ eps (eps = 1e-6 m)
    WHEN potential and gradient are evaluated
    THEN both are ~0 on either side: U ~ kappa (2 delta eps)^2 / (delta^2-d^2)^2 ~ 1e-11 and
    |grad| ~ kappa 8 delta^2 eps / (delta^2 - d^2)^2 ~ 1.2e-5 (bounds 1e-9 and 1e-4), exactly 0 at
    and beyond delta; one millimetre inside they are clearly nonzero (the test can fail)."""
    eps = 1e-6
    p_t, p_o = FAR, FAR
    for s, tiny in [(2.5 - eps, True), (2.5, False), (2.5 + eps, False), (2.499, None)]:
        if which == "uav":
            p_W = np.array([[0.0, 0.0, 0.0], [s, 0.0, 0.0]])
        elif which == "leader":
            p_W, p_t = np.array([[0.0, 0.0, 0.0]]), np.array([s, 0.0, 0.0])
        else:
            p_W, p_o = np.array([[0.0, 0.0, 0.0]]), np.array([s + 2.2, 0.0, 0.0])
        u = apf_potential(p_W, p_t, p_o, PAR)
        g = sum(apf_gradients(p_W, p_t, p_o, PAR))
        if tiny is None:
            assert u > 1e-6 and np.abs(g).max() > 1e-3
        elif tiny:
            assert 0.0 < u < 1e-9 and 0.0 < np.abs(g).max() < 1e-4
        else:
            assert u == 0.0 and np.all(g == 0.0)


def test_obstacle_uses_surface_distance():
    """GIVEN the 2.2 m obstacle sphere and a UAV 2.2 + 2.0 m from its centre, another 2.2 + 3 m
    WHEN potential and gradient are formed
    THEN the first is inside the 2.5 m field with gradient K_O (X_i - X_o) g(s) s / ||X_i - X_o||
    (s = 2 m; rel. 1e-12, round-off), pointing towards the obstacle (so -grad repels); the second
    sees nothing."""
    p_o = np.array([1.0, -2.0, 3.0])
    p_near = p_o + np.array([0.0, 4.2, 0.0])
    gf, gt, go = apf_gradients(p_near[None, :], FAR, p_o, PAR)
    expect = PAR.kappa_obs * np.array([0.0, 4.2, 0.0]) * apf_g(2.0, 1.0, 2.5) * 2.0 / 4.2
    np.testing.assert_allclose(go[0], expect, rtol=1e-12)
    assert go[0, 1] < 0.0
    u = apf_potential(p_near[None, :], FAR, p_o, PAR)
    assert u == pytest.approx(apf_pair_potential(2.0, 1.0, 2.5, 5.5), rel=1e-12) and u > 0.0
    p_far = p_o + np.array([0.0, 0.0, 5.2])
    assert apf_potential(p_far[None, :], FAR, p_o, PAR) == 0.0
    assert np.all(apf_gradients(p_far[None, :], FAR, p_o, PAR)[2] == 0.0)
    _, _, d_obs = apf_distances(np.stack([p_near, p_far]), FAR, p_o, 2.2)
    np.testing.assert_allclose(d_obs, [2.0, 3.0], atol=1e-12)


def test_distances():
    """GIVEN three UAVs, a leader and an obstacle at known places
    WHEN apf_distances is called THEN it returns the symmetric pair matrix (zero diagonal), the
    leader distances and the obstacle surface distances (negative inside the sphere)."""
    p_W = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    d_uav, d_t, d_o = apf_distances(p_W, np.array([0.0, 0.0, 2.0]), np.zeros(3), 2.2)
    expect = np.array([[0.0, 5.0, 1.0], [5.0, 0.0, np.sqrt(26.0)], [1.0, np.sqrt(26.0), 0.0]])
    np.testing.assert_allclose(d_uav, expect, atol=1e-12)
    np.testing.assert_allclose(d_t, [2.0, np.sqrt(29.0), 1.0], atol=1e-12)
    np.testing.assert_allclose(d_o, [-2.2, 2.8, -1.2], atol=1e-12)


@pytest.mark.parametrize("r", [1.0 + EPS_R_APF, 1.0, 0.5, 1e-9, 0.0])
def test_pole_is_clamped(r):
    """GIVEN two UAVs at or inside the danger radius (and coincident)
    WHEN potential and gradient are evaluated
    THEN they are finite; the potential equals its value at d + EPS_R_APF (~6.9e6 kappa), and the
    gradient keeps the clamp magnitude with -grad pointing away from the other UAV (repulsion),
    except for coincident points, whose gradient is zero."""
    p_W = np.array([[0.0, 0.0, 0.0], [r, 0.0, 0.0]])
    u = apf_potential(p_W, FAR, FAR, PAR)
    u_clamp = apf_pair_potential(1.0 + EPS_R_APF, 1.0, 2.5, 6.5)
    assert np.isfinite(u) and u == pytest.approx(u_clamp, rel=1e-12) and u > 1e7
    gf, _, _ = apf_gradients(p_W, FAR, FAR, PAR)
    assert np.all(np.isfinite(gf))
    mag_clamp = -6.5 * apf_g(1.0 + EPS_R_APF, 1.0, 2.5) * (1.0 + EPS_R_APF)
    if r < 1e-12:
        assert np.all(gf == 0.0)
    else:
        # grad_{X_1} = K (X_1 - X_2) g: X_1 - X_2 = -r e_x and g < 0, so grad_F[0] is +x.
        np.testing.assert_allclose(gf[0], [mag_clamp, 0.0, 0.0], rtol=1e-12)
    rates = apf_gradient_rates(p_W, np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]), FAR,
                               np.zeros(3), FAR, np.zeros(3), PAR)
    assert all(np.all(np.isfinite(x)) for x in rates)


# Time FD step 1e-6 s with |v| <= sqrt(3) m/s: displacements ~2e-6 m, error budget as for the
# gradient test one derivative higher (grad ~ 1e2, Hessian ~ 1e3-1e4 in these scenes):
# round-off 1e-16 * 1e2 / 1e-6 ~ 1e-8, truncation ~ h^2 |v|^3 grad'''' ~ 1e-7. atol 1e-4 is loose
# against both, tight against a missing term (O(1) or larger). Scenes where a distance lies
# within 1e-4 m of a sensing radius are skipped, where the rate jumps (Hessian discontinuous).
H_T = 1e-6


@settings(max_examples=60, deadline=None)
@given(scenes(), st.lists(vel, min_size=10, max_size=10), vel, vel)
def test_gradient_rates_match_time_differences(scene, v_list, v_t, v_o):
    """GIVEN random scenes moving along straight lines at constant velocities
    WHEN the analytic gradient rates are formed
    THEN each part equals the central time difference of apf_gradients along the motion."""
    p_W, p_t, p_o = scene
    n = p_W.shape[0]
    v_W = np.array(v_list[:n])
    v_t = np.array(v_t)
    v_o = np.array(v_o)
    d_uav, d_t, d_o = apf_distances(p_W, p_t, p_o, R_OBS)
    off = np.abs(d_uav[np.triu_indices(n, 1)] - 2.5).min()
    off = min(off, np.abs(d_t - 2.5).min(), np.abs(d_o - 2.5).min())
    if off < 1e-4:
        return
    rates = apf_gradient_rates(p_W, v_W, p_t, v_t, p_o, v_o, PAR)
    plus = apf_gradients(p_W + H_T * v_W, p_t + H_T * v_t, p_o + H_T * v_o, PAR)
    minus = apf_gradients(p_W - H_T * v_W, p_t - H_T * v_t, p_o - H_T * v_o, PAR)
    for r, gp, gm in zip(rates, plus, minus, strict=True):
        np.testing.assert_allclose(r, (gp - gm) / (2.0 * H_T), rtol=1e-6, atol=1e-4)


def test_gradient_rates_nonzero_example():
    """GIVEN a UAV approaching another, the leader and the obstacle surface, each inside the field
    WHEN rates are formed THEN every part is nonzero and matches a time difference (1e-4, as above)
    (guards against an all-zero implementation passing the property test)."""
    p_W = np.array([[0.0, 0.0, 0.0], [1.8, 0.3, 0.0]])
    v_W = np.array([[0.5, 0.0, 0.2], [-0.5, 0.1, 0.0]])
    p_t, v_t = np.array([0.0, 2.0, 0.0]), np.array([0.0, 0.3, 0.4])
    p_o, v_o = np.array([-4.0, 0.0, 1.0]), np.array([0.4, 0.0, 0.0])
    rates = apf_gradient_rates(p_W, v_W, p_t, v_t, p_o, v_o, PAR)
    plus = apf_gradients(p_W + H_T * v_W, p_t + H_T * v_t, p_o + H_T * v_o, PAR)
    minus = apf_gradients(p_W - H_T * v_W, p_t - H_T * v_t, p_o - H_T * v_o, PAR)
    for r, gp, gm in zip(rates, plus, minus, strict=True):
        assert np.abs(r).max() > 0.1
        np.testing.assert_allclose(r, (gp - gm) / (2.0 * H_T), rtol=1e-6, atol=1e-4)


def test_params_paper():
    """GIVEN Section 5 WHEN apf_params_paper() THEN d = 1, delta = 2.5, kappa 6.5/6.5/5.5."""
    assert apf_params_paper() == APFParams(1.0, 2.5, 6.5, 1.0, 2.5, 6.5, 1.0, 2.5, 5.5)


def test_compiled_equals_plain():
    """GIVEN flightstack.mathutil and flightstack.apf compiled with numba
    WHEN evaluated on a few scenes (one with a pair inside the clamp)
    THEN every result equals the plain-Python one (rtol 1e-12: same IEEE operations, libm pow
    may differ in the last bit)."""
    from flightstack.accel import compile_modules

    c = _single(compile_modules(["flightstack.mathutil", "flightstack.apf"]))
    craw = compile_modules(["flightstack.mathutil", "flightstack.apf"])
    rng = np.random.default_rng(7)
    for trial in range(3):
        p_W = rng.uniform(-2.0, 2.0, (5, 3))
        if trial == 2:
            p_W[1] = p_W[0] + np.array([0.5, 0.0, 0.0])
        v_W = rng.uniform(-1.0, 1.0, (5, 3))
        p_t, v_t = rng.uniform(-2.0, 2.0, 3), rng.uniform(-1.0, 1.0, 3)
        p_o, v_o = np.array([0.0, 0.0, 4.0]), rng.uniform(-1.0, 1.0, 3)
        np.testing.assert_allclose(c["apf_potential"](p_W, p_t, p_o, PAR),
                                   apf_potential(p_W, p_t, p_o, PAR), rtol=1e-12)
        for a, b in zip(c["apf_gradients"](p_W, p_t, p_o, PAR),
                        apf_gradients(p_W, p_t, p_o, PAR), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        for a, b in zip(c["apf_gradient_rates"](p_W, v_W, p_t, v_t, p_o, v_o, PAR),
                        apf_gradient_rates(p_W, v_W, p_t, v_t, p_o, v_o, PAR), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        for a, b in zip(c["apf_distances"](p_W, p_t, p_o, 2.2),
                        apf_distances(p_W, p_t, p_o, 2.2), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c["apf_gradient_leader"](p_W, p_t, p_o, PAR),
                                   apf_gradient_leader(p_W, p_t, p_o, PAR), rtol=1e-12,
                                   atol=1e-12)
        np.testing.assert_allclose(c["apf_gradient_obstacle"](p_W, p_t, p_o, PAR),
                                   apf_gradient_obstacle(p_W, p_t, p_o, PAR), rtol=1e-12,
                                   atol=1e-12)
    assert craw["apf_pair_potential"](0.5, 1.0, 2.5, 6.5) == apf_pair_potential(0.5, 1.0, 2.5,
                                                                                 6.5)
    assert craw["apf_params_paper"]() == apf_params_paper()


def test_several_obstacles_sum_and_none_is_empty():
    """GIVEN two spheres of different radii WHEN the fields are evaluated THEN the obstacle part
    is the sum of the single-sphere parts, the potential's gradient matches finite differences,
    the distance is to the nearest surface; with no obstacle the part is zero, the distance
    inf."""
    p_W = np.array([[0.0, 0.0, 0.0], [3.0, 0.5, 0.0]])
    p_t = FAR
    obs = np.array([[0.0, 3.5, 0.0, 1.5], [3.0, 0.5, 4.2, 2.0]])
    go = apf_mod.apf_gradients(p_W, p_t, obs, PAR)[2]
    go0 = apf_mod.apf_gradients(p_W, p_t, obs[:1], PAR)[2]
    go1 = apf_mod.apf_gradients(p_W, p_t, obs[1:], PAR)[2]
    assert np.any(go0 != 0.0) and np.any(go1 != 0.0)
    np.testing.assert_allclose(go, go0 + go1, rtol=1e-14, atol=0.0)
    fd = _fd_grad(lambda x: apf_mod.apf_potential(x, p_t, obs, PAR), p_W, H_FD)
    grads = apf_mod.apf_gradients(p_W, p_t, obs, PAR)
    np.testing.assert_allclose(sum(grads), fd, rtol=1e-6, atol=1e-7)
    _, _, d_o = apf_mod.apf_distances(p_W, p_t, obs)
    np.testing.assert_allclose(d_o, [3.5 - 1.5, 4.2 - 2.0])
    none = np.zeros((0, 4))
    assert np.all(apf_mod.apf_gradients(p_W, p_t, none, PAR)[2] == 0.0)
    assert np.all(np.isinf(apf_mod.apf_distances(p_W, p_t, none)[2]))
    assert apf_mod.apf_potential(p_W, p_t, none, PAR) == 0.0


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_rows_equal_the_swarm_functions_bit_for_bit(compiled):
    """apf_gradients_row, apf_gradient_rates_row, apf_distances_row and field_membership_row
    (O(N): what a vehicle's position step uses) equal row i of the swarm functions exactly,
    for swarms of 1-9 vehicles packed inside each other's fields, 0-3 obstacles, with and
    without hysteresis."""
    from flightstack.kernels import kernel
    k = kernel(compiled)
    par = apf_params_paper()
    rng = np.random.default_rng(7)
    inside = 0
    for trial in range(60):
        n = 1 + trial % 9
        m = trial % 4
        p = rng.uniform(-3.0, 3.0, size=(n, 3))
        v = rng.normal(size=(n, 3))
        p_t, v_t = rng.uniform(-3.0, 3.0, size=3), rng.normal(size=3)
        obs = np.zeros((m, 7))
        obs[:, :3] = rng.uniform(-3.0, 3.0, size=(m, 3))
        obs[:, 3] = rng.uniform(0.2, 1.0, size=m)
        v_o = rng.normal(size=3) * (trial % 2)
        g = k.apf_gradients(p, p_t, obs, par)
        dg = k.apf_gradient_rates(p, v, p_t, v_t, obs, v_o, par)
        d = k.apf_distances(p, p_t, obs)
        prev_any = rng.integers(0, 2, size=n).astype(float)
        prev_obs = rng.integers(0, 2, size=n).astype(float)
        hyst = [0.0, 0.3][trial % 2]
        memb = k.field_membership(d[0], d[1], d[2], par.delta_uav, par.delta_leader,
                                  par.delta_obs, prev_any, prev_obs, hyst)
        for i in range(n):
            gi = k.apf_gradients_row(i, p, p_t, obs, par)
            dgi = k.apf_gradient_rates_row(i, p, v, p_t, v_t, obs, v_o, par)
            di = k.apf_distances_row(i, p, p_t, obs)
            for c in range(3):
                assert np.array_equal(gi[c], g[c][i]), (trial, i, c)
                assert np.array_equal(dgi[c], dg[c][i]), (trial, i, c)
            assert np.array_equal(di[0], d[0][i]) and di[1] == d[1][i] and di[2] == d[2][i]
            mi = k.field_membership_row(i, di[0], di[1], di[2], par.delta_uav,
                                        par.delta_leader, par.delta_obs, prev_any[i],
                                        prev_obs[i], hyst)
            assert mi == (memb[0][i], memb[1][i]), (trial, i)
        inside += bool(np.any(g[0] != 0.0))
    assert inside >= 30   # the rows were exercised inside the UAV-UAV fields, not only at zero
