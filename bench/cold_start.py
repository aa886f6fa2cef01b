"""The first `flightstack run` after an install, two trees side by side: command start to the
first simulated step with an empty numba cache.

    git worktree add /tmp/before <commit>
    unshare -n sh -c 'ip link set lo up && python bench/cold_start.py --before /tmp/before'

Each round runs ``flightstack run --scenario paper --duration D --no-plots`` once per tree, one
right after the other (before, then this tree; the order alternates each round), each with a
fresh ``FLIGHTSTACK_CACHE_DIR`` (nothing compiled) and ``PYTHONPATH`` = the tree. The first step
is the mtime of the SITL's ``status.json`` (written after step 1). Prints every run and the
median of each tree; ratios are what count (the absolute times move with the machine's load).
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


def cold_run(tree: Path, duration: float, work: Path) -> dict:
    """One run of ``tree`` with an empty cache: first step and command wall time, s."""
    cache = Path(tempfile.mkdtemp(prefix="cache-", dir=work))
    out = Path(tempfile.mkdtemp(prefix="run-", dir=work))
    env = dict(os.environ, PYTHONPATH=str(tree), FLIGHTSTACK_CACHE_DIR=str(cache))
    cmd = [sys.executable, "-P", "-m", "flightstack", "run", "--scenario", "paper", "--out",
           str(out), "--duration", repr(duration), "--no-plots"]
    tr = run_tree(cmd, env=env, cwd=work, timeout_s=1800.0,
                  watch={"first_step": out / "status.json"})
    compiled = [ln.strip() for ln in tr.stderr.splitlines() if "compiled " in ln]
    return {"ok": tr.returncode == 0, "first_step_s": tr.marks.get("first_step"),
            "wall_s": tr.wall_s, "compiled": compiled,
            "error": tr.stderr[-800:] if tr.returncode != 0 else ""}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, help="the tree to compare with")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=2.0, help="simulated s per run")
    args = ap.parse_args(argv)
    trees = {"before": args.before.resolve(), "this": HERE}
    firsts: dict[str, list[float]] = {k: [] for k in trees}
    with tempfile.TemporaryDirectory(prefix="cold-") as tmp:
        for r in range(args.rounds):
            order = list(trees) if r % 2 == 0 else list(trees)[::-1]
            for name in order:
                res = cold_run(trees[name], args.duration, Path(tmp))
                if not res["ok"]:
                    print(f"{name}: run failed\n{res['error']}", file=sys.stderr)
                    return 1
                firsts[name].append(res["first_step_s"])
                load = os.getloadavg()[0]
                print(f"round {r + 1} {name:6s} first step {res['first_step_s']:6.1f} s, "
                      f"command {res['wall_s']:6.1f} s, load {load:.1f}; "
                      + "; ".join(res["compiled"]), flush=True)
    med = {k: statistics.median(v) for k, v in firsts.items()}
    print(f"median first step: before {med['before']:.1f} s, this {med['this']:.1f} s, "
          f"this / before {med['this'] / med['before']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
