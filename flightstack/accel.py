"""Compile the pure math modules with numba, unchanged.

The math modules import numpy only and are written so that the same source runs in CPython
(the reference, used by tests and the firmware) and under ``numba.njit`` (the fast path of
``flightstack sim``). This module is *not* a math module: it imports numba.

numba resolves a callee by reading the caller's globals at compile time, so a plain Python
callee would fail to type. :func:`compile_modules` therefore rebuilds every function of the
given modules over a copy of its module globals in which every function of those modules is
replaced by its compiled twin. Compilation is lazy and cached on disk (``cache=True``).

The disk cache is keyed on the sources. numba's own cache key is the caller's file stamp, so an
edit to a callee in another file would leave the caller's cached machine code stale. Every
compile therefore caches under ``<base>/<digest>/``, the digest a SHA-256 over numba's version
and the bytes of every module compiled together; an edit to any of them starts a fresh cache.
``<base>`` is ``$FLIGHTSTACK_CACHE_DIR``, else ``$NUMBA_CACHE_DIR``, else
``$XDG_CACHE_HOME/flightstack/numba`` (``~/.cache/flightstack/numba``).

LLVM optimises at level :data:`OPT_LEVEL` (1; numba's default is 3) unless ``$NUMBA_OPT`` is set:
measured (docs/performance.md), levels 1 and 2 compile the kernels ~20 % and ~10 % sooner than 3
and fly bit-identical telemetry (`sim` and the firmware replay) at the same speed. The level is
part of the digest.
"""

from __future__ import annotations

import importlib
import os
import types
import weakref

from flightstack.kcache import OPT_LEVEL, cache_base, source_digest

__all__ = ["OPT_LEVEL", "available", "cache_base", "compile_modules", "compile_progress",
           "plain_functions", "source_digest"]

if "NUMBA_OPT" not in os.environ:
    os.environ["NUMBA_OPT"] = OPT_LEVEL   # read by numba at import, or at its next reload

try:  # numba is a hard dependency, but keep the reference path usable without it
    import numba
    from numba.core import config as _nb_config

    _nb_config.reload_config()   # numba imported before this module: take NUMBA_OPT now
except ImportError:  # pragma: no cover - exercised only on broken installs
    numba = None


def available() -> bool:
    """True when numba can be imported."""
    return numba is not None


def _defined_functions(mods: list[types.ModuleType]) -> dict[tuple[str, str], types.FunctionType]:
    """``{(module, name): function}`` of the functions each of ``mods`` defines (not the ones
    it imports, not its classes)."""
    funcs: dict[tuple[str, str], types.FunctionType] = {}
    for m in mods:
        for k, v in vars(m).items():
            if isinstance(v, types.FunctionType) and v.__module__ == m.__name__:
                funcs[(m.__name__, k)] = v
    return funcs


def _by_name(funcs: dict[tuple[str, str], object], names: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for (_, k), f in funcs.items():
        if k in out:
            raise ValueError(f"function name {k!r} defined twice in {names}")
        out[k] = f
    return out


def plain_functions(names: list[str]) -> dict[str, object]:
    """``{function_name: function}`` for every function defined in ``names``, not compiled: the
    same names :func:`compile_modules` returns."""
    return _by_name(_defined_functions([importlib.import_module(n) for n in names]), names)


#: Every dispatcher :func:`compile_modules` made, for :class:`compile_progress` (the firmware's
#: set and the simulator's are distinct dispatchers).
_MADE: weakref.WeakSet = weakref.WeakSet()


def compile_modules(names: list[str]) -> dict[str, object]:
    """Return ``{function_name: compiled_function}`` for every function defined in ``names``.

    Function names must be unique across the given modules. Without numba the plain functions
    are returned, so callers need no second code path.
    """
    mods = [importlib.import_module(n) for n in names]
    funcs = _defined_functions(mods)
    if numba is None:
        return _by_name(funcs, names)
    new_globals = {m.__name__: dict(vars(m)) for m in mods}
    twin: dict[types.FunctionType, object] = {}
    # The cache locator is chosen when a function is decorated: point it at this digest's
    # folder for the decorations only.
    saved = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = str(cache_base() / source_digest(mods))
    try:
        for (mn, k), f in funcs.items():
            g = types.FunctionType(f.__code__, new_globals[mn], k, f.__defaults__,
                                   f.__closure__)
            twin[f] = numba.njit(cache=True)(g)
            _MADE.add(twin[f])
    finally:
        numba.config.CACHE_DIR = saved
    for g in new_globals.values():
        for k, v in list(g.items()):
            if isinstance(v, types.FunctionType) and v in twin:
                g[k] = twin[v]
    return _by_name({key: twin[f] for key, f in funcs.items()}, names)


class compile_progress:  # noqa: N801  (a context manager used like a function)
    """While active, report each compilation of ``functions`` (not the disk-cache loads, not
    numba's own helpers) on ``stream``.

    ``functions`` is the ``{name: dispatcher}`` of :func:`compile_modules`, or None: every
    dispatcher :func:`compile_modules` made or makes while the block runs (every kernel set a
    command uses: the firmware's and the simulator's are compiled apart).
    ``with compile_progress(functions):`` prints, when the first function compiles, a header and
    then ``compiling kernels: k/total NAME (S s)`` as each function starts compiling (k counts
    distinct functions; one line each, or one line rewritten when ``stream`` is a terminal),
    and at the end how many compiled in how long (not when the block ends in an exception:
    :meth:`doing` names what was under way). Prints nothing when everything came from the
    cache. total is the number of kernel functions; a flight need not call all of them.
    """

    def __init__(self, functions: dict | None = None, stream=None,
                 label: str = "compiling kernels"):
        import sys

        self._mine = None if functions is None else {id(d) for d in functions.values()}
        self._n = None if functions is None else len(functions)
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.names: list[str] = []
        self._t0 = 0.0
        self._listener = None

    @property
    def total(self) -> int:
        """How many kernel functions there are (distinct names): of ``functions``, else of
        every set made so far."""
        return self._n if self._n is not None else len({d.py_func.__name__ for d in _MADE})

    def _started(self, name: str) -> None:
        import time

        if name in self.names:
            return
        if not self.names:
            self._t0 = time.perf_counter()
            print("numba is compiling the kernels (first run after an install or a change to "
                  "a kernel module; cached for the next runs) ...", file=self.stream, flush=True)
        self.names.append(name)
        line = (f"  {self.label}: {len(self.names)}/{self.total} {name} "
                f"({time.perf_counter() - self._t0:.0f} s)")
        if self._tty():
            print(f"\r{line:<72s}", end="", file=self.stream, flush=True)
        else:
            print(line, file=self.stream, flush=True)

    def _tty(self) -> bool:
        try:
            return bool(self.stream.isatty())
        except (AttributeError, ValueError):
            return False

    def __enter__(self):
        if numba is None:
            return self
        from numba.core import event

        progress = self

        class _Listener(event.Listener):
            def on_start(self, ev):
                disp = ev.data.get("dispatcher")
                if (disp in _MADE if progress._mine is None else id(disp) in progress._mine):
                    progress._started(disp.py_func.__name__)

            def on_end(self, ev):
                pass

        self._listener = _Listener()
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc):
        import time

        if self._listener is not None:
            from numba.core import event

            event.unregister("numba:compile", self._listener)
            self._listener = None
        if not self.names:
            return False
        end = "\n" if self._tty() else ""
        if exc[0] is not None:   # interrupted: the caller says so (:meth:`doing`)
            print(end, end="", file=self.stream, flush=True)
            return False
        print(f"{end}  compiled {len(self.names)} of {self.total} kernel functions in "
              f"{time.perf_counter() - self._t0:.1f} s", file=self.stream, flush=True)
        return False

    def doing(self) -> str:
        """What was under way, for a message about an interruption: ``compiling kernels (3 of
        88)``, or ``loading the kernels`` when none compiled (the disk cache)."""
        if self.names:
            return f"compiling kernels ({len(self.names)} of {self.total})"
        return "loading the kernels"
