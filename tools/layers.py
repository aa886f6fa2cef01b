"""The layers of the code base, each module's place in them, and the import rule (with ``ast``).

Layers, bottom to top (docs/architecture.md "Layers"); a module may import its own layer and
the layers below, never above:

0. ``kernel``     pure math, numpy only (kernel-compatible, compiled by numba)
1. ``compile``    the kernel list, the numba compile step, the core built ahead of time
2. ``config``     scenario, vehicle file, expressions, parameters, errors, kernel parameters
3. ``codec``      frames, MAVLink dialect and HIL codec, bus frame (bytes <-> values, no I/O)
4. ``core``       the firmware and the simulator (each behind its codec, no I/O)
5. ``process``    transports and process mains: Zenoh bus, UDP/TCP links, vehicle, SITL, router
6. ``harness``    sim, replay, run, battery, report, metrics, gather, CLI

Sides: a module of the ``firmware`` side never imports one of the ``simulator`` side, nor the
other way round, and a module of no side below the harness imports neither (so nothing the
firmware imports, directly or not, reaches the simulator). The harness sees both.

Used by ``tests/test_layers.py`` (the rule, enforced) and ``tools/import_graph.py`` (the
diagram in docs/architecture.md).
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import NamedTuple

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("flightstack", "sitl", "mixers", "comms")
LAYER_NAMES = ("kernel", "compile", "config", "codec", "core", "process", "harness")
FIRMWARE, SIMULATOR = "firmware", "simulator"

#: module -> (layer, side or None). Every module of PACKAGES must be listed.
MODULES: dict[str, tuple[str, str | None]] = {
    # 0 kernel
    "flightstack": ("kernel", None),
    "flightstack.mathutil": ("kernel", None),
    "flightstack.euler": ("kernel", None),
    "flightstack.apf": ("kernel", None),
    "flightstack.observers": ("kernel", None),
    "flightstack.position_law": ("kernel", None),
    "flightstack.safety": ("kernel", None),
    "flightstack.attitude_law": ("kernel", None),
    "flightstack.distributed": ("kernel", None),
    "flightstack.fwcore": ("kernel", FIRMWARE),
    "mixers": ("kernel", None),
    "mixers.allocation": ("kernel", None),
    "mixers.airframe": ("kernel", None),
    "mixers.output": ("kernel", None),
    "sitl": ("kernel", SIMULATOR),
    "sitl.dynamics": ("kernel", SIMULATOR),
    "flightstack.chain": ("kernel", SIMULATOR),
    # 1 compile
    "flightstack.accel": ("compile", None),
    "flightstack.kernels": ("compile", None),
    "flightstack.kcache": ("compile", None),
    "flightstack.aot": ("compile", FIRMWARE),
    # 2 config
    "flightstack.leanimports": ("config", None),
    "flightstack.errors": ("config", None),
    "flightstack.keyfile": ("config", None),
    "flightstack.chunklog": ("config", None),
    "flightstack.expr": ("config", None),
    "flightstack.tomlfields": ("config", None),
    "flightstack.sections": ("config", None),
    "flightstack.scenariochecks": ("config", None),
    "flightstack.scenario": ("config", None),
    "flightstack.setup": ("config", None),
    "flightstack.params": ("config", None),
    "flightstack.paramtable": ("config", None),
    "flightstack.paramfile": ("config", None),
    "flightstack.paramdoc": ("config", None),
    "mixers.vehicle": ("config", None),
    # 3 codec
    "comms": ("codec", None),
    "comms.frames": ("codec", None),
    "comms.mavlink": ("codec", None),
    "comms.mavfast": ("codec", None),
    "comms.mavframe": ("codec", None),
    "comms.hil": ("codec", None),
    "comms.busframe": ("codec", None),
    # 4 core
    "flightstack.estimator": ("core", FIRMWARE),
    "flightstack.autopilot": ("core", FIRMWARE),
    "flightstack.firmware": ("core", FIRMWARE),
    "flightstack.chainsetup": ("core", SIMULATOR),
    "sitl.sensors": ("core", SIMULATOR),
    "sitl.world": ("core", SIMULATOR),
    "sitl.core": ("core", SIMULATOR),
    # 5 process
    "flightstack.record": ("process", None),
    "flightstack.ports": ("process", None),
    "comms.bus": ("process", None),
    "comms.busconfig": ("process", None),
    "comms.buskey": ("process", None),
    "comms.router": ("process", None),
    "comms.gcs": ("process", None),
    "flightstack.vehicle": ("process", FIRMWARE),
    "sitl.server": ("process", SIMULATOR),
    # 6 harness
    "flightstack.telemetry": ("harness", None),
    "flightstack.metrics": ("harness", None),
    "flightstack.report": ("harness", None),
    "flightstack.gather": ("harness", None),
    "flightstack.sim": ("harness", None),
    "flightstack.replay": ("harness", None),
    "flightstack.run": ("harness", None),
    "flightstack.battery": ("harness", None),
    "flightstack.cli": ("harness", None),
    "flightstack.__main__": ("harness", None),
}


class Import(NamedTuple):
    importer: str
    imported: str
    line: int


def module_files(root: Path = REPO) -> dict[str, Path]:
    """``{module name: file}`` for every ``.py`` file of PACKAGES under ``root``."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def imports_of(name: str, source: str, known: set[str]) -> list[Import]:
    """The project modules ``source`` (module ``name``) imports, at any depth of the file.

    ``from P import x`` counts as importing ``P.x`` when that is a module, else ``P``; relative
    imports are resolved against ``name``. Modules outside PACKAGES are ignored.
    """
    is_pkg = name in PACKAGES
    out: list[Import] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            if t.split(".")[0] not in PACKAGES:
                continue
            # `import a.b.c` of a non-module attribute path: the longest known prefix
            while t not in known and "." in t:
                t = t.rsplit(".", 1)[0]
            imp = Import(name, t, node.lineno)
            if t != name and imp not in out:
                out.append(imp)
    return out


def violations(sources: dict[str, str], table: dict[str, tuple[str, str | None]] = MODULES
               ) -> list[str]:
    """Every breach of the layer rule in ``sources`` (``{module: source}``), as sentences."""
    known = set(sources) | set(table)
    rank = {n: i for i, n in enumerate(LAYER_NAMES)}
    bad: list[str] = []
    for name, src in sorted(sources.items()):
        if name not in table:
            bad.append(f"{name}: not in the layer table (tools/layers.py MODULES)")
            continue
        layer, side = table[name]
        for imp in imports_of(name, src, known):
            if imp.imported not in table:
                bad.append(f"{name}:{imp.line} imports {imp.imported}, not in the layer table")
                continue
            their_layer, their_side = table[imp.imported]
            if rank[their_layer] > rank[layer]:
                bad.append(f"{name}:{imp.line} ({layer}) imports {imp.imported} "
                           f"({their_layer}): a higher layer")
            if layer != "harness" and their_side is not None and their_side != side:
                bad.append(f"{name}:{imp.line} ({side or 'no'} side) imports "
                           f"{imp.imported} ({their_side} side)")
    return bad


def read_sources(root: Path = REPO) -> dict[str, str]:
    return {n: f.read_text() for n, f in module_files(root).items()}
