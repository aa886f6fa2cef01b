"""Vehicle file (TOML) -> validated, frozen :class:`Airframe`.

One vehicle file feeds both the mixer (Eq. (6), ``mixers.allocation``) and the plant
(``sitl.dynamics``) of Huang et al. 2020 (doi:10.1016/j.jfranklin.2020.01.014), which gives
none of these values; ``scenarios/quad_1200g.toml`` documents the chosen ones and their sources.

File layout: an ``[airframe]`` table holding exactly the keys of :data:`AIRFRAME_KEYS`, and an
optional ``[sensors]`` table read by :func:`load_sensors` into :class:`SensorModel` (noise,
biases), which the SITL's sensors draw from and the firmware's filters are tuned to.
Every mistake raises :class:`flightstack.errors.ConfigError` naming file, key, value, reason.

Symbol table (paper -> code): k_if -> ``kf``, k_itau -> ``ktau``, l_i -> ``arm_l``; rotor
limits, motor lag and PWM range are not in the paper.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from flightstack.errors import ConfigError
from flightstack.tomlfields import param, parse_section

#: Keys of the ``[airframe]`` table: name -> (unit, description).
AIRFRAME_KEYS: dict[str, tuple[str, str]] = {
    "kf": ("N/(rad/s)^2", "rotor thrust coefficient, T_j = kf w_j^2 (Eq. (6))"),
    "ktau": ("N m/(rad/s)^2", "rotor reaction-torque coefficient, Q_j = ktau w_j^2 (Eq. (6))"),
    "arm_l": ("m", "rotor-to-centre distance l (Eq. (6))"),
    "omega_min": ("rad/s", "lowest rotor speed in flight (armed idle)"),
    "omega_max": ("rad/s", "highest rotor speed"),
    "tau_motor": ("s", "first-order motor time constant"),
    "pwm_min_us": ("us", "ESC pulse width of a stopped (disarmed) motor"),
    "pwm_max_us": ("us", "ESC pulse width at omega_max"),
}

#: Physical ranges of the coefficients and the geometry (from sub-100 g micro quadrotors to
#: heavy-lift octo-class rotors); outside them a value is a typo or a unit mistake.
PHYSICAL_RANGES: dict[str, tuple[float, float]] = {
    "kf": (1e-9, 1e-2),
    "ktau": (1e-12, 1e-3),
    "arm_l": (0.01, 10.0),
    "omega_max": (10.0, 1e5),
    "tau_motor": (1e-4, 5.0),
}

#: Keys that may be zero (all others must be strictly positive).
_NON_NEGATIVE_KEYS = frozenset({"omega_min"})


@dataclass(frozen=True)
class Airframe:
    """Rotor geometry, coefficients and limits of one quadrotor type (SI; PWM in us)."""

    kf: float
    ktau: float
    arm_l: float
    omega_min: float
    omega_max: float
    tau_motor: float
    pwm_min_us: float
    pwm_max_us: float
    source: str

    @property
    def thrust_max(self) -> float:
        """Total thrust with every rotor at ``omega_max`` [N] (Eq. (6))."""
        return 4.0 * self.kf * self.omega_max**2

    @property
    def thrust_min(self) -> float:
        """Total thrust with every rotor at ``omega_min`` [N] (Eq. (6))."""
        return 4.0 * self.kf * self.omega_min**2


def _number(file: str, key: str, value: object) -> float:
    """A finite TOML int or float as ``float``; anything else raises ConfigError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(file, key, value, "must be a number")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(file, key, value, "must be finite")
    return x


def load_vehicle(path: str | Path) -> Airframe:
    """Read and validate a vehicle file; raise ConfigError on any mistake."""
    file = str(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError as exc:
        raise ConfigError(file, "<file>", file, "file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "<file>", file, f"not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(file, "<file>", file,
                          f"not UTF-8 text (byte offset {exc.start})") from exc
    except OSError as exc:
        raise ConfigError(file, "<file>", file, f"cannot read: {exc.strerror or exc}") from exc

    for top in doc:
        if top not in ("airframe", "sensors"):
            raise ConfigError(file, top, doc[top],
                              "unknown key (expected [airframe] and optionally [sensors])")
    if "airframe" not in doc:
        raise ConfigError(file, "airframe", None, "missing table [airframe]")
    table = doc["airframe"]
    if not isinstance(table, dict):
        raise ConfigError(file, "airframe", table, "must be a table")

    for key in table:
        if key not in AIRFRAME_KEYS:
            raise ConfigError(file, f"airframe.{key}", table[key],
                              f"unknown key (known: {', '.join(AIRFRAME_KEYS)})")
    values: dict[str, float] = {}
    for key, (unit, _desc) in AIRFRAME_KEYS.items():
        full = f"airframe.{key}"
        if key not in table:
            raise ConfigError(file, full, None, f"missing key [{unit}]")
        x = _number(file, full, table[key])
        if key in _NON_NEGATIVE_KEYS:
            if x < 0.0:
                raise ConfigError(file, full, table[key], f"must be >= 0 [{unit}]")
        elif x <= 0.0:
            raise ConfigError(file, full, table[key], f"must be > 0 [{unit}]")
        if key in PHYSICAL_RANGES:
            lo, hi = PHYSICAL_RANGES[key]
            if not lo <= x <= hi:
                raise ConfigError(file, full, table[key],
                                  f"outside the physical range [{lo:g}, {hi:g}] {unit}")
        values[key] = x

    if values["omega_min"] >= values["omega_max"]:
        raise ConfigError(file, "airframe.omega_min", table["omega_min"],
                          f"must be < omega_max = {values['omega_max']}")
    if values["pwm_min_us"] >= values["pwm_max_us"]:
        raise ConfigError(file, "airframe.pwm_min_us", table["pwm_min_us"],
                          f"must be < pwm_max_us = {values['pwm_max_us']}")
    return Airframe(source=file, **values)


#: Earth's magnetic field at the default home (Zurich, WMM 2025: ~0.216 G north, ~0.424 G
#: down, declination ~3 deg, neglected), world ENU, gauss.
MAG_FIELD_W = (0.0, 0.216, -0.424)


@dataclass(frozen=True)
class SensorModel:
    """The ``[sensors]`` table of a vehicle file (discrete-time standard deviations)."""

    accel_noise_std: float = param(
        default=0.0416, unit="m/s^2", ge=0.0,
        doc="white noise per sample; PX4 SITL's 0.00186 m/s^2/sqrt(Hz) at 500 Hz")
    accel_bias_std: float = param(default=0.01, unit="m/s^2", ge=0.0, doc="turn-on bias")
    gyro_noise_std: float = param(
        default=0.0042, unit="rad/s", ge=0.0,
        doc="white noise per sample; PX4 SITL's 0.000187 rad/s/sqrt(Hz) at 500 Hz")
    gyro_bias_std: float = param(default=0.001, unit="rad/s", ge=0.0, doc="turn-on bias")
    mag_noise_std: float = param(default=0.002, unit="gauss", ge=0.0, doc="white noise")
    baro_noise_std: float = param(default=0.05, unit="m", ge=0.0,
                                  doc="white noise of the pressure altitude")
    gps_pos_std: float = param(default=0.02, unit="m", ge=0.0,
                               doc="horizontal position noise (RTK-class receiver)")
    gps_alt_std: float = param(default=0.03, unit="m", ge=0.0, doc="vertical position noise")
    gps_vel_std: float = param(default=0.02, unit="m/s", ge=0.0, doc="velocity noise")


def load_sensors(vehicle_file: str | Path) -> SensorModel:
    """The ``[sensors]`` table of ``vehicle_file`` (defaults when absent); ConfigError if wrong."""
    file = str(vehicle_file)
    with open(vehicle_file, "rb") as fh:
        doc = tomllib.load(fh)
    return parse_section(SensorModel, doc.get("sensors", {}), file, "sensors", {})
