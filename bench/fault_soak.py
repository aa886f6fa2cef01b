"""Fault soak: the faults of docs/reliability.md's matrix, repeated on short real runs.

Each try flies the paper scenario with `flightstack run` (``--duration`` s, moved ports) in a
network and mount namespace of its own: the script re-executes itself under ``unshare -n -m``
once per try (``--one FAULT``), so a stray process or port of one try cannot meet the next. The
fault lands at a simulated time drawn uniformly from [0.5, duration - 1] s by a seeded RNG
(``--seed``; the same seed gives the same times):

- ``sigint`` / ``sigint_twice`` / ``sigterm`` / ``sighup``: the signal to `run` (twice: 0.1 s
  apart);
- ``kill9_sitl`` / ``kill9_vehicle`` (vehicle 2) / ``kill9_parent``: SIGKILL;
- ``dead_before_connect``: SIGKILL of vehicle 1 as soon as ``pids.json`` exists;
- ``disk_full``: ``--out`` on a tmpfs just large enough for the up-front check, filled by this
  process (``mount -t tmpfs`` in the try's mount namespace).

Each try checks what the matrix promises: the exit status, every process gone within 5 s of the
fault, no ``Traceback`` on the console or in a log, no console line twice, every record
(``sitl_truth``, each ``vehicle_<i>``) readable and reaching within 0.1 s of the flight's
progress at the fault (``status.json`` then; no flight for ``dead_before_connect``),
``metrics.json`` where promised, and the fault's own: the cause named once within 5 s
(``dead_before_connect``, ``disk_full``), whole rows only and no empty or temporary file
(``disk_full``). "Lost" is what a try's run folder misses: each record's time short of the
progress at the fault (or of the SITL's last sample), and the files the matrix lists.

Prints the table of fault / tries / passes / exit / what was lost (also ``--out FILE``, as
markdown); exit status 0 when every try passed.

    python bench/fault_soak.py --tries 1 --out soak.md      # docs/reliability.md
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import random
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

# the soaks share their namespace test and scenario files (bench/ is this script's directory)
from fuzz_soak import in_private_netns, scenario_on_ports

REPO = Path(__file__).resolve().parent.parent
N_VEHICLES = 4
#: the paper scenario's logging period [s]
DT_LOG_S = 0.01
RECORDS = ["sitl_truth", *(f"vehicle_{i}" for i in range(N_VEHICLES))]
#: fault -> (how it is injected, the exit status of `run`, metrics.json promised)
FAULTS = {
    "sigint": ("SIGINT to `run`", 130, True),
    "sigint_twice": ("SIGINT to `run` twice, 0.1 s apart", 130, True),
    "sigterm": ("SIGTERM to `run`", 143, True),
    "sighup": ("SIGHUP to `run`", 129, True),
    "kill9_sitl": ("SIGKILL of the SITL", 1, True),
    "kill9_vehicle": ("SIGKILL of vehicle 2", 1, True),
    "kill9_parent": ("SIGKILL of `run`", -9, False),
    "dead_before_connect": ("SIGKILL of vehicle 1 when pids.json appears", 1, False),
    "disk_full": ("tmpfs --out filled by another process", 28, False),
}


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


def fill(path: Path) -> None:
    """Write ``path`` until its file system is full."""
    with open(path, "wb", buffering=0) as fh:
        for size in (1 << 20, 4096, 64):
            try:
                while True:
                    fh.write(b"\0" * size)
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise


def read_any(out: Path, name: str) -> tuple[str, dict | None]:
    """(file name, arrays) of record ``name``: its .npz, else its .rec; None if unreadable."""
    from flightstack.record import read_record

    npz, rec = out / f"{name}.npz", out / f"{name}.rec"
    try:
        if npz.is_file():
            with np.load(npz) as z:
                return npz.name, {k: z[k] for k in z.files}
        if rec.is_file():
            return rec.name, read_record(rec)
    except (OSError, ValueError, EOFError):
        return (npz.name if npz.is_file() else rec.name), None
    return f"{name}.npz", None


def whole_rows(rec: Path) -> bool:
    raw = rec.read_bytes()
    head, _, body = raw.partition(b"\n")
    width = sum(int(np.prod(s)) for _k, s in json.loads(head)["fields"])
    return len(body) % (8 * width) == 0


def one_try(fault: str, rep: int, args) -> dict:
    """Fly once with ``fault`` injected; return the checks and what was lost."""
    rng = random.Random(f"{args.seed}-{fault}-{rep}")
    t_fault = rng.uniform(0.5, args.duration - 1.0)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    scn = scenario_on_ports(work, args.hil_port, args.bus_port, args.gcs_port)
    base = work
    if fault == "disk_full":
        from flightstack.run import _disk_need_bytes
        from flightstack.scenario import load_scenario

        need = _disk_need_bytes(load_scenario(scn), N_VEHICLES, args.duration)
        base = work / "disk"
        base.mkdir(exist_ok=True)
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={need + 4 * 2**20}", "none",
                        str(base)], check=True)
    out = base / "run"
    cmd = [sys.executable, "-m", "flightstack", "run", "--scenario", str(scn), "--out", str(out),
           "--duration", str(args.duration), "--no-progress", "--no-plots"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=str(REPO), start_new_session=True)
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(target=lambda: lines.extend((time.monotonic(), ln)
                                                          for ln in proc.stdout), daemon=True)
    reader.start()
    res: dict = {"fault": fault, "rep": rep, "t_fault_target": round(t_fault, 3), "checks": {}}
    pids: dict = {}
    try:
        deadline = time.monotonic() + args.timeout
        t_at = None
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "pids.json").is_file() and fault == "dead_before_connect":
                try:
                    pids = json.loads((out / "pids.json").read_text())
                    break
                except ValueError:
                    pass
            try:
                t_at = json.loads((out / "status.json").read_text())["t_s"]
            except (OSError, ValueError, KeyError):
                t_at = None
            if t_at is not None and t_at >= t_fault:
                pids = json.loads((out / "pids.json").read_text())
                break
            time.sleep(0.02)
        if not pids:
            res["checks"]["reached_fault"] = False
            res["log"] = "".join(ln for _, ln in lines)[-2000:]
            return res
        res["t_fault_s"] = t_at
        t0 = time.monotonic()
        if fault in ("sigint", "sigint_twice", "sigterm", "sighup"):
            sig = {"sigint": signal.SIGINT, "sigint_twice": signal.SIGINT,
                   "sigterm": signal.SIGTERM, "sighup": signal.SIGHUP}[fault]
            proc.send_signal(sig)
            if fault == "sigint_twice":
                time.sleep(0.1)
                proc.send_signal(sig)
        elif fault == "kill9_sitl":
            os.kill(pids["sitl"], signal.SIGKILL)
        elif fault == "kill9_vehicle":
            os.kill(pids["vehicle_2"], signal.SIGKILL)
        elif fault == "dead_before_connect":
            os.kill(pids["vehicle_1"], signal.SIGKILL)
        elif fault == "kill9_parent":
            proc.kill()
        elif fault == "disk_full":
            fill(base / "filler")
        while any(pid_alive(p) for p in [proc.pid, *pids.values()]) \
                and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        res["stopped_s"] = round(time.monotonic() - t0, 2)
        proc.wait(timeout=60)
        reader.join(10)
        res["exit"] = proc.returncode
        res.update(check_outcome(fault, out, lines, t0, t_at))
        if fault in ("kill9_parent", "disk_full"):
            res["checks"]["recovered_by_report"] = recover(out, base / "filler")
        res["console"] = "".join(ln for _, ln in lines)[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in pids.values():
            if pid_alive(p):
                os.kill(p, signal.SIGKILL)
        if fault == "disk_full" and out.is_dir():   # the tmpfs goes with this namespace
            shutil.copytree(out, work / "run", dirs_exist_ok=True)
    return res


def recover(out: Path, filler: Path) -> bool:
    """What the matrix promises where `run` could not write metrics.json: once the disk has
    room again (``filler`` removed), ``flightstack report DIR`` gathers the records left into
    ``metrics.json`` (``recovered``, ``completed`` false) and ``telemetry.npz``."""
    filler.unlink(missing_ok=True)
    done = subprocess.run([sys.executable, "-P", "-m", "flightstack", "report", str(out)],
                          capture_output=True, text=True, timeout=600)
    if done.returncode != 0 or not (out / "metrics.json").is_file():
        return False
    m = json.loads((out / "metrics.json").read_text())
    return bool(m.get("recovered")) and m.get("completed") is False and \
        (out / "telemetry.npz").is_file()


def check_outcome(fault: str, out: Path, lines, t0: float, t_at: float | None) -> dict:
    """The checks of one try (name -> bool) and what its run folder lost."""
    metrics_promised = FAULTS[fault][2]
    texts = [ln for _, ln in lines]
    stdout = "".join(texts)
    checks: dict[str, bool] = {}
    lost: list[str] = []
    ends: dict[str, float] = {}
    flew = fault != "dead_before_connect"
    for name in RECORDS:
        fname, arrays = read_any(out, name)
        ok = arrays is not None and len(arrays.get("t", ())) > 0
        if flew or ok:
            checks[f"{name}_readable"] = ok
        if ok:
            ends[name] = float(arrays["t"][-1])
            checks[f"{name}_rows_equal"] = all(len(v) == len(arrays["t"])
                                               for v in arrays.values())
        if fname.endswith(".rec") and (out / fname).is_file():
            checks[f"{fname}_whole_rows"] = whole_rows(out / fname)
    lost_s: dict[str, float] = {}
    if flew and t_at is not None:
        for name, t_end in ends.items():
            checks[f"{name}_covers_fault"] = t_end >= t_at - 0.1 - 1e-9
            if t_at - t_end > DT_LOG_S + 1e-9:   # more than the last sample
                lost_s[name] = round(t_at - t_end, 3)
    checks["no_traceback"] = "Traceback" not in stdout and not any(
        "Traceback" in f.read_text(errors="replace") for f in out.glob("*.log"))
    checks["no_line_twice"] = len(texts) == len(set(texts))
    has_metrics = (out / "metrics.json").is_file()
    if metrics_promised:
        checks["metrics_json"] = has_metrics
    if not has_metrics and flew:
        lost.append("metrics.json" + ("" if metrics_promised else
                                      " until `flightstack report DIR` (checked)"))
    for f in ["sitl.json", *(f"vehicle_{i}.json" for i in range(N_VEHICLES))]:
        if flew and not (out / f).is_file():
            lost.append(f)
    if fault == "dead_before_connect":
        said = [t for t, ln in lines if "vehicle_1 exited with status -9" in ln]
        checks["cause_named_once_within_5s"] = len(said) == 1 and said[0] - t0 <= 5.0
    if fault == "disk_full":
        said = [t for t, ln in lines if "No space left on device" in ln]
        checks["cause_named_once_within_5s"] = len(said) == 1 and said[0] - t0 <= 5.0
        checks["no_empty_or_tmp_file"] = not any(
            ".tmp" in f.name or (f.suffix in (".json", ".npz", ".rec") and f.stat().st_size == 0)
            for f in out.iterdir())
    if fault in ("sigint", "sigint_twice", "sigterm", "sighup", "kill9_parent"):
        checks["every_record_converted"] = not list(out.glob("*.rec"))
    # exit status and stopping time: checked by the caller
    return {"checks": checks, "lost": lost, "lost_s": lost_s, "ends": ends}


def outer(args) -> int:
    faults = args.faults.split(",") if args.faults else list(FAULTS)
    results = []
    root = Path(args.work)
    root.mkdir(parents=True, exist_ok=True)
    t_all = time.monotonic()
    for fault in faults:
        for rep in range(args.tries):
            work = root / f"{fault}-{rep}"
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir(parents=True)
            inner = [sys.executable, str(Path(__file__).resolve()), "--one", fault,
                     "--rep", str(rep), "--seed", str(args.seed), "--duration",
                     str(args.duration), "--work", str(work), "--timeout", str(args.timeout),
                     "--hil-port", str(args.hil_port), "--bus-port", str(args.bus_port),
                     "--gcs-port", str(args.gcs_port)]
            t1 = time.monotonic()
            subprocess.call(["unshare", "-n", "-m", "sh", "-c",
                             "ip link set lo up && exec " + shlex.join(inner)],
                            timeout=args.timeout + 120)
            try:
                res = json.loads((work / "result.json").read_text())
            except (OSError, ValueError):
                res = {"fault": fault, "rep": rep, "checks": {"try_ran": False}}
            res["wall_s"] = round(time.monotonic() - t1, 1)
            exp = FAULTS[fault][1]
            res["checks"]["exit_status"] = res.get("exit") == exp
            res["checks"]["gone_within_5s"] = res.get("stopped_s", 99) <= 5.0
            res["passed"] = all(res["checks"].values())
            results.append(res)
            bad = [k for k, v in res["checks"].items() if not v]
            print(f"{fault} #{rep}: t = {res.get('t_fault_s')} s, exit {res.get('exit')}, "
                  f"stopped in {res.get('stopped_s')} s, "
                  f"{'pass' if not bad else 'FAIL ' + str(bad)}, lost {res.get('lost_s')} "
                  f"{res.get('lost')} ({res['wall_s']} s)", flush=True)
            if bad:
                print(res.get("console", res.get("log", ""))[-1500:], flush=True)
    table = markdown(results, faults)
    cmd = "python bench/fault_soak.py " + shlex.join(sys.argv[1:])
    text = (f"`{cmd}` (seed {args.seed}, {args.duration:g} s flights, "
            f"{time.monotonic() - t_all:.0f} s wall)\n\n{table}")
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
        (Path(args.out).with_suffix(".json")).write_text(json.dumps(results, indent=2) + "\n")
    return 0 if all(r["passed"] for r in results) else 1


def markdown(results: list[dict], faults: list[str]) -> str:
    rows = ["| fault | how | tries | passes | exit | stopped within | fault at t = | lost |",
            "|---|---|---|---|---|---|---|---|"]
    for fault in faults:
        rs = [r for r in results if r["fault"] == fault]
        how = FAULTS[fault][0]
        exits = sorted({str(r.get("exit")) for r in rs})
        stopped = max((r.get("stopped_s", float("nan")) for r in rs), default=float("nan"))
        ts = ", ".join(f"{r['t_fault_s']:.2f}" for r in rs if r.get("t_fault_s") is not None)
        worst: dict[str, float] = {}
        for r in rs:
            for name, v in r.get("lost_s", {}).items():
                worst[name] = max(worst.get(name, 0.0), v)
        lost = [f"{name}: up to {v:.2f} s" for name, v in sorted(worst.items())]
        lost += sorted({x for r in rs for x in r.get("lost", [])})
        rows.append(f"| {fault} | {how} | {len(rs)} | {sum(r['passed'] for r in rs)} | "
                    f"{', '.join(exits)} | {stopped:.2f} s | {ts or '-'} | "
                    f"{'; '.join(lost) or 'nothing'} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tries", type=int, default=3, help="repetitions of each fault")
    ap.add_argument("--duration", type=float, default=4.0, help="simulated flight, s")
    ap.add_argument("--seed", type=int, default=1, help="of the fault times")
    ap.add_argument("--faults", help=f"comma-separated subset of {','.join(FAULTS)}")
    ap.add_argument("--work", default="/tmp/fault_soak", help="run folders (replaced)")
    ap.add_argument("--out", help="also write the table here (markdown; the tries as .json)")
    ap.add_argument("--hil-port", type=int, default=25560)
    ap.add_argument("--bus-port", type=int, default=28460)
    ap.add_argument("--gcs-port", type=int, default=29670)
    ap.add_argument("--timeout", type=float, default=600.0, help="per flight, s")
    ap.add_argument("--one", choices=list(FAULTS), help=argparse.SUPPRESS)
    ap.add_argument("--rep", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is None:
        if os.geteuid() != 0 or shutil.which("unshare") is None:
            print("error: needs root and unshare(1) (a network and mount namespace per try)",
                  file=sys.stderr)
            return 2
        return outer(args)
    if not in_private_netns():
        print("error: --one runs inside `unshare -n -m` only", file=sys.stderr)
        return 2
    res = one_try(args.one, args.rep, args)
    (Path(args.work) / "result.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
