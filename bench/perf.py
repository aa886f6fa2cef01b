"""Every performance figure of the flight stack, one command, side by side in one run.

Not a test. Run from the repository root, in a network namespace of its own (``run`` needs
loopback)::

    unshare -n sh -c 'ip link set lo up && python bench/perf.py --duration 5 \\
        --out docs/img/perf.png --md /tmp/perf.md'
    unshare -n sh -c 'ip link set lo up && python bench/perf.py --quick'   # a smoke run

For N = 4 (``scenarios/paper.toml``), 8 and 16 vehicles (and N = 64 for ``sim`` alone) it
starts, one after the other as separate processes of this tree (``PYTHONPATH``):

- ``flightstack sim`` (one process, compiled chain),
- ``flightstack sim --firmware`` (the replay: SITL and vehicle cores in one process),
- ``flightstack run`` lockstep (the SITL, N vehicle processes, Zenoh peers),
- ``flightstack run --realtime`` (over ``--realtime-duration`` s),

each with ``--no-plots``, and samples each command's process tree from ``/proc``
(bench/proctree.py). It prints, and writes as markdown (``--md``):

- the real-time factor, simulated s / flight wall s: ``sim`` and the replay from their
  ``meta.json`` ``wall_s`` (the flight alone; the compile or cache load is before it); ``run``
  from ``metrics.json`` (``realtime_factor``: the SITL's ``fly_wall_s``, which begins before the
  first step and so also holds the vehicles' kernel load) and, "steady", from the SITL's
  ``status.json`` (written after the first step and every 0.25 s: simulated s / wall s from
  the first write to the last);
- per vehicle (``run``): overrun ratio and p99 loop jitter (``vehicle_<i>.json``, in
  ``metrics.json`` ``loop.per_vehicle``; they mean something in ``--realtime``);
- per process: CPU seconds (utime + stime), context switches per simulated control step
  (voluntary + involuntary, summed over the threads), peak resident memory (``VmHWM``);
- start-up: command start to the first simulated step (the first ``status.json``) of each
  ``run``, warm numba cache; and the cold start (``--cold``): the same for a ``run`` of a copy
  of the committed tree (``git archive HEAD``) whose numba cache is empty, then once more in
  that copy with the cache it just wrote;
- ratios side by side: run / sim, replay / run, realtime / lockstep, N / N = 4 for each mode,

and draws the real-time factor against N per mode (log y) into ``--out``.

The N = 8, 16 and 64 scenarios are the paper's (gains, leader, obstacle, disturbances) with N
vehicles on a hexagon of slots 3.5 m apart (``flightstack.battery.make_shape``), a directed
ring (UAV i hears i - 1, UAV 1 hears the leader) and a start within 0.3 m of the slots
(``battery.make_start("near_slots")``, fixed seed); written to ``--scenarios DIR`` (default: a
temporary folder) and checked by ``flightstack.scenario.load_scenario``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from proctree import TreeRun, run_tree  # noqa: E402

HERE = Path(__file__).resolve().parents[1]
MODES = ("sim", "replay", "run", "run --realtime")
N_ALL = (4, 8, 16)
N_SIM_ONLY = (64,)
#: Seed of the generated scenarios' starts (the start is drawn near the slots).
SEED = 12
#: Largest time one command may take, s (then its process group is killed).
TIMEOUT_S = 1800.0


# --------------------------------------------------------------------------------------------
# Scenarios

def make_scenario(n: int, folder: Path) -> Path:
    """The scenario file of N vehicles (N = 4: the packaged paper scenario itself)."""
    from flightstack.scenario import load_scenario, resolve_scenario_path

    if n == 4:
        return resolve_scenario_path("paper")
    from flightstack import battery

    paper = battery._paper_doc()
    rng = np.random.default_rng([SEED, n])
    adj = np.zeros((n, n), dtype=int)
    for i in range(n):
        adj[i, (i - 1) % n] = 1
    hears = np.zeros(n, dtype=int)
    hears[0] = 1
    h = battery.make_shape("hexagon", n, rng)
    lc1 = list(paper["leader"]["position_c1_m"])
    slots0 = battery._eval3(lc1, np.array([0.0]))[0] + h
    x0 = None
    for _ in range(200):
        x0 = battery.make_start("near_slots", slots0, rng)
        if x0 is not None:
            break
    if x0 is None:
        raise RuntimeError(f"no valid start for N = {n}")
    ob = paper["obstacle"]
    spec = {
        "name": f"perf-n{n}", "index": n, "seed": SEED, "n": n, "graph": "ring", "leads": 1,
        "shape": "hexagon", "leader": "paper", "leader_desc": "the paper's path",
        "obstacle": "paper", "start": "near_slots", "disturbance": "paper",
        "duration_s": float(paper["scenario"]["duration_s"]),
        "adjacency": adj.tolist(), "leader_hears": hears.tolist(), "offsets_m": h.tolist(),
        "initial_position_m": x0.tolist(),
        "yaw_desired_rad": float(paper["vehicles"]["yaw_desired_rad"]),
        "leader_position_m": list(paper["leader"]["position_m"]), "leader_position_c1_m": lc1,
        "force_N": list(paper["disturbances"]["force_N"]),
        "torque_Nm": list(paper["disturbances"]["torque_Nm"]),
        "obstacles": [{"radius_m": ob["radius_m"], "position_m": ob["position_m"],
                       "chi_mps": ob["chi_mps"]}],
    }
    text, _ = battery.scenario_toml(spec, "array")
    body = [ln for ln in text.splitlines() if not ln.startswith("# Generated")
            and not ln.startswith("# N = ") and not ln.startswith("# obstacles ")]
    head = [f"# bench/perf.py: the paper scenario with N = {n} vehicles on a hexagon of slots,",
            "# a directed ring (i hears i - 1; UAV 1 hears the leader), start near the slots."]
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(resolve_scenario_path("paper").parent / battery.VEHICLE_FILE,
                    folder / battery.VEHICLE_FILE)
    path = folder / f"perf_n{n}.toml"
    path.write_text("\n".join(head + body) + "\n")
    load_scenario(path)   # raises ConfigError when not valid
    return path


# --------------------------------------------------------------------------------------------
# One command

def command(mode: str, scn: Path, out: Path, duration: float) -> list[str]:
    """The ``python -m flightstack ...`` command line of ``mode``."""
    base = [sys.executable, "-m", "flightstack"]
    common = ["--scenario", str(scn), "--out", str(out), "--duration", repr(duration),
              "--no-progress", "--no-plots"]
    if mode == "sim":
        return base + ["sim", *common]
    if mode == "replay":
        return base + ["sim", "--firmware", *common]
    if mode == "run":
        return base + ["run", *common]
    if mode == "run --realtime":
        return base + ["run", "--realtime", *common]
    raise ValueError(mode)


def status_series(out: Path, first: dict | None) -> dict | None:
    """Steady real-time factor from the first ``status.json`` seen and the final one."""
    try:
        last = json.loads((out / "status.json").read_text())
    except (OSError, ValueError):
        return None
    if first is None or last["wall_s"] <= first["wall_s"]:
        return None
    return {"first_t_s": first["t_s"], "first_wall_s": first["wall_s"],
            "rtf_steady": (last["t_s"] - first["t_s"]) / (last["wall_s"] - first["wall_s"])}


def per_kind(tr: TreeRun, steps: int) -> dict[str, dict]:
    """Per process kind (run, sitl, vehicle, sim): count, CPU s, switches / step, VmHWM MB."""
    out: dict[str, dict] = {}
    for k in sorted({p.kind for p in tr.procs.values() if p.kind}):
        ps = tr.of_kind(k)
        cpu = [p.cpu_s for p in ps]
        ctx = [p.ctx / steps for p in ps]
        mem = [p.hwm_kb / 1024.0 for p in ps]
        out[k] = {"count": len(ps), "cpu_s": cpu, "ctx_per_step": ctx, "hwm_mb": mem,
                  "threads": [p.threads for p in ps]}
    return out


def fly(mode: str, scn: Path, n: int, duration: float, work: Path, env: dict) -> dict:
    """One command of ``mode``; its figures as a dict (``ok`` False when it failed)."""
    out = work / f"{mode.replace(' --', '-')}-n{n}"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    first: dict = {}

    def peek(_t: float) -> None:
        if not first:
            try:
                first.update(json.loads((out / "status.json").read_text()))
            except (OSError, ValueError):
                pass

    tr = run_tree(command(mode, scn, out, duration), env=env, cwd=HERE, timeout_s=TIMEOUT_S,
                  watch={"first_step": out / "status.json"}, on_sample=peek)
    row: dict = {"mode": mode, "n": n, "duration_s": duration, "ok": tr.returncode == 0,
                 "returncode": tr.returncode, "command_wall_s": tr.wall_s,
                 "sampler_cpu_s": tr.sampler_cpu_s}
    if tr.returncode != 0:
        row["error"] = tr.stderr[-1500:]
        return row
    from flightstack.scenario import load_scenario

    steps = int(round(duration / load_scenario(scn).timing.dt_control_s))
    row["steps"] = steps
    ru = tr.rusage
    row["rusage"] = {"cpu_s": ru.ru_utime + ru.ru_stime, "ctx": ru.ru_nvcsw + ru.ru_nivcsw,
                     "maxrss_mb": ru.ru_maxrss / 1024.0}
    row["procs"] = per_kind(tr, steps)
    row["sampled_cpu_s"] = sum(p.cpu_s for p in tr.procs.values())
    if mode in ("sim", "replay"):
        meta = json.loads((out / "meta.json").read_text())
        row["rtf"] = duration / float(meta["wall_s"])
        row["rtf_steady"] = row["rtf"]
        return row
    m = json.loads((out / "metrics.json").read_text())
    row["rtf"] = m["realtime_factor"]
    st = status_series(out, first or None)
    row["rtf_steady"] = st["rtf_steady"] if st else None
    row["first_step_s"] = tr.marks.get("first_step")
    lp = m["loop"]
    row["overrun"] = [v.get("overrun_ratio") for v in lp["per_vehicle"]]
    row["jitter_p99_us"] = [v.get("jitter_p99_us") for v in lp["per_vehicle"]]
    row["compute_p99_us"] = [v.get("compute_p99_us") for v in lp["per_vehicle"]]
    return row


def cold_start(duration: float, work: Path) -> dict:
    """``run`` of the paper scenario from a copy of ``git archive HEAD`` with an empty cache of
    its own (``FLIGHTSTACK_CACHE_DIR``), then again in that copy (its cache now warm): command
    start to the first step, s."""
    tree = work / "cold-tree"
    shutil.rmtree(tree, ignore_errors=True)
    tree.mkdir(parents=True)
    arch = subprocess.run(["git", "-C", str(HERE), "archive", "HEAD"], check=True,
                          capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=arch, check=True)
    left = [str(p) for p in tree.rglob("*.nbi")]
    if left:
        raise RuntimeError(f"the copy holds numba cache files: {left[:3]}")
    # an empty cache of its own: numba's and the core built ahead of time (flightstack.aot,
    # keyed on the sources' content: a copy of the tree would find this tree's)
    env = dict(os.environ, PYTHONPATH=str(tree), FLIGHTSTACK_CACHE_DIR=str(tree / "cache"))
    res: dict = {"tree": "git archive HEAD", "commit": subprocess.run(
        ["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"], capture_output=True,
        text=True).stdout.strip()}
    for name in ("cold", "warm"):
        out = tree / "runs" / name
        out.mkdir(parents=True)
        cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", "paper", "--out",
               str(out), "--duration", repr(duration), "--no-plots"]
        tr = run_tree(cmd, env=env, cwd=tree, timeout_s=TIMEOUT_S,
                      watch={"first_step": out / "status.json"})
        res[name] = {"ok": tr.returncode == 0, "first_step_s": tr.marks.get("first_step"),
                     "command_wall_s": tr.wall_s,
                     "cpu_s": tr.rusage.ru_utime + tr.rusage.ru_stime,
                     "compiled": next((ln.strip() for ln in tr.stderr.splitlines()
                                       if ln.strip().startswith("compiled ")), None)}
        if tr.returncode != 0:
            res[name]["error"] = tr.stderr[-1500:]
    res["cache_files"] = len(list(tree.rglob("*.nbi")))
    shutil.rmtree(tree, ignore_errors=True)
    return res


# --------------------------------------------------------------------------------------------
# Report

def _med(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def _mx(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return max(xs) if xs else None


def _f(x, fmt: str = ".3g", none: str = "-") -> str:
    return none if x is None else format(x, fmt)


def speed_table(rows: list[dict], ns: list[int]) -> list[str]:
    """Markdown: real-time factor per mode and N, with the ratios."""
    by = {(r["mode"], r["n"]): r for r in rows if r.get("ok")}

    def rtf(mode: str, n: int, key: str = "rtf_steady") -> float | None:
        r = by.get((mode, n))
        return None if r is None else r.get(key)

    cols = [f"N = {n}" for n in ns] + [f"N={n} / N=4" for n in ns if n != 4]
    lines = ["| mode | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for mode in MODES:
        cells = []
        for n in ns:
            v = rtf(mode, n)
            raw = rtf(mode, n, "rtf")
            cell = _f(v, ".3g")
            if mode.startswith("run") and v is not None and raw is not None:
                cell += f" ({raw:.3g})"
            cells.append(cell)
        ratios = [_f(None if rtf(mode, n) is None or rtf(mode, 4) is None
                     else rtf(mode, n) / rtf(mode, 4), ".3g") for n in ns if n != 4]
        lines.append("| `" + mode + "` | " + " | ".join(cells + ratios) + " |")
    for name, a, b in (("sim / run", "sim", "run"), ("replay / run", "replay", "run"),
                       ("realtime / lockstep run", "run --realtime", "run")):
        cells = [_f(None if rtf(a, n) is None or rtf(b, n) is None
                    else rtf(a, n) / rtf(b, n), ".3g") for n in ns]
        lines.append(f"| ratio {name} | " + " | ".join(cells) + " |" + " |" * (len(cols) - len(ns)))
    return lines


def resource_table(rows: list[dict]) -> list[str]:
    """Markdown: per process CPU, switches per step, VmHWM; loop figures; start-up."""
    lines = ["| mode | N | sim s | wall s (command) | CPU s total (sampled / wait4) | CPU s per "
             "process: parent / SITL / vehicle median (max) | ctx switches per step: parent / "
             "SITL / vehicle median (max) | VmHWM MB: parent / SITL / vehicle median | overrun "
             "ratio per vehicle: median (worst) | p99 jitter us: median (worst) | first step s "
             "| load avg before-after |",
             "|---|---:|---:|---:|---|---|---|---|---|---|---:|---|"]
    for r in rows:
        if not r.get("ok"):
            lines.append(f"| `{r['mode']}` | {r['n']} | {r['duration_s']:g} | failed "
                         f"(exit {r['returncode']}) | | | | | | | | |")
            continue
        pk = r["procs"]
        top = pk.get("run") or pk.get("sim")
        sitl, veh = pk.get("sitl"), pk.get("vehicle")

        def one(d, key: str, fmt: str) -> str:
            return "-" if d is None else _f(_med(d[key]), fmt)

        def many(d, key: str, fmt: str) -> str:
            if d is None:
                return "-"
            return f"{_f(_med(d[key]), fmt)} ({_f(_mx(d[key]), fmt)})"

        cpu = f"{one(top, 'cpu_s', '.2f')} / {one(sitl, 'cpu_s', '.2f')} / " \
              f"{many(veh, 'cpu_s', '.2f')}"
        ctx = f"{one(top, 'ctx_per_step', '.2f')} / {one(sitl, 'ctx_per_step', '.2f')} / " \
              f"{many(veh, 'ctx_per_step', '.2f')}"
        mem = f"{one(top, 'hwm_mb', '.0f')} / {one(sitl, 'hwm_mb', '.0f')} / " \
              f"{one(veh, 'hwm_mb', '.0f')}"
        ov = (f"{_f(_med(r['overrun']), '.2%')} ({_f(_mx(r['overrun']), '.2%')})"
              if r.get("overrun") else "-")
        jit = (f"{_f(_med(r['jitter_p99_us']), '.0f')} ({_f(_mx(r['jitter_p99_us']), '.0f')})"
               if r.get("jitter_p99_us") else "-")
        load = "-" if not r.get("load") else f"{r['load'][0]:.1f}-{r['load'][1]:.1f}"
        lines.append(f"| `{r['mode']}` | {r['n']} | {r['duration_s']:g} | "
                     f"{r['command_wall_s']:.1f} | {r['sampled_cpu_s']:.1f} / "
                     f"{r['rusage']['cpu_s']:.1f} | {cpu} | {ctx} | {mem} | {ov} | {jit} | "
                     f"{_f(r.get('first_step_s'), '.1f')} | {load} |")
    return lines


def cold_lines(c: dict | None) -> list[str]:
    if not c:
        return []
    out = [f"Cold start (`flightstack run --scenario paper`, a copy of `{c['tree']}` at "
           f"{c['commit']}, PYTHONPATH = the copy): command start to the first simulated step"]
    for name in ("cold", "warm"):
        x = c[name]
        out.append(f"- {name} numba cache: {_f(x['first_step_s'], '.1f')} s (command "
                   f"{x['command_wall_s']:.1f} s, CPU {x['cpu_s']:.1f} s"
                   + (f"; `{x['compiled']}`" if x.get("compiled") else "")
                   + ("" if x["ok"] else f"; FAILED: {x.get('error', '')[-200:]}") + ")")
    if c["cold"]["first_step_s"] and c["warm"]["first_step_s"]:
        ratio = c["cold"]["first_step_s"] / c["warm"]["first_step_s"]
        out.append(f"- ratio cold / warm: {ratio:.1f}")
    return out


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for mode, marker in zip(MODES, "osD^", strict=True):
        pts = sorted((r["n"], r["rtf_steady"]) for r in rows
                     if r.get("ok") and r["mode"] == mode and r.get("rtf_steady"))
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=marker, label=mode)
    ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ns = sorted({r["n"] for r in rows})
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.set_xlabel("vehicles N")
    ax.set_ylabel("real-time factor (simulated s / wall s)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(rows: list[dict], cold: dict | None, head: list[str], a) -> int:
    """Print the tables; write ``a.md`` and the plot ``a.out`` when given."""
    all_ns = sorted({r["n"] for r in rows})
    md = list(head) + ["", "Real-time factor (simulated s / wall s); `run`: steady, from the "
                       "first step on (`status.json`), and in brackets `metrics.json`'s (from "
                       "before the first step):", ""]
    md += speed_table(rows, all_ns) + [""] + resource_table(rows) + [""] + cold_lines(cold)
    text = "\n".join(md)
    print("\n" + text)
    if a.md:
        a.md.write_text(text + "\n")
    if a.out:
        plot(rows, a.out, a.title or "flightstack")
    return 0 if all(r["ok"] for r in rows) and (cold is None or (
        cold["cold"]["ok"] and cold["warm"]["ok"])) else 1


# --------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0, help="simulated s per command")
    ap.add_argument("--realtime-duration", type=float, default=None,
                    help="simulated s of `run --realtime` (default: min(3, --duration))")
    ap.add_argument("--n", default=None, help="comma list of N for every mode (default 4,8,16)")
    ap.add_argument("--sim-n", default=None, help="extra N for `sim` alone (default 64)")
    ap.add_argument("--modes", default=",".join(MODES), help="comma list of " + ", ".join(MODES))
    ap.add_argument("--cold", action=argparse.BooleanOptionalAction, default=True,
                    help="measure the cold start (a copy of `git archive HEAD`; minutes)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: N = 4 only, 0.5 s (0.3 s realtime), no cold start")
    ap.add_argument("--out", type=Path, default=None, help="the plot (PNG)")
    ap.add_argument("--md", type=Path, default=None, help="the markdown tables")
    ap.add_argument("--json", type=Path, default=None, help="every figure as JSON")
    ap.add_argument("--scenarios", type=Path, default=None,
                    help="write the generated scenarios here (default: a temporary folder)")
    ap.add_argument("--from-json", type=Path, default=None, metavar="FILE",
                    help="fly nothing: print the tables (and --md, --out) of a --json file")
    ap.add_argument("--title", default=None, help="the plot's title")
    a = ap.parse_args(argv)
    if a.from_json:
        saved = json.loads(a.from_json.read_text())
        return report(saved["rows"], saved.get("cold"), saved.get("head", []), a)
    if a.quick:
        a.duration, a.cold = 0.5, False
        a.n = a.n or "4"
        a.sim_n = a.sim_n if a.sim_n is not None else ""
        a.realtime_duration = a.realtime_duration or 0.3
    ns = [int(x) for x in (a.n or ",".join(map(str, N_ALL))).split(",") if x]
    sim_ns = [int(x) for x in (a.sim_n if a.sim_n is not None
                               else ",".join(map(str, N_SIM_ONLY))).split(",") if x]
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            ap.error(f"unknown mode {m!r}")
    rt_dur = a.realtime_duration or min(3.0, a.duration)

    work = Path(tempfile.mkdtemp(prefix="perf-"))
    sdir = a.scenarios or work / "scenarios"
    scns = {n: make_scenario(n, sdir) for n in sorted(set(ns) | set(sim_ns))}
    env = dict(os.environ, PYTHONPATH=str(HERE))
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    print("scenarios: " + ", ".join(f"N={n}: {p}" for n, p in scns.items()), flush=True)
    # warm numba's cache for this tree (untimed): one short sim and replay
    for mode in ("sim", "replay"):
        subprocess.run(command(mode, scns[ns[0]], work / f"warm-{mode}", 0.05), env=env,
                       cwd=HERE, check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
    rows = []
    jobs = [(m, n) for n in ns for m in modes] + [("sim", n) for n in sim_ns
                                                  if "sim" in modes and n not in ns]
    for mode, n in jobs:
        dur = rt_dur if mode == "run --realtime" else a.duration
        la = os.getloadavg()[0]
        r = fly(mode, scns[n], n, dur, work, env)
        r["load"] = [la, os.getloadavg()[0]]   # 1-minute load average before and after
        rows.append(r)
        if a.json:   # as it goes: a bench stopped half-way keeps what it measured
            a.json.write_text(json.dumps({"rows": rows}, indent=1, default=str) + "\n")
        if r["ok"]:
            print(f"{mode:15s} N={n:3d} {dur:g} s: RTF {_f(r['rtf'], '.3g')} (steady "
                  f"{_f(r['rtf_steady'], '.3g')}), command {r['command_wall_s']:.1f} s, "
                  f"CPU {r['rusage']['cpu_s']:.1f} s", flush=True)
        else:
            print(f"{mode:15s} N={n:3d}: FAILED (exit {r['returncode']}): "
                  f"{r['error'][-400:]}", flush=True)
    cold = cold_start(min(1.0, a.duration), work) if a.cold else None
    load1 = os.getloadavg()
    head = [f"Machine: {os.cpu_count()} cores; load average {load0[0]:.2f} at the start, "
            f"{load1[0]:.2f} at the end (each command's in the JSON); bench "
            f"{time.perf_counter() - t0:.0f} s wall; {a.duration:g} s simulated per command "
            f"(`run --realtime`: {rt_dur:g} s)."]
    if a.json:
        a.json.write_text(json.dumps({"rows": rows, "cold": cold, "load": [load0, load1],
                                      "head": head, "duration_s": a.duration,
                                      "scenarios": {n: str(p) for n, p in scns.items()}},
                                     indent=1, default=str) + "\n")
    a.title = a.title or (f"flightstack, {a.duration:g} s per command, load {load0[0]:.1f}"
                          f"-{load1[0]:.1f} on {os.cpu_count()} cores")
    report(rows, cold, head, a)
    shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r["ok"] for r in rows) and (cold is None or (
        cold["cold"]["ok"] and cold["warm"]["ok"])) else 1


if __name__ == "__main__":
    raise SystemExit(main())
