"""Wall time of the whole ``flightstack sim`` command (flight, telemetry files, metrics, plots).

Not a test. Run from the repository root::

    python bench/sim_end_to_end.py [--before TREE] [--reps 3] [--duration 90]

Runs ``python -m flightstack sim --scenario paper --no-progress`` as a fresh process per call,
with these variants in turn (round robin, so that a change in the machine's load hits every
variant alike), ``--reps`` times each:

- ``before``: the source tree ``TREE`` (e.g. ``git archive <commit> | tar -x -C TREE``), with
  its own defaults (only with ``--before``);
- ``default``: this tree (``telemetry.npz``, plots by 2 worker processes);
- ``--csv``: this tree, also writing ``telemetry.csv``;
- ``--no-plots``: this tree, telemetry and metrics only;
- ``report``: ``flightstack report DIR`` alone on the ``--no-plots`` folder.

Every variant first flies 0.5 s untimed (numba's disk cache warm for its tree). Prints the
median wall time of each, the ratios to ``before`` (or to ``--csv``), the kernel's own
``wall_s`` (meta.json), the CPU seconds of the command and its plot workers (user + system,
``RUSAGE_CHILDREN``: the work done, less sensitive to the machine's load than the wall time)
and whether the telemetry of every variant is bit-identical (``np.array_equal`` over every
series of ``telemetry.npz``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]


#: CPU seconds (user + system) of each command and the processes it waited for (the plot
#: workers), by variant: less sensitive to the machine's load than the wall time.
CPU_S: dict[str, list[float]] = {}


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cmd(tree: Path, args: list[str], work: Path, name: str | None = None) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    c0 = _cpu_children()
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "flightstack", *args], cwd=work, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    if name is not None:
        CPU_S.setdefault(name, []).append(_cpu_children() - c0)
    return wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, metavar="TREE",
                    help="a source tree of the code before (its `flightstack sim` defaults)")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--duration", type=float, default=90.0)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep the run folders here")
    a = ap.parse_args(argv)

    sim = ["sim", "--scenario", a.scenario, "--no-progress", "--duration", repr(a.duration)]
    variants: list[tuple[str, Path, list[str]]] = []
    if a.before is not None:
        variants.append(("before", a.before.resolve(), []))
    variants += [("default", HERE, []), ("--csv", HERE, ["--csv"]),
                 ("--no-plots", HERE, ["--no-plots"])]
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="sim-e2e-"))
    work.mkdir(parents=True, exist_ok=True)
    for i, tree in enumerate(dict.fromkeys(t for _, t, _ in variants)):
        warm = work / f"warm-{i}"
        _cmd(tree, ["sim", "--scenario", a.scenario, "--no-progress", "--duration", "0.5",
                    "--out", str(warm)], work)
        shutil.rmtree(warm, ignore_errors=True)

    walls: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    walls["report"] = []
    kernel_s: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    for rep in range(a.reps):
        for name, tree, extra in variants:
            out = work / f"{name.strip('-')}-{rep}"
            shutil.rmtree(out, ignore_errors=True)
            walls[name].append(_cmd(tree, [*sim, "--out", str(out), *extra], work, name))
            kernel_s[name].append(json.loads((out / "meta.json").read_text())["wall_s"])
            if name == "--no-plots":
                walls["report"].append(_cmd(HERE, ["report", str(out)], work, "report"))
        print(f"rep {rep + 1}/{a.reps}: " + ", ".join(
            f"{k} {v[-1]:.2f} s" for k, v in walls.items()), flush=True)

    ref = "before" if a.before is not None else "--csv"
    med = {k: statistics.median(v) for k, v in walls.items()}
    print(f"\nflightstack sim --scenario {a.scenario} --duration {a.duration:g}, "
          f"median of {a.reps}, wall s of the whole command (fresh process each)")
    cpu = {k: statistics.median(v) for k, v in CPU_S.items()}
    print(f"{'variant':12s}{'wall s':>9s}{'/ ' + ref:>12s}{'kernel s':>10s}{'cpu s':>8s}"
          f"{'/ ' + ref:>12s}  runs (wall s)")
    for k, m in med.items():
        ks = f"{statistics.median(kernel_s[k]):10.2f}" if k in kernel_s else f"{'-':>10s}"
        print(f"{k:12s}{m:9.2f}{m / med[ref]:12.2f}{ks}{cpu[k]:8.2f}{cpu[k] / cpu[ref]:12.2f}  "
              + ", ".join(f"{w:.2f}" for w in walls[k]))

    files = sorted(work.glob("*/telemetry.npz"))
    first = np.load(files[0])
    same = True
    for f in files[1:]:
        z = np.load(f)
        same &= z.files == first.files and all(np.array_equal(z[k], first[k])
                                               for k in first.files)
    print(f"telemetry.npz of all {len(files)} runs bit-identical: {'yes' if same else 'NO'}")
    sizes = {p.name: p.stat().st_size / 1e6 for p in
             [work / "csv-0" / "telemetry.csv", work / "csv-0" / "telemetry.npz"]}
    print("sizes: " + ", ".join(f"{k} {v:.1f} MB" for k, v in sizes.items()))
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
