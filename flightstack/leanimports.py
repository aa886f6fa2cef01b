"""The child processes' imports without scipy's packages: package ``__init__`` files deferred.

``flightstack vehicle`` and ``flightstack sitl`` call :func:`install` first thing (from
:func:`flightstack.cli.main`, when the process's own command line names them); nothing else
does, so the test process, ``flightstack sim`` and every other command import filterpy and
scipy as they are. What brought scipy into a child without it being used:

- **filterpy's package ``__init__`` files** (the vehicle). ``filterpy/__init__.py`` imports every
  subpackage; ``filterpy/kalman/__init__.py`` every filter (EKF, UKF, IMM, ...);
  ``filterpy/common`` its ``discretization`` and ``kinematic`` (scipy.linalg); ``filterpy/stats``
  its ``stats`` (scipy.stats, scipy.sparse): ~490 scipy modules. The estimator uses one class,
  ``filterpy.kalman.kalman_filter.KalmanFilter``, whose module needs ``pretty_str`` and
  ``reshape_z`` (``filterpy/common/helpers.py``, no scipy) and ``logpdf``
  (``filterpy/stats/stats.py``, scipy; called only by the filter's ``log_likelihood`` and
  ``likelihood`` properties).
- **scipy.linalg's ``__init__``** (both). numba's array ``@``/``np.dot`` call BLAS through the
  function pointers of the extension module ``scipy.linalg.cython_blas`` (numba's C helper
  imports it on the first call; numba's target context imports it once to probe for BLAS,
  ``numba.np.arraymath._HAVE_BLAS``). The kernels do: the attitude law's ``J @ inner``
  (Eq. (50), dgemv, every firmware step), the position law's ``H @ e_w`` (Eq. (40), dgemm, the
  sim's chain). Importing that one extension module ran ``scipy/linalg/__init__.py`` (~75
  scipy modules, ~14 MB: every decomposition, ``scipy.linalg.blas``/``lapack`` wrappers); the
  extension itself needs none of it.

:func:`defer_package` registers such a package as a *deferred package*: the real package module
(the installed spec, ``__file__``, ``__path__``) whose ``__init__`` has not run. Its submodules
import as usual (``scipy.linalg.cython_blas``, ``filterpy.kalman.kalman_filter``); a function or
class that its *light* submodule defines (``filterpy.kalman`` -> ``kalman_filter``,
``filterpy.common`` -> ``helpers``) is served by importing that submodule alone; any other name
(and ``__all__``, ``__version__``) runs the real ``__init__`` in the module, once: everything
still works, only later. ``filterpy.stats.logpdf`` is a function that imports the real
``filterpy.stats.stats`` (scipy) on its first call. ``from filterpy.kalman import KalmanFilter``
(the estimator's unchanged import) then gives filterpy's own class from filterpy's own file.

What stays of scipy: its top package (``import numba`` imports ``scipy`` to check its version:
~10 modules, ~2 MB) and the deferred ``scipy.linalg`` with ``scipy.linalg.cython_blas`` (the BLAS
numba calls, ~1.7 MB). A package imported already is left as it is.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from types import ModuleType

#: filterpy's deferred packages, parents first -> the submodule whose functions and classes are
#: served without the package's ``__init__`` (None: none).
FILTERPY_PACKAGES: dict[str, str | None] = {
    "filterpy": None,
    "filterpy.common": "helpers",
    "filterpy.stats": None,
    "filterpy.kalman": "kalman_filter",
}

#: scipy's deferred packages (its top package is imported as it is).
SCIPY_PACKAGES: dict[str, str | None] = {"scipy.linalg": None}

#: Dunder names that run a deferred package's real ``__init__``; any other missing dunder
#: (looked up by the import system, inspect, pytest, ...) stays missing.
_FULL_DUNDERS = ("__all__", "__version__")

#: In a deferred package's namespace: True until its real ``__init__`` runs.
DEFERRED_FLAG = "__flightstack_deferred__"


def is_loaded(top: str) -> bool:
    """True when ``top`` or any module under it is in ``sys.modules``."""
    return any(n == top or n.startswith(top + ".") for n in list(sys.modules))


def deferred_packages() -> list[str]:
    """The deferred packages of this process whose real ``__init__`` has not run (sorted)."""
    return sorted(n for n, m in list(sys.modules.items())
                  if m is not None and m.__dict__.get(DEFERRED_FLAG) is True)


def defer_package(name: str, light: str | None = None) -> ModuleType:
    """Register the installed package ``name`` deferred (module docstring) and return it; its
    parent must be in ``sys.modules`` (as it is, or deferred). ``light``: the submodule whose
    functions and classes are served without the ``__init__``."""
    if name in sys.modules:
        raise ImportError(f"{name} is imported already")
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None or spec.submodule_search_locations is None:
        raise ImportError(f"{name} is not an installed package")
    mod = importlib.util.module_from_spec(spec)
    loading = False

    def run_init() -> None:
        nonlocal loading
        if loading or mod.__dict__.get(DEFERRED_FLAG) is not True:
            return
        loading = True
        try:
            mod.__dict__[DEFERRED_FLAG] = False
            spec.loader.exec_module(mod)   # the real __init__, in this very module
        finally:
            loading = False

    def __getattr__(attr: str):   # noqa: N807 - PEP 562 module __getattr__
        if attr.startswith("__") and attr not in _FULL_DUNDERS:
            raise AttributeError(f"module {name!r} has no attribute {attr!r}")
        if light is not None and not attr.startswith("_") and not loading:
            sub = importlib.import_module(f"{name}.{light}")
            obj = sub.__dict__.get(attr)
            if getattr(obj, "__module__", None) == sub.__name__:
                mod.__dict__[attr] = obj
                return obj
        run_init()
        try:
            return mod.__dict__[attr]
        except KeyError:
            raise AttributeError(f"module {name!r} has no attribute {attr!r}") from None

    mod.__dict__[DEFERRED_FLAG] = True
    mod.__getattr__ = __getattr__
    sys.modules[name] = mod
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(sys.modules[parent], child, mod)
    return mod


def _deferred_logpdf() -> Callable:
    def logpdf(*args, **kwargs):
        from filterpy.stats.stats import logpdf as real  # scipy.stats, on the first call

        return real(*args, **kwargs)

    logpdf.__module__ = "filterpy.stats"
    logpdf.__qualname__ = "logpdf"
    logpdf.__doc__ = ("filterpy.stats.stats.logpdf, imported (with scipy) on the first call "
                      "(flightstack.leanimports).")
    return logpdf


def defer_filterpy() -> bool:
    """Register filterpy's packages deferred; False (nothing done) when any filterpy module is
    imported already (filterpy's own ``__init__`` imports all of them) or filterpy is missing."""
    if is_loaded("filterpy") or importlib.util.find_spec("filterpy") is None:
        return False
    for name, light in FILTERPY_PACKAGES.items():
        mod = defer_package(name, light)
        if name == "filterpy.stats":
            mod.logpdf = _deferred_logpdf()
    return True


def defer_scipy_linalg() -> bool:
    """Register ``scipy.linalg`` deferred (importing scipy's top package); False (nothing done)
    when it is imported already or scipy is missing."""
    if is_loaded("scipy.linalg") or importlib.util.find_spec("scipy") is None:
        return False
    for name, light in SCIPY_PACKAGES.items():
        defer_package(name, light)
    return True


def install(filterpy: bool = True) -> dict[str, bool]:
    """For a child process, before anything imports numba or filterpy: ``scipy.linalg``
    deferred, and filterpy's packages when ``filterpy`` (the vehicle); what was done."""
    return {"scipy_linalg": defer_scipy_linalg(),
            "filterpy": defer_filterpy() if filterpy else False}
