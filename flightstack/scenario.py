"""Scenario file (TOML) -> validated, frozen :class:`Scenario`.

A scenario is Huang et al. 2020 Section 5 (doi:10.1016/j.jfranklin.2020.01.014) as data: the
topology of Fig. 2, masses, offsets ``h_i``, initial positions ``X_i(0)``, the leader and
obstacle trajectories, the disturbances and every gain. ``scenarios/paper.toml`` is the paper's;
``docs/scenarios.md`` documents the format, every key and the expression grammar.

Each TOML table maps to a frozen dataclass. The loader is generic: a section's keys, types,
shapes and ranges come from its dataclass fields (``param(...)`` metadata), so adding a field
adds a validated key. Every mistake raises :class:`~flightstack.errors.ConfigError` with the
file, the dotted key (``position.beta1``), the value and the reason.

Symbol table (paper -> code):
``a_ij`` -> ``topology.adjacency[i, j]`` (1 when UAV i receives from UAV j); ``a_i0`` / ``B`` ->
``topology.leader`` / ``topology.B``; ``L`` -> ``topology.laplacian``; ``H = L + B`` ->
``topology.H`` (Eq. (40)); ``m_i`` -> ``vehicles.mass_kg``; ``I`` -> ``vehicles.inertia_kgm2``
(its diagonal);
``h_i`` -> ``vehicles.offsets_m[i]``; ``X_i(0)`` -> ``vehicles.initial_position_m[i]``;
``psi_id`` -> ``vehicles.yaw_desired_rad``; ``d_i(t)``, ``tau_di(t)`` ->
``disturbances.force_N``, ``disturbances.torque_Nm``; ``X_t(t)`` -> ``leader.position_m``
(``leader.position_c1_m``); ``X_o(t)``, ``chi`` -> ``obstacle.position_m``,
``obstacle.chi_mps``; ``d``, ``delta``, ``kappa`` -> ``apf.*``; observer,
position-law and attitude-law gains keep the paper's names (``lambda`` -> ``lam``).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from dataclasses import MISSING, dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flightstack.errors import ConfigError
from flightstack.expr import Expr, compile_expr

if TYPE_CHECKING:  # imported lazily at run time (load_scenario)
    from mixers.vehicle import Airframe

#: Name of the packaged scenario -> file inside the ``scenarios`` package.
PACKAGED = {"paper": "paper.toml", "hexagon_ring": "hexagon_ring.toml"}


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


_MISSING_VALUE = _Missing()


def param(*, default: Any = MISSING, key: str | None = None, unit: str = "",
          doc: str = "", gt: float | None = None, ge: float | None = None,
          lt: float | None = None, le: float | None = None,
          shape: tuple | None = None, choices: tuple | None = None,
          binary: bool = False):
    """A dataclass field carrying what the loader validates and the docs print.

    ``key``: TOML key when it differs from the field name; ``gt/ge/lt/le``: range (applied
    elementwise to arrays); ``shape``: array shape, with ``"N"`` for the number of vehicles;
    ``choices``: allowed strings; ``binary``: array entries must be 0 or 1.
    """
    md = {"key": key, "unit": unit, "doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le,
          "shape": shape, "choices": choices, "binary": binary}
    if default is MISSING:
        return field(metadata=md)
    return field(default=default, metadata=md)


# --------------------------------------------------------------------------------------------
# Section dataclasses. Field names are the TOML keys unless ``key=`` says otherwise.


@dataclass(frozen=True)
class ScenarioHeader:
    """The ``[scenario]`` table."""

    name: str = param(doc="scenario name (used in run-folder names and metrics.json)")
    duration_s: float = param(unit="s", gt=0.0, doc="simulated flight time")
    vehicle: str = param(doc="vehicle file, relative to the scenario file's folder")
    settle_window_s: float | None = param(
        default=None, unit="s", gt=0.0,
        doc="formation time is judged on [0, settle_window_s]; the whole flight when absent")
    g: float = param(default=9.80665, unit="m/s^2", gt=0.0, doc="gravity")
    variant: str = param(default="engineered", choices=("engineered", "literal"),
                         doc="'engineered' (what flies) or 'literal' (the paper as printed)")


@dataclass(frozen=True)
class Timing:
    """The ``[timing]`` table; ``plant_substeps`` and ``log_every`` are derived."""

    dt_control_s: float = param(unit="s", gt=0.0, doc="control (observers, laws) sample period")
    dt_plant_s: float = param(unit="s", gt=0.0, doc="plant RK4 step; divides dt_control_s")
    dt_log_s: float = param(unit="s", gt=0.0, doc="telemetry period; a multiple of dt_control_s")
    plant_substeps: int = field(init=False, default=0)
    log_every: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        # The loader checks that both ratios are integers (to 1e-9); here they are rounded.
        object.__setattr__(self, "plant_substeps", round(self.dt_control_s / self.dt_plant_s))
        object.__setattr__(self, "log_every", round(self.dt_log_s / self.dt_control_s))


@dataclass(frozen=True)
class Topology:
    """The ``[topology]`` table; ``laplacian``, ``B`` and ``H = L + B`` (Eq. (40)) are derived."""

    adjacency: np.ndarray = param(shape=("N", "N"), binary=True,
                                  doc="a_ij = 1 when UAV i receives from UAV j")
    leader: np.ndarray = param(shape=("N",), binary=True,
                               doc="a_i0 = 1 when UAV i hears the leader")
    laplacian: np.ndarray = field(init=False, default=None, repr=False)  # type: ignore[assignment]
    B: np.ndarray = field(init=False, default=None, repr=False)  # type: ignore[assignment]
    H: np.ndarray = field(init=False, default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        # L = D - A, D = diag(sum_j a_ij): Laplacian of the directed graph (rows = receivers)
        lap = np.diag(self.adjacency.sum(axis=1)) - self.adjacency
        # B = diag(a_10, ..., a_N0)
        pin = np.diag(self.leader.astype(np.float64))
        # H = L + B  (Eq. (40))
        h = lap + pin
        for name, arr in (("laplacian", lap), ("B", pin), ("H", h)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n(self) -> int:
        """Number of vehicles N."""
        return int(self.adjacency.shape[0])


@dataclass(frozen=True)
class Vehicles:
    """The ``[vehicles]`` table (per-vehicle rows in UAV order 1..N)."""

    mass_kg: np.ndarray = param(unit="kg", shape=("N",), gt=0.0, doc="m_i")
    inertia_kgm2: np.ndarray = param(unit="kg m^2", shape=(3,), gt=0.0,
                                     doc="diagonal of I, the same for every UAV")
    offsets_m: np.ndarray = param(unit="m", shape=("N", 3),
                                  doc="formation offsets h_i from the leader")
    initial_position_m: np.ndarray = param(unit="m", shape=("N", 3),
                                           doc="X_i(0); velocities, attitudes, rates start at 0")
    yaw_desired_rad: float = param(unit="rad", doc="psi_id, the same for every UAV")


@dataclass(frozen=True)
class Disturbances:
    """The ``[disturbances]`` table: ``d_i(t)`` (world) and ``tau_di(t)`` (Euler coordinates)."""

    # Field names are the TOML keys, unit suffix included (hence the mixedCase noqa).
    force_N: tuple[Expr, Expr, Expr] = param(unit="N", shape=(3,),  # noqa: N815
                                             doc="d_i(t), world frame, every UAV")
    torque_Nm: tuple[Expr, Expr, Expr] = param(unit="N m", shape=(3,),  # noqa: N815
                                               doc="tau_di(t), Euler-angle coordinates, every UAV")


@dataclass(frozen=True)
class Leader:
    """The ``[leader]`` table: ``X_t(t)`` as printed and its C^1 reading."""

    position_m: tuple[Expr, Expr, Expr] = param(unit="m", shape=(3,),
                                                doc="X_t(t) as printed (literal variant)")
    position_c1_m: tuple[Expr, Expr, Expr] | None = param(
        default=None, unit="m", shape=(3,),
        doc="C^1 X_t(t) (engineered variant); defaults to position_m")


@dataclass(frozen=True)
class Obstacle:
    """One obstacle, a moving sphere: the ``[obstacle]`` table, or one ``[[obstacles]]`` entry.

    A scenario holds any number of obstacles: either one ``[obstacle]`` table or an array of
    ``[[obstacles]]`` tables (the same keys), or neither (no obstacle).
    """

    radius_m: float = param(unit="m", gt=0.0, doc="sphere radius; distances are to its surface")
    position_m: tuple[Expr, Expr, Expr] = param(unit="m", shape=(3,),
                                                doc="X_o(t), the sphere's centre")
    chi_mps: float = param(unit="m/s", ge=0.0, doc="chi of Eq. (38): bound on |X_o-dot| components")


@dataclass(frozen=True)
class Apf:
    """The ``[apf]`` table: danger radii d, sensing radii delta, gains kappa (Eqs. (38)-(39))."""

    danger_uav_m: float = param(unit="m", gt=0.0)
    sensing_uav_m: float = param(unit="m", gt=0.0)
    kappa_uav: float = param(gt=0.0)
    danger_leader_m: float = param(unit="m", gt=0.0)
    sensing_leader_m: float = param(unit="m", gt=0.0)
    kappa_leader: float = param(gt=0.0)
    danger_obstacle_m: float = param(unit="m", gt=0.0)
    sensing_obstacle_m: float = param(unit="m", gt=0.0)
    kappa_obstacle: float = param(gt=0.0)


@dataclass(frozen=True)
class ObserverForce:
    """The ``[observer.force]`` table: Eq. (27) gains, ``0 < alpha11 < 1``."""

    k11: float = param(gt=0.0)
    k12: float = param(gt=0.0)
    k13: float = param(gt=0.0)
    k14: float = param(gt=0.0)
    alpha11: float = param(gt=0.0, lt=1.0)


@dataclass(frozen=True)
class ObserverTorque:
    """The ``[observer.torque]`` table: Eq. (36) gains, ``0 < alpha21 < 1``."""

    k21: float = param(gt=0.0)
    k22: float = param(gt=0.0)
    k23: float = param(gt=0.0)
    k24: float = param(gt=0.0)
    alpha21: float = param(gt=0.0, lt=1.0)


@dataclass(frozen=True)
class PositionGains:
    """The ``[position]`` table: Eqs. (41)-(45); ``0 < k < 1``, ``0 < alpha1 < 1``."""

    beta1: float = param(gt=0.0)
    a: float = param(gt=0.0)
    k: float = param(gt=0.0, lt=1.0)
    zeta: float = param(gt=0.0)
    eta1: float = param(gt=0.0)
    eta2: float = param(gt=0.0)
    alpha1: float = param(gt=0.0, lt=1.0)
    u_s: float = param(gt=0.0, doc="saturation level of Remark 4 (not given by the paper)")


@dataclass(frozen=True)
class AttitudeGains:
    """The ``[attitude]`` table: Eqs. (47)-(50); ``0 < lambda < 1``, ``0 < alpha2 < 1``."""

    beta2: float = param(gt=0.0)
    b: float = param(gt=0.0)
    lam: float = param(key="lambda", gt=0.0, lt=1.0)
    eta4: float = param(gt=0.0)
    eta5: float = param(gt=0.0)
    alpha2: float = param(gt=0.0, lt=1.0)
    u_s: float = param(gt=0.0, doc="attitude twin of Remark 4's u_s")


@dataclass(frozen=True)
class EngineeredParams:
    """The optional ``[engineered]`` table: choices of the engineered variant (flightstack.sim).

    Every key has a default (the values of ``scenarios/paper.toml``), so the table may be left
    out; ``docs/equations.md`` ("Engineered variant") gives the reasoning for each. A new key is
    one more ``param(default=..., unit=..., gt=...)`` field here.
    """

    leader_c1: bool = param(default=True, doc="fly leader.position_c1_m instead of position_m")
    beta1: float = param(default=2.0, gt=0.0, doc="position gain (replaces position.beta1)")
    a: float = param(default=1.0, gt=0.0, doc="position gain (replaces position.a)")
    eta1: float = param(default=2.0, gt=0.0, doc="position gain (replaces position.eta1)")
    beta2: float = param(default=6.0, gt=0.0, doc="attitude gain (replaces attitude.beta2)")
    eta4: float = param(default=12.0, gt=0.0, doc="attitude gain (replaces attitude.eta4)")
    e_max: float = param(default=2.0, unit="m", gt=0.0, doc="row-norm bound of e_X in s_X")
    apf_max: float = param(default=5.0, unit="m/s", gt=0.0,
                           doc="row-norm bound of zeta grad U in s_X")
    apf_rate_max: float = param(default=10.0, unit="m/s^2", gt=0.0,
                                doc="row-norm bound of the APF part of P-dot")
    hysteresis: float = param(default=0.2, unit="m", ge=0.0,
                              doc="sigma / q switch hysteresis beyond the sensing radius")
    filter_wn: float = param(default=10.0, unit="rad/s", gt=0.0,
                             doc="attitude-command filter natural frequency")
    tilt_max_deg: float = param(default=35.0, unit="deg", gt=0.0, lt=90.0,
                                doc="largest commanded tilt")
    ua3_min: float = param(default=3.0, unit="m/s^2", gt=0.0,
                           doc="smallest vertical specific-force demand (Eq. (46))")
    thrust_max_frac: float = param(default=0.7, gt=0.0, le=1.0,
                                   doc="collective thrust limit as a fraction of the rotors' max")
    local_apf: bool = param(default=True,
                            doc="APF and q terms per vehicle, not through H^-1 (position_law)")
    q_norm_ratio: bool = param(default=True,
                               doc="Eq. (42)'s q weight as the bounded ratio of norms "
                               "norm(grad U_io) / (norm(grad U_io) + norm(other fields)), "
                               "not componentwise")
    slot_surface: bool = param(default=True,
                               doc="Extension F: the formation surface on each UAV's own slot "
                               "error X_i - X_t - h_i, not on e_X through H^-1")
    safety_filter: bool = param(default=True,
                                doc="Extensions S and D (flightstack.safety): braking-aware "
                                "safety filter and deadlock escape on the law's acceleration")
    brake_frac: float = param(default=0.5, gt=0.0, le=1.0,
                              doc="braking acceleration as a fraction of the smallest the "
                              "vehicle can produce in any direction (tilt, thrust, ua3_min)")
    t_react_s: float = param(default=0.3, unit="s", gt=0.0,
                             doc="time before a commanded acceleration is there (filter + "
                             "attitude loop)")
    gamma: float = param(default=2.0, unit="1/s", gt=0.0,
                         doc="barrier condition h-dot >= -gamma h")
    safety_margin_m: float = param(default=0.3, unit="m", ge=0.0,
                                   doc="kept beyond every danger radius by the filter")
    accel_max_frac: float = param(default=1.5, gt=0.0,
                                  doc="bound on the law's acceleration before the filter, as a "
                                  "multiple of the smallest acceleration the vehicle can "
                                  "produce in any direction")
    slide_mps: float = param(default=2.5, unit="m/s", ge=0.0,
                             doc="deadlock escape: tangential slide speed (0 = off)")
    escape_error_m: float = param(default=0.5, unit="m", gt=0.0,
                                  doc="deadlock escape acts beyond this formation error")
    escape_gain: float = param(default=2.0, unit="1/s", ge=0.0,
                               doc="deadlock escape: gain of the tangential velocity command")
    slot_projection: bool = param(default=True,
                                  doc="Extension P: a slot inside an obstacle's field is "
                                  "tracked pushed out of it, across its motion, before the "
                                  "obstacle reaches the UAV")
    obstacle_band_m: float = param(default=0.5, unit="m", ge=0.0,
                                   doc="Extension P: with slot_projection, the obstacle field "
                                   "reaches this far beyond the danger radius (capped at the "
                                   "sensing radius; 0 = the sensing radius)")
    projection_horizon_s: float = param(default=1.5, unit="s", ge=0.0, le=10.0,
                                        doc="Extension P: the slot is pushed out for where it "
                                        "will pass the obstacle this far ahead (0 = now)")


@dataclass(frozen=True)
class SitlParams:
    """The optional ``[sitl]`` table: the SITL process (``flightstack sitl``), see docs/sitl.md."""

    home_lat_deg: float = param(default=47.397742, unit="deg", ge=-85.0, le=85.0,
                                doc="latitude of the world origin (PX4 SITL's default home)")
    home_lon_deg: float = param(default=8.545594, unit="deg", ge=-180.0, le=180.0,
                                doc="longitude of the world origin")
    home_alt_m: float = param(default=488.0, unit="m", doc="altitude AMSL of the world origin")
    noise: bool = param(default=True, doc="sensor noise and biases on (the vehicle file's "
                        "[sensors] table); false gives ideal sensors")
    seed: int = param(default=1, ge=0, doc="seed of every sensor noise stream")
    gps_rate_hz: float = param(default=10.0, unit="Hz", gt=0.0,
                               doc="HIL_GPS rate; the physics rate is an integer multiple")
    world_rate_hz: float = param(default=100.0, unit="Hz", gt=0.0,
                                 doc="FOLLOW_TARGET / OBSTACLE_DISTANCE_3D rate")
    obstacle_range_m: float = param(default=10.0, unit="m", gt=0.0,
                                    doc="obstacle sensor range, to the obstacle's surface")
    step_timeout_s: float = param(default=10.0, unit="s", gt=0.0,
                                  doc="lockstep: longest wait for a vehicle's actuator answer")
    ground: bool = param(default=False,
                         doc="a ground plane at z = 0 (the paper's start dips below it, so off "
                         "by default; `run --wait-gcs` turns it on)")


@dataclass(frozen=True)
class FirmwareParams:
    """The optional ``[firmware]`` table: the vehicle process (``flightstack vehicle``)."""

    law: str = param(default="exchange", choices=("exchange", "jacobi"),
                     doc="distributed law: the paper's H^-1 with exchanged terms, or a "
                     "neighbour-only Jacobi solve of H a = r (docs/distributed.md)")
    position_divider: int = param(default=1, ge=1, le=50,
                                  doc="the position law and the bus run every this many "
                                  "loop steps (the attitude loop every step)")
    estimator: str = param(default="kf", choices=("kf", "truth"),
                           doc="position/velocity: filterpy KF (accelerometer + GPS) or "
                           "HIL_STATE_QUATERNION ground truth")
    attitude: str = param(default="truth", choices=("truth", "filter"),
                          doc="attitude: HIL_STATE_QUATERNION or the gyro/accel/mag filter")
    observer_lpf_wn: float = param(default=30.0, unit="rad/s", ge=0.0,
                                   doc="first-order low-pass on the disturbance estimates "
                                   "(0 = off); used only with sensor noise on")
    bus_timeout_s: float = param(default=2.0, unit="s", gt=0.0,
                                 doc="lockstep: longest wait for a neighbour's step k-1")
    bus_base_port: int = param(default=7450, ge=1024, le=65000,
                               doc="vehicle i listens on tcp/127.0.0.1:(bus_base_port + i)")
    bus_mode: str = param(default="peer", choices=("peer", "router"),
                          doc="Zenoh topology of `run`: a peer mesh on loopback, or clients of "
                          "one `flightstack router` process")
    router_port: int = param(default=7447, ge=1024, le=65000,
                             doc="bus_mode router: the router listens on tcp/127.0.0.1:router_port")
    bus_key: str = param(default="",
                         doc="swarm key file of the bus (hex, mode 0600), relative to the "
                         "scenario file's folder; empty: `run` draws a fresh key per run "
                         "(docs/security.md)")
    gcs_key: str = param(default="",
                         doc="MAVLink 2 signing key file of every vehicle's ground-station link "
                         "(64 hex digits, mode 0600), relative to the scenario file's folder; "
                         "empty: the link is unsigned (docs/security.md)")
    hil_base_port: int = param(default=4560, ge=1024, le=65000,
                               doc="SITL serves vehicle i on TCP 127.0.0.1:(hil_base_port + i)")
    gcs_base_port: int = param(default=18570, ge=1024, le=65000,
                               doc="vehicle i's ground-station link binds UDP "
                               "127.0.0.1:(gcs_base_port + i)")
    gcs_stream_port: int = param(default=14550, ge=0, le=65000,
                                 doc="where the GCS link streams until a ground station talks "
                                 "to it (QGroundControl's port; 0 = nowhere)")
    arm_at_start: bool = param(default=True,
                               doc="vehicles arm at t = 0 in FORMATION mode; false (or `run "
                               "--wait-gcs`): they wait disarmed for the ground station")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``path`` is the file it came from."""

    name: str
    path: Path
    duration_s: float
    settle_window_s: float
    g: float
    variant: str
    vehicle_file: Path
    timing: Timing
    topology: Topology
    vehicles: Vehicles
    disturbances: Disturbances
    leader: Leader
    obstacles: tuple[Obstacle, ...]
    apf: Apf
    observer_force: ObserverForce
    observer_torque: ObserverTorque
    position: PositionGains
    attitude: AttitudeGains
    engineered: EngineeredParams
    airframe: Airframe
    sitl: SitlParams = SitlParams()
    firmware: FirmwareParams = FirmwareParams()

    @property
    def n(self) -> int:
        """Number of vehicles N."""
        return self.topology.n

    @property
    def chi_mps(self) -> float:
        """chi of Eq. (38) for the swarm: the largest obstacle speed bound (0 without any)."""
        return max((ob.chi_mps for ob in self.obstacles), default=0.0)


# --------------------------------------------------------------------------------------------
# Generic section parser.


def toml_key(f: dataclasses.Field) -> str:
    """The TOML key of a dataclass field."""
    return f.metadata.get("key") or f.name


def _base_type(tp: Any) -> tuple[Any, bool]:
    """``(type, optional)`` of an annotation, unwrapping ``X | None``."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_range(file: str, key: str, value: Any, arr: np.ndarray, md: dict) -> None:
    for name, ok, words in (("gt", np.greater, "> "), ("ge", np.greater_equal, ">= "),
                            ("lt", np.less, "< "), ("le", np.less_equal, "<= ")):
        bound = md.get(name)
        if bound is not None and not np.all(ok(arr, bound)):
            raise ConfigError(file, key, value, f"must be {words}{bound:g}")


def _parse_array(file: str, key: str, value: Any, md: dict, dims: dict) -> np.ndarray:
    shape = md.get("shape")
    if shape is None:  # pragma: no cover - a programming error in a section dataclass
        raise TypeError(f"array field {key} declares no shape")

    def check(v: Any, depth: int) -> None:
        if depth < len(shape):
            if not isinstance(v, list):
                raise ConfigError(file, key, value, f"must be a {len(shape)}-D array "
                                  f"(nested lists) of shape {_shape_text(shape)}")
            for x in v:
                check(x, depth + 1)
        elif not _is_number(v):
            raise ConfigError(file, key, value, f"entries must be numbers, got {v!r}")

    check(value, 0)
    try:
        arr = np.array(value, dtype=np.float64)
    except ValueError:
        raise ConfigError(file, key, value, "ragged array: rows of different lengths") from None
    if arr.ndim != len(shape):
        raise ConfigError(file, key, value, f"must have shape {_shape_text(shape)}")
    for axis, (want, got) in enumerate(zip(shape, arr.shape, strict=True)):
        if isinstance(want, str):
            if want not in dims:
                dims[want] = (got, key)
            n, origin = dims[want]
            if got != n and origin == key:
                raise ConfigError(file, key, value, f"must have shape {_shape_text(shape)} "
                                  f"(the same {want} on every such axis), got {arr.shape}")
            if got != n:
                raise ConfigError(file, key, value,
                                  f"axis {axis} has length {got}, but {origin} gives "
                                  f"{want} = {n} (the number of vehicles)")
        elif got != want:
            raise ConfigError(file, key, value,
                              f"must have shape {_shape_text(shape)}, got {arr.shape}")
    if arr.size == 0:
        raise ConfigError(file, key, value, "must not be empty")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(file, key, value, "entries must be finite")
    if md.get("binary") and not np.all((arr == 0.0) | (arr == 1.0)):
        raise ConfigError(file, key, value, "entries must be 0 or 1")
    _check_range(file, key, value, arr, md)
    arr.setflags(write=False)
    return arr


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _parse_value(file: str, key: str, value: Any, tp: Any, md: dict, dims: dict) -> Any:
    if tp is float:
        if not _is_number(value):
            raise ConfigError(file, key, value, "must be a number")
        x = float(value)
        if not math.isfinite(x):
            raise ConfigError(file, key, value, "must be finite")
        _check_range(file, key, value, np.float64(x), md)
        return x
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, value, "must be an integer")
        _check_range(file, key, value, np.float64(value), md)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, value, "must be true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, value, "must be a string")
        choices = md.get("choices")
        if choices and value not in choices:
            raise ConfigError(file, key, value, f"must be one of {', '.join(choices)}")
        return value
    if tp is np.ndarray:
        return _parse_array(file, key, value, md, dims)
    if tp is Expr:
        return compile_expr(value, file, key)
    if typing.get_origin(tp) is tuple and all(a is Expr for a in typing.get_args(tp)):
        n = len(typing.get_args(tp))
        if not isinstance(value, list) or len(value) != n:
            raise ConfigError(file, key, value, f"must be a list of {n} expressions (strings)")
        return tuple(compile_expr(v, file, f"{key}[{i}]") for i, v in enumerate(value))
    raise TypeError(f"unsupported field type {tp!r} for {key}")  # pragma: no cover


def parse_section(cls: type, table: Any, file: str, prefix: str,
                  dims: dict | None = None) -> Any:
    """Build the frozen dataclass ``cls`` from the TOML ``table`` named ``prefix``.

    Unknown keys, missing keys without default, wrong types, non-finite numbers, values out of
    range and wrong shapes raise ``ConfigError(file, "prefix.key", value, reason)``. ``dims``
    binds symbolic dimensions such as ``"N"`` across sections: ``{"N": (n, "where from")}``.
    """
    dims = {} if dims is None else dims
    if not isinstance(table, dict):
        raise ConfigError(file, prefix, table, "must be a table ([" + prefix + "])")
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]
    by_key = {toml_key(f): f for f in fields}
    for k in table:
        if k not in by_key:
            near = difflib.get_close_matches(k, list(by_key), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            known = ", ".join(by_key) if by_key else "none"
            raise ConfigError(file, f"{prefix}.{k}", table[k],
                              f"unknown key{hint} (known keys: {known})")
    kwargs = {}
    for k, f in by_key.items():
        dotted = f"{prefix}.{k}"
        tp, _ = _base_type(hints[f.name])
        if k not in table:
            if f.default is MISSING and f.default_factory is MISSING:
                raise ConfigError(file, dotted, _MISSING_VALUE, "required key is missing")
            continue
        kwargs[f.name] = _parse_value(file, dotted, table[k], tp, dict(f.metadata), dims)
    return cls(**kwargs)


# --------------------------------------------------------------------------------------------
# Loader.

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
            raise ConfigError(file, k, _MISSING_VALUE, f"required section [{k}] is missing")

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
            raise ConfigError(file, f"observer.{k}", _MISSING_VALUE,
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
    _check_expressions_finite(file, duration, timing.dt_log_s,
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


def _check_expressions_finite(file: str, duration: float, dt: float,
                              groups: list[tuple[str, tuple[Expr, ...]]]) -> None:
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
