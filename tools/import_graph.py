"""Print the import graph of flightstack, sitl, mixers and comms, grouped by layer.

    python tools/import_graph.py            # Mermaid flowchart (pasted in docs/architecture.md)
    python tools/import_graph.py --text     # one line per module: layer, side, what it imports

Reads the sources with ``ast`` (imports at every depth, as tests/test_layers.py checks them);
layers and sides come from tools/layers.py. Run from anywhere; reads this repository.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import layers  # noqa: E402


def edges() -> dict[str, list[str]]:
    sources = layers.read_sources()
    known = set(sources)
    return {name: sorted({i.imported for i in layers.imports_of(name, src, known)})
            for name, src in sorted(sources.items())}


def _node(name: str) -> str:
    return name.replace(".", "_")


def mermaid() -> str:
    graph = edges()
    lines = ["flowchart BT"]
    for layer in reversed(layers.LAYER_NAMES):
        members = [m for m in graph if layers.MODULES[m][0] == layer
                   and m not in layers.PACKAGES]
        if not members:
            continue
        lines.append(f"  subgraph {layer}")
        for m in members:
            side = layers.MODULES[m][1]
            label = m + (f" [{side}]" if side else "")
            lines.append(f'    {_node(m)}["{label}"]')
        lines.append("  end")
    for m, targets in graph.items():
        for t in targets:
            if t not in layers.PACKAGES and m not in layers.PACKAGES:
                lines.append(f"  {_node(m)} --> {_node(t)}")
    return "\n".join(lines)


def text() -> str:
    graph = edges()
    out = []
    for layer in layers.LAYER_NAMES:
        for m, targets in graph.items():
            lay, side = layers.MODULES[m]
            if lay == layer:
                out.append(f"{layer:8} {side or '-':9} {m}: {', '.join(targets) or '-'}")
    return "\n".join(out)


if __name__ == "__main__":
    print(text() if "--text" in sys.argv[1:] else mermaid())
