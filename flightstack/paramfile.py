"""Parameter files: MAVProxy's ``param save`` / ``param load`` format
(``pymavlink.mavparm.MAVParmDict``), NAME VALUE lines, read into and written from a
:class:`flightstack.paramtable.ParamTable`.
"""

from __future__ import annotations

import math
from pathlib import Path

from flightstack.errors import ConfigError
from flightstack.paramtable import ParamTable

#: Two values closer than this count as equal on load (MAVProxy's ``MAVParmDict.mindelta``).
LOAD_MIN_DELTA = 1e-6


def format_params(table: ParamTable) -> str:
    """The text MAVProxy's ``param save`` writes: sorted names, ``"%-16.16s %f"`` per line."""
    lines = [f"{name:<16.16s} {table.get(name):f}\n" for name in sorted(table.names)]
    return "".join(lines)


def save_params(table: ParamTable, path) -> None:
    """Write ``table`` to ``path`` in MAVProxy's parameter-file format."""
    Path(path).write_text(format_params(table), encoding="ascii")


def _parse_line(raw: str) -> tuple[str, str] | tuple[None, None] | tuple[str, None]:
    # As MAVProxy: a '#' starts a comment anywhere, commas count as blanks.
    line = raw.split("#")[0].strip().replace(",", " ")
    if not line:
        return None, None
    parts = line.split()
    if len(parts) != 2:
        return line, None
    return parts[0], parts[1]


def _number(text: str) -> float | None:
    try:
        if text.lower().startswith("0x"):
            return float(int(text[2:], 16))
        return float(text)
    except ValueError:
        return None


def load_params_text(table: ParamTable, text: str) -> list[tuple[str, str]]:
    """Apply the lines of a parameter file; return the refused lines as ``(name, reason)``.

    A value within :data:`LOAD_MIN_DELTA` of the current one is skipped, not set (as MAVProxy
    does), so a file saved from the vehicle loads back even with its read-only parameters.
    Lines refused only by a :data:`flightstack.params.CONSTRAINTS` pair are retried once the
    others are in.
    """
    refused: list[tuple[str, str]] = []
    pending: list[tuple[str, float]] = []
    first_line: dict[str, int] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        name, value_text = _parse_line(raw)
        if name is None:
            continue
        if name in first_line:
            refused.append((name, f"{name}: duplicate (line {lineno}; first on line "
                                  f"{first_line[name]}): which value is meant?"))
            continue
        first_line[name] = lineno
        if value_text is None:
            refused.append((name, f"invalid line {raw.strip()!r}: expected 'NAME VALUE'"))
            continue
        value = _number(value_text)
        if value is None:
            refused.append((name, f"{name}: value {value_text!r} is not a number"))
            continue
        if name in table.names and math.isfinite(value) and \
                abs(table.get(name) - value) <= LOAD_MIN_DELTA:
            continue
        pending.append((name, value))
    progress = True
    while pending and progress:
        progress = False
        retry: list[tuple[str, float]] = []
        for name, value in pending:
            ok, reason = table.set(name, value)
            if ok:
                progress = True
            elif " would break " in reason:
                retry.append((name, value))
            else:
                refused.append((name, reason))
        pending = retry
    for name, value in pending:
        refused.append((name, table.set(name, value)[1]))
    return refused


def load_params(table: ParamTable, path) -> list[tuple[str, str]]:
    """Load a MAVProxy parameter file into ``table``; return the refused ``(name, reason)``.

    Raises ConfigError when the file cannot be read or is not UTF-8 text."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(str(path), "<file>", str(path),
                          f"cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), "<file>", str(path),
                          f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset "
                          f"{exc.start}): a parameter file holds NAME VALUE lines") from None
    return load_params_text(table, text)
