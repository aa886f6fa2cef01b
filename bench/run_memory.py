"""Resident memory of the processes of a short ``flightstack run``.

Not a test. Run from the repository root, in a network namespace of its own::

    unshare -n sh -c 'ip link set lo up && python bench/run_memory.py [--before TREE]
                      [--n 4] [--scenario paper] [--duration 3]'

Starts ``python -m flightstack run --scenario S --duration D --no-plots`` (this tree, and the
source tree ``TREE`` when given, one after the other; ``PYTHONPATH`` names the tree) and
samples every ``flightstack vehicle`` / ``flightstack sitl`` child and the ``flightstack run``
parent every 0.1 s (bench/proctree.py). Per process it reports:

- ``VmHWM``: the kernel's peak resident set (``/proc/<pid>/status``, the last sample); for the
  parent that peak is its report step (gathering the records into ``telemetry.npz`` and
  ``metrics.json``);
- mid-flight, once, at the first sample at which the SITL's ``status.json`` shows half the
  flight simulated: ``Rss``, ``Pss`` (shared pages divided among the processes that map
  them: numba's and numpy's libraries, the Python files), ``Private`` (``Private_Clean +
  Private_Dirty``: what the process alone holds) and ``Anonymous`` (its heap: the LLVM
  objects of the loaded kernels, the Python objects), from ``/proc/<pid>/smaps_rollup``;
- from its own ``.json`` (``modules``, flightstack.record.loaded_modules, when the tree writes
  it): the modules it imported and how many of them are scipy's,

and the median per kind. ``--n N`` flies the paper scenario with N vehicles (N = 4: the
packaged scenario itself; else bench/perf.py's ``make_scenario``: the paper's gains and
obstacle with N vehicles on a hexagon of slots, a directed ring), ``--scenario`` a file.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from proctree import run_tree  # noqa: E402

HERE = Path(__file__).resolve().parents[1]
KINDS = ("vehicle", "sitl", "run")
#: The fields of smaps_rollup kept (kB); "Private" is Private_Clean + Private_Dirty.
ROLLUP = ("Rss", "Pss", "Private", "Anonymous")


def smaps_rollup_kb(pid: int) -> dict[str, int] | None:
    """``Rss``, ``Pss``, ``Private`` and ``Anonymous`` of ``/proc/<pid>/smaps_rollup`` (kB)."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    f: dict[str, int] = {}
    for line in text.splitlines()[1:]:
        key, _, rest = line.partition(":")
        if rest.strip():
            f[key] = int(rest.split()[0])
    return {"Rss": f.get("Rss", 0), "Pss": f.get("Pss", 0),
            "Private": f.get("Private_Clean", 0) + f.get("Private_Dirty", 0),
            "Anonymous": f.get("Anonymous", 0)}


def measure(tree: Path, scenario: str, duration: float) -> dict[str, list[dict]]:
    """Per kind, one dict per process: ``hwm`` (VmHWM, MB), the mid-flight ``ROLLUP`` fields
    (MB; absent when the flight ended before half of it was sampled), ``modules`` and
    ``scipy`` (from the process's own .json, when written)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    work = Path(tempfile.mkdtemp(prefix="run-mem-"))
    out = work / "run"
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", scenario, "--duration",
           repr(duration), "--no-progress", "--no-plots", "--out", str(out)]
    mid: dict[int, dict[str, int]] = {}

    def on_sample(_t: float) -> None:
        if mid:
            return
        try:
            status = json.loads((out / "status.json").read_text())
            pids = json.loads((out / "pids.json").read_text())
        except (OSError, ValueError):
            return
        if status.get("t_s", 0.0) < 0.5 * duration:
            return
        for pid in pids.values():
            r = smaps_rollup_kb(int(pid))
            if r is not None:
                mid[int(pid)] = r

    tr = run_tree(cmd, env=env, cwd=work, on_sample=on_sample)
    if tr.returncode != 0:
        print(f"run with {tree} exited {tr.returncode}: {tr.stderr[-500:]}", file=sys.stderr)
    infos: dict[int, dict] = {}
    for f in [out / "sitl.json", *sorted(out.glob("vehicle_*.json"))]:
        try:
            info = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if "pid" in info:
            infos[int(info["pid"])] = info.get("modules") or {}
    res: dict[str, list[dict]] = {k: [] for k in KINDS}
    for k in KINDS:
        for p in tr.of_kind(k):
            row: dict = {"hwm": p.hwm_kb / 1024.0}
            if p.pid in mid:
                row.update({f: v / 1024.0 for f, v in mid[p.pid].items()})
            mods = infos.get(p.pid)
            if mods:
                row["modules"], row["scipy"] = mods.get("count"), mods.get("scipy")
            res[k].append(row)
    return res


def _median(rows: list[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(vals) if vals else None


def report(name: str, m: dict[str, list[dict]]) -> None:
    for kind in KINDS:
        rows = m[kind]
        if not rows:
            continue
        parts = []
        for key, label in (("hwm", "VmHWM"), *((f, f) for f in ROLLUP)):
            v = _median(rows, key)
            if v is not None:
                parts.append(f"{label} {v:6.1f}")
        for key in ("modules", "scipy"):
            v = _median(rows, key)
            if v is not None:
                parts.append(f"{key} {v:.0f}")
        print(f"{name:7s}{kind:8s} n={len(rows):2d}  median MB: " + "  ".join(parts),
              flush=True)
        if kind == "vehicle":
            print(f"{'':15s} VmHWM each: " + ", ".join(f"{r['hwm']:.1f}" for r in rows),
                  flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, metavar="TREE")
    ap.add_argument("--n", type=int, default=4, metavar="N",
                    help="vehicles (paper scenario; N != 4: bench/perf.py's make_scenario)")
    ap.add_argument("--scenario", default=None, help="a scenario file (instead of --n)")
    ap.add_argument("--duration", type=float, default=3.0)
    a = ap.parse_args(argv)
    if a.scenario is None:
        from perf import make_scenario

        a.scenario = str(make_scenario(a.n, Path(tempfile.mkdtemp(prefix="run-mem-scn-"))))
    trees = ([("before", a.before.resolve())] if a.before else []) + [("after", HERE)]
    print(f"scenario {a.scenario}, duration {a.duration:g} s", flush=True)
    for name, tree in trees:
        report(name, measure(tree, a.scenario, a.duration))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
