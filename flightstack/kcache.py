"""Where compiled kernels are cached and what keys them, without importing numba.

:mod:`flightstack.accel` (numba's JIT cache) and :mod:`flightstack.aot` (the firmware core
built ahead of time) share these; a vehicle process that loads the ahead-of-time core computes
the same key without numba (docs/performance.md, "The firmware core ahead of time").
"""

from __future__ import annotations

import hashlib
import os
import types
from importlib import metadata
from pathlib import Path

#: LLVM's optimisation level for the kernels when ``$NUMBA_OPT`` is not set (flightstack.accel).
OPT_LEVEL = "1"


def cache_base() -> Path:
    """The folder under which every source digest gets its compiled kernels:
    ``$FLIGHTSTACK_CACHE_DIR``, else ``$NUMBA_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/flightstack/numba`` (``~/.cache/flightstack/numba``)."""
    for var in ("FLIGHTSTACK_CACHE_DIR", "NUMBA_CACHE_DIR"):
        if os.environ.get(var):
            return Path(os.environ[var])
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "flightstack" / "numba"


def opt_level() -> str:
    """The optimisation level numba compiles at: ``$NUMBA_OPT`` (flightstack.accel sets it to
    :data:`OPT_LEVEL` before numba is imported, unless it is set already)."""
    return os.environ.get("NUMBA_OPT", OPT_LEVEL).strip()


def numba_version() -> str:
    """The installed numba's version, from its package metadata (numba is not imported)."""
    try:
        return metadata.version("numba")
    except metadata.PackageNotFoundError:
        return "-"


def source_digest(mods: list[types.ModuleType]) -> str:
    """SHA-256 (hex, 16 digits) over numba's version, the optimisation level and the source
    bytes of ``mods`` (in name order)."""
    h = hashlib.sha256(f"numba {numba_version()} opt {opt_level()}\n".encode())
    for m in sorted(mods, key=lambda m: m.__name__):
        h.update(m.__name__.encode() + b"\n")
        h.update(Path(m.__file__).read_bytes())
    return h.hexdigest()[:16]
