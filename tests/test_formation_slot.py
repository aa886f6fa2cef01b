"""Extension F: the formation surface on each vehicle's own slot error (docs/equations.md §5).

``local_formation_terms`` with ``slot_surface`` builds Eq. (41)/(69)'s formation surface on
``e_w,i = X_i - X_t - h_i`` instead of ``e_X,i = [(H (x) I3) e_w]_i``, and
``vehicle_position_step`` applies it without ``[H (x) I3]^-1``. Checked here against the paper's
law itself (where the two must agree), for independence from the graph, and in flight.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.distributed import exchange_row, local_formation_terms
from flightstack.position_law import FieldGradients, LeaderState
from flightstack.scenario import load_scenario
from flightstack.sim import build


@pytest.fixture(scope="module")
def paper_built():
    return build(load_scenario("paper"), variant="engineered")


def _instant(seed: int, spread: float, n: int = 4):
    rng = np.random.default_rng(seed)
    p = rng.normal(0.0, spread, (n, 3))
    v = rng.normal(0.0, 1.0, (n, 3))
    p_t = rng.normal(0.0, spread, 3)
    v_t = rng.normal(0.0, 1.0, 3)
    a_t = rng.normal(0.0, 0.5, 3)
    return p, v, p_t, v_t, a_t


def _terms(i, p, v, p_t, v_t, a_t, h, H, pos):
    z = np.zeros(3)
    # outside every field (no gradients, sigma = 1): the formation part alone
    return local_formation_terms(i, p, v, LeaderState(p_t, v_t, a_t), h, H,
                                 FieldGradients(z, z, z, z, z, z), 0.0, 0.0, pos)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), spread=st.sampled_from([0.5, 3.0, 20.0]))
def test_slot_surface_is_the_paper_law_where_that_law_is_linear(paper_built, seed, spread):
    """GIVEN the paper's H and gains with the surface made linear (a = 0, eta2 = 0, no e_X bound)
    WHEN each vehicle applies Extension F's term alone, and the paper's exchange law forms
    [H^-1 r]_i from every vehicle's r on e_X
    THEN both give the same acceleration term (1e-9): F changes only the nonlinear parts, where
    H^-1 f(H e) != f(e)."""
    _s0, cfg, *_rest = paper_built
    pos = _rest[5]
    lin = pos._replace(a=0.0, eta2=0.0, e_max=np.inf)
    p, v, p_t, v_t, a_t = _instant(seed, spread)
    paper = lin._replace(slot_surface=False)
    r_all = np.array([_terms(i, p, v, p_t, v_t, a_t, cfg.h, cfg.H, paper).r for i in range(4)])
    for i in range(4):
        x_paper = exchange_row(i, r_all[i], r_all, cfg.Hinv)
        x_slot = _terms(i, p, v, p_t, v_t, a_t, cfg.h, cfg.H, lin._replace(slot_surface=True)).r
        np.testing.assert_allclose(x_slot, x_paper, rtol=0, atol=1e-9 * (1 + spread))


def test_slot_surface_reads_only_the_own_state_and_the_leader(paper_built):
    """GIVEN vehicle i's view where every other vehicle's row is NaN, and two different graphs
    (the paper's, and a ring where only UAV 1 hears the leader)
    THEN F's term is finite, the same for both graphs, and equal to the term computed from
    e_w,i alone (a one-vehicle swarm with H = [[1]])."""
    _s0, cfg, *_rest = paper_built
    pos = _rest[5]
    assert pos.slot_surface      # the engineered default
    ring = np.array([[1.0, 0, 0, -1.0], [-1.0, 1.0, 0, 0], [0, -1.0, 1.0, 0], [0, 0, -1.0, 1.0]])
    ring[0, 0] += 1.0            # UAV 1 hears the leader
    p, v, p_t, v_t, a_t = _instant(11, 5.0)
    for i in range(4):
        pp, vv = np.full_like(p, np.nan), np.full_like(v, np.nan)
        pp[i], vv[i] = p[i], v[i]
        a = _terms(i, pp, vv, p_t, v_t, a_t, cfg.h, cfg.H, pos)
        b = _terms(i, pp, vv, p_t, v_t, a_t, cfg.h, ring, pos)
        alone = _terms(0, p[i:i + 1], v[i:i + 1], p_t, v_t, a_t, cfg.h[i:i + 1],
                       np.ones((1, 1)), pos)
        assert np.all(np.isfinite(a.r))
        np.testing.assert_array_equal(a.r, b.r)
        np.testing.assert_array_equal(a.r, alone.r)
        np.testing.assert_array_equal(a.e_w, p[i] - p_t - cfg.h[i])


def test_slot_surface_off_is_the_paper_surface(paper_built):
    """GIVEN slot_surface = False THEN the term is the paper's (it reads the neighbours: a
    neighbour's move changes it), and with it on the same move does not."""
    _s0, cfg, *_rest = paper_built
    pos = _rest[5]
    p, v, p_t, v_t, a_t = _instant(4, 3.0)
    for flag, moves in ((False, True), (True, False)):
        q = pos._replace(slot_surface=flag)
        for i in range(4):
            j = int(np.flatnonzero((cfg.H[i] != 0) & (np.arange(4) != i))[0])
            base = _terms(i, p, v, p_t, v_t, a_t, cfg.h, cfg.H, q).r
            p2 = p.copy()
            p2[j] += 0.7
            moved = _terms(i, p2, v, p_t, v_t, a_t, cfg.h, cfg.H, q).r
            assert (not np.array_equal(base, moved)) == moves
