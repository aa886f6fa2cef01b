"""The distributed law (flightstack.distributed) against the swarm-wide Eq. (69).

GIVEN one instant where every vehicle knows every other's exact state, the per-vehicle rows must
reproduce ``position_law`` (engineered split) row by row; the Jacobi sweep, iterated, must
converge to the same ``[H^-1 r]``.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.apf import apf_distances, apf_gradient_rates, apf_gradients, obstacles_array
from flightstack.distributed import exchange_row, jacobi_row, local_formation_terms
from flightstack.position_law import (
    FieldGradients,
    LeaderState,
    field_membership,
    position_law,
)
from flightstack.scenario import load_scenario
from flightstack.sim import build


@pytest.fixture(scope="module")
def paper_built():
    return build(load_scenario("paper"), duration_s=0.01)


def _swarm_instant(seed, spread):
    rng = np.random.default_rng(seed)
    p = rng.normal(0.0, spread, (4, 3)) + np.array([0.0, 0.0, 5.0])
    v = rng.normal(0.0, 1.0, (4, 3))
    p_t = rng.normal(0.0, spread, 3)
    v_t = rng.normal(0.0, 1.0, 3)
    a_t = rng.normal(0.0, 1.0, 3)
    p_o = obstacles_array(rng.normal(0.0, spread, 3), 2.2)
    d_hat = rng.normal(0.0, 1.0, (4, 3))
    return p, v, p_t, v_t, a_t, p_o, d_hat


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), spread=st.sampled_from([1.0, 3.0, 10.0]))
def test_rows_reproduce_swarm_law(paper_built, seed, spread):
    """GIVEN exact states of all vehicles at one instant (inside and outside the APF fields)
    WHEN each vehicle computes its row with the exchanged r of all others
    THEN u_i equals position_law's row i (1e-9 N: same operations, different summation order)."""
    _s0, cfg, _traj, _plant, apf, _fo, _to, pos, *_ = paper_built
    assert pos.local_apf
    # the paper's surface on e_X (Extension F's own-slot surface: tests/test_formation_slot.py)
    pos = pos._replace(slot_surface=False)
    p, v, p_t, v_t, a_t, p_o, d_hat = _swarm_instant(seed, spread)
    gF, gT, gO = apf_gradients(p, p_t, p_o, apf)
    dgF, dgT, dgO = apf_gradient_rates(p, v, p_t, v_t, p_o, np.zeros(3), apf)
    d_uav, d_lead, d_obs = apf_distances(p, p_t, p_o)
    in_any, in_obs = field_membership(d_uav, d_lead, d_obs, apf.delta_uav, apf.delta_leader,
                                      apf.delta_obs, np.zeros(4), np.zeros(4), pos.hysteresis)
    lead = LeaderState(p_t, v_t, a_t)
    ref = position_law(p, v, lead, cfg.h, cfg.H, cfg.Hinv, cfg.mass, cfg.g, d_hat,
                       FieldGradients(gF, gT, gO, dgF, dgT, dgO), in_any, in_obs, pos)
    terms = [local_formation_terms(i, p, v, lead, cfg.h, cfg.H,
                                   FieldGradients(gF[i], gT[i], gO[i], dgF[i], dgT[i], dgO[i]),
                                   in_any[i], in_obs[i], pos)
             for i in range(4)]
    r_all = np.array([t.r for t in terms])
    for i in range(4):
        x_i = exchange_row(i, terms[i].r, r_all, cfg.Hinv)
        u_i = -cfg.mass[i] * (x_i + terms[i].loc) - d_hat[i]
        u_i[2] += cfg.mass[i] * cfg.g
        np.testing.assert_allclose(u_i, ref.u_W[i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(terms[i].e_X, ref.e_X[i], atol=1e-12)
        assert terms[i].sigma == ref.sigma[i]


def test_jacobi_converges_to_inverse(paper_built):
    """GIVEN the paper's H (only UAV 1 hears the leader) and a fixed r
    WHEN every vehicle repeats its Jacobi sweep from neighbours' previous x
    THEN x converges to H^-1 r (to 1e-10 within 200 sweeps) and uses only rows H[i, j] != 0."""
    _s0, cfg, *_ = paper_built
    rng = np.random.default_rng(3)
    r = rng.normal(0.0, 1.0, (4, 3))
    x = np.zeros((4, 3))
    for _ in range(200):
        x = np.array([jacobi_row(i, r[i], x, cfg.H) for i in range(4)])
    np.testing.assert_allclose(x, cfg.Hinv @ r, atol=1e-10)
    # non-neighbour rows are never read: poison them
    for i in range(4):
        poisoned = x.copy()
        for j in range(4):
            if j != i and cfg.H[i, j] == 0.0:
                poisoned[j] = np.nan
        assert np.all(np.isfinite(jacobi_row(i, r[i], poisoned, cfg.H)))


def test_local_terms_ignore_non_neighbours(paper_built):
    """GIVEN vehicle i's view where non-neighbour rows are garbage
    THEN its formation term is unchanged (it truly uses in-neighbours only)."""
    _s0, cfg, _t, _p, apf, _fo, _to, pos, *_ = paper_built
    p, v, p_t, v_t, a_t, _p_o, _d = _swarm_instant(5, 10.0)
    z = np.zeros(3)
    for i in range(4):
        none = FieldGradients(z, z, z, z, z, z)
        lead = LeaderState(p_t, v_t, a_t)
        base = local_formation_terms(i, p, v, lead, cfg.h, cfg.H, none, 0.0, 0.0, pos)
        pp, vv = p.copy(), v.copy()
        for j in range(4):
            if j != i and cfg.H[i, j] == 0.0:
                pp[j] = 1e3
                vv[j] = -1e3
        other = local_formation_terms(i, pp, vv, lead, cfg.h, cfg.H, none, 0.0, 0.0, pos)
        np.testing.assert_array_equal(base.r, other.r)
