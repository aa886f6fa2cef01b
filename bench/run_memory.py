"""Resident memory of the processes of a short ``flightstack run``.

Not a test. Run from the repository root, in a network namespace of its own::

    unshare -n sh -c 'ip link set lo up && python bench/run_memory.py [--before TREE]
                      [--scenario paper] [--duration 3]'

Starts ``python -m flightstack run --scenario S --duration D --no-plots`` (this tree, and the
source tree ``TREE`` when given, one after the other), samples ``VmRSS`` of
``/proc/<pid>/status`` of every ``flightstack vehicle`` / ``flightstack sitl`` child every
0.1 s, and of the ``flightstack run`` parent itself (whose peak is its report step: gathering
the records into ``telemetry.npz`` and ``metrics.json``), and prints each process's peak and
their median per kind.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _children(root: int) -> list[int]:
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        try:
            kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        except OSError:
            continue
        out += [int(k) for k in kids]
        todo += [int(k) for k in kids]
    return out


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _kind(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    for k in (b"vehicle", b"sitl"):
        if k in argv:
            return k.decode()
    return None


def measure(tree: Path, scenario: str, duration: float) -> dict[str, list[float]]:
    """Peak VmRSS [MB] of each vehicle and SITL process and of the parent of one run."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    work = Path(tempfile.mkdtemp(prefix="run-mem-"))
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", scenario, "--duration",
           repr(duration), "--no-progress", "--out", str(work / "run")]
    if tree == HERE:
        cmd.append("--no-plots")   # the tree before has no such option (and draws them)
    p = subprocess.Popen(cmd, cwd=work, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    peak: dict[int, int] = {}
    kinds: dict[int, str] = {}
    kinds[p.pid] = "run"
    while p.poll() is None:
        r = _rss_kb(p.pid)
        if r is not None:
            peak[p.pid] = max(peak.get(p.pid, 0), r)
        for c in _children(p.pid):
            k = kinds.get(c) or _kind(c)
            if k is None:
                continue
            kinds[c] = k
            r = _rss_kb(c)
            if r is not None:
                peak[c] = max(peak.get(c, 0), r)
        time.sleep(0.1)
    err = p.stderr.read().decode() if p.stderr else ""
    if p.returncode != 0:
        print(f"run with {tree} exited {p.returncode}: {err[-500:]}", file=sys.stderr)
    out: dict[str, list[float]] = {"vehicle": [], "sitl": [], "run": []}
    for pid, kb in sorted(peak.items()):
        out[kinds[pid]].append(kb / 1024.0)
    return out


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
