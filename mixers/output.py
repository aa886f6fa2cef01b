"""Motor output stage: rotor speeds of Eq. (6) -> normalised ESC commands -> PWM (numpy only).

Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking control with
collision avoidance for quadrotor UAVs", J. Franklin Inst. (2020),
doi:10.1016/j.jfranklin.2020.01.014. The paper stops at the rotor speeds of its Eq. (6)
(``mixers.allocation``); what an ESC takes is not in the paper. This module is the output stage
PX4 and ArduPilot put after their mixers, in five steps (docs/outputs.md, numbered O1-O5):

    O1  thrust fraction     t   = (w^2 - w_min^2) / (w_max^2 - w_min^2)          in [0, 1]
    O2  thrust curve        t   = (1 - k) c + k c^2, inverted exactly for c      in [0, 1]
    O3  idle spin           out = s_min + (1 - s_min) c   (armed);  out = 0 (disarmed)
    O4  slew limit          |out_k - out_{k-1}| <= r dt   (armed steps; r = 0: off)
    O5  pulse width         pwm = pwm_min + out (pwm_max - pwm_min)  [us]

plus the motor orderings of PX4's "Quadrotor +" and ArduPilot's QUAD PLUS (O6, ``reorder``).
Plain numpy, no I/O, not a numba kernel. Every function works elementwise on arrays (the rotor
axis last where it matters), so one call serves one vehicle ``(4,)`` or a log ``(samples, N, 4)``.

Symbol table (paper / docs -> code)
===================================
=========================  =========================================================
paper / docs/outputs.md    code
=========================  =========================================================
w_i1 .. w_i4 (Eq. (6))     ``omega`` (4,) rad/s, rotor j+1 in Eq. (6)'s numbering
w_min, w_max               ``p.omega_min``, ``p.omega_max`` rad/s (vehicle file)
t                          thrust fraction, ``thrust_fraction(omega, p)``
k                          ``p.thrust_expo`` (MOT_THST_EXPO / THR_MDL_FAC)
c                          normalised command after the thrust curve
s_min                      ``p.spin_min`` (MOT_SPIN_MIN)
out                        normalised ESC output, 0 = stopped, 1 = full
r                          ``p.slew_rate`` 1/s (normalised units per second)
pwm_min, pwm_max           ``p.pwm_min_us``, ``p.pwm_max_us`` us
=========================  =========================================================
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class OutputParams(NamedTuple):
    """Output-stage parameters (validate with :func:`validate_output_params`).

    ``omega_min`` is the armed idle speed; it maps to ``out = spin_min``. ``slew_rate`` is in
    normalised units per second (1/s); 0 switches the slew limit off.
    """

    omega_min: float
    omega_max: float
    pwm_min_us: float
    pwm_max_us: float
    spin_min: float = 0.1
    thrust_expo: float = 0.0
    slew_rate: float = 0.0


class OutputState(NamedTuple):
    """Last normalised output per rotor (4,) (0 = stopped), in Eq. (6)'s rotor numbering."""

    out: np.ndarray


def _clip(x, lo, hi):
    """``np.clip`` for the 4-element arrays here (same result, NaN kept; np.clip is ~5x slower
    on small arrays and this runs per loop step)."""
    return np.minimum(np.maximum(x, lo), hi)


def _finite(name: str, value: float) -> float:
    x = float(value)
    if not np.isfinite(x):
        raise ValueError(f"{name} = {value!r}: must be finite")
    return x


def _check_expo(k: float) -> float:
    k = _finite("thrust_expo", k)
    if not 0.0 <= k <= 1.0:
        raise ValueError(f"thrust_expo = {k!r}: must be in [0, 1] (0 = linear, 1 = quadratic)")
    return k


def validate_output_params(p: OutputParams) -> OutputParams:
    """Return ``p`` unchanged if it is consistent; raise ValueError naming the field otherwise.

    Every function here validates its parameters; a parameter set already found valid is
    remembered (it runs per loop step), so the check costs a lookup after the first call.
    """
    if p in _VALIDATED:
        return p
    _validate(p)
    if len(_VALIDATED) > 64:
        _VALIDATED.clear()
    _VALIDATED.add(p)
    return p


_VALIDATED: set = set()


def _validate(p: OutputParams) -> None:
    w_min = _finite("omega_min", p.omega_min)
    w_max = _finite("omega_max", p.omega_max)
    pwm_min = _finite("pwm_min_us", p.pwm_min_us)
    pwm_max = _finite("pwm_max_us", p.pwm_max_us)
    spin_min = _finite("spin_min", p.spin_min)
    slew = _finite("slew_rate", p.slew_rate)
    if w_min < 0.0:
        raise ValueError(f"omega_min = {w_min!r} rad/s: must be >= 0")
    if not w_min < w_max:
        raise ValueError(f"omega_min = {w_min!r} rad/s: must be < omega_max = {w_max!r} rad/s")
    if not pwm_min < pwm_max:
        raise ValueError(f"pwm_min_us = {pwm_min!r}: must be < pwm_max_us = {pwm_max!r}")
    if not 0.0 <= spin_min < 1.0:
        raise ValueError(f"spin_min = {spin_min!r}: must be in [0, 1)")
    _check_expo(p.thrust_expo)
    if slew < 0.0:
        raise ValueError(f"slew_rate = {slew!r} 1/s: must be >= 0 (0 = off)")


def output_params_from_airframe(af, spin_min=0.1, thrust_expo=0.0, slew_rate=0.0) -> OutputParams:
    """Validated :class:`OutputParams` from a ``mixers.vehicle.Airframe`` and the output knobs."""
    p = OutputParams(
        omega_min=float(af.omega_min),
        omega_max=float(af.omega_max),
        pwm_min_us=float(af.pwm_min_us),
        pwm_max_us=float(af.pwm_max_us),
        spin_min=float(spin_min),
        thrust_expo=float(thrust_expo),
        slew_rate=float(slew_rate),
    )
    return validate_output_params(p)


# --- O1: thrust fraction ------------------------------------------------------------------

def thrust_fraction(omega, p: OutputParams) -> np.ndarray:
    """O1 (rotor thrust ``kf w^2`` of Eq. (6), normalised): ``t`` in [0, 1] from ``omega``.

    Speeds outside ``[omega_min, omega_max]`` are clipped; a non-finite speed gives ``t = 0``
    (idle), so no NaN ever reaches an ESC.
    """
    w = np.asarray(omega, dtype=float)
    s_min = p.omega_min * p.omega_min
    s_max = p.omega_max * p.omega_max
    with np.errstate(over="ignore", invalid="ignore"):  # inf / NaN speeds are handled below
        # t = (w^2 - w_min^2) / (w_max^2 - w_min^2)
        t = (w * w - s_min) / (s_max - s_min)
    return np.where(np.isfinite(t), _clip(t, 0.0, 1.0), 0.0)


def speed_from_thrust_fraction(t, p: OutputParams) -> np.ndarray:
    """O1 inverted: ``omega = sqrt(w_min^2 + t (w_max^2 - w_min^2))``, ``t`` clipped to [0, 1]."""
    tc = _clip(np.asarray(t, dtype=float), 0.0, 1.0)
    s_min = p.omega_min * p.omega_min
    s_max = p.omega_max * p.omega_max
    # w = sqrt(w_min^2 + t (w_max^2 - w_min^2))
    return np.sqrt(s_min + tc * (s_max - s_min))


# --- O2: thrust curve ---------------------------------------------------------------------

def thrust_curve(c, k) -> np.ndarray:
    """O2 (MOT_THST_EXPO / THR_MDL_FAC model): thrust fraction ``t`` from command ``c``.

    ``c`` is clipped to [0, 1]; ``k`` in [0, 1] (0 linear, 1 quadratic).
    """
    k = _check_expo(k)
    cc = _clip(np.asarray(c, dtype=float), 0.0, 1.0)
    # t = (1 - k) c + k c^2
    return (1.0 - k) * cc + k * cc * cc


def thrust_curve_inverse(t, k) -> np.ndarray:
    """O2 inverted exactly: the root ``c`` in [0, 1] of ``k c^2 + (1 - k) c - t = 0``.

    The textbook root ``c = (-(1-k) + sqrt((1-k)^2 + 4 k t)) / (2 k)`` cancels catastrophically
    as ``k -> 0`` (and is 0/0 at ``k = 0``); multiplying numerator and denominator by
    ``(1-k) + sqrt(...)`` gives the same root as ``c = 2 t / ((1-k) + sqrt((1-k)^2 + 4 k t))``,
    exact at ``k = 0`` (``c = t``) and at ``k = 1`` (``c = sqrt(t)``); its denominator vanishes
    only at ``k = 1, t = 0``, where ``c = 0``. ``t`` is clipped to [0, 1].
    """
    k = _check_expo(k)
    tc = _clip(np.asarray(t, dtype=float), 0.0, 1.0)
    b = 1.0 - k
    # c = (-(1-k) + sqrt((1-k)^2 + 4 k t)) / (2 k)  ==  2 t / ((1-k) + sqrt((1-k)^2 + 4 k t))
    den = b + np.sqrt(b * b + 4.0 * k * tc)
    c = np.divide(2.0 * tc, den, out=np.zeros_like(tc), where=den > 0.0)
    return _clip(c, 0.0, 1.0)


# --- O3: idle spin, armed / disarmed ------------------------------------------------------

def normalised_from_speed(omega, armed, p: OutputParams) -> np.ndarray:
    """O1-O3 (no slew): normalised output ``out`` from rotor speeds ``omega`` (4,) rad/s.

    Armed: ``out = s_min + (1 - s_min) c`` in [spin_min, 1] (``omega_min -> spin_min``,
    ``omega_max -> 1``). Disarmed: ``out = 0`` whatever ``omega``.
    """
    validate_output_params(p)
    w = np.asarray(omega, dtype=float)
    if not armed:
        return np.zeros(w.shape)
    c = thrust_curve_inverse(thrust_fraction(w, p), p.thrust_expo)
    # out = s_min + (1 - s_min) c
    out = p.spin_min + (1.0 - p.spin_min) * c
    return _clip(out, p.spin_min, 1.0)


def speed_from_normalised(out, p: OutputParams) -> np.ndarray:
    """O3, O2, O1 inverted: rotor speeds (rad/s) from armed outputs ``out`` in [spin_min, 1].

    ``c = (out - s_min) / (1 - s_min)``, ``t = (1 - k) c + k c^2``,
    ``omega = sqrt(w_min^2 + t (w_max^2 - w_min^2))``. Outputs below ``spin_min`` (a disarmed 0
    included) are clipped to idle and give ``omega_min``: a stopped motor is not a speed command.
    """
    validate_output_params(p)
    o = np.asarray(out, dtype=float)
    # c = (out - s_min) / (1 - s_min)
    c = (o - p.spin_min) / (1.0 - p.spin_min)
    t = thrust_curve(c, p.thrust_expo)
    return speed_from_thrust_fraction(t, p)


# --- O5: pulse width ----------------------------------------------------------------------

def pwm_from_normalised(out, p: OutputParams) -> np.ndarray:
    """O5: ``pwm_us = pwm_min + out (pwm_max - pwm_min)`` (float us), ``out`` clipped to [0, 1].

    ``out = 0`` gives ``pwm_min`` exactly.
    """
    validate_output_params(p)
    o = _clip(np.asarray(out, dtype=float), 0.0, 1.0)
    # pwm = pwm_min + out (pwm_max - pwm_min)
    return p.pwm_min_us + o * (p.pwm_max_us - p.pwm_min_us)


def normalised_from_pwm(pwm_us, p: OutputParams) -> np.ndarray:
    """O5 inverted: ``out = (pwm - pwm_min) / (pwm_max - pwm_min)`` clipped to [0, 1]."""
    validate_output_params(p)
    x = np.asarray(pwm_us, dtype=float)
    # out = (pwm - pwm_min) / (pwm_max - pwm_min)
    return _clip((x - p.pwm_min_us) / (p.pwm_max_us - p.pwm_min_us), 0.0, 1.0)


def servo_raw_from_pwm(pwm_us) -> np.ndarray:
    """SERVO_OUTPUT_RAW's ``servoN_raw``: ``pwm_us`` rounded half up to whole us (uint16)."""
    x = np.asarray(pwm_us, dtype=float)
    return _clip(np.floor(x + 0.5), 0.0, 65535.0).astype(np.uint16)


# --- O1-O5 with O4: one output step -------------------------------------------------------

def initial_output_state() -> OutputState:
    """Motors stopped: ``out = 0`` on all four rotors."""
    return OutputState(out=np.zeros(4))


def output_step(state: OutputState, omega_cmd, armed, p: OutputParams, dt):
    """O1-O5: one output update. Returns ``(new_state, out (4,), pwm_us (4,) float)``.

    Armed: O1-O3 give the target; O4 moves each rotor from its last output towards it by at most
    ``slew_rate * dt`` (``slew_rate = 0``: no limit). The last output is first clipped into
    [spin_min, 1], so arming starts at idle (the ESC's own arming, not slewed) and the output
    stays in [spin_min, 1]. Disarmed: ``out = 0`` and ``pwm = pwm_min`` at once (never slewed).
    """
    validate_output_params(p)
    dt = _finite("dt", dt)
    if dt < 0.0:
        raise ValueError(f"dt = {dt!r} s: must be >= 0")
    if not armed:
        out = np.zeros(4)
        return OutputState(out=out.copy()), out, np.full(4, float(p.pwm_min_us))
    target = normalised_from_speed(omega_cmd, True, p)
    if p.slew_rate > 0.0:
        prev = _clip(np.asarray(state.out, dtype=float), p.spin_min, 1.0)
        step = p.slew_rate * dt
        # |out_k - out_{k-1}| <= r dt
        out = _clip(target, prev - step, prev + step)
    else:
        out = target
    out = np.array(out, dtype=float)
    return OutputState(out=out.copy()), out, pwm_from_normalised(out, p)


# --- O6: motor orderings ------------------------------------------------------------------

#: Output channel j (0-based, motor j+1 of the autopilot) <- paper rotor ``ORDERINGS[f][j]``
#: (0-based, Eq. (6)'s rotor number minus 1), the rotor at the same physical position.
#: Paper (FLU): rotor 1 left, 2 rear, 3 right, 4 front. PX4 "Quadrotor +"
#: (src/lib/mixer/geometries/quad_plus.toml): 1 right, 2 left, 3 front, 4 rear. ArduPilot QUAD
#: PLUS (AP_MotorsMatrix.cpp, add_motor angles 90, -90, 0, 180): the same. docs/outputs.md.
ORDERINGS: dict[str, tuple[int, ...]] = {
    "paper": (0, 1, 2, 3),
    "px4_plus": (2, 0, 3, 1),
    "ardupilot_plus": (2, 0, 3, 1),
}

#: True where the frame's standard propeller directions are the mirror of the paper's (paper:
#: rotors 1, 3 clockwise seen from above; PX4 and ArduPilot plus: left/right counter-clockwise).
#: On such a frame Eq. (6)'s yaw row changes sign (ktau -> -ktau) unless the props are swapped.
YAW_MIRRORED: dict[str, bool] = {"paper": False, "px4_plus": True, "ardupilot_plus": True}


def _ordering(frame: str) -> tuple[int, ...]:
    if frame not in ORDERINGS:
        raise ValueError(f"frame = {frame!r}: unknown (known: {', '.join(ORDERINGS)})")
    return ORDERINGS[frame]


def reorder(values, frame: str) -> np.ndarray:
    """Paper rotor order -> autopilot channel order along the last axis (size 4).

    ``reorder(v, f)[..., j] = v[..., ORDERINGS[f][j]]``.
    """
    v = np.asarray(values)
    if v.shape[-1:] != (4,):
        raise ValueError(f"values: last axis must have 4 rotors, got shape {v.shape}")
    return v[..., list(_ordering(frame))]


def unorder(values, frame: str) -> np.ndarray:
    """Autopilot channel order -> paper rotor order (the inverse of :func:`reorder`)."""
    v = np.asarray(values)
    if v.shape[-1:] != (4,):
        raise ValueError(f"values: last axis must have 4 rotors, got shape {v.shape}")
    inverse = np.argsort(np.array(_ordering(frame)))
    return v[..., list(inverse)]
