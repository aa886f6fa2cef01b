"""``flightstack run``: the SITL, N vehicle processes and their Zenoh bus, then the report.

Separate OS processes (``flightstack sitl``, ``flightstack vehicle --id i``), each logging to
``<out>/<name>.log``. The numba kernels are compiled (or loaded from the cache) here first, so the
children only load them. Progress (simulated time, real-time factor, ETA) is read from the SITL's
``status.json``. Ctrl-C (or SIGTERM) stops every child within 5 s (SIGINT, then SIGKILL) and the
run folder is still written from what the processes recorded. A child that crashes is reported
and does not take the others or the logs down: the SITL notices the closed link, ends the
flight and writes its truth; the others exit when their link closes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sitl.server import SITL_JSON, STATUS_JSON, TRUTH_NPZ

#: Ctrl-C must leave no child after 5 s: SIGINT, this long to finish and write the records,
#: then SIGKILL (the remaining second covers the kill and the reaping).
STOP_GRACE_S = 4.0


def _child_cmd(kind: str, scenario_path: Path, out: Path, extra: list[str]) -> list[str]:
    # -P: the working directory is not put on sys.path, so a child imports the very package
    # this process runs (a source tree in the cwd would otherwise shadow the installed one,
    # with its own numba cache to compile from scratch); _child_env points PYTHONPATH at it.
    return [sys.executable, "-P", "-m", "flightstack", kind, "--scenario", str(scenario_path),
            "--out", str(out), *extra]


def _child_env() -> dict[str, str]:
    """The environment of the children: unbuffered output, this package first on the path."""
    import flightstack

    root = str(Path(flightstack.__file__).resolve().parent.parent)
    path = os.environ.get("PYTHONPATH", "")
    return dict(os.environ, PYTHONUNBUFFERED="1",
                PYTHONPATH=root + (os.pathsep + path if path else ""))


def _stop_all(procs: dict[str, subprocess.Popen], grace_s: float) -> None:
    """SIGINT every live child, wait up to ``grace_s`` in total, SIGKILL what is left."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for name, p in procs.items():
        left = deadline - time.monotonic()
        try:
            p.wait(timeout=max(0.0, left))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            print(f"{name} did not stop within {grace_s:g} s of SIGINT: killed (its record "
                  f"may be missing)", file=sys.stderr)


def _progress(out: Path, duration: float, t_start: float) -> str | None:
    try:
        st = json.loads((out / STATUS_JSON).read_text())
    except (OSError, ValueError):
        return None
    t_s, wall = float(st["t_s"]), float(st["wall_s"])
    rtf = t_s / wall if wall > 0 else 0.0
    eta = (duration - t_s) / rtf if rtf > 0 else float("inf")
    width = 30
    done = int(width * min(1.0, t_s / duration))
    wall_now = time.perf_counter() - t_start
    return (f"\r[{'#' * done}{'.' * (width - done)}] t = {t_s:6.2f}/{duration:g} s  "
            f"{rtf:5.2f}x real time  ETA {eta:5.0f} s  (wall {wall_now:.0f} s)")


def gather(scn, out: Path, n: int, *, mode: str = "run") -> dict:
    """Merge the processes' records in ``out`` into the run folder; return the metrics."""
    from flightstack.gather import assemble, run_meta, write_run_folder
    from flightstack.sim import build

    built = build(scn, duration_s=None)
    cfg, apf, binfo = built.cfg, built.apf, built.info
    truth = dict(np.load(out / TRUTH_NPZ))
    sitl_info = json.loads((out / SITL_JSON).read_text())
    fw_logs: list[dict | None] = []
    vinfo = []
    for i in range(n):
        f = out / f"vehicle_{i}.npz"
        if f.is_file():
            fw_logs.append(dict(np.load(f)))
        else:
            print(f"vehicle {i} left no telemetry ({f} missing; see vehicle_{i}.log): its "
                  f"channels are NaN", file=sys.stderr)
            fw_logs.append(None)
        j = out / f"vehicle_{i}.json"
        vinfo.append(json.loads(j.read_text()) if j.is_file() else {})
    present = [f for f in fw_logs if f is not None]
    if not present:
        raise RuntimeError(f"no vehicle left telemetry in {out}")
    n_t = len(truth["t"])
    fw_logs = [f if f is not None else
               {k: np.full((n_t,) + v.shape[1:], np.nan) for k, v in present[0].items()}
               for f in fw_logs]
    tel = assemble(truth, fw_logs, cfg.h, cfg.psi_d, apf,
                   [ob.radius_m for ob in scn.obstacles])
    info = dict(binfo)
    # the flown duration: the last sample's time (the scenario's duration when completed)
    info.update(duration_s=float(sitl_info.get("t_end_s", 0.0)),
                wall_s=sitl_info.get("fly_wall_s"), ok=bool(sitl_info.get("ok")))
    meta = run_meta(scn, info, mode)
    meta["law"] = scn.firmware.law
    meta["noise"] = sitl_info.get("noise")
    loops = [v.get("loop", {}) for v in vinfo]
    ratios = [lp["overrun_ratio"] for lp in loops if lp.get("overrun_ratio") is not None]
    jit = [lp["jitter_p99_us"] for lp in loops if lp.get("jitter_p99_us") is not None]
    rtf = (float(sitl_info.get("t_end_s", 0.0)) / sitl_info["fly_wall_s"]
           if sitl_info.get("fly_wall_s") else None)
    loop = {"rate_hz": round(1.0 / cfg.dt_control, 6),
            # realtime mode: did the swarm keep pace with the wall clock (within 2 %)?
            "kept_pace": (rtf is not None and rtf >= 0.98) if sitl_info.get("realtime")
            else None,
            "overrun_ratio": max(ratios) if ratios else None,
            "jitter_p99_us": max(jit) if jit else None,
            "per_vehicle": loops,
            "bus": [v.get("bus", {}) for v in vinfo],
            "neighbour_missing": [v.get("counters", {}).get("neighbour_missing") for v in vinfo],
            "realtime": bool(sitl_info.get("realtime"))}
    meta["loop"] = loop
    return write_run_folder(out, tel, meta, {"stop_reason": sitl_info.get("reason")})


def run(scn, out_dir, *, duration_s: float | None = None, noise: bool | None = None,
        realtime: bool = False, progress: bool = True, wait_gcs: bool = False,
        bus_mode: str | None = None, params_file: str | None = None) -> tuple[int, dict | None]:
    """Fly ``scn`` as N+1 processes; return ``(exit status, metrics or None)``."""
    from flightstack.replay import replay

    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    for stale in [out / STATUS_JSON, out / TRUTH_NPZ, out / SITL_JSON,
                  *out.glob("vehicle_*.npz"), *out.glob("vehicle_*.json")]:
        stale.unlink(missing_ok=True)
    n = len(scn.vehicles.mass_kg)
    duration = float(duration_s if duration_s is not None else scn.duration_s)
    if params_file:   # refuse a bad file here, before any process starts
        from flightstack.errors import ConfigError
        from flightstack.params import ParamTable, load_params, param_specs

        if not Path(params_file).is_file():
            raise ConfigError(str(params_file), "<file>", str(params_file), "no such file")
        refused = load_params(ParamTable(param_specs(scn)), params_file)
        if refused:
            name, why = refused[0]
            value = next((ln.split()[1] for ln in Path(params_file).read_text().splitlines()
                          if ln.split()[:1] == [name] and len(ln.split()) > 1), "")
            why = why[len(name) + 2:] if why.startswith(name + ": ") else why
            raise ConfigError(str(params_file), name, value,
                              f"{why} ({len(refused)} line(s) refused)")
    if progress:
        print("compiling / loading the kernels ...", file=sys.stderr, flush=True)
    replay(scn, duration_s=0.01, noise=noise)   # compiles every kernel the children call
    extra = []
    if duration_s is not None:
        extra += ["--duration", repr(float(duration_s))]
    if noise is not None:
        extra += ["--noise" if noise else "--ideal"]
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    t_start = time.perf_counter()
    status = 1
    interrupted = False
    env = _child_env()
    try:
        sitl_extra = extra + (["--realtime"] if realtime else []) + (
            ["--ground"] if wait_gcs else [])
        bus_mode = bus_mode or scn.firmware.bus_mode
        veh_extra = extra + (["--wait-gcs"] if wait_gcs else []) + ["--bus", bus_mode]
        if params_file:
            veh_extra += ["--params", str(Path(params_file).resolve())]
        lf = open(out / "sitl.log", "w")  # noqa: SIM115 - closed in finally
        logs.append(lf)
        procs["sitl"] = subprocess.Popen(_child_cmd("sitl", scn.path, out, sitl_extra),
                                         stdout=lf, stderr=subprocess.STDOUT, env=env)
        if bus_mode == "router":
            lf = open(out / "router.log", "w")  # noqa: SIM115
            logs.append(lf)
            procs["router"] = subprocess.Popen(
                [sys.executable, "-P", "-m", "flightstack", "router", "--listen",
                 f"tcp/127.0.0.1:{scn.firmware.router_port}"],
                stdout=lf, stderr=subprocess.STDOUT, env=env)
        for i in range(n):
            lf = open(out / f"vehicle_{i}.log", "w")  # noqa: SIM115
            logs.append(lf)
            procs[f"vehicle_{i}"] = subprocess.Popen(
                _child_cmd("vehicle", scn.path, out, ["--id", str(i), *veh_extra]),
                stdout=lf, stderr=subprocess.STDOUT, env=env)
        (out / "pids.json").write_text(json.dumps({k: p.pid for k, p in procs.items()}))
        while procs["sitl"].poll() is None:
            if progress:
                line = _progress(out, duration, t_start)
                if line:
                    print(line, end="", file=sys.stderr, flush=True)
            for name, p in procs.items():
                if name not in ("sitl", "router") and p.poll() not in (None, 0):
                    print(f"\n{name} exited with status {p.returncode}; see "
                          f"{out / (name + '.log')}", file=sys.stderr)
            time.sleep(0.25)
        if progress:
            line = _progress(out, duration, t_start)
            print((line or "") + "\n", end="", file=sys.stderr)
        deadline = time.monotonic() + 15.0
        for name, p in procs.items():
            if name == "router":   # serves until told to stop (below)
                continue
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        _stop_all({k: p for k, p in procs.items() if k == "router"}, STOP_GRACE_S)
        status = 0 if all(p.returncode == 0 for p in procs.values()) else 1
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: stopping every process ...", file=sys.stderr)
    finally:
        _stop_all(procs, STOP_GRACE_S)
        for lf in logs:
            lf.close()
    failed = {k: p.returncode for k, p in procs.items() if p.returncode != 0}
    if failed and not interrupted:
        print(f"processes that failed: {failed} (logs in {out})", file=sys.stderr)
    if not (out / TRUTH_NPZ).is_file():
        print(f"error: the SITL left no record in {out}", file=sys.stderr)
        return 1, None
    try:
        metrics = gather(scn, out, n)
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1, None
    if interrupted:
        return 130, metrics
    return status, metrics
