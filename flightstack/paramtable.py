"""The live values of a vehicle's parameter table (:mod:`flightstack.params`): the parameter
protocol's view (``param_count`` / ``param_index``, PARAM_SET validated by :meth:`ParamTable.set`)
and the copy into the frozen NamedTuples the math kernels take (:meth:`ParamTable.apply`).

Plain Python (not a kernel): the firmware calls it between loop iterations, never inside one.
"""

from __future__ import annotations

import math
import typing

import numpy as np

from flightstack.params import CONSTRAINTS, ParamSpec

#: NamedTuple prefixes of :meth:`ParamTable.apply`, in its argument order.
TUPLE_PREFIXES = ("pos", "att", "apf", "fobs", "tobs")


def _field_types(nt: tuple) -> dict[str, type]:
    hints = typing.get_type_hints(type(nt))
    return {f: hints.get(f, float) for f in nt._fields}


def _as_type(value: float, tp: type):
    if tp is bool:
        return bool(value)
    if tp is int:
        return int(value)
    return float(value)


class ParamTable:
    """The live parameter values of one vehicle; the index order is the ``param_index``."""

    def __init__(self, specs) -> None:
        specs = tuple(specs)
        self._specs = {s.name: s for s in specs}
        if len(self._specs) != len(specs):
            raise ValueError("parameter names must be unique")
        self._names = [s.name for s in specs]
        self._index = {n: i for i, n in enumerate(self._names)}
        self._values = {s.name: float(s.default) for s in specs}
        self._by_target = {s.target: s.name for s in specs}
        self._version = 0

    @property
    def count(self) -> int:
        """``param_count``: the number of parameters."""
        return len(self._names)

    @property
    def names(self) -> list[str]:
        """Parameter names in ``param_index`` order (a copy)."""
        return list(self._names)

    @property
    def version(self) -> int:
        """Increments on every successful :meth:`set` (the firmware rebuilds on change)."""
        return self._version

    @property
    def specs(self) -> tuple[ParamSpec, ...]:
        """The specs in ``param_index`` order."""
        return tuple(self._specs[n] for n in self._names)

    def spec(self, name: str) -> ParamSpec:
        """The spec of ``name`` (KeyError if unknown)."""
        return self._specs[name]

    def get(self, name: str) -> float:
        """Current value of ``name`` (KeyError if unknown)."""
        return self._values[name]

    def index(self, name: str) -> int:
        """``param_index`` of ``name`` (KeyError if unknown)."""
        return self._index[name]

    def by_index(self, i: int) -> tuple[str, float]:
        """``(name, value)`` at ``param_index`` ``i`` (IndexError if out of range)."""
        if not 0 <= i < len(self._names):
            raise IndexError(f"param_index {i} outside [0, {len(self._names) - 1}]")
        name = self._names[i]
        return name, self._values[name]

    def check(self, name: str, value) -> tuple[bool, str, float]:
        """``(acceptable?, reason if not, value to store)`` for ``set(name, value)``."""
        spec = self._specs.get(name)
        if spec is None:
            return False, f"unknown parameter {name!r}", math.nan
        if spec.read_only:
            return False, f"{name} is read-only", math.nan
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False, f"{name}: value {value!r} is not a number", math.nan
        if not math.isfinite(v):
            return False, f"{name}: value {v!r} is not finite", math.nan
        if not spec.min <= v <= spec.max:
            # A bound typed on a ground station arrives as float32: float32(0.99) > 0.99.
            v32 = np.float32(v)
            if v32 == np.float32(spec.min):
                v = spec.min
            elif v32 == np.float32(spec.max):
                v = spec.max
            else:
                return False, (f"{name}: {v:g} outside [{spec.min:g}, {spec.max:g}]"
                               f"{' ' + spec.unit if spec.unit else ''}"), math.nan
        if spec.integer and v != round(v):
            return False, f"{name}: {v:g} is not an integer", math.nan
        for lower, upper in CONSTRAINTS:
            if name in (lower, upper) and lower in self._values and upper in self._values:
                lo = v if name == lower else self._values[lower]
                hi = v if name == upper else self._values[upper]
                if not lo < hi:
                    return False, (f"{name}: {v:g} would break {lower} < {upper} "
                                   f"({lo:g} >= {hi:g})"), math.nan
        return True, "", v

    def set(self, name: str, value) -> tuple[bool, str]:
        """PARAM_SET: ``(applied?, reason if refused)``; a refused set keeps the old value.

        Refused: unknown name, read-only, non-number or non-finite value, outside the inclusive
        ``[min, max]`` (a float32 rounding of a bound snaps to the bound), non-integer value of
        an integer parameter, or a broken :data:`CONSTRAINTS` pair.
        """
        ok, reason, v = self.check(name, value)
        if not ok:
            return False, reason
        self._values[name] = v
        self._version += 1
        return True, ""

    def value_of(self, target: str) -> float:
        """The value a target gets, ``param value * scale`` (KeyError if no parameter has it)."""
        name = self._by_target[target]
        return self._values[name] * self._specs[name].scale

    def apply(self, pos_p, att_p, apf_p, fobs_p, tobs_p):
        """The five kernel NamedTuples with every targeted field replaced (``_replace``).

        Fields no parameter targets keep the given value; bool/int fields get bool/int.
        """
        tuples = dict(zip(TUPLE_PREFIXES, (pos_p, att_p, apf_p, fobs_p, tobs_p), strict=True))
        changes: dict[str, dict] = {p: {} for p in TUPLE_PREFIXES}
        types_ = {p: _field_types(nt) for p, nt in tuples.items()}
        for name in self._names:
            spec = self._specs[name]
            prefix, _, fld = spec.target.partition(".")
            if prefix not in tuples:
                continue
            if fld not in types_[prefix]:
                raise ValueError(f"{name}: {type(tuples[prefix]).__name__} has no field {fld!r}")
            changes[prefix][fld] = _as_type(self._values[name] * spec.scale, types_[prefix][fld])
        out = tuple(tuples[p]._replace(**changes[p]) for p in TUPLE_PREFIXES)
        return out
