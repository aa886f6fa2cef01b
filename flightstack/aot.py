"""The firmware core compiled ahead of time: an extension module a vehicle loads without numba.

A vehicle process that compiles (or loads) its core with numba's JIT carries numba and LLVM:
~134 MB resident before any kernel is loaded, ~197 MB in flight (docs/performance.md, "Memory
of the `run` processes"). This module builds the two compiled entries of the firmware step,
:func:`flightstack.fwcore.firmware_core_step` and :func:`flightstack.fwcore.kf_propagate`, into
a CPython extension module with numba's ahead-of-time compiler (``numba.pycc``): the same
numba front end and LLVM at the same optimisation level, for the host CPU, with numba's runtime
and helper library linked in. Loading it needs numpy only.

- :func:`build` (imports numba; needs a C compiler) compiles the module for the argument types
  of a :class:`flightstack.firmware.Firmware`'s core and caches it on disk.
- :func:`find` and :func:`load` (numba-free) give it back: a vehicle started by
  ``flightstack run`` gets the path (``--core-module``) from the parent, which built it; one
  started by hand finds the cached module for its core's types. ``$FLIGHTSTACK_AOT=0`` turns
  all of it off (numba's JIT core everywhere).
- :func:`type_fingerprint` describes argument types as numba types them (numpy dtype,
  dimensions, layout, writeable; NamedTuple class and fields; bool / int / float), in
  plain Python. A module is used only for arguments with its fingerprint: the compiled wrapper
  converts its arguments blindly.

Cache: ``<base>/<digest>/aot/<key>/`` (``<base>``, ``<digest>``: :mod:`flightstack.kcache`, over
the firmware's kernel modules and numba's version and optimisation level), ``<key>`` a SHA-256
over the fingerprint, the host (CPU model and flags, Python's extension suffix) and
:data:`FORMAT`. The module is ``fwcore_<key>`` plus its sidecar ``fwcore_<key>.json``
(fingerprint, versions, build time), both moved in place when complete.

Bit-identical to the JIT core (tests/test_aot.py: every output array of random steps, and a
firmware replay's telemetry).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
import platform
import shutil
import sys
import sysconfig
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from flightstack import kcache

#: Bumped when what is built changes (exports, compiler options): part of the cache key.
FORMAT = 1

#: ``0`` in the environment: no module is built or used; numba's JIT compiles the core.
AOT_ENV = "FLIGHTSTACK_AOT"

#: The kernel functions the module exports (by the same names).
EXPORTS = ("firmware_core_step", "kf_propagate")

_INT64 = (-(2 ** 63), 2 ** 63 - 1)
_SCALARS = {np.dtype(np.float64).str: "f8", np.dtype(np.int64).str: "i8"}


class CoreModule(NamedTuple):
    """A loaded ahead-of-time core: its file, the fingerprint it was built for, its entries."""

    path: Path
    fingerprint: str
    firmware_core_step: object
    kf_propagate: object


def enabled() -> bool:
    """False when ``$FLIGHTSTACK_AOT`` is ``0`` (every process of a run inherits it)."""
    return os.environ.get(AOT_ENV, "1").strip() != "0"


def type_fingerprint(value) -> str:
    """How numba types ``value``, as a string (numba-free): equal strings, equal numba types.

    Raises TypeError for a value outside what the firmware core takes (arrays, NamedTuples and
    tuples of them, bool, int in int64's range, float, numpy scalars)."""
    if isinstance(value, np.ndarray):
        f = value.flags
        layout = "C" if f.c_contiguous else "F" if f.f_contiguous else "A"
        # numba's typeof takes no account of alignment (an unaligned view types as aligned)
        return f"a{value.dtype.str}{value.ndim}{layout}{'' if f.writeable else 'r'}"
    if isinstance(value, tuple):
        inner = ",".join(type_fingerprint(v) for v in value)
        cls = type(value)
        if cls is tuple:
            return f"({inner})"
        return f"{cls.__module__}.{cls.__qualname__}({inner})"
    if isinstance(value, (bool, np.bool_)):
        return "b"
    if isinstance(value, np.generic):   # float64 and int64 type as Python's float and int
        code = np.dtype(value.dtype).newbyteorder("=").str
        return _SCALARS.get(code, f"s{code}")
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise TypeError(f"an int outside int64's range: {value}")
        return "i8"
    if isinstance(value, float):
        return "f8"
    raise TypeError(f"no ahead-of-time type for {type(value).__name__}")


def core_fingerprint(core_args: tuple, kf_args: tuple) -> str:
    """The fingerprint of both entries' arguments (:data:`EXPORTS`' order)."""
    return f"{type_fingerprint(core_args)};{type_fingerprint(kf_args)}"


def host_id() -> str:
    """The host the machine code is for: the CPU's model and flags (Linux's /proc/cpuinfo,
    else the platform's names) and Python's extension suffix."""
    cpu = platform.machine() + " " + platform.processor()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            seen = {}
            for line in f:
                k, _, v = line.partition(":")
                k = k.strip()
                if k in ("model name", "flags", "Features", "CPU part") and k not in seen:
                    seen[k] = v.strip()
            cpu += " " + " | ".join(f"{k}={v}" for k, v in sorted(seen.items()))
    except OSError:
        pass
    return f"{cpu} {sysconfig.get_config_var('EXT_SUFFIX')} {sys.version_info[:2]}"


def firmware_digest() -> str:
    """The source digest of the firmware's kernel modules (:mod:`flightstack.kcache`)."""
    from flightstack.kernels import FIRMWARE_KERNEL_MODULES

    return kcache.source_digest([importlib.import_module(m) for m in FIRMWARE_KERNEL_MODULES])


def module_path(fingerprint: str) -> Path:
    """Where the module for ``fingerprint`` is (or would be) cached."""
    key = hashlib.sha256(f"format {FORMAT}\n{host_id()}\n{fingerprint}".encode()).hexdigest()
    name = f"fwcore_{key[:16]}"
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    return kcache.cache_base() / firmware_digest() / "aot" / key[:16] / f"{name}{suffix}"


def module_name(path: Path) -> str:
    """The module's import name: its file name up to the first dot (``fwcore_<key>``)."""
    return path.name.split(".")[0]


def sidecar(path: Path) -> Path:
    """The module's sidecar, ``fwcore_<key>.json`` beside it (fingerprint, versions, build)."""
    return path.with_name(module_name(path) + ".json")


def load(path: str | os.PathLike) -> CoreModule:
    """Import the module at ``path`` (built by :func:`build`); numba-free. Raises OSError or
    ImportError when it is missing or does not load, ValueError when its sidecar is unreadable."""
    path = Path(path)
    try:
        side = json.loads(sidecar(path).read_text())
        fingerprint = side["fingerprint"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{sidecar(path)}: not a core module's sidecar ({exc})") from None
    name = module_name(path)
    mod = sys.modules.get(name)
    if mod is None or getattr(mod, "__file__", None) != str(path):
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            raise ImportError(f"{path}: not an extension module")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        sys.modules.setdefault(name, mod)
    return CoreModule(path, fingerprint, *(getattr(mod, e) for e in EXPORTS))


def find(core_args: tuple, kf_args: tuple) -> CoreModule | None:
    """The cached module for these arguments' types, loaded; None when none is built."""
    if not enabled():
        return None
    fp = core_fingerprint(core_args, kf_args)
    path = module_path(fp)
    if not path.exists():
        return None
    try:
        mod = load(path)
    except (OSError, ImportError, ValueError):
        return None   # unreadable: built again (by build) or compiled by the JIT
    return mod if mod.fingerprint == fp else None


def _import_pycc():
    """``numba.pycc`` (its CC class and compiler probe). numba marks the module "pending
    deprecation" since 0.57, its replacement not yet released: the warning is silenced here,
    and a numba without it makes :func:`compiler_missing` say so (the JIT core flies)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*pycc.*", category=Warning)
        from numba.pycc import CC
        from numba.pycc.platform import external_compiler_works
    return CC, external_compiler_works


#: The core's callee compiled in a second process during `run`'s first warm-up (the largest:
#: ~8 of the core's ~25 s of compiling, one process, fresh cache; docs/performance.md).
ASIDE_CALLEES = ("vehicle_position_step",)


def traced_callees(core_args: tuple) -> dict[str, list[tuple]]:
    """``{name: [argument values, one per distinct type fingerprint]}`` of the kernel functions
    :func:`flightstack.fwcore.firmware_core_step` calls directly, from two steps of the plain
    (Python) core on copies of ``core_args``' writeable arrays (a first step, then a position
    step with the Kalman propagation), run over a copy of the module's globals whose kernel
    functions record their arguments (nothing of the module is changed).

    numba types a compiled call's arguments from the caller's code, the same types for every
    value; compiling a callee for these values' types ahead of the caller puts the caller's
    signature in numba's cache when the two typings agree (tests/test_aot.py checks that they
    do for every direct callee), and costs nothing else when they do not."""
    import types

    from flightstack import fwcore as fc

    seen: dict[str, dict[str, tuple]] = {}
    glob = dict(vars(fc))

    def recorder(name: str, f):
        def call(*args):
            seen.setdefault(name, {}).setdefault(type_fingerprint(args), args)
            return f(*args)
        return call

    code = fc.firmware_core_step.__code__
    for name in code.co_names:
        f = glob.get(name)
        if isinstance(f, types.FunctionType) and f.__module__.split(".")[0] in (
                "flightstack", "mixers"):
            glob[name] = recorder(name, f)
    step = types.FunctionType(code, glob, code.co_name)
    args = _copy_writeable(core_args)
    st = args[0]
    st.scal[fc.S_DT] = st.scal[fc.S_KF_DT] = 0.002
    for first in (1, 0):
        st.flags[:] = 0
        st.flags[fc.F_FIRST], st.flags[fc.F_PREDICT] = first, 1 - first
        st.flags[fc.F_POSITION] = st.flags[fc.F_FORMATION] = st.flags[fc.F_ARMED] = 1
        with np.errstate(all="ignore"):
            step(*args)
    return {name: list(v.values()) for name, v in seen.items()}


def _copy_writeable(value):
    """``value`` with every writeable array copied (read-only ones kept: a copy would be
    writeable, another numba type), tuples and NamedTuples rebuilt around them."""
    if isinstance(value, np.ndarray):
        return value.copy() if value.flags.writeable else value
    if isinstance(value, tuple):
        items = [_copy_writeable(v) for v in value]
        return tuple(items) if type(value) is tuple else type(value)(*items)
    return value


def compile_callees(kern, traced: dict[str, list[tuple]], names) -> None:
    """Compile (or load) the kernel functions ``names`` of ``kern`` for the traced argument
    types (:func:`traced_callees`)."""
    for name in names:
        disp = getattr(kern, name)
        for args in traced.get(name, []):
            disp.compile(tuple(disp.typeof_pyval(a) for a in args))


def compiler_missing() -> str | None:
    """Why a module cannot be built here (no numba.pycc, no working C compiler), else None."""
    try:
        _, external_compiler_works = _import_pycc()
    except ImportError as exc:
        return f"numba's ahead-of-time compiler is not available ({exc})"
    if not external_compiler_works():
        return "no working C compiler (numba.pycc needs one, e.g. gcc)"
    return None


def build(kern, core_args: tuple, kf_args: tuple) -> CoreModule:
    """Build (or find in the cache) the module for these arguments, with the compiled kernel
    set ``kern`` (:func:`flightstack.kernels.firmware_kernel`; its callees' JIT cache is used).

    numba's LLVM work runs here while a thread compiles numba's C runtime for the module (both
    cores). Raises RuntimeError with the reason when it cannot be built."""
    found = find(core_args, kf_args)
    if found is not None:
        return found
    why = compiler_missing()
    if why:
        raise RuntimeError(why)
    import numba

    CC, _ = _import_pycc()

    fp = core_fingerprint(core_args, kf_args)
    path = module_path(fp)
    name = module_name(path)
    cc = CC(name, source_module="flightstack.fwcore")
    cc.target_cpu = "host"   # the JIT's machine code is for the host: the same instructions
    cc.verbose = False
    cc._toolchain.verbose = False   # distutils' log at WARN (CC.compile sets it so)
    for ename, args in zip(EXPORTS, (core_args, kf_args), strict=True):
        disp = getattr(kern, ename)
        sig = numba.types.none(*(disp.typeof_pyval(a) for a in args))
        cc.export(ename, sig)(disp.py_func)
    path.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=path.parent))
    try:
        mixins: dict = {}

        def compile_c() -> None:
            try:
                mixins["objects"] = cc._compile_mixins(str(work))
            except BaseException as exc:   # noqa: BLE001 - re-raised in the caller's thread
                mixins["error"] = exc

        t0 = time.perf_counter()
        c_thread = threading.Thread(target=compile_c, name="aot-c-runtime", daemon=True)
        c_thread.start()
        objects, exports = cc._compile_object_files(str(work))
        c_thread.join()
        if "error" in mixins:
            raise RuntimeError(f"numba's C runtime did not compile: {mixins['error']}")
        tc = cc._toolchain
        out = work / path.name
        tc.link_shared(str(out), objects + mixins["objects"], tc.get_python_libraries(),
                       tc.get_python_library_dirs(), export_symbols=exports,
                       extra_ldflags=cc._get_extra_ldflags())
        side = {"fingerprint": fp, "exports": list(EXPORTS), "numba": numba.__version__,
                "opt": kcache.opt_level(), "host": host_id(), "format": FORMAT,
                "built_s": round(time.perf_counter() - t0, 2),
                "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        (work / sidecar(path).name).write_text(json.dumps(side, indent=1) + "\n")
        # the sidecar first: a module in place always has its sidecar
        os.replace(work / sidecar(path).name, sidecar(path))
        os.replace(out, path)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return load(path)
