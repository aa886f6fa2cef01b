"""The sections of a scenario file: one frozen dataclass per TOML table, and :class:`Scenario`.

Field names are the TOML keys unless ``key=`` says otherwise; each field's ``param(...)``
(:mod:`flightstack.tomlfields`) gives its unit, range, shape and doc, which the loader
(:mod:`flightstack.scenario`) validates and ``docs/scenarios.md`` prints.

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

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flightstack.expr import Expr
from flightstack.tomlfields import param

if TYPE_CHECKING:  # imported lazily at run time (load_scenario)
    from mixers.vehicle import Airframe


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
    obstacle_band_m: float = param(default=0.2, unit="m", ge=0.0,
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
