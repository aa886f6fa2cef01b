"""Speed of the firmware path in one process (``flightstack sim --firmware``), this tree against
another, measured side by side in one run.

Not a test. Run from the repository root::

    git archive <commit> | tar -x -C /tmp/before
    python bench/replay_speed.py --before /tmp/before [--reps 3] [--duration 10]

Each call is a fresh ``python -m flightstack sim --scenario paper --firmware --no-plots``
process in the tree's own folder (so that tree, not an installed copy, is imported), the two
trees in turn (round robin, so that a change in the machine's load hits both alike), after one
untimed 0.2 s flight per tree (numba's disk cache warm for its sources). Prints each tree's
median wall time of the whole command and of the flight alone (``wall_s`` in meta.json), the
command's CPU time (user + system of the child: steadier than wall on a loaded machine), each
run's command wall time, the ratios after / before, and whether the telemetry of the two is
bit-identical (``np.array_equal`` over every series of ``telemetry.npz``).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent.parent


def _children_cpu_s() -> float:
    """CPU time (user + system) of this process's waited-for children so far, s."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def fly(tree: Path, out: Path, duration: float) -> tuple[float, float, float]:
    """One replay of ``duration`` s from ``tree`` into ``out``: (command wall, flight wall,
    command CPU) [s]. The CPU time counts what the command computed, not how long it waited
    for a core: on a loaded machine it is the steadier of the two."""
    cmd = [sys.executable, "-m", "flightstack", "sim", "--scenario", "paper", "--firmware",
           "--no-plots", "--duration", str(duration), "--out", str(out)]
    c0 = _children_cpu_s()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    cpu = _children_cpu_s() - c0
    if proc.returncode != 0:
        raise SystemExit(f"replay_speed: {tree}: exit {proc.returncode}\n{proc.stderr[-2000:]}")
    meta = json.loads((out / "meta.json").read_text())
    return wall, float(meta["wall_s"]), cpu


def same_telemetry(a: Path, b: Path) -> bool:
    ta, tb = np.load(a / "telemetry.npz"), np.load(b / "telemetry.npz")
    return set(ta.files) == set(tb.files) and all(
        np.array_equal(ta[k], tb[k], equal_nan=True) for k in ta.files)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", required=True, type=Path, help="the other source tree")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per flight")
    args = ap.parse_args(argv)
    trees = {"before": args.before.resolve(), "after": HERE}
    with tempfile.TemporaryDirectory() as d:
        base = Path(d)
        for name, tree in trees.items():
            fly(tree, base / f"warm-{name}", 0.2)
        times: dict[str, list[tuple[float, float, float]]] = {name: [] for name in trees}
        for rep in range(args.reps):
            for name, tree in trees.items():
                times[name].append(fly(tree, base / f"{name}-{rep}", args.duration))
        identical = same_telemetry(base / "before-0", base / "after-0")
    med = {name: tuple(statistics.median(t[j] for t in ts) for j in range(3))
           for name, ts in times.items()}
    rows = [f"  {name:6s}  command {med[name][0]:7.2f}   flight {med[name][1]:7.2f}   "
            f"real-time factor {args.duration / med[name][1]:5.2f}x   "
            f"command CPU {med[name][2]:7.2f}   runs (command wall) "
            + ", ".join(f"{t[0]:.2f}" for t in times[name]) for name in trees]
    ratio = [med["after"][j] / med["before"][j] for j in range(3)]
    report = [f"sim --firmware, paper, {args.duration:g} s simulated, {args.reps} reps each "
              "(median, s):", *rows,
              f"  after / before: command {ratio[0]:.3f}, flight {ratio[1]:.3f}, "
              f"command CPU {ratio[2]:.3f}",
              f"  telemetry bit-identical: {identical}"]
    print("\n".join(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
