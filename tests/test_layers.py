"""Layers with one direction (docs/architecture.md "Layers"; the table is tools/layers.py).

Every module's imports (module level and inside functions, read with ``ast``) go to its own
layer or below, never across firmware <-> simulator; the checker is shown to catch a planted
breach; and the firmware imports and builds for the paper scenario with ``sitl`` unimportable.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import layers  # noqa: E402


def test_every_module_is_in_the_layer_table():
    """GIVEN the repository's packages WHEN their modules are listed THEN each has a layer,
    and the table names no module that does not exist (it cannot go stale silently)."""
    found = set(layers.module_files())
    assert found - set(layers.MODULES) == set()
    assert set(layers.MODULES) - found == set()


def test_no_import_goes_up_or_across():
    """GIVEN every module's source WHEN its imports are checked THEN none breaks the rule."""
    assert layers.violations(layers.read_sources()) == []


def test_imports_are_read_at_every_depth():
    """GIVEN imports at module level, in a function, relative, and `from pkg import module`
    WHEN read THEN each is seen with its line."""
    src = textwrap.dedent("""\
        import numpy as np
        from flightstack.errors import ConfigError
        def f():
            from sitl.world import World
            if True:
                import comms.hil
        from . import euler
        from flightstack import scenario as sc
        """)
    known = set(layers.MODULES)
    got = {(i.imported, i.line) for i in layers.imports_of("flightstack.apf", src, known)}
    assert got == {("flightstack.errors", 2), ("sitl.world", 4), ("comms.hil", 6),
                   ("flightstack.euler", 7), ("flightstack.scenario", 8)}


@pytest.mark.parametrize("name, source, expect", [
    # the firmware reaching into the simulator, inside a function
    ("flightstack.firmware", "def f():\n    from sitl.dynamics import applied_wrench\n",
     "imports sitl.dynamics (simulator side)"),
    # the simulator reaching into the firmware
    ("sitl.world", "from flightstack.firmware import VehicleCore\n",
     "imports flightstack.firmware (firmware side)"),
    # a kernel importing the harness
    ("flightstack.apf", "import flightstack.sim\n", "a higher layer"),
    # a codec importing a transport
    ("comms.hil", "from comms.bus import Bus\n", "a higher layer"),
    # a neutral module leaking the simulator to whoever imports it
    ("mixers.airframe", "from sitl.dynamics import plant_rk4_step\n",
     "(no side) imports sitl.dynamics"),
])
def test_checker_catches_a_planted_violation(name, source, expect):
    """GIVEN the real sources with one module's source replaced by a breach WHEN checked THEN
    the checker names that module and the breach."""
    sources = layers.read_sources()
    sources[name] = sources[name] + "\n" + source
    bad = layers.violations(sources)
    assert bad and all(b.startswith(name) for b in bad), bad
    assert any(expect in b for b in bad), bad


def test_checker_catches_an_unlisted_module(tmp_path):
    """GIVEN a package tree with a module the table does not list WHEN checked THEN it fails."""
    for pkg in layers.PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "flightstack" / "newthing.py").write_text("import numpy\n")
    bad = layers.violations(layers.read_sources(tmp_path))
    assert bad == ["flightstack.newthing: not in the layer table (tools/layers.py MODULES)"]


_NO_SITL = """
import importlib.abc
import sys


class NoSitl(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "sitl" or name.startswith("sitl."):
            raise ImportError(f"{name} is not installed (test)")
        return None


sys.meta_path.insert(0, NoSitl())
for m in [m for m in sys.modules if m == "sitl" or m.startswith("sitl.")]:
    del sys.modules[m]
try:
    import sitl  # noqa: F401
except ImportError:
    pass
else:
    raise SystemExit("the blocker does not block")

import numpy as np

from flightstack.firmware import VehicleCore
from flightstack.kernels import firmware_kernel
from flightstack.scenario import load_scenario

scn = load_scenario("paper")
cores = [VehicleCore(scn, i, firmware_kernel(False), noise=True, duration_s=1.0)
         for i in range(4)]
fw = cores[2].firmware
assert fw.i == 2 and fw.n == 4 and fw.noise
assert np.array_equal(fw.p_known, np.asarray(scn.vehicles.initial_position_m, dtype=float))
loaded = sorted(m for m in sys.modules
                if m.split(".")[0] == "sitl" or m in ("flightstack.sim", "flightstack.chain"))
print("loaded:", loaded)
"""


def test_firmware_builds_without_sitl():
    """GIVEN a fresh interpreter in which `sitl` cannot be imported WHEN the firmware is
    imported and the four vehicle cores of the paper scenario are built THEN it works and
    neither sitl, the coupled chain nor the sim harness was loaded."""
    res = subprocess.run([sys.executable, "-c", _NO_SITL], capture_output=True, text=True,
                         cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "loaded: []" in res.stdout


def test_architecture_doc_has_the_current_import_graph():
    """GIVEN docs/architecture.md WHEN the import graph is generated again THEN the doc holds
    it verbatim (text and Mermaid), so the diagram cannot go stale silently."""
    import import_graph

    doc = (REPO / "docs" / "architecture.md").read_text()
    assert import_graph.text() in doc
    assert import_graph.mermaid() in doc


def _doc_layer_table(doc: str) -> dict[str, set[str]]:
    """``{layer: modules named in its row}`` of the layer table in docs/architecture.md
    (``pkg.{a, b}`` and ``pkg.mod`` in backticks)."""
    rows: dict[str, set[str]] = {}
    for line in doc.splitlines():
        m = re.match(r"\| \d (\w+) \|", line)
        if not m:
            continue
        names = {f"{pkg}.{x.strip()}" for pkg, body in re.findall(r"`(\w+)\.\{([^}]*)\}`", line)
                 for x in body.split(",")}
        names |= set(re.findall(r"`(\w+(?:\.\w+)+)`", line))
        rows[m.group(1)] = names
    return rows


def test_architecture_doc_layer_table_lists_every_module_in_its_layer():
    """GIVEN the layer table of docs/architecture.md WHEN each row's modules are read THEN they
    are exactly the modules tools/layers.py puts in that layer (packages aside), so a new
    module cannot be left out of the doc."""
    rows = _doc_layer_table((REPO / "docs" / "architecture.md").read_text())
    assert list(rows) == list(layers.LAYER_NAMES)
    for layer in layers.LAYER_NAMES:
        want = {m for m, (lay, _) in layers.MODULES.items()
                if lay == layer and m not in layers.PACKAGES}
        assert rows[layer] == want, layer
