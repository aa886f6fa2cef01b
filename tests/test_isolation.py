"""The math modules import numpy and each other only (DESIGN.md, STYLE.md 1, architecture.md).

Two checks per module: (1) importing it in a fresh interpreter, after numpy, pulls in no I/O,
clock, network, concurrency, compiler or plotting module; (2) its own import statements (read
from the source, including imports inside functions) name only numpy, typing, math,
``__future__`` and the other math modules.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from flightstack.kernels import KERNEL_MODULES

REPO = Path(__file__).resolve().parents[1]

#: Every module the sim compiles is a math module: the list is defined once, in
#: flightstack.kernels.
MATH_MODULES = list(KERNEL_MODULES)

#: Top-level modules a math module must not cause to be imported.
FORBIDDEN = {
    "socket", "time", "zenoh", "pymavlink", "select", "selectors", "asyncio", "threading",
    "_thread", "subprocess", "multiprocessing", "concurrent", "numba", "llvmlite", "matplotlib",
    "tomllib", "ssl", "http", "urllib", "email", "sqlite3", "shutil", "tempfile", "logging",
    "filterpy", "scipy", "comms",
}
#: Modules (by full name) of this project that are not math modules.
FORBIDDEN_OWN = {"flightstack.accel", "flightstack.kernels", "flightstack.setup",
                 "flightstack.chainsetup", "flightstack.sim", "flightstack.scenario",
                 "flightstack.expr", "flightstack.cli", "flightstack.report",
                 "flightstack.metrics", "flightstack.telemetry", "mixers.vehicle"}

ALLOWED_IMPORTS = {"numpy", "typing", "math", "__future__"}

# `time` and `_thread` are already in sys.modules when the interpreter starts; they are
# dropped from it (after numpy) so that a module importing them re-adds them and is seen.
_PROBE = """
import sys
import numpy
for preloaded in ("time", "_thread"):
    sys.modules.pop(preloaded, None)
before = set(sys.modules)
import importlib
importlib.import_module({name!r})
new = sorted(set(sys.modules) - before)
import json
print(json.dumps(new))
"""


def _require(name: str) -> importlib.machinery.ModuleSpec:
    try:
        spec = importlib.util.find_spec(name)
    except ModuleNotFoundError:
        spec = None
    if spec is None:
        pytest.skip(f"{name} does not exist yet")
    return spec


@pytest.mark.parametrize("name", MATH_MODULES)
def test_math_module_imports_no_io(name):
    """GIVEN a fresh interpreter with numpy imported WHEN the math module is imported
    THEN no I/O, clock, network, concurrency, numba or plotting module got imported."""
    _require(name)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-c", _PROBE.format(name=name)], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    new = json.loads(res.stdout.strip().splitlines()[-1])
    bad = sorted(m for m in new if m.split(".")[0] in FORBIDDEN or m in FORBIDDEN_OWN)
    assert not bad, f"importing {name} also imported {bad}"


def _resolve(module: str | None, level: int, package: str) -> str:
    if level == 0:
        return module or ""
    base = package.split(".")
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, module] if module else base)


def _bad_imports(source: str, package: str) -> list[str]:
    """Import targets in ``source`` outside numpy/typing/math/__future__ and the math modules."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = _resolve(node.module, node.level, package)
            # `from flightstack import mathutil` imports a submodule; `from numpy import x` not.
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in MATH_MODULES else mod
                       for a in node.names]
        else:
            continue
        for target in targets:
            if target.split(".")[0] not in ALLOWED_IMPORTS and target not in MATH_MODULES:
                bad.append(f"line {node.lineno}: {target}")
    return bad


@pytest.mark.parametrize("name", MATH_MODULES)
def test_math_module_import_statements(name):
    """GIVEN the math module's source WHEN its import statements are read
    THEN each names numpy, typing, math, __future__ or another math module only."""
    spec = _require(name)
    assert spec.origin, f"{name} has no source file"
    bad = _bad_imports(Path(spec.origin).read_text(), name.rpartition(".")[0])
    assert not bad, f"{name} imports outside numpy/typing/math and the math modules: {bad}"


def test_import_statement_check_can_fail():
    """GIVEN sources with forbidden imports (also relative, also inside a function)
    WHEN checked THEN each is reported, and allowed ones are not."""
    src = ("from __future__ import annotations\nimport math\nimport numpy as np\n"
           "from typing import NamedTuple\nfrom flightstack.mathutil import sig\n"
           "from . import euler\nfrom .accel import compile_modules\n"
           "from flightstack import sim\n"
           "def f():\n    import socket\n    from dataclasses import dataclass\n")
    bad = _bad_imports(src, "flightstack")
    assert [b.split(": ")[1] for b in bad] == ["flightstack.accel", "flightstack", "socket",
                                               "dataclasses"]


def test_probe_detects_a_forbidden_import(tmp_path):
    """GIVEN a module that imports `time` WHEN probed like a math module THEN it is caught
    (the check can fail)."""
    (tmp_path / "leaky_mod.py").write_text("import time\nimport numpy as np\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tmp_path)
    res = subprocess.run([sys.executable, "-c", _PROBE.format(name="leaky_mod")], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=120, check=False)
    new = json.loads(res.stdout.strip().splitlines()[-1])
    assert "time" in new
