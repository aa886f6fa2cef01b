"""Resident memory of the processes of a short ``flightstack run``.

Not a test. Run from the repository root, in a network namespace of its own::

    unshare -n sh -c 'ip link set lo up && python bench/run_memory.py [--before TREE]
                      [--scenario paper] [--duration 3]'

Starts ``python -m flightstack run --scenario S --duration D --no-plots`` (this tree, and the
source tree ``TREE`` when given, one after the other), samples ``VmRSS`` of
``/proc/<pid>/status`` of every ``flightstack vehicle`` / ``flightstack sitl`` child every
0.1 s (bench/proctree.py), and of the ``flightstack run`` parent itself (whose peak is its
report step: gathering the records into ``telemetry.npz`` and ``metrics.json``), and prints
each process's peak and their median per kind.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from proctree import run_tree  # noqa: E402

HERE = Path(__file__).resolve().parents[1]


def measure(tree: Path, scenario: str, duration: float) -> dict[str, list[float]]:
    """Peak VmRSS [MB] of each vehicle and SITL process and of the parent of one run."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    work = Path(tempfile.mkdtemp(prefix="run-mem-"))
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", scenario, "--duration",
           repr(duration), "--no-progress", "--out", str(work / "run")]
    if tree == HERE:
        cmd.append("--no-plots")   # the tree before has no such option (and draws them)
    tr = run_tree(cmd, env=env, cwd=work)
    if tr.returncode != 0:
        print(f"run with {tree} exited {tr.returncode}: {tr.stderr[-500:]}", file=sys.stderr)
    return {k: [p.rss_peak_kb / 1024.0 for p in tr.of_kind(k)]
            for k in ("vehicle", "sitl", "run")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, metavar="TREE")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--duration", type=float, default=3.0)
    a = ap.parse_args(argv)
    trees = ([("before", a.before.resolve())] if a.before else []) + [("after", HERE)]
    for name, tree in trees:
        m = measure(tree, a.scenario, a.duration)
        for kind, mbs in m.items():
            if mbs:
                print(f"{name:7s}{kind:8s} n={len(mbs)}  peak VmRSS median "
                      f"{statistics.median(mbs):6.1f} MB  each: "
                      + ", ".join(f"{x:.1f}" for x in mbs), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
