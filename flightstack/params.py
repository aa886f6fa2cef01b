"""The MAVLink parameter table of a vehicle: one table -> the parameter protocol and its docs.

Each vehicle process is a MAVLink autopilot whose gains and limits are MAVLink parameters. This
module holds the ONE table of them (name, group, unit, range, default, target) as data:
:func:`param_specs` gives a scenario's :class:`ParamSpec` rows. The live values are a
:class:`flightstack.paramtable.ParamTable`: the firmware serves it with the parameter protocol
(``param_count`` / ``param_index``, PARAM_SET validated by its ``set``) and copies it into the
frozen NamedTuples the math kernels take (its ``apply``); :mod:`flightstack.paramfile` saves and
loads it in MAVProxy's file format, and :mod:`flightstack.paramdoc` generates
``docs/parameters.md`` (``python -m flightstack.params``).

The control law is Huang et al. 2020, "Finite-time formation tracking control with collision
avoidance for quadrotor UAVs", J. Franklin Inst., doi:10.1016/j.jfranklin.2020.01.014. The
defaults are what :func:`flightstack.setup.vehicle_setup` gives the engineered variant of a
scenario; the units and ranges reuse the scenario's ``param(...)`` metadata
(``flightstack.sections``), and the reason for every range bound the metadata does not give is
in :data:`RANGE_NOTES`.

Symbol table (paper -> parameter -> NamedTuple field):
``beta1, a, k, zeta, eta1, eta2, alpha1`` (Eq. (41)-(45)) -> ``POS_BETA1, POS_A, POS_K,
POS_ZETA, POS_ETA1, POS_ETA2, POS_ALPHA1`` -> ``PositionParams.<same>``; ``u_s`` (Remark 4) ->
``POS_U_S`` / ``ATT_U_S``; ``chi`` (Eq. (38)) -> ``POS_CHI`` -> ``PositionParams.chi``;
``beta2, b, lambda, eta4, eta5, alpha2`` (Eq. (48)-(50)) -> ``ATT_BETA2, ATT_B, ATT_LAMBDA,
ATT_ETA4, ATT_ETA5, ATT_ALPHA2`` -> ``AttitudeParams.beta2, b, lam, eta4, eta5, alpha2``;
``d, delta, kappa`` of the UAV, leader and obstacle fields (Eq. (10)-(18)) -> ``APF_D_*,
APF_DELTA_*, APF_KAPPA_*`` -> ``APFParams.d_*, delta_*, kappa_*``; ``k11..k14, alpha11``
(Eq. (24)-(27)) -> ``FOBS_K11..FOBS_K14, FOBS_ALPHA11`` -> ``ForceObserverParams``;
``k21..k24, alpha21`` (Eq. (33)-(36)) -> ``TOBS_K21..TOBS_K24, TOBS_ALPHA21`` ->
``TorqueObserverParams``. The engineered limits (``e_max``, ``apf_max``, ``apf_rate_max``,
``hysteresis``, ``local_apf``, ``wn``, ``tilt_max``, ``ua3_min``), the loop rate, firmware
settings and motor outputs are not in the paper.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass

from flightstack.errors import ConfigError

#: MAV_PARAM_TYPE_REAL32: every parameter travels as a float32, integer ones included.
MAV_PARAM_TYPE_REAL32 = 9
#: Longest MAVLink ``param_id`` (char[16], not NUL-terminated when 16 long).
PARAM_ID_LEN = 16

_DEG = math.pi / 180.0  # math.radians(x) is x * (pi / 180) in CPython: the same float


@dataclass(frozen=True)
class ParamSpec:
    """One MAVLink parameter: ``value in the NamedTuple = param value * scale``.

    ``target`` is ``"<tuple>.<field>"`` for the kernel NamedTuples (``pos``, ``att``, ``apf``,
    ``fobs``, ``tobs``) or ``"fw.*"``, ``"mot.*"``, ``"loop.*"`` for the firmware's scalars.
    ``min``/``max`` are inclusive. ``integer`` values are whole numbers (still sent as float32).
    """

    name: str
    group: str
    unit: str
    min: float
    max: float
    default: float
    doc: str
    target: str
    scale: float = 1.0
    integer: bool = False
    read_only: bool = False


#: Why each range is what it is (key -> reason); ``_ROWS`` name a key per parameter.
RANGE_NOTES: dict[str, str] = {
    "gain": "strictly positive (scenario: > 0); the inclusive floor 0.001 is the smallest value "
            "MAVProxy's 6-decimal files keep to 0.05 %; the ceiling is about ten times the larger "
            "of the paper's and the engineered value, to refuse slips (a gain typed 100x), not a "
            "stability bound",
    "exponent": "the open interval (0, 1) of the paper's theorems (scenario: > 0, < 1) made "
                "inclusive: [0.01, 0.99]",
    "bound_m": "engineered row-norm bound, > 0 (scenario); 100 m exceeds every e_X of the "
               "paper's start (~20 m), so the top of the range flies the literal law",
    "bound_apf": "engineered bound, > 0 (scenario); the top exceeds what the printed field "
                 "reaches at 2 m (zeta |grad U| ~ 1137 m/s), i.e. it is the literal law",
    "hysteresis": ">= 0 (scenario; 0 = literal switches); 5 m is two sensing radii",
    "chi": ">= 0 (scenario); 20 m/s is fifty times the paper's 0.4 m/s",
    "local_apf": "boolean: 0 = the literal law (everything through [H (x) I3]^-1), 1 = per vehicle",
    "filter_wn": "> 0 (scenario); 0.1 rad/s is a 10 s filter, 200 rad/s is faster than the "
                 "rotors (25 ms lag) can follow",
    "tilt": "(0, 90) deg (scenario); 5 deg leaves no lateral authority, 80 deg leaves 17 % "
            "of the thrust vertical",
    "ua3_min": "> 0 (scenario); kept below g: a floor at or above g would forbid every "
               "downward acceleration",
    "dist": "> 0 (scenario); 0.1 m is inside the 450 mm airframe, 50 m is five times the 10 m "
            "obstacle sensor range; each sensing radius must also exceed its danger radius "
            "(checked on set, as the scenario loader does)",
    "divider": "[1, 50] as firmware.position_divider; read-only because the bus step index is "
               "k // divider: every vehicle must use the same value for the whole flight",
    "lpf": ">= 0 (scenario; 0 = off); 500 rad/s is well below the Nyquist frequency of the "
           "500 Hz loop (pi/dt = 1571 rad/s)",
    "timeout": "> 0 (scenario); 10 ms is five periods of the paper's 500 Hz loop, 60 s "
               "catches a timeout typed in ms",
    "takeoff_alt": "PX4's MIS_TAKEOFF_ALT (MAVSDK's set_takeoff_altitude writes it); the "
                   "autopilot's NAV_TAKEOFF range: 0.5 m is well above the 0.15 m on-ground band, "
                   "50 m bounds a software-in-the-loop test field",
    "loop_rate": "read-only: 1 / timing.dt_control_s; 20 Hz is the slowest control period "
                 "flightstack sim accepts (0.05 s), 5000 Hz the 0.2 ms floor PX4 clamps dt to",
    "pwm_min": "800-1400 us, the lower half of the 800-2200 us RC pulse range ESCs accept; "
               "MOT_PWM_MIN < MOT_PWM_MAX is also checked on set",
    "pwm_max": "1600-2200 us, the upper half of the 800-2200 us RC pulse range ESCs accept; "
               "MOT_PWM_MIN < MOT_PWM_MAX is also checked on set",
    "spin_min": "fraction of the output range, [0, 1) in mixers.output; above 0.3 the idle "
                "floor eats a third of the range",
    "expo": "thrust-curve exponent, 0 = linear, 1 = quadratic: the [0, 1] that "
            "mixers.output.validate_output_params accepts",
    "slew": "0 = off; at 1000 /s the full range takes 1 ms, under one 500 Hz period (no effect)",
    "order": "0 paper (Eq. (6) numbering), 1 PX4 quad plus, 2 ArduPilot quad plus",
    "omega": "read-only: the vehicle file's physical rotor limits; the range only brackets "
             "physical values (10000 rad/s = 95 500 rpm)",
    "thrust_frac": "(0, 1] (scenario); below 0.1 no practical quadrotor hovers",
}

# One row per parameter: (name, target, source, unit, min, max, range note, doc, extras).
# ``source``: dotted path into the Scenario whose value is the default (its param() metadata
# gives the unit when ``unit`` is None), or a number (a firmware constant), or
# ``"1/timing.dt_control_s"``. ``extras``: ParamSpec keyword arguments (scale, integer,
# read_only).
_ROWS: tuple[tuple, ...] = (
    # --- position law, Eq. (41)-(45), (68)-(69)
    ("POS_BETA1", "pos.beta1", "engineered.beta1", "", 0.001, 100.0, "gain",
     "beta1 of the sliding surface s_X (Eq. (41)); engineered default", {}),
    ("POS_A", "pos.a", "engineered.a", "", 0.001, 50.0, "gain",
     "a of the sliding surface s_X (Eq. (41)); engineered default", {}),
    ("POS_K", "pos.k", "position.k", "", 0.01, 0.99, "exponent",
     "k, the exponent of |e_X|^k in s_X (Eq. (41))", {}),
    ("POS_ZETA", "pos.zeta", "position.zeta", "", 0.001, 500.0, "gain",
     "zeta, weight of the APF gradient in s_X (Eq. (41))", {}),
    ("POS_ETA1", "pos.eta1", "engineered.eta1", "", 0.001, 100.0, "gain",
     "eta1 of the reaching law (Eq. (45)); engineered default", {}),
    ("POS_ETA2", "pos.eta2", "position.eta2", "", 0.001, 10.0, "gain",
     "eta2 of the reaching law (Eq. (45))", {}),
    ("POS_ALPHA1", "pos.alpha1", "position.alpha1", "", 0.01, 0.99, "exponent",
     "alpha1, reaching-law exponent (Eq. (45))", {}),
    ("POS_U_S", "pos.u_s", "position.u_s", "", 0.001, 1000.0, "gain",
     "u_s, Remark 4 saturation of |e_X|^(k-1) e_dot_X (Eq. (68))", {}),
    ("POS_CHI", "pos.chi", "chi_mps", "m/s", 0.0, 20.0, "chi",
     "chi, bound on every component of the obstacle velocity (Eq. (38))", {}),
    ("POS_E_MAX", "pos.e_max", "engineered.e_max", None, 0.01, 100.0, "bound_m",
     "row-norm bound of e_X fed to s_X (engineered)", {}),
    ("POS_APF_MAX", "pos.apf_max", "engineered.apf_max", None, 0.01, 2000.0, "bound_apf",
     "row-norm bound of zeta grad U in s_X (engineered)", {}),
    ("POS_APF_RATE_MAX", "pos.apf_rate_max", "engineered.apf_rate_max", None, 0.01, 10000.0,
     "bound_apf", "row-norm bound of the APF part of P-dot (engineered)", {}),
    ("POS_HYST", "pos.hysteresis", "engineered.hysteresis", None, 0.0, 5.0, "hysteresis",
     "sigma / q switch hysteresis beyond the sensing radius (engineered)", {}),
    ("POS_LOCAL_APF", "pos.local_apf", "engineered.local_apf", "", 0.0, 1.0, "local_apf",
     "1: APF and q terms per vehicle, 0: through [H (x) I3]^-1 (engineered)",
     {"integer": True}),
    ("POS_Q_NORM", "pos.q_norm_ratio", "engineered.q_norm_ratio", "", 0.0, 1.0, "local_apf",
     "1: Eq. (42)'s q weight as the bounded norm ratio, 0: the paper's componentwise ratio "
     "(engineered)", {"integer": True}),
    ("POS_SLOT_SURF", "pos.slot_surface", "engineered.slot_surface", "", 0.0, 1.0, "local_apf",
     "1: the formation surface on the own slot error X_i - X_t - h_i (Extension F), 0: on e_X "
     "through [H (x) I3]^-1 (engineered)", {"integer": True}),
    # --- attitude law, Eq. (46)-(50)
    ("ATT_BETA2", "att.beta2", "engineered.beta2", "", 0.001, 100.0, "gain",
     "beta2 of the attitude sliding surface (Eq. (48)); engineered default", {}),
    ("ATT_B", "att.b", "attitude.b", "", 0.001, 50.0, "gain",
     "b of the attitude sliding surface (Eq. (48))", {}),
    ("ATT_LAMBDA", "att.lam", "attitude.lam", "", 0.01, 0.99, "exponent",
     "lambda, exponent of |e|^lambda in the attitude surface (Eq. (48))", {}),
    ("ATT_ETA4", "att.eta4", "engineered.eta4", "", 0.001, 200.0, "gain",
     "eta4 of the attitude reaching law (Eq. (50)); engineered default", {}),
    ("ATT_ETA5", "att.eta5", "attitude.eta5", "", 0.001, 10.0, "gain",
     "eta5 of the attitude reaching law (Eq. (50))", {}),
    ("ATT_ALPHA2", "att.alpha2", "attitude.alpha2", "", 0.01, 0.99, "exponent",
     "alpha2, attitude reaching-law exponent (Eq. (50))", {}),
    ("ATT_U_S", "att.u_s", "attitude.u_s", "", 0.001, 1000.0, "gain",
     "attitude twin of Remark 4's u_s", {}),
    ("ATT_FILT_WN", "att.wn", "engineered.filter_wn", None, 0.1, 200.0, "filter_wn",
     "attitude-command filter natural frequency (engineered)", {}),
    ("ATT_TILT_MAX", "att.tilt_max", "engineered.tilt_max_deg", None, 5.0, 80.0, "tilt",
     "largest commanded tilt (engineered); the kernel takes rad", {"scale": _DEG}),
    ("ATT_UA3_MIN", "att.ua3_min", "engineered.ua3_min", None, 0.1, 9.0, "ua3_min",
     "smallest vertical specific-force demand kept by Eq. (46) (engineered)", {}),
    # --- artificial potential fields, Eq. (10)-(18)
    ("APF_D_UAV", "apf.d_uav", "apf.danger_uav_m", None, 0.1, 50.0, "dist",
     "d, UAV-UAV danger radius", {}),
    ("APF_DELTA_UAV", "apf.delta_uav", "apf.sensing_uav_m", None, 0.1, 50.0, "dist",
     "delta, UAV-UAV sensing radius", {}),
    ("APF_KAPPA_UAV", "apf.kappa_uav", "apf.kappa_uav", "", 0.001, 100.0, "gain",
     "kappa_ij, UAV-UAV field weight", {}),
    ("APF_D_LEADER", "apf.d_leader", "apf.danger_leader_m", None, 0.1, 50.0, "dist",
     "d, UAV-leader danger radius", {}),
    ("APF_DELTA_LEADER", "apf.delta_leader", "apf.sensing_leader_m", None, 0.1, 50.0, "dist",
     "delta, UAV-leader sensing radius", {}),
    ("APF_KAPPA_LEADER", "apf.kappa_leader", "apf.kappa_leader", "", 0.001, 100.0, "gain",
     "kappa_it, UAV-leader field weight", {}),
    ("APF_D_OBS", "apf.d_obs", "apf.danger_obstacle_m", None, 0.1, 50.0, "dist",
     "d, UAV-obstacle danger radius (to the obstacle's surface)", {}),
    ("APF_DELTA_OBS", "apf.delta_obs", "apf.sensing_obstacle_m", None, 0.1, 50.0, "dist",
     "delta, UAV-obstacle sensing radius (to the obstacle's surface)", {}),
    ("APF_KAPPA_OBS", "apf.kappa_obs", "apf.kappa_obstacle", "", 0.001, 100.0, "gain",
     "kappa_io, UAV-obstacle field weight", {}),
    # --- force observer, Eq. (24)-(27)
    ("FOBS_K11", "fobs.k11", "observer_force.k11", "1/s", 0.001, 100.0, "gain",
     "k11 (Eq. (24))", {}),
    ("FOBS_K12", "fobs.k12", "observer_force.k12", "", 0.001, 100.0, "gain",
     "k12, y1 = k12 x_e (Eq. (25))", {}),
    ("FOBS_K13", "fobs.k13", "observer_force.k13", "1/s", 0.001, 1000.0, "gain",
     "k13 (Eq. (25))", {}),
    ("FOBS_K14", "fobs.k14", "observer_force.k14", "", 0.001, 100.0, "gain",
     "k14 (Eq. (25)), unit (m/s)^(1-alpha11)/s", {}),
    ("FOBS_ALPHA11", "fobs.alpha11", "observer_force.alpha11", "", 0.01, 0.99, "exponent",
     "alpha11 (Eq. (25), Theorem 1)", {}),
    # --- torque observer, Eq. (33)-(36)
    ("TOBS_K21", "tobs.k21", "observer_torque.k21", "1/s", 0.001, 100.0, "gain",
     "k21 (Eq. (33))", {}),
    ("TOBS_K22", "tobs.k22", "observer_torque.k22", "", 0.001, 100.0, "gain",
     "k22, y2 = k22 theta_e (Eq. (35))", {}),
    ("TOBS_K23", "tobs.k23", "observer_torque.k23", "1/s", 0.001, 1000.0, "gain",
     "k23 (Eq. (35))", {}),
    ("TOBS_K24", "tobs.k24", "observer_torque.k24", "", 0.001, 100.0, "gain",
     "k24 (Eq. (35)), unit (N m)^(1-alpha21)/s", {}),
    ("TOBS_ALPHA21", "tobs.alpha21", "observer_torque.alpha21", "", 0.01, 0.99, "exponent",
     "alpha21 (Eq. (35), Theorem 2)", {}),
    # --- firmware
    ("FW_POS_DIV", "fw.position_divider", "firmware.position_divider", "", 1.0, 50.0,
     "divider", "the position law and the bus run every this many loop steps",
     {"integer": True, "read_only": True}),
    ("FW_OBS_LPF_WN", "fw.observer_lpf_wn", "firmware.observer_lpf_wn", None, 0.0, 500.0,
     "lpf", "low-pass on the disturbance estimates, 0 = off (used with sensor noise on)", {}),
    ("FW_BUS_TIMEOUT", "fw.bus_timeout_s", "firmware.bus_timeout_s", None, 0.01, 60.0,
     "timeout", "lockstep: longest wait for a neighbour's previous bus step", {}),
    ("MIS_TAKEOFF_ALT", "fw.takeoff_alt_m", 2.5, "m", 0.5, 50.0, "takeoff_alt",
     "NAV_TAKEOFF altitude above home when the command gives none (NaN), as PX4's",
     {}),
    ("LOOP_RATE", "loop.rate_hz", "1/timing.dt_control_s", "Hz", 20.0, 5000.0, "loop_rate",
     "control loop rate (observers and laws); set by the scenario", {"read_only": True}),
    # --- mixer and motor outputs
    ("MOT_PWM_MIN", "mot.pwm_min_us", "airframe.pwm_min_us", None, 800.0, 1400.0, "pwm_min",
     "ESC pulse width at omega_min", {}),
    ("MOT_PWM_MAX", "mot.pwm_max_us", "airframe.pwm_max_us", None, 1600.0, 2200.0, "pwm_max",
     "ESC pulse width at omega_max", {}),
    ("MOT_SPIN_MIN", "mot.spin_min", 0.1, "", 0.0, 0.3, "spin_min",
     "lowest normalised motor output while armed", {}),
    ("MOT_THST_EXPO", "mot.thrust_expo", 0.0, "", 0.0, 1.0, "expo",
     "thrust-curve exponent of the normalised output, 0 = linear", {}),
    ("MOT_SLEW_RATE", "mot.slew_rate", 0.0, "1/s", 0.0, 1000.0, "slew",
     "largest change of a normalised motor output per second, 0 = off", {}),
    ("MOT_ORDER", "mot.order", 0.0, "", 0.0, 2.0, "order",
     "motor output order: 0 paper, 1 px4_plus, 2 ardupilot_plus", {"integer": True}),
    ("MOT_OMEGA_MIN", "mot.omega_min", "airframe.omega_min", None, 0.0, 10000.0, "omega",
     "lowest rotor speed in flight (physical)", {"read_only": True}),
    ("MOT_OMEGA_MAX", "mot.omega_max", "airframe.omega_max", None, 0.0, 10000.0, "omega",
     "highest rotor speed (physical)", {"read_only": True}),
    ("MOT_THST_MAX", "mot.thrust_max_frac", "engineered.thrust_max_frac", "", 0.1, 1.0,
     "thrust_frac", "collective thrust cap as a fraction of 4 kf omega_max^2", {}),
)

#: Pairs (lower, upper) that must satisfy value(lower) < value(upper) after every set.
CONSTRAINTS: tuple[tuple[str, str], ...] = (
    ("APF_D_UAV", "APF_DELTA_UAV"),
    ("APF_D_LEADER", "APF_DELTA_LEADER"),
    ("APF_D_OBS", "APF_DELTA_OBS"),
    ("MOT_PWM_MIN", "MOT_PWM_MAX"),
)


def source_of(name: str) -> str | float:
    """The scenario path (``"engineered.beta1"``) or constant a parameter's default comes from."""
    for row in _ROWS:
        if row[0] == name:
            return row[2]
    raise KeyError(name)


def range_note_key(name: str) -> str:
    """The :data:`RANGE_NOTES` key explaining the range of parameter ``name``."""
    for row in _ROWS:
        if row[0] == name:
            return row[6]
    raise KeyError(name)


def range_note(name: str) -> str:
    """Why the parameter ``name`` has its range (:data:`RANGE_NOTES`)."""
    return RANGE_NOTES[range_note_key(name)]


def source_metadata(scn, source: str) -> dict:
    """The ``param(...)`` metadata (unit, gt/ge/lt/le, doc) of a scenario path; {} if none."""
    if source.startswith("1/") or "." not in source:
        return {}
    section, _, key = source.partition(".")
    if section == "airframe":
        from mixers.vehicle import AIRFRAME_KEYS

        unit, doc = AIRFRAME_KEYS[key]
        return {"unit": unit, "doc": doc}
    obj = getattr(scn, section)
    for f in dataclasses.fields(obj):
        if f.name == key:
            return dict(f.metadata)
    return {}


def _source_value(scn, source: str | float) -> float:
    if not isinstance(source, str):
        return float(source)
    if source.startswith("1/"):
        section, _, key = source[2:].partition(".")
        # rate = 1 / period, rounded to 1 uHz so that 1 / 0.002 reads 500
        return round(1.0 / float(getattr(getattr(scn, section), key)), 6)
    if "." not in source:
        # a property of the scenario itself (e.g. chi_mps, the obstacles' largest bound)
        return float(getattr(scn, source))
    section, _, key = source.partition(".")
    return float(getattr(getattr(scn, section), key))


def param_specs(scn) -> tuple[ParamSpec, ...]:
    """The parameter table of scenario ``scn``, ordered by group, then name.

    Defaults are the engineered variant's values (what
    :func:`flightstack.setup.vehicle_setup` gives it).
    Raises :class:`ConfigError` when a scenario value lies outside its parameter's range.
    """
    specs = []
    for name, target, source, unit, lo, hi, _note, doc, extras in _ROWS:
        default = _source_value(scn, source)
        md = source_metadata(scn, source) if isinstance(source, str) else {}
        if unit is None:
            unit = md.get("unit", "")
        if not lo <= default <= hi:
            raise ConfigError(str(getattr(scn, "path", "")), str(source), default,
                              f"outside the range [{lo:g}, {hi:g}] of parameter {name}")
        specs.append(ParamSpec(name=name, group=name.split("_", 1)[0], unit=unit, min=lo,
                               max=hi, default=default, doc=doc, target=target, **extras))
    specs.sort(key=lambda s: (s.group, s.name))
    return tuple(specs)


def main(argv: list[str] | None = None) -> int:
    """``python -m flightstack.params [SCENARIO]``: print the parameter Markdown
    (:func:`flightstack.paramdoc.parameters_markdown`)."""
    from flightstack.paramdoc import parameters_markdown
    from flightstack.scenario import load_scenario

    args = sys.argv[1:] if argv is None else argv
    scn = load_scenario(args[0] if args else "paper")
    sys.stdout.write(parameters_markdown(scn))
    return 0


if __name__ == "__main__":
    sys.exit(main())
