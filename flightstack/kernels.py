"""The kernel modules and their compile step (the bottom layers' only entry point for callers).

``KERNEL_MODULES`` lists every kernel-compatible module (docs/architecture.md): the one-process
chain (``flightstack sim``) and the SITL compile them all. ``FIRMWARE_KERNEL_MODULES`` is the
part a vehicle's firmware runs: no plant (``sitl.dynamics``) and no coupled chain
(``flightstack.chain``, which steps the plant), so the firmware compiles and flies without the
``sitl`` package. Modules are named as strings and imported when compiled, so importing this
module imports no kernel, and it imports numba (:mod:`flightstack.accel`) only when a kernel
set is asked for: a vehicle flying the ahead-of-time core (:mod:`flightstack.aot`) never does.
"""

from __future__ import annotations

from collections.abc import Callable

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
    "flightstack.fwcore",
]

#: Simulator-side kernels: the plant and the coupled chain that steps it.
SIMULATOR_KERNEL_MODULES = ["sitl.dynamics", "flightstack.chain"]

#: What the firmware compiles: everything but the simulator-side kernels.
FIRMWARE_KERNEL_MODULES = [m for m in KERNEL_MODULES if m not in SIMULATOR_KERNEL_MODULES]


class Kernel:
    """The functions of kernel modules as attributes, frozen: ``kern.solve3(A, b)``.

    What :func:`kernel` and :func:`firmware_kernel` return. Compiled or plain, it holds the same
    names: the functions the modules define (not the NamedTuple classes, not what a module
    imports from another). :meth:`functions` gives them as a ``{name: function}`` dict.
    """

    def __init__(self, functions: dict[str, Callable]) -> None:
        for name, f in functions.items():
            if hasattr(Kernel, name):
                raise ValueError(f"kernel function {name!r} hides Kernel.{name}")
            object.__setattr__(self, name, f)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"a Kernel is frozen (cannot set {name!r})")

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"a Kernel is frozen (cannot delete {name!r})")

    def functions(self) -> dict[str, Callable]:
        """``{name: function}`` (a copy)."""
        return dict(vars(self))

    def __repr__(self) -> str:
        return f"Kernel({len(vars(self))} functions)"


_COMPILED: dict[tuple[str, ...], Kernel] = {}


def kernel(compiled: bool = True, modules: list[str] | None = None) -> Kernel:
    """The functions of ``modules`` (default: all), compiled (cached on disk by numba) or plain."""
    from flightstack import accel  # imports numba

    names = list(KERNEL_MODULES if modules is None else modules)
    if not compiled:
        return Kernel(accel.plain_functions(names))
    key = tuple(names)
    if key not in _COMPILED:
        _COMPILED[key] = Kernel(accel.compile_modules(names))
    return _COMPILED[key]


def firmware_kernel(compiled: bool = True) -> Kernel:
    """The firmware's kernels (:data:`FIRMWARE_KERNEL_MODULES`), compiled or plain."""
    return kernel(compiled, FIRMWARE_KERNEL_MODULES)


def entry_point(f: Callable, args: tuple) -> Callable:
    """The compiled machine-code entry of kernel function ``f`` for the types of ``args``
    (compiled now if needed), or ``f`` itself when it is not compiled.

    A numba dispatcher resolves the type of every argument at every call; for NamedTuples of
    arrays that costs more than the call's work (docs/performance.md: the firmware core step's
    dispatch was half its time). The entry point only unboxes, so it must be called with
    arguments of exactly these types (the same dtypes, dimensions and NamedTuple classes):
    take it again whenever one may have changed.
    """
    overloads = getattr(f, "overloads", None)
    if overloads is None:
        return f
    types_ = tuple(f.typeof_pyval(a) for a in args)
    if types_ not in overloads:
        f.compile(types_)
    return overloads[types_].entry_point
