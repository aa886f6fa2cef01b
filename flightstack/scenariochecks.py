"""The cross-checks of a scenario: what no single key's range can say.

Physical vehicles, timing ratios, a topology the leader reaches (``H = L + B`` nonsingular),
sensing beyond danger radii, the paper's Assumption 2 at the start and a feasible formation,
obstacle speeds within ``chi`` (Eq. (38)), finite expressions. Each raises
:class:`~flightstack.errors.ConfigError` naming the file, the key, the value and the reason;
:func:`flightstack.scenario.load_scenario` runs them on the parsed sections.
"""

from __future__ import annotations

import numpy as np

from flightstack.errors import ConfigError
from flightstack.expr import Expr
from flightstack.sections import (
    Apf,
    EngineeredParams,
    Leader,
    Obstacle,
    Timing,
    Topology,
    Vehicles,
)

#: Physical ranges of [vehicles] (sub-100 g micro quadrotors to heavy-lift multirotors).
MASS_RANGE_KG = (0.01, 1000.0)
INERTIA_RANGE_KGM2 = (1e-6, 1000.0)

#: Least ratio of the thrust the controller may command (the rotors' 4 kf omega_max^2, times
#: engineered.thrust_max_frac in the engineered variant) to a vehicle's weight.
MIN_THRUST_TO_WEIGHT = 1.5


def check_vehicles(file: str, vehicles: Vehicles, airframe, g: float, variant: str,
                   thrust_max_frac: float) -> None:
    """Refuse masses and inertias outside their physical ranges, and a vehicle whose hover
    thrust is not well within what its rotors give (:data:`MIN_THRUST_TO_WEIGHT`)."""
    masses = np.asarray(vehicles.mass_kg, dtype=float)
    for key, arr, (lo, hi), unit in (("mass_kg", masses, MASS_RANGE_KG, "kg"),
                                     ("inertia_kgm2", np.asarray(vehicles.inertia_kgm2, float),
                                      INERTIA_RANGE_KGM2, "kg m^2")):
        for i, x in enumerate(arr):
            if not lo <= x <= hi:
                raise ConfigError(file, f"vehicles.{key}[{i}]", float(x),
                                  f"outside the physical range [{lo:g}, {hi:g}] {unit}")
    cap = (thrust_max_frac if variant == "engineered" else 1.0) * airframe.thrust_max
    for i, m in enumerate(masses):
        ratio = cap / (m * g)
        if not ratio >= MIN_THRUST_TO_WEIGHT:
            m_max = cap / (MIN_THRUST_TO_WEIGHT * g)
            raise ConfigError(file, f"vehicles.mass_kg[{i}]", float(m),
                              f"cannot fly: thrust-to-weight {ratio:.3g} < "
                              f"{MIN_THRUST_TO_WEIGHT:g} (thrust limit {cap:.4g} N = "
                              f"{thrust_max_frac if variant == 'engineered' else 1.0:g} x 4 kf "
                              f"omega_max^2 of {airframe.source}; weight {m * g:.4g} N); at "
                              f"most {m_max:.3g} kg")


def _integer_ratio(num: float, den: float) -> int | None:
    """``num / den`` when it is an integer >= 1 (to 1e-9 relative), else ``None``."""
    r = num / den
    k = round(r)
    if k >= 1 and abs(r - k) <= 1e-9 * max(1.0, r):
        return int(k)
    return None


def check_timing(file: str, timing: Timing) -> Timing:
    """Raise ConfigError unless dt_plant_s divides dt_control_s and dt_log_s is a multiple."""
    sub = _integer_ratio(timing.dt_control_s, timing.dt_plant_s)
    if sub is None:
        raise ConfigError(file, "timing.dt_plant_s", timing.dt_plant_s,
                          f"must divide timing.dt_control_s = {timing.dt_control_s:g} "
                          "an integer number of times")
    every = _integer_ratio(timing.dt_log_s, timing.dt_control_s)
    if every is None:
        raise ConfigError(file, "timing.dt_log_s", timing.dt_log_s,
                          f"must be an integer multiple of timing.dt_control_s = "
                          f"{timing.dt_control_s:g}")
    assert (sub, every) == (timing.plant_substeps, timing.log_every)
    return timing


def check_topology(file: str, topo: Topology) -> None:
    """Raise ConfigError unless the diagonal is 0 and every UAV is reachable from the leader.

    Reachability (a spanning tree rooted at the leader) is what makes ``H = L + B`` of
    Eq. (40) nonsingular.
    """
    adj = topo.adjacency
    if adj.shape[0] != adj.shape[1]:  # pragma: no cover - the ("N", "N") shape enforces it
        raise ConfigError(file, "topology.adjacency", adj.tolist(), "must be square")
    if np.any(np.diag(adj) != 0.0):
        raise ConfigError(file, "topology.adjacency", adj.tolist(),
                          "diagonal must be 0 (a UAV does not receive from itself)")
    # Information flows j -> i when a_ij = 1; start from the UAVs that hear the leader.
    n = adj.shape[0]
    reached = {i for i in range(n) if topo.leader[i] == 1.0}
    frontier = list(reached)
    while frontier:
        j = frontier.pop()
        for i in range(n):
            if adj[i, j] == 1.0 and i not in reached:
                reached.add(i)
                frontier.append(i)
    missing = sorted(set(range(n)) - reached)
    if missing:
        uavs = ", ".join(str(i + 1) for i in missing)
        raise ConfigError(file, "topology", {"adjacency": adj.tolist(),
                                             "leader": topo.leader.tolist()},
                          f"H = L + B is singular: UAV(s) {uavs} (1-based) cannot be reached "
                          "from the leader through the graph")
    # Reachability is equivalent to a nonsingular H (an M-matrix); keep the check honest.
    if np.linalg.matrix_rank(topo.H) < n:  # pragma: no cover
        raise ConfigError(file, "topology", topo.H.tolist(), "H = L + B is singular")


def check_apf(file: str, apf: Apf) -> None:
    """Raise ConfigError unless every sensing radius exceeds its danger radius."""
    for what in ("uav", "leader", "obstacle"):
        d = getattr(apf, f"danger_{what}_m")
        delta = getattr(apf, f"sensing_{what}_m")
        if not delta > d:
            raise ConfigError(file, f"apf.sensing_{what}_m", delta,
                              f"sensing radius must exceed the danger radius apf.danger_{what}_m"
                              f" = {d:g}")


def check_start_and_formation(file: str, variant: str, engineered: EngineeredParams,
                              vehicles: Vehicles, leader: Leader,
                              obstacles: tuple[Obstacle, ...], obstacle_keys_: list[str],
                              apf: Apf) -> None:
    """The paper's Assumption 2 and a feasible formation, or ConfigError.

    At t = 0 every UAV pair, every UAV and the leader (the path the variant flies) and every UAV
    and obstacle surface must be farther apart than their danger radius; no two formation slots
    ``h_i`` closer than the UAV danger radius, and no slot within the leader's.
    """
    p0 = vehicles.initial_position_m
    h = vehicles.offsets_m
    n = p0.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            d = float(np.linalg.norm(p0[i] - p0[j]))
            if not d > apf.danger_uav_m:
                raise ConfigError(file, "vehicles.initial_position_m", [p0[i].tolist(),
                                                                        p0[j].tolist()],
                                  f"UAVs {i + 1} and {j + 1} start {d:.3g} m apart, within the "
                                  f"danger radius apf.danger_uav_m = {apf.danger_uav_m:g} "
                                  "(Assumption 2)")
            dh = float(np.linalg.norm(h[i] - h[j]))
            if not dh > apf.danger_uav_m:
                raise ConfigError(file, "vehicles.offsets_m", [h[i].tolist(), h[j].tolist()],
                                  f"the slots of UAVs {i + 1} and {j + 1} are {dh:.3g} m apart, "
                                  f"within the danger radius apf.danger_uav_m = "
                                  f"{apf.danger_uav_m:g}: the formation cannot be flown")
    for i in range(n):
        dh = float(np.linalg.norm(h[i]))
        if not dh > apf.danger_leader_m:
            raise ConfigError(file, "vehicles.offsets_m", h[i].tolist(),
                              f"UAV {i + 1}'s slot is {dh:.3g} m from the leader, within the "
                              f"danger radius apf.danger_leader_m = {apf.danger_leader_m:g}")
    use_c1 = variant == "engineered" and engineered.leader_c1
    exprs = leader.position_c1_m if use_c1 else leader.position_m
    key = "leader.position_c1_m" if use_c1 else "leader.position_m"
    p_t0 = eval_vector(exprs, np.zeros(1))[0]
    for i in range(n):
        d = float(np.linalg.norm(p0[i] - p_t0))
        if not d > apf.danger_leader_m:
            raise ConfigError(file, "vehicles.initial_position_m", p0[i].tolist(),
                              f"UAV {i + 1} starts {d:.3g} m from the leader ({key} at t = 0 is "
                              f"{p_t0.tolist()}), within apf.danger_leader_m = "
                              f"{apf.danger_leader_m:g} (Assumption 2)")
    for key_o, ob in zip(obstacle_keys_, obstacles, strict=True):
        c0 = eval_vector(ob.position_m, np.zeros(1))[0]
        for i in range(n):
            s = float(np.linalg.norm(p0[i] - c0)) - ob.radius_m
            if not s > apf.danger_obstacle_m:
                raise ConfigError(file, "vehicles.initial_position_m", p0[i].tolist(),
                                  f"UAV {i + 1} starts {s:.3g} m from the surface of {key_o} "
                                  f"(centre {c0.tolist()} at t = 0), within "
                                  f"apf.danger_obstacle_m = {apf.danger_obstacle_m:g} "
                                  "(Assumption 2)")


#: A step of an obstacle's path longer than this between two samples is a jump (the paper's
#: obstacle reappears elsewhere at 48 s and 57 s), not motion: its speed is not checked there.
OBSTACLE_JUMP_M = 0.5


def check_obstacle_speeds(file: str, duration: float, dt: float,
                          obstacles: tuple[Obstacle, ...], keys: list[str]) -> None:
    """Eq. (38): every velocity component of every obstacle within its ``chi_mps``.

    Checked on [0, duration] every ``dt`` by backward differences, 1 % and 1e-6 m/s of slack
    for the sampling; steps longer than OBSTACLE_JUMP_M are jumps and skipped.
    """
    t = np.arange(0.0, duration + 0.5 * dt, dt)
    if t.shape[0] < 2:
        return
    for key, ob in zip(keys, obstacles, strict=True):
        p = eval_vector(ob.position_m, t)
        step = np.diff(p, axis=0)
        moving = np.linalg.norm(step, axis=1) <= OBSTACLE_JUMP_M
        v = np.abs(step[moving]) / dt
        if v.size and v.max() > ob.chi_mps * 1.01 + 1e-6:
            k = int(np.flatnonzero(moving)[np.argmax(v.max(axis=1))])
            raise ConfigError(file, f"{key}.chi_mps", ob.chi_mps,
                              f"the obstacle moves at {v.max():.3g} m/s in one component near "
                              f"t = {t[k + 1]:g} s, above chi (Eq. (38))")


def check_expressions_finite(file: str, duration: float, dt: float,
                             groups: list[tuple[str, tuple[Expr, ...]]]) -> None:
    """Every expression of ``groups`` (``(dotted key, expressions)``) finite on [0, duration]
    every ``dt``, or ConfigError naming the first time it is not."""
    t = np.arange(0.0, duration + 0.5 * dt, dt)
    for key, exprs in groups:
        for i, e in enumerate(exprs):
            v = e.evaluate(t)
            bad = ~np.isfinite(v)
            if np.any(bad):
                t_bad = float(t[np.argmax(bad)])
                raise ConfigError(file, f"{key}[{i}]", e.text,
                                  f"not finite at t = {t_bad:g} s (checked on [0, {duration:g}] "
                                  f"every {dt:g} s)")


def eval_vector(exprs: tuple[Expr, ...], t) -> np.ndarray:
    """Evaluate a tuple of expressions at times ``t``: array of shape ``t.shape + (len,)``."""
    return np.stack([e.evaluate(t) for e in exprs], axis=-1)
