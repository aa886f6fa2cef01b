"""``flightstack battery``: a seeded battery of generated scenarios, flown and summarised.

Not a math module (it writes files and starts processes). The generator draws scenario ``j`` of
seed ``S`` from ``numpy.random.default_rng([S, j])`` alone, so scenario ``j`` is the same
whatever ``--count``; the categorical dimensions (graph, shape, leader motion, obstacles, start,
disturbance, N) are assigned in blocks, each block of ``len(values)`` consecutive scenarios
holding every value once in a seeded order. Every scenario is written as a TOML scenario file
(docs/scenarios.md) with the gains of ``scenarios/paper.toml``, so any of them re-flies with
``flightstack sim --scenario FILE``. docs/robustness.md describes the dimensions and the outputs.

The runner flies every file with the one-process chain (:func:`flightstack.sim.fly_scenario`,
ideal sensors, no plots) and :func:`flightstack.metrics.compute_metrics`, in parallel over the
local cores (``ProcessPoolExecutor``) or on a Dask cluster (``--scheduler ADDRESS``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
import shutil
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from importlib import resources
from pathlib import Path

import numpy as np

from flightstack.errors import ConfigError

# --------------------------------------------------------------------------------------------
# Dimensions

GRAPHS = ("ring", "line", "tree", "random")
SHAPES = ("line", "wedge", "square", "hexagon", "two_rings", "random")
LEADERS = ("hover", "straight", "climb", "circle", "figure8", "paper")
OBSTACLES = ("none", "static", "crossing", "head_on", "several")
STARTS = ("close_pairs", "far", "near_slots")
DISTURBANCES = ("none", "paper", "paper_x2")
N_VALUES = tuple(range(2, 17))

#: Nominal spacing of the regular shapes' slots, m (2 x the 1 m danger radius + margin, beyond
#: the 2.5 m sensing radius + 0.2 m hysteresis so a formed swarm feels no UAV-UAV field).
SPACING_M = 3.5
#: Smallest spacing of any two slots, and of a slot from the leader (offset origin), m.
MIN_SPACING_M = 3.0
#: Pairs of the ``close_pairs`` start: centre distance, m (just outside the 1 m danger radius).
CLOSE_PAIR_M = (1.3, 1.6)
#: ``far`` start: distance of each UAV from its slot, m.
FAR_M = (5.0, 15.0)
#: ``near_slots`` start: largest distance from the slot, m.
NEAR_M = 0.3
#: Smallest centre distance between two UAVs at the start outside the intended close pairs, m.
START_CLEARANCE_M = 1.7
#: Flight length drawn when no duration is imposed, s.
DURATION_S = (30.0, 45.0)
#: Longest flight the generator extends to so that the formation can re-form, s.
DURATION_MAX_S = 45.0
#: Time the formation is given after the last obstacle encounter, s.
RECOVERY_S = 15.0
#: Obstacle radius, m, and chi (the per-component speed bound), m/s.
OBSTACLE_RADIUS_M = (0.5, 2.5)
CHI_MPS = (0.4, 1.0)
#: A slot is "in an encounter" when the obstacle's surface is nearer than this, m (the 2.5 m
#: sensing radius + 1 m).
ENCOUNTER_M = 3.5
#: No obstacle surface nearer than this to a slot or a start at t = 0, m ...
CLEAR_START_M = 4.0
#: ... and no encounter before this fraction of the flight.
FIRST_ENCOUNTER_FRAC = 0.2
#: Where a "none" obstacle sits when the loader only knows a single [obstacle] table.
FAR_AWAY = (1000.0, 1000.0, 1000.0)

VEHICLE_FILE = "quad_1200g.toml"


def _paper_doc() -> dict:
    path = Path(str(resources.files("scenarios").joinpath("paper.toml")))
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def loader_obstacle_format() -> str:
    """``"array"`` when the scenario loader reads ``[[obstacles]]``, else ``"single"``."""
    from flightstack import scenario as sc

    names = {f.name for f in dataclasses.fields(sc.Scenario)}
    return "array" if "obstacles" in names else "single"


# --------------------------------------------------------------------------------------------
# Generator pieces (each takes the scenario's rng)


def _reachable(adj: np.ndarray, leader: np.ndarray) -> np.ndarray:
    """UAVs reachable from the leader: i hears j when adj[i, j] = 1 (information j -> i)."""
    n = adj.shape[0]
    seen = leader.astype(bool).copy()
    frontier = list(np.flatnonzero(seen))
    while frontier:
        j = frontier.pop()
        for i in range(n):
            if adj[i, j] and not seen[i]:
                seen[i] = True
                frontier.append(i)
    return seen


def make_graph(kind: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(adjacency, leader)`` of ``kind``; every UAV reachable from a UAV hearing the leader.

    ring: i receives from i-1 (cyclic; for n = 2, a two-way pair); line: i receives from i-1,
    UAV 0 the root; tree: each i > 0 receives from a random parent < i; random: each directed
    edge with probability ~2.5/n, then edges from reached UAVs added until all are reached.
    One UAV hears the leader, or (half of the time) 2 to max(2, n // 3) UAVs.
    """
    adj = np.zeros((n, n), dtype=int)
    if kind == "ring":
        for i in range(n):
            adj[i, (i - 1) % n] = 1
    elif kind == "line":
        for i in range(1, n):
            adj[i, i - 1] = 1
    elif kind == "tree":
        for i in range(1, n):
            adj[i, int(rng.integers(0, i))] = 1
    elif kind == "random":
        p = min(1.0, 2.5 / max(n - 1, 1))
        adj = (rng.random((n, n)) < p).astype(int)
        np.fill_diagonal(adj, 0)
    else:
        raise ValueError(kind)
    leader = np.zeros(n, dtype=int)
    several = n > 2 and rng.random() < 0.5
    k = int(rng.integers(2, max(2, n // 3) + 1)) if several else 1
    if kind in ("line", "tree"):
        # the root hears the leader, and k - 1 others
        leader[0] = 1
        if k > 1:
            leader[rng.choice(np.arange(1, n), size=k - 1, replace=False)] = 1
    else:
        leader[rng.choice(n, size=k, replace=False)] = 1
    seen = _reachable(adj, leader)
    while not seen.all():
        i = int(rng.choice(np.flatnonzero(~seen)))
        j = int(rng.choice(np.flatnonzero(seen)))
        adj[i, j] = 1
        seen = _reachable(adj, leader)
    return adj, leader


def _min_spacing(pts: np.ndarray) -> float:
    """Smallest distance between two points and from a point to the origin."""
    d0 = float(np.min(np.linalg.norm(pts, axis=1)))
    if len(pts) < 2:
        return d0
    diff = pts[:, None, :] - pts[None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    d[np.diag_indices(len(pts))] = np.inf
    return min(d0, float(d.min()))


def _scaled(pts: np.ndarray, spacing: float) -> np.ndarray:
    """``pts`` scaled up (never down) until their spacing (and from the origin) >= spacing."""
    s = _min_spacing(pts)
    return pts * (spacing / s) if s < spacing else pts


def _polygon_perimeter(k: int, n: int, phase: float) -> np.ndarray:
    """n points equally spaced along a regular k-gon of circumradius 1 (z = 0)."""
    corners = np.array([[math.cos(phase + 2 * math.pi * c / k),
                         math.sin(phase + 2 * math.pi * c / k)] for c in range(k + 1)])
    out = []
    for q in np.arange(n) * (k / n):
        c = int(q)
        f = q - c
        out.append(corners[c] * (1 - f) + corners[c + 1] * f)
    return np.column_stack([np.array(out), np.zeros(n)])


def make_shape(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """Offsets ``h_i`` (n, 3), m: slots >= MIN_SPACING_M apart and from the leader (origin)."""
    s = SPACING_M
    if kind == "line":  # abreast, one spacing behind the leader
        pts = np.column_stack([np.full(n, -s), s * (np.arange(n) - (n - 1) / 2), np.zeros(n)])
    elif kind == "wedge":  # a V behind the leader, alternating sides
        r = np.arange(n) // 2 + 1
        side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
        pts = np.column_stack([-s * r, side * s * r, np.zeros(n)])
    elif kind == "square":
        pts = _scaled(_polygon_perimeter(4, n, math.pi / 4), s)
    elif kind == "hexagon":
        pts = _scaled(_polygon_perimeter(6, n, 0.0), s)
    elif kind == "two_rings":
        n1 = max(1, n // 3)
        n2 = n - n1
        inner = _scaled(_polygon_perimeter(max(n1, 3), n1, 0.3), s) if n1 > 1 else \
            np.array([[s, 0.0, 0.0]])
        r1 = float(np.max(np.linalg.norm(inner, axis=1)))
        outer = _polygon_perimeter(max(n2, 3), n2, 0.0) if n2 > 1 else np.array([[1.0, 0, 0]])
        r2 = max(r1 + s, s * n2 / (2 * math.pi) * 1.1)
        pts = np.vstack([inner, outer * r2])
    elif kind == "random":
        half = max(6.0, 2.2 * math.sqrt(n) * MIN_SPACING_M / 2)
        pts = np.zeros((0, 3))
        tries = 0
        while len(pts) < n:
            tries += 1
            if tries % 500 == 0:
                half *= 1.2
            p = np.array([rng.uniform(-half, half), rng.uniform(-half, half),
                          rng.uniform(-1.5, 1.5)])
            if np.linalg.norm(p) < MIN_SPACING_M:
                continue
            if len(pts) and np.min(np.linalg.norm(pts - p, axis=1)) < MIN_SPACING_M:
                continue
            pts = np.vstack([pts, p])
    else:
        raise ValueError(kind)
    pts = np.round(pts, 3)
    assert _min_spacing(pts) >= MIN_SPACING_M - 1e-3, (kind, n)
    return pts


def _num(x: float) -> str:
    """A number for an expression (repr of a rounded float, no exponent surprises)."""
    x = round(float(x), 6)
    return "0" if x == 0 else repr(x)


def make_leader(kind: str, rng: np.random.Generator, paper: Mapping) -> dict:
    """``{"position_m": [...], "position_c1_m": [...], "desc": str}``: expressions in t.

    Every path starts at the origin; speeds stay within 2 m/s.
    """
    if kind == "hover":
        e = ["0", "0", "0"]
        return {"position_m": e, "position_c1_m": e, "desc": "hover at the origin"}
    if kind == "straight":
        v = rng.uniform(1.0, 2.0)
        psi = rng.uniform(-math.pi, math.pi)
        e = [f"{_num(v * math.cos(psi))}*t", f"{_num(v * math.sin(psi))}*t", "0"]
        return {"position_m": e, "position_c1_m": e, "desc": f"straight at {v:.2f} m/s"}
    if kind == "climb":
        v = rng.uniform(0.5, 2.0)
        e = ["0", "0", f"{_num(v)}*t"]
        return {"position_m": e, "position_c1_m": e, "desc": f"climb at {v:.2f} m/s"}
    if kind == "circle":
        r = rng.uniform(12.0, 20.0)
        v = rng.uniform(0.8, 1.8)
        w = v / r
        psi = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(psi), math.sin(psi)
        # (R sin wt, R (1 - cos wt)) rotated by psi: starts at the origin heading psi
        x = f"{_num(r * c)}*sin({_num(w)}*t) - {_num(r * s)}*(1 - cos({_num(w)}*t))"
        y = f"{_num(r * s)}*sin({_num(w)}*t) + {_num(r * c)}*(1 - cos({_num(w)}*t))"
        e = [x, y, "0"]
        return {"position_m": e, "position_c1_m": e,
                "desc": f"circle R {r:.1f} m at {v:.2f} m/s"}
    if kind == "figure8":
        a = rng.uniform(12.0, 18.0)
        vmax = rng.uniform(1.0, 2.0)
        w = vmax / (a * math.sqrt(2.0))
        e = [f"{_num(a)}*sin({_num(w)}*t)", f"{_num(a / 2)}*sin({_num(2 * w)}*t)", "0"]
        return {"position_m": e, "position_c1_m": e,
                "desc": f"figure-8 A {a:.1f} m, peak {vmax:.2f} m/s"}
    if kind == "paper":
        ld = paper["leader"]
        return {"position_m": list(ld["position_m"]), "position_c1_m": list(ld["position_c1_m"]),
                "desc": "the paper's piecewise path (C^1 reading flown)"}
    raise ValueError(kind)


def _eval3(exprs: Sequence[str], t: np.ndarray) -> np.ndarray:
    from flightstack.expr import compile_expr

    cols = []
    for e in exprs:
        v = compile_expr(str(e)).evaluate(t)
        cols.append(np.broadcast_to(np.asarray(v, dtype=float), t.shape))
    return np.stack(cols, axis=-1)


def _bounded_velocity(direction: np.ndarray, chi: float, frac: float) -> np.ndarray:
    """A velocity along ``direction`` whose largest component is ``frac * chi``."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    return d * (frac * chi / float(np.max(np.abs(d))))


def _horizontal_unit(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-math.pi, math.pi)
    return np.array([math.cos(a), math.sin(a), 0.0])


def make_obstacle(kind: str, t_e: float, leader_c1: Sequence[str], h: np.ndarray,
                  rng: np.random.Generator) -> dict:
    """One obstacle of ``kind`` (static, crossing, head_on) meeting the formation at ``t_e``.

    static: at rest where UAV j's slot passes at t_e (+ up to 1 m aside); crossing: moving
    across the leader's heading at t_e through that point; head_on: moving
    against the leader's velocity through UAV j's slot at t_e (for a hovering leader: towards
    the slot from a random horizontal direction). Moving obstacles keep every velocity component
    within chi; paths are straight lines in t (no teleports).
    """
    radius = round(float(rng.uniform(*OBSTACLE_RADIUS_M)), 2)
    chi = round(float(rng.uniform(*CHI_MPS)), 2)
    te = np.array([t_e])
    p_e = _eval3(leader_c1, te)[0]
    v_e = (p_e - _eval3(leader_c1, te - 1e-3)[0]) / 1e-3
    speed = float(np.linalg.norm(v_e))
    j = int(rng.integers(0, len(h)))
    if kind == "head_on":
        aim = p_e + h[j]
        direction = -v_e if speed > 0.1 else -_horizontal_unit(rng)
        vel = _bounded_velocity(direction, chi, float(rng.uniform(0.8, 1.0)))
    else:
        side = _horizontal_unit(rng) * rng.uniform(0.0, 1.0)
        aim = p_e + h[j] + side
        if kind == "static":
            vel = np.zeros(3)
        elif kind == "crossing":
            if speed > 0.1 and np.linalg.norm(v_e[:2]) > 0.1:
                across = np.array([-v_e[1], v_e[0], 0.0])
            else:
                across = _horizontal_unit(rng)
            if rng.random() < 0.5:
                across = -across
            vel = _bounded_velocity(across, chi, float(rng.uniform(0.8, 1.0)))
        else:
            raise ValueError(kind)
    aim = np.round(aim, 3)
    vel = np.round(vel, 4)
    assert np.all(np.abs(vel) <= chi + 1e-12)
    pos = [f"{_num(aim[c])} + {_num(vel[c])}*(t - {_num(t_e)})" if vel[c] != 0
           else _num(aim[c]) for c in range(3)]
    return {"kind": kind, "radius_m": radius, "chi_mps": chi, "position_m": pos,
            "t_encounter_s": round(t_e, 2)}


def make_start(kind: str, slots0: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """Initial positions (n, 3) of ``kind`` around the slots at t = 0, or None if this draw
    failed (a start too close to another UAV or to the leader at the origin)."""
    n = len(slots0)
    if kind == "near_slots":
        d = rng.normal(size=(n, 3))
        d *= (rng.uniform(0.0, NEAR_M, size=n) / np.linalg.norm(d, axis=1))[:, None]
        x0 = slots0 + d
        close: set = set()
    elif kind == "far":
        d = rng.normal(size=(n, 3))
        d[:, 2] *= 0.3
        d *= (rng.uniform(*FAR_M, size=n) / np.linalg.norm(d, axis=1))[:, None]
        x0 = slots0 + d
        close = set()
    elif kind == "close_pairs":
        # UAVs at their slots, then one pair (two for n >= 6) put CLOSE_PAIR_M apart: the
        # second of each pair next to the first one's slot.
        x0 = slots0 + rng.normal(scale=0.05, size=(n, 3))
        npairs = 1 if n < 6 else 2
        order = rng.permutation(n)
        close = set()
        for p in range(npairs):
            a, b = int(order[2 * p]), int(order[2 * p + 1])
            x0[b] = x0[a] + _horizontal_unit(rng) * rng.uniform(*CLOSE_PAIR_M)
            close.add((min(a, b), max(a, b)))
    else:
        raise ValueError(kind)
    for i in range(n):
        if np.linalg.norm(x0[i]) < CLOSE_PAIR_M[0]:  # the leader starts at the origin
            return None
        for j in range(i + 1, n):
            dij = float(np.linalg.norm(x0[i] - x0[j]))
            if (i, j) in close:
                if not CLOSE_PAIR_M[0] - 1e-9 <= dij:
                    return None
            elif dij < START_CLEARANCE_M:
                return None
    return np.round(x0, 3)


def encounter_window(obstacles: Sequence[Mapping], leader_c1: Sequence[str], h: np.ndarray,
                     x0: np.ndarray, duration: float) -> tuple[float | None, float | None, float]:
    """``(first, last, clearance)``: the first and last time (0.1 s grid) at which an obstacle's
    surface is within ENCOUNTER_M of a slot (None, None without encounter), and the smallest
    surface distance to a slot or a start at t = 0."""
    t = np.arange(0.0, duration + 1e-9, 0.1)
    slots = _eval3(leader_c1, t)[:, None, :] + h[None, :, :]
    first = last = None
    clearance = math.inf
    for ob in obstacles:
        po = _eval3(ob["position_m"], t)
        d = np.linalg.norm(slots - po[:, None, :], axis=-1) - ob["radius_m"]
        near = np.flatnonzero(np.min(d, axis=1) < ENCOUNTER_M)
        if near.size:
            f, la = float(t[near[0]]), float(t[near[-1]])
            first = f if first is None else min(first, f)
            last = la if last is None else max(last, la)
        d0 = np.linalg.norm(x0 - po[0], axis=-1) - ob["radius_m"]
        clearance = min(clearance, float(np.min(d0)), float(np.min(d[0])))
    return first, last, clearance


# --------------------------------------------------------------------------------------------
# The generator


def _block_choice(values: Sequence, seed: int, dim: int, j: int):
    """Value of dimension ``dim`` for scenario ``j``: each block of len(values) consecutive
    scenarios holds every value once, in an order seeded by (seed, dim, block)."""
    m = len(values)
    perm = np.random.default_rng([seed, 1000 + dim, j // m]).permutation(m)
    return values[int(perm[j % m])]


def generate_spec(seed: int, j: int) -> dict:
    """Scenario ``j`` of seed ``seed`` as a plain dict (dimensions, arrays, expressions).

    The duration is drawn in DURATION_S and extended (up to DURATION_MAX_S) so that RECOVERY_S
    follow the last encounter. (A shorter flight, ``--duration``, cuts the same scenario.)
    """
    paper = _paper_doc()
    dims = {
        "n": _block_choice(N_VALUES, seed, 0, j),
        "graph": _block_choice(GRAPHS, seed, 1, j),
        "shape": _block_choice(SHAPES, seed, 2, j),
        "leader": _block_choice(LEADERS, seed, 3, j),
        "obstacle": _block_choice(OBSTACLES, seed, 4, j),
        "start": _block_choice(STARTS, seed, 5, j),
        "disturbance": _block_choice(DISTURBANCES, seed, 6, j),
    }
    rng = np.random.default_rng([seed, j])
    n = int(dims["n"])
    adj, hears = make_graph(dims["graph"], n, rng)
    h = make_shape(dims["shape"], n, rng)
    leader = make_leader(dims["leader"], rng, paper)
    if dims["leader"] == "hover" and dims["obstacle"] == "static":
        # A static obstacle on a hovering formation's path would sit in a slot for the whole
        # flight; it becomes a crossing one (recorded as such).
        dims["obstacle"] = "crossing"
    lc1 = leader["position_c1_m"]
    slots0 = _eval3(lc1, np.array([0.0]))[0] + h
    x0 = None
    for _ in range(200):
        x0 = make_start(dims["start"], slots0, rng)
        if x0 is not None:
            break
    if x0 is None:
        raise RuntimeError(f"scenario {j}: no valid start for {dims}")
    duration = float(round(rng.uniform(*DURATION_S)))
    obstacles: list[dict] = []
    window: tuple = (None, None)
    placement = None
    if dims["obstacle"] != "none":
        best: tuple | None = None
        for _attempt in range(60):
            if dims["obstacle"] == "several":
                m = int(rng.integers(2, 4))
                kinds = [str(k) for k in rng.choice(("static", "crossing", "head_on"), size=m)]
                if dims["leader"] == "hover":
                    kinds = ["crossing" if k == "static" else k for k in kinds]
                fracs = np.sort(rng.uniform(0.3, 0.5, size=m))
            else:
                kinds = [dims["obstacle"]]
                fracs = np.array([rng.uniform(0.3, 0.45)])
            obs = [make_obstacle(k, float(round(f * duration, 2)), lc1, h, rng)
                   for k, f in zip(kinds, fracs, strict=True)]
            d_try = duration
            first, last, clear = encounter_window(obs, lc1, h, x0, d_try)
            if last is not None and last + RECOVERY_S > d_try:
                d_try = float(min(DURATION_MAX_S, math.ceil(last + RECOVERY_S)))
                first, last, clear = encounter_window(obs, lc1, h, x0, d_try)
            checks = (clear >= CLEAR_START_M,
                      first is None or first >= FIRST_ENCOUNTER_FRAC * d_try,
                      last is None or last + RECOVERY_S <= d_try)
            # The start clearance first (the loader refuses a start within a danger radius).
            score = (checks[0], sum(checks), clear)
            if best is None or score > best[0]:
                best = (score, obs, d_try, (first, last), checks)
            if all(checks):
                break
        _, obstacles, duration, window, checks = best
        if not checks[0]:
            raise RuntimeError(f"scenario {j}: no obstacle placement clear of the start for "
                               f"{dims}")
        placement = "ok" if all(checks) else "relaxed: " + ", ".join(
            name for name, ok in zip(("start clearance", "first encounter", "recovery"),
                                     checks, strict=True) if not ok)
    dist = paper["disturbances"]
    if dims["disturbance"] == "none":
        force, torque = ["0", "0", "0"], ["0", "0", "0"]
    elif dims["disturbance"] == "paper":
        force, torque = list(dist["force_N"]), list(dist["torque_Nm"])
    else:
        force = [f"2*({e})" for e in dist["force_N"]]
        torque = [f"2*({e})" for e in dist["torque_Nm"]]
    return {
        "name": f"battery-s{seed}-{j:03d}", "index": j, "seed": seed, **dims,
        "leads": int(hears.sum()), "leader_desc": leader["desc"],
        "duration_s": duration, "encounter_s": list(window), "placement": placement,
        "adjacency": adj.tolist(), "leader_hears": hears.tolist(), "offsets_m": h.tolist(),
        "initial_position_m": x0.tolist(), "yaw_desired_rad": round(float(
            rng.uniform(-0.3, 0.3)), 3),
        "leader_position_m": leader["position_m"], "leader_position_c1_m": lc1,
        "force_N": force, "torque_Nm": torque, "obstacles": obstacles,
    }


# --------------------------------------------------------------------------------------------
# TOML writing


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"not finite: {v}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        if v and isinstance(v[0], (list, tuple)):
            inner = ",\n    ".join(_toml_value(x) for x in v)
            return f"[\n    {inner},\n]"
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def _toml_table(name: str, table: Mapping, header: str = "[{}]") -> list[str]:
    lines = [header.format(name)]
    subs = []
    for k, v in table.items():
        if isinstance(v, Mapping):
            subs.append((f"{name}.{k}", v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    lines.append("")
    for sub_name, sub in subs:
        lines += _toml_table(sub_name, sub)
    return lines


def obstacle_tables(obstacles: Sequence[Mapping], fmt: str) -> tuple[list[str], int]:
    """TOML lines of the obstacles and how many were written.

    ``fmt = "array"``: one ``[[obstacles]]`` table each, none for no obstacle. ``"single"``
    (a loader without ``[[obstacles]]``): the first obstacle as ``[obstacle]``, or a 1 m sphere
    at rest at FAR_AWAY for none; later obstacles are left out (the count says so).
    """
    keys = ("radius_m", "position_m", "chi_mps")
    if fmt == "array":
        lines: list[str] = []
        for ob in obstacles:
            lines += _toml_table("obstacles", {k: ob[k] for k in keys}, "[[{}]]")
        return lines, len(obstacles)
    if fmt != "single":
        raise ValueError(fmt)
    if not obstacles:
        far = {"radius_m": 1.0, "position_m": [_num(c) for c in FAR_AWAY], "chi_mps": 0.4}
        return _toml_table("obstacle", far), 0
    return _toml_table("obstacle", {k: obstacles[0][k] for k in keys}), 1


def scenario_toml(spec: Mapping, fmt: str) -> tuple[str, int]:
    """The TOML text of ``spec`` (gains and the [engineered] table from paper.toml) and the
    number of obstacles written."""
    paper = _paper_doc()
    n = spec["n"]
    head = [
        f"# Generated by `flightstack battery` (seed {spec['seed']}, scenario {spec['index']});",
        f"# N = {n}, graph {spec['graph']} ({spec['leads']} UAV(s) hear the leader), shape "
        f"{spec['shape']}, leader {spec['leader']} ({spec['leader_desc']}),",
        f"# obstacles {spec['obstacle']}, start {spec['start']}, disturbance "
        f"{spec['disturbance']}. Gains: scenarios/paper.toml. docs/robustness.md.",
        "",
    ]
    doc: dict = {
        "scenario": {"name": spec["name"], "duration_s": float(spec["duration_s"]),
                     "settle_window_s": float(spec["duration_s"]),
                     "g": float(paper["scenario"]["g"]), "vehicle": VEHICLE_FILE,
                     "variant": "engineered"},
        "timing": paper["timing"],
        "topology": {"adjacency": spec["adjacency"], "leader": spec["leader_hears"]},
        "vehicles": {"mass_kg": [1.2] * n,
                     "inertia_kgm2": [float(x) for x in paper["vehicles"]["inertia_kgm2"]],
                     "offsets_m": spec["offsets_m"],
                     "initial_position_m": spec["initial_position_m"],
                     "yaw_desired_rad": float(spec["yaw_desired_rad"])},
        "disturbances": {"force_N": spec["force_N"], "torque_Nm": spec["torque_Nm"]},
        "leader": {"position_m": spec["leader_position_m"],
                   "position_c1_m": spec["leader_position_c1_m"]},
    }
    lines = list(head)
    for name, table in doc.items():
        lines += _toml_table(name, table)
    obs_lines, written = obstacle_tables(spec["obstacles"], fmt)
    lines += obs_lines
    for name in ("apf", "observer", "position", "attitude", "engineered"):
        if name in paper:
            lines += _toml_table(name, paper[name])
    return "\n".join(lines).rstrip() + "\n", written


def write_battery(out: Path, count: int, seed: int, fmt: str | None = None) -> list[dict]:
    """Write ``count`` scenario files into ``out/scenarios/`` (with the vehicle file and
    ``index.json``); return the specs with their ``file``."""
    fmt = fmt or loader_obstacle_format()
    sdir = out / "scenarios"
    sdir.mkdir(parents=True, exist_ok=True)
    veh = Path(str(resources.files("scenarios").joinpath(VEHICLE_FILE)))
    shutil.copyfile(veh, sdir / VEHICLE_FILE)
    specs = []
    for j in range(count):
        spec = generate_spec(seed, j)
        text, written = scenario_toml(spec, fmt)
        path = sdir / f"{spec['name']}.toml"
        path.write_text(text)
        spec["file"] = str(path)
        spec["obstacles_written"] = written
        specs.append(spec)
    index = [{k: s[k] for k in ("name", "file", "n", "graph", "leads", "shape", "leader",
                                "leader_desc", "obstacle", "start", "disturbance", "duration_s",
                                "encounter_s", "placement", "obstacles_written")} | {
        "obstacles": [{k: o[k] for k in ("kind", "radius_m", "chi_mps", "t_encounter_s")}
                      for o in s["obstacles"]]} for s in specs]
    (sdir / "index.json").write_text(json.dumps(
        {"seed": seed, "count": count, "obstacle_format": fmt,
         "scenarios": index}, indent=1) + "\n")
    return specs


# --------------------------------------------------------------------------------------------
# Flying


def _margin(m: Mapping, danger: Mapping[str, float]) -> float | None:
    vals = [m["min_distance_m"][k] - danger[k] for k in danger
            if m["min_distance_m"].get(k) is not None]
    return min(vals) if vals else None


def fly_one(path: str, duration_s: float | None = None, firmware: bool = False) -> dict:
    """Fly one scenario file (no run folder); return its metrics with ``completed``,
    ``danger_margin_m`` and ``error`` (None, or the text of an exception)."""
    from flightstack.gather import run_meta
    from flightstack.metrics import compute_metrics
    from flightstack.scenario import load_scenario

    t0 = time.perf_counter()
    try:
        scn = load_scenario(path)
        if firmware:
            from flightstack.replay import collect, replay

            sitl, vehicles, info = replay(scn, duration_s=duration_s, noise=True)
            tel, meta = collect(scn, sitl, vehicles, info, "sim-firmware", info["wall_s"])
            ok = bool(meta.get("ok"))
        else:
            from flightstack.sim import fly_scenario

            tel, info = fly_scenario(scn, duration_s=duration_s)
            meta = run_meta(scn, info, "sim")
            ok = info["ok"]
        m = compute_metrics(tel, meta)
        m["completed"] = ok
        radii = meta["radii"]
        m["danger_margin_m"] = _margin(m, {"uav_uav": radii["danger_uav"],
                                           "uav_leader": radii["danger_leader"],
                                           "uav_obstacle": radii["danger_obstacle"]})
        m["error"] = None
    except Exception as exc:  # a failed flight is a row, not the end of the battery
        m = {"completed": False, "error": f"{type(exc).__name__}: {exc}"}
    m["file"] = str(path)
    m["mode"] = "sim-firmware" if firmware else "sim"
    m["wall_with_load_s"] = time.perf_counter() - t0
    return m


def _warm(_: int = 0) -> bool:
    """Compile (or load from numba's cache) the kernels in this process."""
    from flightstack.sim import kernel

    kernel(True)
    return True


def run_jobs(jobs: Sequence[tuple[str, float | None, bool]], *, scheduler: str | None = None,
             workers: int | None = None,
             progress: Callable[[int, int, dict], None] | None = None) -> list[dict]:
    """Fly ``(path, duration, firmware)`` jobs; results in the jobs' order."""
    results: list[dict | None] = [None] * len(jobs)
    done = 0
    if scheduler is not None:
        from dask.distributed import Client, as_completed

        with Client(scheduler) as client:
            futs = {client.submit(fly_one, p, d, f, pure=False): i
                    for i, (p, d, f) in enumerate(jobs)}
            for fut in as_completed(futs):
                results[futs[fut]] = fut.result()
                done += 1
                if progress:
                    progress(done, len(jobs), results[futs[fut]])
        return results  # type: ignore[return-value]
    from concurrent.futures import ProcessPoolExecutor, as_completed

    _warm()  # compile once here so the workers load the cache instead of all compiling
    workers = workers or os.cpu_count() or 1
    with ProcessPoolExecutor(max_workers=workers) as ex:
        futs = {ex.submit(fly_one, p, d, f): i for i, (p, d, f) in enumerate(jobs)}
        for fut in as_completed(futs):
            results[futs[fut]] = fut.result()
            done += 1
            if progress:
                progress(done, len(jobs), results[futs[fut]])
    return results  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# Results

COLUMNS = ("name", "mode", "n", "graph", "leads", "shape", "leader", "obstacle", "start",
           "disturbance", "duration_s", "min_uav_uav_m", "min_uav_leader_m",
           "min_uav_obstacle_m", "danger_margin_m", "danger_violation", "formation_time_0.1_s",
           "final_error_m", "peak_excursion_m", "forced_excursion_m",
           "peak_excursion_unforced_m", "stuck_time_s", "stuck_total_s", "peak_command_force_N",
           "peak_force_N", "completed", "wall_s", "error", "file")


def result_row(spec: Mapping, m: Mapping) -> dict:
    """One row of battery.csv / battery.json from a spec and its flight's metrics."""
    md = m.get("min_distance_m") or {}
    ft = m.get("formation_time_s") or {}
    return {
        "name": spec["name"], "mode": m.get("mode"), "n": spec["n"], "graph": spec["graph"],
        "leads": spec["leads"], "shape": spec["shape"], "leader": spec["leader"],
        "obstacle": spec["obstacle"], "start": spec["start"],
        "disturbance": spec["disturbance"], "duration_s": m.get("duration_s"),
        "min_uav_uav_m": md.get("uav_uav"), "min_uav_leader_m": md.get("uav_leader"),
        "min_uav_obstacle_m": md.get("uav_obstacle") if spec.get("obstacles_written", 1) else
        None,
        "danger_margin_m": m.get("danger_margin_m"),
        "danger_violation": m.get("collision"),
        "formation_time_0.1_s": ft.get("0.1"),
        "final_error_m": m.get("final_formation_error_m"),
        "peak_excursion_m": m.get("peak_excursion_m"),
        "forced_excursion_m": m.get("forced_excursion_m"),
        "peak_excursion_unforced_m": m.get("peak_excursion_unforced_m"),
        "stuck_time_s": m.get("stuck_time_s"),
        "stuck_total_s": m.get("stuck_total_s"),
        "peak_command_force_N": m.get("peak_command_force_N"),
        "peak_force_N": m.get("peak_force_N"), "completed": m.get("completed"),
        "wall_s": m.get("wall_s"), "error": m.get("error"), "file": spec["file"],
    }


def _clean(v: object) -> object:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return _clean(v.item())
    return v


def write_results(out: Path, rows: Sequence[Mapping]) -> None:
    """``battery.csv`` (COLUMNS; empty cell for null) and ``battery.json`` (a list of rows)."""
    with open(out / "battery.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else _clean(r.get(k)) for k in COLUMNS})
    (out / "battery.json").write_text(json.dumps(
        [{k: _clean(r.get(k)) for k in COLUMNS} for r in rows], indent=1,
        allow_nan=False) + "\n")


def _worst(rows: Sequence[Mapping], key: str, largest: bool, k: int) -> list[Mapping]:
    have = [r for r in rows if r.get(key) is not None]
    return sorted(have, key=lambda r: r[key], reverse=largest)[:k]


#: Dimensions broken down in the summary.
SUMMARY_DIMENSIONS = ("obstacle", "start", "graph", "shape", "leader", "disturbance", "n")


def _by_dimension(flown: Sequence[Mapping]) -> dict:
    """``{dimension: {value: {"flown", "violations", "formed"}}}`` over the flown rows."""
    out: dict = {}
    for dim in SUMMARY_DIMENSIONS:
        table: dict = {}
        for r in flown:
            if dim not in r:
                continue
            c = table.setdefault(str(r[dim]), {"flown": 0, "violations": 0, "formed": 0})
            c["flown"] += 1
            c["violations"] += int(bool(r.get("danger_violation")))
            c["formed"] += int(r.get("formation_time_0.1_s") is not None)
        if table:
            keys = sorted(table, key=lambda v: (len(v), v)) if dim == "n" else sorted(table)
            out[dim] = {v: table[v] for v in keys}
    return out


def summarise(rows: Sequence[Mapping], k: int = 3) -> dict:
    """Counts and the worst cases of the ``sim`` rows (firmware rows are counted apart)."""
    sim = [r for r in rows if r.get("mode") == "sim"]
    fw = [r for r in rows if r.get("mode") == "sim-firmware"]
    flown = [r for r in sim if r.get("error") is None]
    formed = [r for r in flown if r.get("formation_time_0.1_s") is not None]

    def mx(key: str) -> float | None:
        vals = [r[key] for r in flown if r.get(key) is not None]
        return max(vals) if vals else None

    return {
        "scenarios": len(sim), "flown": len(flown),
        "errors": [r["name"] for r in sim if r.get("error") is not None],
        "not_completed": [r["name"] for r in flown if not r.get("completed")],
        "danger_violations": sum(1 for r in flown if r.get("danger_violation")),
        "violating": [r["name"] for r in flown if r.get("danger_violation")],
        "formed_0.1_pct": 100.0 * len(formed) / len(flown) if flown else None,
        "max_stuck_time_s": mx("stuck_time_s"),
        "max_peak_excursion_m": mx("peak_excursion_m"),
        "excursion_over_3m": sum(1 for r in flown if (r.get("peak_excursion_m") or 0.0) > 3.0),
        "max_forced_excursion_m": mx("forced_excursion_m"),
        "max_peak_excursion_unforced_m": mx("peak_excursion_unforced_m"),
        "unforced_excursion_over_3m": sum(
            1 for r in flown if (r.get("peak_excursion_unforced_m") or 0.0) > 3.0),
        "worst_margin": _worst(flown, "danger_margin_m", False, k),
        "worst_stuck": _worst(flown, "stuck_time_s", True, k),
        "worst_excursion": _worst(flown, "peak_excursion_m", True, k),
        "by_dimension": _by_dimension(flown),
        "firmware": {"flown": len(fw),
                     "danger_violations": sum(1 for r in fw if r.get("danger_violation")),
                     "violating": [r["name"] for r in fw if r.get("danger_violation")]},
    }


def _f(v: object, fmt: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format(v, fmt)
    return str(v)


def summary_markdown(s: Mapping, meta: Mapping) -> str:
    """``summary.md``: the counts and the worst-case tables."""
    cols = ("name", "n", "graph", "shape", "leader", "obstacle", "start", "disturbance",
            "danger_margin_m", "stuck_time_s", "peak_excursion_m", "forced_excursion_m",
            "peak_excursion_unforced_m", "formation_time_0.1_s", "final_error_m")
    lines = [f"# Battery: seed {meta['seed']}, {s['scenarios']} scenarios", "",
             f"Flown with `{meta['command']}` in {meta['wall_s']:.0f} s wall "
             f"({meta['runner']}).", "",
             f"- flown: {s['flown']} (errors: {len(s['errors'])}"
             f"{': ' + ', '.join(s['errors']) if s['errors'] else ''})",
             f"- not completed (chain stopped on an invalid state): {len(s['not_completed'])}",
             f"- danger-radius violations: {s['danger_violations']}",
             "- formation within 0.1 m (over the whole flight): "
             f"{_f(s['formed_0.1_pct'], '.1f')} %",
             f"- max stuck time: {_f(s['max_stuck_time_s'])} s",
             f"- max peak excursion: {_f(s['max_peak_excursion_m'])} m "
             f"({s['excursion_over_3m']} above 3 m)",
             f"- max displacement an obstacle forces: {_f(s['max_forced_excursion_m'])} m",
             "- max peak excursion beyond the initial error and the forced displacement: "
             f"{_f(s['max_peak_excursion_unforced_m'])} m "
             f"({s['unforced_excursion_over_3m']} above 3 m)"]
    fw = s["firmware"]
    if fw["flown"]:
        lines.append(f"- firmware path (sensor noise on): {fw['flown']} flown, "
                     f"{fw['danger_violations']} danger-radius violations")
    for title, key in (("Smallest danger margin (min distance - danger radius)", "worst_margin"),
                       ("Longest stuck time", "worst_stuck"),
                       ("Largest peak excursion", "worst_excursion")):
        lines += ["", f"## {title}", "", "| " + " | ".join(cols) + " |",
                  "|" + "---|" * len(cols)]
        for r in s[key]:
            lines.append("| " + " | ".join(_f(r.get(c)) for c in cols) + " |")
    if s["by_dimension"]:
        lines += ["", "## By dimension (flown / danger-radius violations / formed within 0.1 m)",
                  ""]
        for dim, table in s["by_dimension"].items():
            cells = [f"{v}: {c['flown']} / {c['violations']} / {c['formed']}"
                     for v, c in table.items()]
            lines.append(f"- {dim}: " + "; ".join(cells))
    if s["violating"]:
        lines += ["", "## Violating the danger radius", "", ", ".join(s["violating"])]
    return "\n".join(lines) + "\n"


def refly_worst(out: Path, s: Mapping, specs_by_name: Mapping[str, Mapping],
                duration_s: float | None) -> list[Path]:
    """Re-fly the worst case of each kind with ``run_sim`` into ``out/worst/<name>/``."""
    from flightstack.scenario import load_scenario
    from flightstack.sim import run_sim

    names: list[str] = []
    for key in ("worst_margin", "worst_stuck", "worst_excursion"):
        if s[key] and s[key][0]["name"] not in names:
            names.append(s[key][0]["name"])
    dirs = []
    for name in names:
        d = out / "worst" / name
        run_sim(load_scenario(specs_by_name[name]["file"]), d, duration_s=duration_s,
                progress=False)
        dirs.append(d)
    return dirs


def run_battery(out: Path, *, count: int, seed: int, duration_s: float | None = None,
                firmware: int = 0, write_only: bool = False, scheduler: str | None = None,
                workers: int | None = None, plots: bool = True, command: str = "",
                log: Callable[[str], None] | None = None) -> dict:
    """Write the battery, fly it, write battery.csv/.json and summary.md; return the summary."""
    say = log or (lambda _msg: None)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    specs = write_battery(out, count, seed)
    say(f"wrote {len(specs)} scenario files to {out / 'scenarios'}")
    if write_only:
        return {"scenarios": len(specs), "written_only": True}
    jobs = [(s["file"], duration_s, False) for s in specs]
    jobs += [(s["file"], duration_s, True) for s in specs[:firmware]]
    spec_of = {s["file"]: s for s in specs}

    partial = open(out / "battery.partial.jsonl", "w")  # closed below

    def progress(i: int, total: int, m: dict) -> None:
        # Each flight as it ends, so an interrupted battery keeps what it flew.
        row = result_row(spec_of[m["file"]], m)
        partial.write(json.dumps({k: _clean(row.get(k)) for k in COLUMNS}) + "\n")
        partial.flush()
        tag = "VIOLATION " if m.get("collision") else ""
        err = f" error {m['error']}" if m.get("error") else ""
        say(f"[{i}/{total}] {Path(m['file']).stem} ({m['mode']}) {tag}"
            f"margin {_f(m.get('danger_margin_m'))} m{err}")

    try:
        results = run_jobs(jobs, scheduler=scheduler, workers=workers, progress=progress)
    finally:
        partial.close()
    rows = [result_row(spec_of[m["file"]], m) for m in results]
    write_results(out, rows)
    s = summarise(rows)
    meta = {"seed": seed, "command": command or "flightstack battery", "wall_s":
            time.perf_counter() - t0,
            "runner": f"dask {scheduler}" if scheduler else
            f"{workers or os.cpu_count()} local processes"}
    if plots:
        for d in refly_worst(out, s, {sp["name"]: sp for sp in specs}, duration_s):
            say(f"worst case re-flown with plots: {d}")
    meta["wall_s"] = time.perf_counter() - t0
    (out / "summary.md").write_text(summary_markdown(s, meta))
    (out / "summary.json").write_text(json.dumps(
        {**{k: v for k, v in s.items() if not k.startswith("worst_")},
         **{k: [r["name"] for r in v] for k, v in s.items() if k.startswith("worst_")},
         **meta}, indent=1, default=_clean) + "\n")
    return {**s, **meta}


_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx)://[^\s/]+(:\d+)?/?$")


def check_scheduler_address(address: str) -> str:
    """A Dask scheduler address like ``tcp://127.0.0.1:8786``, or ConfigError."""
    if not _ADDRESS.match(address):
        raise ConfigError("--scheduler", "scheduler", address,
                          "not a Dask scheduler address (e.g. tcp://127.0.0.1:8786)")
    return address
