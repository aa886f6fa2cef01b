"""Print the Markdown key table of scenario sections from their dataclasses' metadata.

``python tools/scenario_tables.py engineered sitl firmware obstacle`` prints one table per
section, in the layout of docs/scenarios.md (key, type, unit, range, default, meaning), so a
new key's row is written from the same ``param(...)`` that the loader validates with.
"""

from __future__ import annotations

import dataclasses
import sys
import typing

from flightstack import sections as sc
from flightstack.tomlfields import base_type, toml_key

CLASSES = {"obstacle": sc.Obstacle, "engineered": sc.EngineeredParams, "sitl": sc.SitlParams,
           "firmware": sc.FirmwareParams, "leader": sc.Leader}


def _type(tp) -> str:
    base, _ = base_type(tp)
    if base is bool:
        return "boolean"
    if base is int:
        return "integer"
    if base is str:
        return "string"
    if base is float:
        return "number"
    return "3 expressions" if "Expr" in str(base) else str(base)


def _range(md: dict) -> str:
    if md.get("choices"):
        return " \\| ".join(f"`{c}`" for c in md["choices"])
    parts = []
    for name, sym in (("gt", "> "), ("ge", ">= "), ("lt", "< "), ("le", "<= ")):
        if md.get(name) is not None:
            parts.append(f"{sym}{md[name]:g}")
    return ", ".join(parts)


def _default(f: dataclasses.Field) -> str:
    if f.default is dataclasses.MISSING:
        return "required"
    v = f.default
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "-"
    return f"`{v}`" if isinstance(v, str) else f"{v:g}"


def table(name: str) -> str:
    cls = CLASSES[name]
    hints = typing.get_type_hints(cls)
    rows = ["| key | type | unit | range | default | meaning |", "|---|---|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        md = dict(f.metadata)
        rows.append(f"| `{toml_key(f)}` | {_type(hints[f.name])} | {md.get('unit', '')} | "
                    f"{_range(md)} | {_default(f)} | {md.get('doc', '')} |")
    return "\n".join(rows)


if __name__ == "__main__":
    for n in sys.argv[1:] or list(CLASSES):
        print(f"### [{n}]\n{table(n)}\n")
