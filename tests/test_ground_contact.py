"""The SITL's ground plane as the accelerometer sees it (sitl/world.py).

A vehicle resting on the ground reads +g up (the ground's reaction), not free fall; a touchdown's
impulse is in the specific force of the step that absorbed it, so integrating the accelerometer
(what the KF's predict does) gives the velocity the plant really has.
"""

from __future__ import annotations

import numpy as np

from sitl.world import World


def _world(paper_scenario, ground=True):
    return World(paper_scenario, duration_s=3.0, noise=False, ground=ground)


def test_resting_on_the_ground_reads_plus_g(paper_scenario):
    """GIVEN the swarm on the ground plane, rotors stopped WHEN 0.5 s pass THEN every vehicle
    stays at z = 0 and its accelerometer reads (0, 0, +g) in FLU (level on the ground), and the
    recorded kinematic acceleration is zero."""
    w = _world(paper_scenario)
    n = w.n
    for _ in range(250):
        assert w.step(np.zeros((n, 4)))
    g = w.plant.g
    for s in w.samples():
        assert s.truth_p_W[2] == 0.0
        np.testing.assert_allclose(s.imu.f_B, [0.0, 0.0, g], atol=1e-9)
        np.testing.assert_allclose(s.truth_a_W, 0.0, atol=1e-9)


def test_touchdown_impulse_is_in_the_specific_force(paper_scenario):
    """GIVEN vehicle 0 dropped from 1 m, rotors stopped WHEN it falls, hits the ground and rests
    THEN the integral of its specific force minus gravity over the whole drop equals its velocity
    change (0 -> 0) within 1 % of the touchdown speed (about 4.4 m/s): no free fall is left in the
    estimate; without the ground plane the same integral is the free-fall speed (same tolerance:
    the rectangle rule against the plant's RK4 and the scenario's disturbance)."""
    for ground in (True, False):
        w = _world(paper_scenario, ground)
        p = w.state.p_W.copy()
        p[:, 2] = 1.0
        w.state = w.state._replace(p_W=p, v_W=np.zeros_like(p))
        dv = np.zeros(3)
        for _ in range(400):              # 0.8 s: touchdown at ~0.45 s
            s = w.samples()[0]
            dv += s.truth_a_W * w.dt
            assert w.step(np.zeros((w.n, 4)))
        if ground:
            assert w.state.p_W[0, 2] == 0.0 and np.all(w.state.v_W[0] == 0.0)
            assert abs(dv[2]) < 0.01 * 4.4
        else:
            assert abs(dv[2] - w.state.v_W[0, 2]) < 0.01 * 4.4 and w.state.v_W[0, 2] < -7.0
