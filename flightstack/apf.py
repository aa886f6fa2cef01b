"""Repulsive artificial potential field (APF), Eqs. (10)-(18) of Huang et al. 2020.

Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking control with collision
avoidance for quadrotor UAVs", J. Franklin Inst. (2020), doi:10.1016/j.jfranklin.2020.01.014,
Section 2.4. numpy only, kernel-compatible (``docs/architecture.md``): every function also runs
compiled by ``flightstack.accel.compile_modules(["flightstack.mathutil", "flightstack.apf"])``.

Symbol table (paper -> code)

=====================  =================================================================
X_i, X_t, X_o          ``p_W[i]`` (N, 3), ``p_t`` (3,), ``obs[m, :3]`` (M, 4)  world W (ENU), m
X_i-dot, X_t-dot, ...  ``v_W[i]``, ``v_t``, ``v_o``                    m/s
d_ij, d_it, d_io       ``params.d_uav``, ``params.d_leader``, ``params.d_obs``  danger radius, m
delta_ij, _it, _io     ``params.delta_uav``, ``.delta_leader``, ``.delta_obs``  sensing radius, m
kappa_ij, _it, _io     ``params.kappa_uav``, ``.kappa_leader``, ``.kappa_obs``  weights
(not in the paper)     ``obs[m, 3]``  radius of spherical obstacle m, m
K_F, K_T, K_O          the switching weights of Eq. (12): kappa inside the sensing radius, else 0
U_ij, U_it, U_io       :func:`apf_pair_potential`
g_in                   :func:`apf_g` (Eq. (15)); its derivative d g / d r: :func:`apf_g_prime`
grad_{X_i} U           ``grad_F + grad_T + grad_O`` from :func:`apf_gradients` (Eq. (16))
grad_{X_t} U           :func:`apf_gradient_leader` (Eq. (17))
grad_{X_o} U           :func:`apf_gradient_obstacle` (Eq. (18))
=====================  =================================================================

Obstacles. The paper has one moving sphere; here a scenario has any number M >= 0 of spheres,
passed as ``obs`` (M, 4): rows ``[x, y, z, radius]`` (world frame, m; a row may carry the
obstacle's velocity in columns 4:7, which only Extension P reads). Every field of Eq. (10)
sums over them: U_io is the sum of one term per obstacle, each using the distance to that
sphere's *surface*, ``s = ||X_i - X_o|| - r_o`` (measured to the centre, no UAV of the paper's
Section 5 ever enters the field: docs/equations.md). By the chain rule its gradient is
``grad_{X_i} U_io = K_O (X_i - X_o) g_io(s) s / ||X_i - X_o||``; Eq. (14) is the case r_o = 0.
K_O of Eq. (12) switches on ``s < delta_io``. Each U_io depends on X_i - X_o only, so Eq. (13),
``grad_{X_o} U_io = -grad_{X_i} U_io``, and hence Eqs. (18), (21) hold per obstacle. With
M = 1 every sum is the paper's single term (the same floating-point operations).

Pole at the danger radius. U = kappa (r^2 - delta^2)^2 / (r^2 - d^2)^2 has a pole at r = d. Every
formula here evaluates it at the clamped distance ``max(r, d + EPS_R_APF)``, ``EPS_R_APF = 1e-3 m``:
for r <= d + EPS_R_APF the potential is the (large, finite) value at d + EPS_R_APF (~6.9e6 kappa
for d = 1 m, delta = 2.5 m) and the gradient keeps the magnitude it has there while pointing along
X_i - X_n (pure repulsion, continuous at the clamp). Two coincident points (r < EPS_COINCIDENT_APF)
have no direction: their gradient is zero. Inside the clamp the returned gradient is therefore a
bounded repulsion, not the derivative of the (flat) clamped potential.
"""

from typing import NamedTuple

import numpy as np

#: Clamp of the distance fed to the pole of Eqs. (11), (15): r -> max(r, d + EPS_R_APF), m.
EPS_R_APF = 1e-3
#: Below this separation (m) two points count as coincident: their gradient has no direction.
EPS_COINCIDENT_APF = 1e-12


class APFParams(NamedTuple):
    """Danger radii d, sensing radii delta (m) and weights kappa (Eq. (12)).

    Section 5 of the paper: d = 1, delta = 2.5 for all three fields, kappa_ij = kappa_it = 6.5,
    kappa_io = 5.5 (see :func:`apf_params_paper`). Obstacle radii travel with the obstacles
    (``obs[:, 3]``).
    """

    d_uav: float
    delta_uav: float
    kappa_uav: float
    d_leader: float
    delta_leader: float
    kappa_leader: float
    d_obs: float
    delta_obs: float
    kappa_obs: float


def apf_params_paper():
    """The APF parameters of Section 5 (d = 1 m, delta = 2.5 m, kappa 6.5 / 6.5 / 5.5)."""
    return APFParams(1.0, 2.5, 6.5, 1.0, 2.5, 6.5, 1.0, 2.5, 5.5)


def obstacles_array(p_o, r_o):
    """``obs`` (1, 4) for one sphere of centre ``p_o`` (3,) and radius ``r_o`` (the paper's)."""
    obs = np.zeros((1, 4))
    obs[0, 0] = p_o[0]
    obs[0, 1] = p_o[1]
    obs[0, 2] = p_o[2]
    obs[0, 3] = r_o
    return obs


def apf_g(r, d, delta):
    """Eq. (15): g(r) = 4 (delta^2 - d^2)(r^2 - delta^2) / (r^2 - d^2)^3.

    ``r`` is a distance (m). With it, Eq. (14) reads grad_{X_i} U_in = kappa (X_i - X_n) g(r).
    r is clamped at d + EPS_R_APF, which keeps the pole at r = d finite (module docstring).
    """
    rc = max(r, d + EPS_R_APF)
    u = rc * rc
    # g(r) = 4 (delta^2 - d^2)(r^2 - delta^2) / (r^2 - d^2)^3          (15)
    return 4.0 * (delta * delta - d * d) * (u - delta * delta) / (u - d * d) ** 3


def apf_g_prime(r, d, delta):
    """d g / d r of Eq. (15): 8 (delta^2 - d^2) r (3 delta^2 - d^2 - 2 r^2) / (r^2 - d^2)^4.

    Unclamped formula evaluated at the clamped distance max(r, d + EPS_R_APF); callers that need the
    derivative of the clamped field (zero inside the clamp) handle that case themselves.
    """
    rc = max(r, d + EPS_R_APF)
    u = rc * rc
    # dg/dr = 2 r dg/du,  dg/du = 4 (delta^2 - d^2)(3 delta^2 - d^2 - 2 u) / (u - d^2)^4
    return 8.0 * (delta * delta - d * d) * rc * (3.0 * delta * delta - d * d - 2.0 * u) / (
        u - d * d
    ) ** 4


def apf_pair_potential(r, d, delta, kappa):
    """Eqs. (11)-(12): K U_in = kappa (r^2 - delta^2)^2 / (r^2 - d^2)^2 for r < delta, else 0.

    ``r`` is the distance (m) between the two bodies (to the surface for the obstacle). For
    r <= d + EPS_R_APF the value at d + EPS_R_APF is returned: large and finite, never inf/NaN.
    """
    if r >= delta:
        # K = 0 for ||X_i - X_n|| >= delta_in                          (12)
        return 0.0
    rc = max(r, d + EPS_R_APF)
    u = rc * rc
    # U_in = (||X_i - X_n||^2 - delta^2)^2 / (||X_i - X_n||^2 - d^2)^2,  K = kappa   (11), (12)
    return kappa * (u - delta * delta) ** 2 / (u - d * d) ** 2


def apf_pair_gradient(e_W, r_off, d, delta, kappa):
    """Eqs. (12), (14): grad_{X_i} (K U_in) for e_W = X_i - X_n, distance s = ||e_W|| - r_off.

    ``r_off`` = 0 for a UAV or the leader, the obstacle radius for the obstacle (surface distance):
    grad = K e_W g(s) s / ||e_W||, i.e. K (X_i - X_n) g(||X_i - X_n||) when r_off = 0 (Eq. (14)).
    Inside the clamp (s <= d + EPS_R_APF) the magnitude stays at its clamp value.
    Returns a new (3,) array; zero outside the sensing radius or for coincident points.
    """
    out = np.zeros(3)
    r = np.sqrt(e_W[0] * e_W[0] + e_W[1] * e_W[1] + e_W[2] * e_W[2])
    s = r - r_off
    if s >= delta or r < EPS_COINCIDENT_APF:
        # K = 0 outside the sensing radius                              (12)
        return out
    sc = max(s, d + EPS_R_APF)
    # grad_{X_i} U_in = kappa (X_i - X_n) g(s) s / ||X_i - X_n||        (14), chain rule for s
    psi = kappa * apf_g(sc, d, delta) * sc / r
    out[0] = e_W[0] * psi
    out[1] = e_W[1] * psi
    out[2] = e_W[2] * psi
    return out


def apf_pair_gradient_tuple(e0, e1, e2, r_off, d, delta, kappa):
    """:func:`apf_pair_gradient` on the components of ``e_W``: a 3-tuple, no array.

    Hot-loop twin of the array form (Eqs. (12), (14)), kept because a vehicle's position step
    evaluates it for every other vehicle, and a (3,) array per pair (allocated even when the
    pair is out of range) made the 64-vehicle ``sim`` O(N^2) in allocations (docs/performance.md);
    the same operations in the same order, equal to the array form (tests/test_kernel_forms.py).
    """
    r = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    s = r - r_off
    if s >= delta or r < EPS_COINCIDENT_APF:
        # K = 0 outside the sensing radius                              (12)
        return 0.0, 0.0, 0.0
    sc = max(s, d + EPS_R_APF)
    # grad_{X_i} U_in = kappa (X_i - X_n) g(s) s / ||X_i - X_n||        (14), chain rule for s
    psi = kappa * apf_g(sc, d, delta) * sc / r
    return e0 * psi, e1 * psi, e2 * psi


def apf_pair_gradient_rate(e_W, e_dot_W, r_off, d, delta, kappa):
    """d/dt of :func:`apf_pair_gradient` along e_W(t) with rate e_dot_W (Hessian times e_dot_W).

    With grad = kappa e psi(r), psi(r) = m(s) / r, m(s) = s g(s), s = r - r_off:
    d/dt grad = kappa [e_dot psi + e psi'(r) r_dot], r_dot = e . e_dot / r,
    psi' = m'(s) / r - m / r^2, m'(s) = g(s) + s g'(s) (0 inside the clamp, where m is constant).
    Zero outside the sensing radius (the rate jumps there: the Hessian of U is discontinuous at
    s = delta although U and its gradient are continuous).
    """
    out = np.zeros(3)
    r = np.sqrt(e_W[0] * e_W[0] + e_W[1] * e_W[1] + e_W[2] * e_W[2])
    s = r - r_off
    if s >= delta or r < EPS_COINCIDENT_APF:
        return out
    sc = max(s, d + EPS_R_APF)
    # m(s) = s g(s)
    m = sc * apf_g(sc, d, delta)
    # m'(s) = g(s) + s g'(s), zero where the distance is clamped
    dm = 0.0
    if s > d + EPS_R_APF:
        dm = apf_g(s, d, delta) + s * apf_g_prime(s, d, delta)
    psi = m / r
    dpsi = dm / r - m / (r * r)
    # r_dot = (e . e_dot) / ||e||
    r_dot = (e_W[0] * e_dot_W[0] + e_W[1] * e_dot_W[1] + e_W[2] * e_dot_W[2]) / r
    # d/dt [kappa e psi(r)] = kappa [e_dot psi + e psi'(r) r_dot]
    for k in range(3):
        out[k] = kappa * (e_dot_W[k] * psi + e_W[k] * dpsi * r_dot)
    return out


def apf_pair_gradient_rate_tuple(e0, e1, e2, ed0, ed1, ed2, r_off, d, delta, kappa):
    """:func:`apf_pair_gradient_rate` on the components of ``e_W`` and ``e_dot_W``: a 3-tuple.

    Hot-loop twin of the array form, kept for the reason :func:`apf_pair_gradient_tuple` is
    (one evaluation per pair of a vehicle's position step, no array allocated); the same
    operations in the same order, equal to the array form (tests/test_kernel_forms.py).
    """
    r = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    s = r - r_off
    if s >= delta or r < EPS_COINCIDENT_APF:
        return 0.0, 0.0, 0.0
    sc = max(s, d + EPS_R_APF)
    # m(s) = s g(s)
    m = sc * apf_g(sc, d, delta)
    # m'(s) = g(s) + s g'(s), zero where the distance is clamped
    dm = 0.0
    if s > d + EPS_R_APF:
        dm = apf_g(s, d, delta) + s * apf_g_prime(s, d, delta)
    psi = m / r
    dpsi = dm / r - m / (r * r)
    # r_dot = (e . e_dot) / ||e||
    r_dot = (e0 * ed0 + e1 * ed1 + e2 * ed2) / r
    # d/dt [kappa e psi(r)] = kappa [e_dot psi + e psi'(r) r_dot]
    return (kappa * (ed0 * psi + e0 * dpsi * r_dot), kappa * (ed1 * psi + e1 * dpsi * r_dot),
            kappa * (ed2 * psi + e2 * dpsi * r_dot))


def apf_distances(p_W, p_t, obs):
    """Distances the fields of Eq. (11) use: UAV-UAV (N, N), UAV-leader (N,), UAV-obstacle (N,).

    The obstacle distance of UAV i is the smallest surface distance ``||X_i - X_o|| - r_o``
    over the obstacles ``obs`` (M, 4) (negative inside a sphere; +inf when M = 0). Diagonal of
    the UAV-UAV matrix is 0.
    """
    n = p_W.shape[0]
    d_uav = np.zeros((n, n))
    d_leader = np.zeros(n)
    d_obs_surface = np.full(n, np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            dx = p_W[i, 0] - p_W[j, 0]
            dy = p_W[i, 1] - p_W[j, 1]
            dz = p_W[i, 2] - p_W[j, 2]
            # ||X_i - X_j||
            rij = np.sqrt(dx * dx + dy * dy + dz * dz)
            d_uav[i, j] = rij
            d_uav[j, i] = rij
        dx = p_W[i, 0] - p_t[0]
        dy = p_W[i, 1] - p_t[1]
        dz = p_W[i, 2] - p_t[2]
        # ||X_i - X_t||
        d_leader[i] = np.sqrt(dx * dx + dy * dy + dz * dz)
        for m in range(obs.shape[0]):
            dx = p_W[i, 0] - obs[m, 0]
            dy = p_W[i, 1] - obs[m, 1]
            dz = p_W[i, 2] - obs[m, 2]
            # s_i = min_o ||X_i - X_o|| - r_o
            s_im = np.sqrt(dx * dx + dy * dy + dz * dz) - obs[m, 3]
            if s_im < d_obs_surface[i]:
                d_obs_surface[i] = s_im
    return d_uav, d_leader, d_obs_surface


def obstacle_surface_distances(p_W, obs):
    """Surface distance of every UAV to every obstacle, (N, M): ``||X_i - X_o|| - r_o``."""
    n = p_W.shape[0]
    out = np.zeros((n, obs.shape[0]))
    for i in range(n):
        for m in range(obs.shape[0]):
            dx = p_W[i, 0] - obs[m, 0]
            dy = p_W[i, 1] - obs[m, 1]
            dz = p_W[i, 2] - obs[m, 2]
            out[i, m] = np.sqrt(dx * dx + dy * dy + dz * dz) - obs[m, 3]
    return out


def apf_potential(p_W, p_t, obs, params):
    """Eq. (10): U = sum_{i<j} K_F U_ij + sum_i K_T U_it + sum_i K_O U_io (weights Eq. (12)).

    U_io sums one term per obstacle of ``obs`` (M, 4), each on the surface distance
    ||X_i - X_o|| - r_o. Returns a float (dimensionless).
    """
    d_uav, d_leader, _d_min = apf_distances(p_W, p_t, obs)
    d_obs_surface = obstacle_surface_distances(p_W, obs)
    n = p_W.shape[0]
    u_total = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            # sum_{i<j} K_F U_ij                                        (10)
            u_total += apf_pair_potential(
                d_uav[i, j], params.d_uav, params.delta_uav, params.kappa_uav
            )
        # + sum_i K_T U_it                                              (10)
        u_total += apf_pair_potential(
            d_leader[i], params.d_leader, params.delta_leader, params.kappa_leader
        )
        for m in range(obs.shape[0]):
            # + sum_i K_O U_io                                          (10)
            u_total += apf_pair_potential(
                d_obs_surface[i, m], params.d_obs, params.delta_obs, params.kappa_obs
            )
    return u_total


def apf_gradients(p_W, p_t, obs, params):
    """Eq. (16): the three weighted parts of grad_{X_i} U, each (N, 3).

    grad_F[i] = sum_{j != i} K_F (X_i - X_j) g_ij,  grad_T[i] = K_T (X_i - X_t) g_it,
    grad_O[i] = sum_o K_O (X_i - X_o) g_io(s) s / ||X_i - X_o|| (surface distance s to each
    obstacle of ``obs`` (M, 4)), and
    grad_{X_i} U = grad_F[i] + grad_T[i] + grad_O[i]. Each pair is evaluated once and enters
    rows i and j with opposite signs (Eq. (13)), so sum_i grad_F = 0 (Eq. (20)).
    """
    n = p_W.shape[0]
    grad_f = np.zeros((n, 3))
    grad_t = np.zeros((n, 3))
    grad_o = np.zeros((n, 3))
    for i in range(n):
        for j in range(i + 1, n):
            # K_F (X_i - X_j) g_ij(||X_i - X_j||)                       (14), (16)
            g0, g1, g2 = apf_pair_gradient_tuple(
                p_W[i, 0] - p_W[j, 0], p_W[i, 1] - p_W[j, 1], p_W[i, 2] - p_W[j, 2], 0.0,
                params.d_uav, params.delta_uav, params.kappa_uav)
            grad_f[i, 0] += g0
            grad_f[i, 1] += g1
            grad_f[i, 2] += g2
            # grad_{X_j} U_ij = -grad_{X_i} U_ij                    (13)
            grad_f[j, 0] -= g0
            grad_f[j, 1] -= g1
            grad_f[j, 2] -= g2
        # K_T (X_i - X_t) g_it(||X_i - X_t||)                           (16)
        g0, g1, g2 = apf_pair_gradient_tuple(
            p_W[i, 0] - p_t[0], p_W[i, 1] - p_t[1], p_W[i, 2] - p_t[2], 0.0, params.d_leader,
            params.delta_leader, params.kappa_leader)
        grad_t[i, 0] = g0
        grad_t[i, 1] = g1
        grad_t[i, 2] = g2
        for m in range(obs.shape[0]):
            # sum_o K_O (X_i - X_o) g_io(s) s / ||X_i - X_o||, s = ||X_i - X_o|| - r_o  (16)
            g0, g1, g2 = apf_pair_gradient_tuple(
                p_W[i, 0] - obs[m, 0], p_W[i, 1] - obs[m, 1], p_W[i, 2] - obs[m, 2],
                obs[m, 3], params.d_obs, params.delta_obs, params.kappa_obs)
            grad_o[i, 0] += g0
            grad_o[i, 1] += g1
            grad_o[i, 2] += g2
    return grad_f, grad_t, grad_o


def apf_gradient_leader(p_W, p_t, obs, params):
    """Eq. (17): grad_{X_t} U = -sum_i K_T (X_i - X_t) g_it, a (3,) array."""
    grad_f, grad_t, grad_o = apf_gradients(p_W, p_t, obs, params)
    out = np.zeros(3)
    for i in range(grad_t.shape[0]):
        for k in range(3):
            # grad_{X_t} U = -sum_i K_T (X_i - X_t) g_it                (17)
            out[k] -= grad_t[i, k]
    return out


def apf_gradient_obstacle(p_W, p_t, obs, params):
    """Eq. (18): grad_{X_o} U = -sum_i K_O (X_i - X_o) g_io(s_i) s_i / ||X_i - X_o||, (3,).

    Summed over the obstacles of ``obs``: the gradient with respect to a common translation of
    all of them (for M = 1, the paper's single obstacle).
    """
    grad_f, grad_t, grad_o = apf_gradients(p_W, p_t, obs, params)
    out = np.zeros(3)
    for i in range(grad_o.shape[0]):
        for k in range(3):
            # grad_{X_o} U = -sum_i grad_{X_i} U_io                     (18)
            out[k] -= grad_o[i, k]
    return out


def apf_gradient_rates(p_W, v_W, p_t, v_t, obs, v_o, params):
    """Exact time derivatives (dgrad_F, dgrad_T, dgrad_O), each (N, 3), of Eq. (16)'s three parts.

    Along the motion X_i' = v_W[i], X_t' = v_t, every obstacle of ``obs`` (M, 4) moving at
    ``v_o`` (3,) (the vehicles take them as momentarily still: v_o = 0): each pair's Hessian
    times the relative velocity (:func:`apf_pair_gradient_rate`), each obstacle in its
    surface-distance form.
    Used for the P-dot term of Eq. (44). The weights K of Eq. (12) are piecewise constant, so the
    rate is the one-sided derivative inside the sensing radius and zero outside it.
    """
    n = p_W.shape[0]
    dgrad_f = np.zeros((n, 3))
    dgrad_t = np.zeros((n, 3))
    dgrad_o = np.zeros((n, 3))
    for i in range(n):
        for j in range(i + 1, n):
            # d/dt [K_F (X_i - X_j) g_ij]
            r0, r1, r2 = apf_pair_gradient_rate_tuple(
                p_W[i, 0] - p_W[j, 0], p_W[i, 1] - p_W[j, 1], p_W[i, 2] - p_W[j, 2],
                v_W[i, 0] - v_W[j, 0], v_W[i, 1] - v_W[j, 1], v_W[i, 2] - v_W[j, 2], 0.0,
                params.d_uav, params.delta_uav, params.kappa_uav)
            dgrad_f[i, 0] += r0
            dgrad_f[i, 1] += r1
            dgrad_f[i, 2] += r2
            # d/dt grad_{X_j} U_ij = -d/dt grad_{X_i} U_ij          (13)
            dgrad_f[j, 0] -= r0
            dgrad_f[j, 1] -= r1
            dgrad_f[j, 2] -= r2
        # d/dt [K_T (X_i - X_t) g_it]
        r0, r1, r2 = apf_pair_gradient_rate_tuple(
            p_W[i, 0] - p_t[0], p_W[i, 1] - p_t[1], p_W[i, 2] - p_t[2], v_W[i, 0] - v_t[0],
            v_W[i, 1] - v_t[1], v_W[i, 2] - v_t[2], 0.0, params.d_leader,
            params.delta_leader, params.kappa_leader)
        dgrad_t[i, 0] = r0
        dgrad_t[i, 1] = r1
        dgrad_t[i, 2] = r2
        for m in range(obs.shape[0]):
            # d/dt sum_o [K_O (X_i - X_o) g_io(s) s / ||X_i - X_o||]
            r0, r1, r2 = apf_pair_gradient_rate_tuple(
                p_W[i, 0] - obs[m, 0], p_W[i, 1] - obs[m, 1], p_W[i, 2] - obs[m, 2],
                v_W[i, 0] - v_o[0], v_W[i, 1] - v_o[1], v_W[i, 2] - v_o[2], obs[m, 3],
                params.d_obs, params.delta_obs, params.kappa_obs)
            dgrad_o[i, 0] += r0
            dgrad_o[i, 1] += r1
            dgrad_o[i, 2] += r2
    return dgrad_f, dgrad_t, dgrad_o


# --- one vehicle's row, in O(N) -------------------------------------------------------------
# A vehicle's position step (distributed.vehicle_position_step) needs only its own row of the
# fields above; computing every row costs O(N^2) per vehicle, O(N^3) per swarm step. These
# add the same pair terms in the same order as the swarm functions do into row i (pairs
# (j, i) with j < i subtracted, then (i, j) with j > i added), so they equal those rows bit for
# bit (tests/test_apf.py).

def apf_gradients_row(i, p_W, p_t, obs, params):  # noqa: N803 - frame suffix
    """Row ``i`` of :func:`apf_gradients` (Eq. (16)): ``(grad_F[i], grad_T[i], grad_O[i])``."""
    f0, f1, f2, t0, t1, t2, o0, o1, o2 = apf_gradients_row_tuple(i, p_W, p_t, obs, params)
    return np.array([f0, f1, f2]), np.array([t0, t1, t2]), np.array([o0, o1, o2])


def apf_gradients_row_tuple(i, p_W, p_t, obs, params):  # noqa: N803 - frame suffix
    """:func:`apf_gradients_row` as a flat 9-tuple ``(grad_F[i], grad_T[i], grad_O[i])``.

    Hot-loop twin of the array form, kept because the position step
    (:func:`flightstack.distributed.vehicle_position_step`) reads the row once per vehicle and
    step and the three (3,) arrays cost an allocation each and their reference counts in every
    function they pass through (docs/performance.md); the same pair terms added in the same
    order from the same +0.0 (tests/test_kernel_forms.py).
    """
    n = p_W.shape[0]
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    for j in range(n):
        if j == i:
            continue
        a, b = (j, i) if j < i else (i, j)
        # K_F (X_a - X_b) g_ab, pair (a, b) = (min, max) of (i, j)            (14), (16)
        g0, g1, g2 = apf_pair_gradient_tuple(
            p_W[a, 0] - p_W[b, 0], p_W[a, 1] - p_W[b, 1], p_W[a, 2] - p_W[b, 2], 0.0,
            params.d_uav, params.delta_uav, params.kappa_uav)
        # grad_{X_b} U_ab = -grad_{X_a} U_ab                                     (13)
        if j < i:
            f0 -= g0
            f1 -= g1
            f2 -= g2
        else:
            f0 += g0
            f1 += g1
            f2 += g2
    # K_T (X_i - X_t) g_it(||X_i - X_t||)                                       (16)
    t0, t1, t2 = apf_pair_gradient_tuple(
        p_W[i, 0] - p_t[0], p_W[i, 1] - p_t[1], p_W[i, 2] - p_t[2], 0.0, params.d_leader,
        params.delta_leader, params.kappa_leader)
    o0 = 0.0
    o1 = 0.0
    o2 = 0.0
    for m in range(obs.shape[0]):
        # sum_o K_O (X_i - X_o) g_io(s) s / ||X_i - X_o||                       (16)
        g0, g1, g2 = apf_pair_gradient_tuple(
            p_W[i, 0] - obs[m, 0], p_W[i, 1] - obs[m, 1], p_W[i, 2] - obs[m, 2], obs[m, 3],
            params.d_obs, params.delta_obs, params.kappa_obs)
        o0 += g0
        o1 += g1
        o2 += g2
    return f0, f1, f2, t0, t1, t2, o0, o1, o2


def apf_gradient_rates_row(i, p_W, v_W, p_t, v_t, obs, v_o, params):  # noqa: N803
    """Row ``i`` of :func:`apf_gradient_rates`: ``(dgrad_F[i], dgrad_T[i], dgrad_O[i])``."""
    f0, f1, f2, t0, t1, t2, o0, o1, o2 = apf_gradient_rates_row_tuple(i, p_W, v_W, p_t, v_t,
                                                                      obs, v_o, params)
    return np.array([f0, f1, f2]), np.array([t0, t1, t2]), np.array([o0, o1, o2])


def apf_gradient_rates_row_tuple(i, p_W, v_W, p_t, v_t, obs, v_o, params):  # noqa: N803
    """:func:`apf_gradient_rates_row` as a flat 9-tuple; ``v_o`` may be a 3-tuple.

    Hot-loop twin of the array form, kept for the reason of :func:`apf_gradients_row_tuple`
    (the position step's own row, once per vehicle and step); the same pair terms added in the
    same order from the same +0.0 (tests/test_kernel_forms.py).
    """
    n = p_W.shape[0]
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    for j in range(n):
        if j == i:
            continue
        a, b = (j, i) if j < i else (i, j)
        # d/dt [K_F (X_a - X_b) g_ab]
        r0, r1, r2 = apf_pair_gradient_rate_tuple(
            p_W[a, 0] - p_W[b, 0], p_W[a, 1] - p_W[b, 1], p_W[a, 2] - p_W[b, 2],
            v_W[a, 0] - v_W[b, 0], v_W[a, 1] - v_W[b, 1], v_W[a, 2] - v_W[b, 2], 0.0,
            params.d_uav, params.delta_uav, params.kappa_uav)
        # d/dt grad_{X_b} U_ab = -d/dt grad_{X_a} U_ab                           (13)
        if j < i:
            f0 -= r0
            f1 -= r1
            f2 -= r2
        else:
            f0 += r0
            f1 += r1
            f2 += r2
    # d/dt [K_T (X_i - X_t) g_it]
    t0, t1, t2 = apf_pair_gradient_rate_tuple(
        p_W[i, 0] - p_t[0], p_W[i, 1] - p_t[1], p_W[i, 2] - p_t[2], v_W[i, 0] - v_t[0],
        v_W[i, 1] - v_t[1], v_W[i, 2] - v_t[2], 0.0, params.d_leader, params.delta_leader,
        params.kappa_leader)
    o0 = 0.0
    o1 = 0.0
    o2 = 0.0
    for m in range(obs.shape[0]):
        # d/dt sum_o [K_O (X_i - X_o) g_io(s) s / ||X_i - X_o||]
        r0, r1, r2 = apf_pair_gradient_rate_tuple(
            p_W[i, 0] - obs[m, 0], p_W[i, 1] - obs[m, 1], p_W[i, 2] - obs[m, 2],
            v_W[i, 0] - v_o[0], v_W[i, 1] - v_o[1], v_W[i, 2] - v_o[2], obs[m, 3],
            params.d_obs, params.delta_obs, params.kappa_obs)
        o0 += r0
        o1 += r1
        o2 += r2
    return f0, f1, f2, t0, t1, t2, o0, o1, o2


def apf_distances_row(i, p_W, p_t, obs):  # noqa: N803
    """Row ``i`` of :func:`apf_distances`: ``(d_uav[i] (N,), d_leader[i], d_obs[i])``."""
    n = p_W.shape[0]
    d_uav = np.zeros(n)
    for j in range(n):
        if j == i:
            continue
        a, b = (j, i) if j < i else (i, j)
        dx = p_W[a, 0] - p_W[b, 0]
        dy = p_W[a, 1] - p_W[b, 1]
        dz = p_W[a, 2] - p_W[b, 2]
        # ||X_i - X_j||
        d_uav[j] = np.sqrt(dx * dx + dy * dy + dz * dz)
    dx = p_W[i, 0] - p_t[0]
    dy = p_W[i, 1] - p_t[1]
    dz = p_W[i, 2] - p_t[2]
    # ||X_i - X_t||
    d_leader = np.sqrt(dx * dx + dy * dy + dz * dz)
    d_obs = np.inf
    for m in range(obs.shape[0]):
        dx = p_W[i, 0] - obs[m, 0]
        dy = p_W[i, 1] - obs[m, 1]
        dz = p_W[i, 2] - obs[m, 2]
        # s_i = min_o ||X_i - X_o|| - r_o
        s_im = np.sqrt(dx * dx + dy * dy + dz * dz) - obs[m, 3]
        if s_im < d_obs:
            d_obs = s_im
    return d_uav, d_leader, d_obs
