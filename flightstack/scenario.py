"""Scenario file (TOML) -> validated, frozen :class:`~flightstack.sections.Scenario`.

A scenario is Huang et al. 2020 Section 5 (doi:10.1016/j.jfranklin.2020.01.014) as data: the
topology of Fig. 2, masses, offsets ``h_i``, initial positions ``X_i(0)``, the leader and
obstacle trajectories, the disturbances and every gain. ``scenarios/paper.toml`` is the paper's;
``docs/scenarios.md`` documents the format, every key and the expression grammar.

Each TOML table maps to a frozen dataclass (:mod:`flightstack.sections`). The loader is generic:
a section's keys, types, shapes and ranges come from its dataclass fields (``param(...)``
metadata, parsed by :func:`flightstack.tomlfields.parse_section`), so adding a field adds a
validated key; the checks across keys and sections are :mod:`flightstack.scenariochecks`.
Every mistake raises :class:`~flightstack.errors.ConfigError` with the file, the dotted key
(``position.beta1``), the value and the reason.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from importlib import resources
from pathlib import Path

from flightstack.errors import ConfigError
from flightstack.scenariochecks import (
    check_apf,
    check_expressions_finite,
    check_obstacle_speeds,
    check_start_and_formation,
    check_timing,
    check_topology,
    check_vehicles,
)
from flightstack.sections import (
    Apf,
    AttitudeGains,
    Disturbances,
    EngineeredParams,
    FirmwareParams,
    Leader,
    ObserverForce,
    ObserverTorque,
    Obstacle,
    PositionGains,
    Scenario,
    ScenarioHeader,
    SitlParams,
    Timing,
    Topology,
    Vehicles,
)
from flightstack.tomlfields import MISSING_VALUE, parse_section

#: Name of the packaged scenario -> file inside the ``scenarios`` package.
PACKAGED = {"paper": "paper.toml", "hexagon_ring": "hexagon_ring.toml"}

_SECTIONS = ("scenario", "timing", "topology", "vehicles", "disturbances", "leader", "obstacle",
             "obstacles", "apf", "observer", "position", "attitude", "engineered", "sitl",
             "firmware")

#: Sections that may be left out (every key has a default, or none is the default).
_OPTIONAL_SECTIONS = ("engineered", "sitl", "firmware", "obstacle", "obstacles")


def obstacle_keys(doc: dict) -> list[str]:
    """The dotted key of each obstacle of a parsed TOML document, in order."""
    if "obstacles" in doc:
        items = doc["obstacles"]
        return [f"obstacles[{m}]" for m in range(len(items) if isinstance(items, list) else 0)]
    return ["obstacle"] if "obstacle" in doc else []


def parse_obstacles(file: str, doc: dict, dims: dict) -> tuple[Obstacle, ...]:
    """``[obstacle]`` (one), ``[[obstacles]]`` (any number) or neither (none)."""
    if "obstacle" in doc and "obstacles" in doc:
        raise ConfigError(file, "obstacles", "[obstacle] and [[obstacles]]",
                          "give one [obstacle] table or an array of [[obstacles]], not both")
    if "obstacles" in doc:
        items = doc["obstacles"]
        if not isinstance(items, list) or not all(isinstance(x, dict) for x in items):
            raise ConfigError(file, "obstacles", items,
                              "must be an array of tables ([[obstacles]] entries)")
        return tuple(parse_section(Obstacle, x, file, f"obstacles[{m}]", dims)
                     for m, x in enumerate(items))
    if "obstacle" in doc:
        return (parse_section(Obstacle, doc["obstacle"], file, "obstacle", dims),)
    return ()


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """``"paper"`` -> the packaged ``scenarios/paper.toml``; anything else is a file path."""
    key = str(name_or_path)
    if key in PACKAGED:
        return Path(str(resources.files("scenarios").joinpath(PACKAGED[key])))
    return Path(name_or_path)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read, validate and return a scenario; raise ConfigError naming file, key and reason."""
    path = resolve_scenario_path(name_or_path)
    file = str(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        known = ", ".join(PACKAGED)
        raise ConfigError(file, "<file>", str(name_or_path),
                          f"scenario file not found (packaged scenarios: {known})") from None
    except IsADirectoryError:
        raise ConfigError(file, "<file>", str(name_or_path), "is a directory") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "<file>", str(name_or_path), f"not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(file, "<file>", str(name_or_path),
                          f"not UTF-8 text (byte offset {exc.start}): a scenario is a TOML "
                          f"file") from None
    except OSError as exc:
        raise ConfigError(file, "<file>", str(name_or_path),
                          f"cannot read: {exc.strerror or exc}") from None

    for k in doc:
        if k not in _SECTIONS:
            near = difflib.get_close_matches(k, _SECTIONS, n=1)
            hint = f"; did you mean [{near[0]}]?" if near else ""
            raise ConfigError(file, k, doc[k], f"unknown section{hint}")
    for k in _SECTIONS:
        if k not in doc and k not in _OPTIONAL_SECTIONS:
            raise ConfigError(file, k, MISSING_VALUE, f"required section [{k}] is missing")

    dims: dict = {}
    header = parse_section(ScenarioHeader, doc["scenario"], file, "scenario", dims)
    timing = check_timing(file, parse_section(Timing, doc["timing"], file, "timing", dims))
    topology = parse_section(Topology, doc["topology"], file, "topology", dims)
    check_topology(file, topology)
    vehicles = parse_section(Vehicles, doc["vehicles"], file, "vehicles", dims)
    disturbances = parse_section(Disturbances, doc["disturbances"], file, "disturbances", dims)
    leader = parse_section(Leader, doc["leader"], file, "leader", dims)
    if leader.position_c1_m is None:
        leader = dataclasses.replace(leader, position_c1_m=leader.position_m)
    obstacles = parse_obstacles(file, doc, dims)
    apf = parse_section(Apf, doc["apf"], file, "apf", dims)
    check_apf(file, apf)
    obs = doc["observer"]
    if not isinstance(obs, dict):
        raise ConfigError(file, "observer", obs, "must hold the tables [observer.force] and "
                          "[observer.torque]")
    for k in obs:
        if k not in ("force", "torque"):
            raise ConfigError(file, f"observer.{k}", obs[k],
                              "unknown table (known: observer.force, observer.torque)")
    for k in ("force", "torque"):
        if k not in obs:
            raise ConfigError(file, f"observer.{k}", MISSING_VALUE,
                              f"required section [observer.{k}] is missing")
    observer_force = parse_section(ObserverForce, obs["force"], file, "observer.force", dims)
    observer_torque = parse_section(ObserverTorque, obs["torque"], file, "observer.torque", dims)
    position = parse_section(PositionGains, doc["position"], file, "position", dims)
    attitude = parse_section(AttitudeGains, doc["attitude"], file, "attitude", dims)
    engineered = parse_section(EngineeredParams, doc.get("engineered", {}), file, "engineered",
                               dims)
    sitl = parse_section(SitlParams, doc.get("sitl", {}), file, "sitl", dims)
    firmware = parse_section(FirmwareParams, doc.get("firmware", {}), file, "firmware", dims)

    duration = header.duration_s
    settle = header.settle_window_s if header.settle_window_s is not None else duration
    if settle > duration:
        raise ConfigError(file, "scenario.settle_window_s", settle,
                          f"must not exceed scenario.duration_s = {duration:g}")
    if timing.dt_log_s > duration:
        raise ConfigError(file, "timing.dt_log_s", timing.dt_log_s,
                          f"must not exceed scenario.duration_s = {duration:g}")
    check_expressions_finite(file, duration, timing.dt_log_s,
                             [("disturbances.force_N", disturbances.force_N),
                              ("disturbances.torque_Nm", disturbances.torque_Nm),
                              ("leader.position_m", leader.position_m),
                              ("leader.position_c1_m", leader.position_c1_m)]
                             + [(f"{key}.position_m", ob.position_m)
                                for key, ob in zip(obstacle_keys(doc), obstacles,
                                                   strict=True)])

    check_start_and_formation(file, header.variant, engineered, vehicles, leader, obstacles,
                              obstacle_keys(doc), apf)
    check_obstacle_speeds(file, duration, timing.dt_log_s, obstacles, obstacle_keys(doc))

    vehicle_file = (path.parent / header.vehicle)
    if not vehicle_file.is_file():
        raise ConfigError(file, "scenario.vehicle", header.vehicle,
                          f"vehicle file not found: {vehicle_file.resolve()} (a relative "
                          f"path is taken from the scenario file's folder)")
    from mixers.vehicle import load_vehicle  # lazy: the mixer package is not needed to parse

    try:
        airframe = load_vehicle(vehicle_file)
    except ConfigError as exc:
        if exc.key != "<file>":
            raise
        raise ConfigError(file, "scenario.vehicle", header.vehicle,
                          f"{vehicle_file.resolve()} is not a vehicle file: {exc.reason}") from None
    check_vehicles(file, vehicles, airframe, float(header.g), header.variant,
                           engineered.thrust_max_frac)
    return Scenario(
        name=header.name, path=path, duration_s=duration, settle_window_s=settle, g=header.g,
        variant=header.variant, vehicle_file=vehicle_file, timing=timing, topology=topology,
        vehicles=vehicles, disturbances=disturbances, leader=leader, obstacles=obstacles, apf=apf,
        observer_force=observer_force, observer_torque=observer_torque, position=position,
        attitude=attitude, engineered=engineered, airframe=airframe, sitl=sitl,
        firmware=firmware,
    )
