"""The kernel modules and their compile step (the bottom layers' only entry point for callers).

``KERNEL_MODULES`` lists every kernel-compatible module (docs/architecture.md): the one-process
chain (``flightstack sim``) and the SITL compile them all. ``FIRMWARE_KERNEL_MODULES`` is the
part a vehicle's firmware runs: no plant (``sitl.dynamics``) and no coupled chain
(``flightstack.chain``, which steps the plant), so the firmware compiles and flies without the
``sitl`` package. Modules are named as strings and imported when compiled, so importing this
module imports no kernel.
"""

from __future__ import annotations

import importlib

from flightstack import accel

#: Every kernel module (shared namespace when compiled: function names are unique across it).
KERNEL_MODULES = [
    "flightstack.mathutil",
    "flightstack.euler",
    "flightstack.apf",
    "flightstack.observers",
    "flightstack.position_law",
    "flightstack.safety",
    "flightstack.attitude_law",
    "mixers.allocation",
    "mixers.airframe",
    "sitl.dynamics",
    "flightstack.chain",
    "flightstack.distributed",
]

#: Simulator-side kernels: the plant and the coupled chain that steps it.
SIMULATOR_KERNEL_MODULES = ["sitl.dynamics", "flightstack.chain"]

#: What the firmware compiles: everything but the simulator-side kernels.
FIRMWARE_KERNEL_MODULES = [m for m in KERNEL_MODULES if m not in SIMULATOR_KERNEL_MODULES]

_COMPILED: dict[tuple[str, ...], dict[str, object]] = {}


def _plain(names: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for name in names:
        m = importlib.import_module(name)
        out.update({k: v for k, v in vars(m).items() if callable(v)})
    return out


def kernel(compiled: bool = True, modules: list[str] | None = None) -> dict[str, object]:
    """The functions of ``modules`` (default: all), compiled (cached on disk by numba) or plain."""
    names = list(KERNEL_MODULES if modules is None else modules)
    if not compiled:
        return _plain(names)
    key = tuple(names)
    if key not in _COMPILED:
        _COMPILED[key] = accel.compile_modules(names)
    return _COMPILED[key]


def firmware_kernel(compiled: bool = True) -> dict[str, object]:
    """The firmware's kernels (:data:`FIRMWARE_KERNEL_MODULES`), compiled or plain."""
    return kernel(compiled, FIRMWARE_KERNEL_MODULES)
