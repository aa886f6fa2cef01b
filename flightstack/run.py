"""``flightstack run``: the SITL, N vehicle processes and their Zenoh bus, then the report.

Separate OS processes (``flightstack sitl``, ``flightstack vehicle --id i``), each logging to
``<out>/<name>.log``. The numba kernels are compiled (or loaded from the cache) here first, so the
children only load them. Progress (simulated time, real-time factor, ETA) is read from the SITL's
``status.json``.

Before anything starts: the run folder must be writable, the ports distinct (else exit 2) and free
(else exit 1, naming the port: another run on the same ports? ``--instance K``), the machine must
have the memory for N vehicle processes and the report step (:func:`memory_need_mb`).

Stopping (docs/reliability.md): each child runs in its own process group (a terminal's Ctrl-C
reaches only this process, which forwards one SIGINT), asks the kernel for SIGTERM when this
process dies (``prctl(PR_SET_PDEATHSIG)``), ignores a second signal while it writes its record, and
writes its telemetry incrementally (:mod:`flightstack.record`). SIGINT, SIGTERM or SIGHUP here
(once or repeatedly) stop every child and still write ``metrics.json``; the exit status says how
the run ended: :data:`EXIT_OK`, :data:`EXIT_FAILED`, 2 (bad input), :data:`EXIT_DISK_FULL`
(28: the run folder's disk filled in flight; nothing more is written there, the records stay
as written and ``flightstack report DIR`` finishes the folder once there is room), 128 + the
signal number when stopped by a signal (130 SIGINT, 143 SIGTERM, 129 SIGHUP). A child that
fails (exit status, the last line of its log) is reported once and ends the flight at once.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from flightstack.errors import ConfigError
from flightstack.record import (
    EXIT_NO_SPACE,
    PARENT_ENV,
    CommandSignals,
    is_no_space,
    load_record,
    read_record,
)
from flightstack.telemetry import check_out_dir as _check_out_dir
from sitl.server import SITL_JSON, STATUS_JSON, TRUTH_NPZ, TRUTH_REC

#: The per-run swarm key `run` draws when none is given (hex, mode 0600; docs/security.md).
BUS_KEY = "bus.key"
#: What `run` writes first into the run folder: the scenario file, the vehicles and how to
#: recover a run whose parent died before writing metrics.json (:func:`recover`).
RUN_JSON = "run.json"
RECOVER_HINT = ("no metrics.json here means the run's parent was killed (kill -9): "
                "`flightstack report DIR` gathers the records the processes left")
#: Ctrl-C must leave no child after 5 s: SIGINT, this long to finish and write the records,
#: then SIGKILL (the remaining second covers the kill and the reaping).
STOP_GRACE_S = 4.0
#: SCHED_FIFO priorities of a realtime run's processes (run(rt_priority=True)); measured in
#: docs/performance.md ("Realtime"): the vehicles above the SITL.
VEHICLE_RT_PRIORITY = 50
SITL_RT_PRIORITY = 40

EXIT_OK = 0
EXIT_FAILED = 1
#: the disk of the run folder filled in flight (flightstack.record.EXIT_NO_SPACE, as the
#: children): the records are kept as written, no metrics.json
EXIT_DISK_FULL = EXIT_NO_SPACE

#: Resident memory of one vehicle process [MB], measured (docs/reliability.md): Python, numpy,
#: numba's loaded kernels, pymavlink, Zenoh. 240 MB with filterpy and scipy, ~195 MB without
#: them (bench/run_memory.py); the figure with a margin.
VEHICLE_RSS_MB = 240.0
#: The SITL [MB] (measured 171-190 MB, bench/run_memory.py).
SITL_RSS_MB = 200.0
#: This process before its report step [MB] (measured 285 MB after a 20 s flight of 4 vehicles,
#: 303 MB after 60 s: 276 MB extrapolated to none) ...
RUN_RSS_MB = 300.0
#: ... and what its report step (the records gathered into telemetry.npz, metrics, the plots'
#: forked workers) adds per vehicle and logged sample [MB]: measured 1.1 kB (docs/reliability.md).
REPORT_MB_PER_VEHICLE_SAMPLE = 2.0 / 1024

def _child_cmd(kind: str, scenario_path: Path, out: Path, extra: list[str]) -> list[str]:
    # -P: the working directory is not put on sys.path, so a child imports the very package
    # this process runs (a source tree in the cwd would otherwise shadow the installed one,
    # with its own numba cache to compile from scratch); _child_env points PYTHONPATH at it.
    return [sys.executable, "-P", "-m", "flightstack", kind, "--scenario", str(scenario_path),
            "--out", str(out), *extra]


def _child_env() -> dict[str, str]:
    """The environment of the children: unbuffered output, this package first on the path, the
    PID of this process (they die with it, flightstack.record.die_with_parent)."""
    import flightstack

    root = str(Path(flightstack.__file__).resolve().parent.parent)
    path = os.environ.get("PYTHONPATH", "")
    return dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())},
                PYTHONPATH=root + (os.pathsep + path if path else ""))


def warm_simulator(scenario_path: str, noise: bool | None) -> None:
    """Compile (or load) the simulator's kernels: two steps of the SITL's world with every
    vehicle armed (what :func:`_compile_aside` runs in a second process)."""
    from flightstack.scenario import load_scenario
    from sitl.core import SitlCore

    scn = load_scenario(scenario_path)
    sitl = SitlCore(scn, duration_s=0.01, noise=noise)
    for _ in range(2):
        sitl.begin_step()
        sitl.armed[:] = True
        sitl.omega_cmd[:] = 0.5 * (sitl.omega_min + sitl.omega_max)
        sitl.end_step()


def warm_core_callees(scenario_path: str, noise: bool | None, marker: str) -> None:
    """Compile (or load) the firmware core's callees :data:`flightstack.aot.ASIDE_CALLEES` for
    the types the core calls them with (:func:`flightstack.aot.traced_callees`), then create
    the file ``marker``: the parent compiles the core's other callees meanwhile and the core
    once the marker is there, finding these in numba's cache."""
    from flightstack import aot
    from flightstack.scenario import load_scenario

    fw = _vehicle0_firmware(load_scenario(scenario_path), noise)
    core_args, kf_args = fw.core_arguments()
    if aot.find(core_args, kf_args) is None:   # else the core needs no compiling
        aot.compile_callees(fw.kern, aot.traced_callees(core_args), aot.ASIDE_CALLEES)
    Path(marker).touch()


def _warm_simulator_main() -> None:
    """``python -P -c ...`` entry of :func:`_compile_aside`: argv = scenario, noise (1/0/-),
    and a marker file: the core's :data:`flightstack.aot.ASIDE_CALLEES` first
    (:func:`warm_core_callees`), then the simulator's kernels; prints ``compiled N of M kernel
    functions in S s`` when numba compiled (nothing when all came from the cache)."""
    import io

    from flightstack import accel

    path, noise = sys.argv[1], {"1": True, "0": False, "-": None}[sys.argv[2]]
    out = io.StringIO()
    with accel.compile_progress(stream=out):   # reports nothing without numba
        if len(sys.argv) > 3:
            warm_core_callees(path, noise, sys.argv[3])
        warm_simulator(path, noise)
    summary = [ln for ln in out.getvalue().splitlines() if ln.strip().startswith("compiled ")]
    if summary:
        print(summary[-1].strip(), flush=True)


def _compile_aside(scn, noise: bool | None, env: dict[str, str], log,
                   marker: Path) -> subprocess.Popen:
    """Start the firmware core's largest callee (:func:`warm_core_callees`, then ``marker``)
    and the simulator's kernels compiling in a second process (the first run's warm-up uses
    both cores: this process compiles the rest of the firmware's meanwhile)."""
    flag = "-" if noise is None else ("1" if noise else "0")
    return subprocess.Popen(
        [sys.executable, "-P", "-c",
         "from flightstack.run import _warm_simulator_main; _warm_simulator_main()",
         str(scn.path), flag, str(marker)],
        stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
        start_new_session=True)


#: How long the core waits for the second process's callees (s); then it compiles them itself.
ASIDE_WAIT_S = 300.0


def _wait_aside(proc: subprocess.Popen | None, marker: Path | None) -> None:
    """Until the second process has made ``marker`` (its callees are in numba's cache), has
    ended, or :data:`ASIDE_WAIT_S` passed."""
    if proc is None or marker is None:
        return
    deadline = time.monotonic() + ASIDE_WAIT_S
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)


def _join_aside(proc: subprocess.Popen, log, progress: bool) -> None:
    """Wait for :func:`_compile_aside`'s process and say what it compiled; a failure is only
    told (the replay that follows compiles whatever is missing)."""
    code = proc.wait()
    log.seek(0)
    text = log.read().decode(errors="replace").strip()
    if not progress:
        return
    if code != 0:
        tail = text.splitlines()[-1] if text else ""
        print(f"  the simulator's kernels did not compile aside (exit {code}: {tail}); "
              f"compiling them here", file=sys.stderr, flush=True)
    elif text:
        print(f"  simulator kernels, in a second process: {text}", file=sys.stderr,
              flush=True)


def _vehicle0_firmware(scn, noise: bool | None):
    """Vehicle 0's firmware with the compiled kernel set, its core not compiled (the stages
    path): what the warm-up takes the core's argument types from. ``noise``: as told, else the
    scenario's ``sitl.noise``."""
    from flightstack.firmware import Firmware
    from flightstack.kernels import firmware_kernel

    noisy = bool(scn.sitl.noise if noise is None else noise)
    return Firmware(scn, 0, firmware_kernel(True), noise=noisy, duration_s=0.01, stages=True)


def _firmware_probe(scn, noise: bool | None):
    """Vehicle 0's firmware (:func:`_vehicle0_firmware`) and the core module cached for its
    arguments' types (None: none is, or ``$FLIGHTSTACK_AOT`` is ``0``)."""
    from flightstack import aot

    fw = _vehicle0_firmware(scn, noise)
    return fw, aot.find(*fw.core_arguments())


def _firmware_core(fw, progress: bool, aside: subprocess.Popen | None = None,
                   marker: Path | None = None):
    """The vehicles' firmware core (``fw``: :func:`_firmware_probe`'s): built ahead of time
    (:mod:`flightstack.aot`; its callees compile with numba first, reported by the caller's
    progress) and returned, or, when it cannot be built or ``$FLIGHTSTACK_AOT`` is ``0``,
    compiled by numba's JIT here for ``fw``'s arguments (the vehicles load it from numba's
    cache) and None returned. The core's direct callees compile first, but for
    :data:`flightstack.aot.ASIDE_CALLEES`, which the second process ``aside`` compiles
    meanwhile (:func:`_wait_aside`)."""
    from flightstack import aot
    from flightstack.kernels import entry_point

    core_args, kf_args = fw.core_arguments()
    traced = aot.traced_callees(core_args)
    aot.compile_callees(fw.kern, traced, [n for n in traced if n not in aot.ASIDE_CALLEES])
    _wait_aside(aside, marker)
    if aot.enabled():
        try:
            t0 = time.perf_counter()
            mod = aot.build(fw.kern, core_args, kf_args)
            if progress:
                print(f"  firmware core built ahead of time in {time.perf_counter() - t0:.1f} "
                      f"s: {mod.path.name} (the vehicles load it without numba)",
                      file=sys.stderr, flush=True)
            return mod
        except RuntimeError as exc:
            if progress:
                print(f"  the firmware core was not built ahead of time ({exc}); the vehicles "
                      "load numba's JIT core", file=sys.stderr, flush=True)
    entry_point(fw.kern.firmware_core_step, core_args)
    entry_point(fw.kern.kf_propagate, kf_args)
    return None


def _spawn(cmd: list[str], log, env: dict[str, str]) -> subprocess.Popen:
    # own process group: the terminal's Ctrl-C goes to this process only, which forwards one
    # SIGINT (a second one used to abort a child's writing of its record)
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            env=env, process_group=0)


def _record_state(out: Path, name: str) -> str:
    """What the record files of child ``name`` hold (for the message about a killed child)."""
    npz = out / (TRUTH_NPZ if name == "sitl" else f"{name}.npz")
    if name == "router":
        return "it keeps no record"
    if npz.is_file():
        return f"its record {npz.name} is complete"
    rec = npz.with_suffix(".rec")
    if rec.is_file():
        try:
            arr = read_record(rec)
        except (OSError, ValueError) as exc:
            return f"its record {rec.name} is unreadable ({exc})"
        t = arr.get("t")
        if t is not None and len(t):
            return f"its record {rec.name} holds t = 0 .. {t[-1]:.2f} s (the rest is lost)"
        return f"its record {rec.name} is empty"
    return "it left no record"


def _stop_all(procs: dict[str, subprocess.Popen], grace_s: float, out: Path | None = None) -> None:
    """SIGINT every live child, wait up to ``grace_s`` in total, SIGKILL what is left and say
    what of its record survived."""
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
            what = _record_state(out, name) if out is not None else "its record may be missing"
            print(f"{name} did not stop within {grace_s:g} s of SIGINT: killed ({what})",
                  file=sys.stderr)


def _log_tail(path: Path) -> str:
    """The last non-empty line of a child's log ('' when none)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(max(0, os.path.getsize(path) - 4096))
            lines = [ln.strip() for ln in fh.read().decode(errors="replace").splitlines()]
    except OSError:
        return ""
    lines = [ln for ln in lines if ln]
    return lines[-1] if lines else ""


def _say_no_space(out: Path, names: list[str]) -> None:
    """The one console line of a disk that filled in flight (names the processes that hit it)."""
    free = shutil.disk_usage(out).free if out.is_dir() else 0
    print(f"error: {out}: No space left on device ({free / 2**20:.1f} MB free): "
          f"{', '.join(names)} could not write {'its' if len(names) == 1 else 'their'} "
          f"record; the flight is stopped", file=sys.stderr, flush=True)


def _say_kept(out: Path, n: int) -> None:
    """After a full disk: what the run folder holds, and how to finish it once there is room."""
    held = []
    for name in ["sitl", *(f"vehicle_{i}" for i in range(n))]:
        npz = out / (TRUTH_NPZ if name == "sitl" else f"{name}.npz")
        f = npz if npz.is_file() else npz.with_suffix(".rec")
        try:
            t = (np.load(f)["t"] if f.suffix == ".npz" else read_record(f)["t"])
        except (OSError, ValueError, KeyError, EOFError):
            held.append(f"{f.name}: none")
            continue
        held.append(f"{f.name}: t = 0 .. {t[-1]:.2f} s" if len(t) else f"{f.name}: empty")
    print(f"records kept as written ({'; '.join(held)}); no metrics.json: free space on "
          f"that disk, then run `flightstack report {out}`", file=sys.stderr, flush=True)


def _mem_available_mb() -> float | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_need_mb(n: int, samples: int) -> float:
    """Resident memory a run of ``n`` vehicles and ``samples`` logged samples needs [MB]: in
    flight the SITL, the vehicles and this process; at the report step (the children gone) this
    process with the gathered telemetry, which grows with ``n * samples``."""
    flight = SITL_RSS_MB + n * VEHICLE_RSS_MB
    report = n * samples * REPORT_MB_PER_VEHICLE_SAMPLE
    return RUN_RSS_MB + max(flight, report)


def _logged_samples(scn, duration: float) -> int:
    """Samples each vehicle logs in a flight of ``duration`` s (both ends, one spare)."""
    return int(duration / scn.timing.dt_log_s) + 2


def _check_memory(scn, n: int, duration: float) -> None:
    """Refuse a swarm (or a flight) whose processes would not fit in the memory available now."""
    avail = _mem_available_mb()
    samples = _logged_samples(scn, duration)
    need = memory_need_mb(n, samples)
    if avail is not None and need > avail:
        most = 0
        while most < 4096 and memory_need_mb(most + 1, samples) <= avail:
            most += 1
        raise ConfigError(scn.path, "vehicles.mass_kg", f"{n} vehicles",
                          f"{n} vehicles for {duration:g} s need about {need / 1024:.1f} GB "
                          f"(in flight {VEHICLE_RSS_MB:g} MB per vehicle + "
                          f"{SITL_RSS_MB + RUN_RSS_MB:g} MB for the SITL and run; the report "
                          f"step {REPORT_MB_PER_VEHICLE_SAMPLE * 1024:g} kB per vehicle and "
                          f"logged sample: measured), but only {avail / 1024:.1f} GB is "
                          f"available (MemAvailable); this machine holds about {most} for "
                          f"{duration:g} s")


def _disk_need_bytes(scn, n: int, duration: float) -> int:
    """A generous estimate of the run folder's size [bytes]: the records, telemetry.npz/.csv."""
    samples = _logged_samples(scn, duration)
    per_sample = n * 250 * (8 * 3 + 14)   # ~250 values per vehicle: records, npz, csv text
    return samples * per_sample + 8 * 2**20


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
    return (f"[{'#' * done}{'.' * (width - done)}] t = {t_s:6.2f}/{duration:g} s  "
            f"{rtf:5.2f}x real time  ETA {eta:5.0f} s  (wall {wall_now:.0f} s)")


#: Off a terminal (a log file, a pipe, CI) the progress line is printed at most this often (s).
PROGRESS_EVERY_S = 5.0


class _ProgressOut:
    """The progress line on ``stream``: rewritten in place on a terminal; elsewhere a line of
    its own when it changed, at most every :data:`PROGRESS_EVERY_S` (and the last one)."""

    def __init__(self, stream) -> None:
        self.stream = stream
        try:
            self.tty = bool(stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self.last = ""
        self.t_last = -float("inf")

    def show(self, line: str | None) -> None:
        if not line or line == self.last:
            return
        if self.tty:
            print(f"\r{line}", end="", file=self.stream, flush=True)
        elif time.monotonic() - self.t_last >= PROGRESS_EVERY_S:
            print(line, file=self.stream, flush=True)
            self.t_last = time.monotonic()
        else:
            return
        self.last = line

    def end(self, line: str | None) -> None:
        if self.tty:
            print(f"\r{line or self.last}\n", end="", file=self.stream, flush=True)
        elif line and line != self.last:
            print(line, file=self.stream, flush=True)


def _read_json(path: Path) -> dict:
    """A child's JSON record, or {} when it is missing or unreadable (a killed child)."""
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return obj if isinstance(obj, dict) else {}


def gather(scn, out: Path, n: int, *, mode: str = "run", draw: bool = True,
           csv: bool = False, recovered: bool = False) -> dict:
    """Merge the processes' records in ``out`` into the run folder; return the metrics.

    A record that only survives as its incremental ``.rec`` (a process killed before it could
    convert it) is converted first; ``sitl.json`` missing (the SITL killed) is rebuilt from the
    truth record. ``recovered``: gathered after the run's parent died (:func:`recover`),
    said in ``metrics.json`` (``recovered``). Raises RuntimeError when nothing usable is left.
    """
    from flightstack.gather import assemble, run_meta, write_run_folder
    from flightstack.sim import build

    built = build(scn, duration_s=None)
    cfg, apf, binfo = built.cfg, built.apf, built.info
    truth = load_record(out / TRUTH_NPZ)
    if truth is None or len(truth.get("t", ())) == 0:
        raise RuntimeError(f"the SITL left no truth record in {out} (see sitl.log)")
    sitl_info = _read_json(out / SITL_JSON)
    if not sitl_info:
        print(f"sitl.json missing in {out} (the SITL was killed): its record ends at t = "
              f"{truth['t'][-1]:.3f} s", file=sys.stderr)
        sitl_info = {"ok": False, "reason": "the SITL was killed", "t_end_s": float(truth["t"][-1])}
    fw_logs: list[dict | None] = []
    vinfo = []
    for i in range(n):
        f = out / f"vehicle_{i}.npz"
        log = load_record(f)
        if log is not None and len(log.get("t", ())) > 0:
            fw_logs.append(log)
        else:
            print(f"vehicle {i} left no telemetry ({f} missing; see vehicle_{i}.log): its "
                  f"channels are NaN", file=sys.stderr)
            fw_logs.append(None)
        vinfo.append(_read_json(out / f"vehicle_{i}.json"))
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
    extra = {"stop_reason": sitl_info.get("reason")}
    if recovered:
        extra["recovered"] = ("gathered by `flightstack report` from the records left: the "
                              "run's parent ended before writing metrics.json (incomplete run)")
    return write_run_folder(out, tel, meta, extra, draw=draw, csv=csv)


def recover(out: Path) -> dict:
    """Gather the run folder ``out`` whose ``run`` parent died before writing ``metrics.json``
    (kill -9: the children wrote their records, nobody gathered them), from its
    :data:`RUN_JSON`; return the metrics. Raises RuntimeError when that is not possible."""
    from flightstack.scenario import load_scenario

    info = _read_json(out / RUN_JSON)
    if not info.get("scenario"):
        raise RuntimeError(f"{out}: no metrics.json and no {RUN_JSON} naming the scenario: "
                           f"not a folder `flightstack run` started")
    scn = load_scenario(info["scenario"])
    return gather(scn, out, int(info["n_vehicles"]), draw=False, recovered=True)


def _flown(out: Path) -> bool:
    """True when the SITL recorded a sample in ``out`` (the flight started)."""
    truth = load_record(out / TRUTH_NPZ)
    return truth is not None and len(truth.get("t", ())) > 0


def _params_check(scn, params_file: str) -> None:
    """Refuse a bad parameter file here, before any process starts."""
    from flightstack.paramfile import load_params
    from flightstack.params import param_specs
    from flightstack.paramtable import ParamTable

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


def _draw_in_background(out: Path) -> int | None:
    """Start ``flightstack report OUT`` detached (it outlives this process); return its PID."""
    try:
        with open(out / "report.log", "w") as log:
            p = subprocess.Popen([sys.executable, "-P", "-m", "flightstack", "report", str(out)],
                                 stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                 env={k: v for k, v in _child_env().items() if k != PARENT_ENV},
                                 start_new_session=True)
    except OSError:
        return None
    return p.pid


def run(scn, out_dir, *, duration_s: float | None = None, noise: bool | None = None,
        realtime: bool = False, progress: bool = True, wait_gcs: bool = False,
        bus_mode: str | None = None, params_file: str | None = None,
        instance: int = 0, bus_key: str | None = None, gcs_key: str | None = None,
        csv: bool = False, plots: bool = True,
        rt_priority: bool = True) -> tuple[int, dict | None]:
    """Fly ``scn`` as N+1 processes; return ``(exit status, metrics or None)``.

    ``rt_priority``: with ``realtime``, the vehicles' loops and the SITL's step in
    ``SCHED_FIFO`` (`VEHICLE_RT_PRIORITY`, `SITL_RT_PRIORITY`; each process falls back to
    normal priority and says so where the kernel refuses). Lockstep runs stay normal: they run
    flat out, and in SCHED_FIFO would leave the machine's other work 5 % of the CPU.

    ``csv``: also write ``telemetry.csv``; ``plots``: draw the report (else ``flightstack report
    DIR`` draws it later).

    The bus key: ``bus_key`` (a key file), else the scenario's ``firmware.bus_key``, else a
    fresh random 32-byte key written to ``<out>/bus.key`` (mode 0600) for this run only.
    The ground-station signing key: ``gcs_key`` (a key file), else the scenario's
    ``firmware.gcs_key``, else none (the links are unsigned); one key for the swarm.

    ``instance`` moves every port by ``flightstack.ports.INSTANCE_STRIDE * instance``. Raises
    ConfigError for bad input (exit 2).
    """
    from comms.gcs import read_gcs_key_file
    from flightstack.ports import busy_port, check_distinct, with_instance
    from flightstack.replay import replay

    scn = with_instance(scn, instance)
    bus_mode = bus_mode or scn.firmware.bus_mode
    out = Path(out_dir).resolve()
    n = len(scn.vehicles.mass_kg)
    duration = float(duration_s if duration_s is not None else scn.duration_s)
    ports = check_distinct(scn, bus_mode, instance)
    _check_out_dir(out)
    if params_file:
        _params_check(scn, params_file)
    if gcs_key is None and scn.firmware.gcs_key:
        gcs_key = str(Path(scn.path).parent / scn.firmware.gcs_key)
    if gcs_key is not None:
        gcs_key = str(Path(gcs_key).resolve())
        read_gcs_key_file(gcs_key)   # refused here, before any process starts
    _check_memory(scn, n, duration)
    free = shutil.disk_usage(out).free
    need = _disk_need_bytes(scn, n, duration)
    if free < need:
        print(f"error: {out}: {free / 2**20:.1f} MB free, the run folder needs about "
              f"{need / 2**20:.1f} MB ({n} vehicles, {duration:g} s)", file=sys.stderr)
        return EXIT_FAILED, None
    busy = busy_port(ports)
    if busy is not None:
        port, why = busy
        hint = f"--instance {instance + 1}" if instance else "--instance 1"
        print(f"error: {port.what} (127.0.0.1:{port.port}, {port.key}) is {why}: another run "
              f"flying on these ports? Fly beside it with {hint}, or stop it", file=sys.stderr)
        return EXIT_FAILED, None
    for stale in [out / STATUS_JSON, out / TRUTH_NPZ, out / TRUTH_REC, out / SITL_JSON,
                  out / "metrics.json", out / BUS_KEY, *out.glob("vehicle_*.npz"),
                  *out.glob("vehicle_*.rec"), *out.glob("vehicle_*.json")]:
        stale.unlink(missing_ok=True)
    (out / RUN_JSON).write_text(json.dumps({
        "scenario": str(Path(scn.path).resolve()), "n_vehicles": n, "duration_s": duration,
        "instance": instance, "pid": os.getpid(), "recover": RECOVER_HINT}, indent=2) + "\n")
    from comms.buskey import read_key_file, write_key_file

    if bus_key is None and scn.firmware.bus_key:
        bus_key = str(Path(scn.path).parent / scn.firmware.bus_key)
    if bus_key is not None:
        key_file = Path(bus_key).resolve()
        read_key_file(key_file)   # refuse a bad key file here, before any process starts
    else:
        key_file = out / BUS_KEY
        write_key_file(key_file)

    sigs = CommandSignals().install()
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    failed_first: dict[str, str] = {}
    no_space = False
    t_start = time.perf_counter()
    status = EXIT_FAILED
    comp = None   # the compile progress, for a message about an interrupted compile
    stage = "loading the kernels"   # what a signal before the children start interrupts
    try:
        try:
            if progress:
                print("compiling / loading the kernels ...", file=sys.stderr, flush=True)
            from flightstack.sim import compiling

            # compiles every kernel the children call; deferred: a signal raises only while
            # numba compiles, never in a compiled call (record.CommandSignals). The
            # simulator's kernels compile in a second process meanwhile (both cores), the
            # firmware's here (its core built ahead of time: _firmware_core); the 10 ms
            # replay then loads them all (and compiles any left)
            with compiling(progress) as comp, sigs.deferred():
                import tempfile

                fw, core_module = _firmware_probe(scn, noise)
                if core_module is None:   # the core is to be built: both cores compile
                    with tempfile.TemporaryFile() as aside_log, \
                            tempfile.TemporaryDirectory() as aside_dir:
                        marker = Path(aside_dir) / "callees"
                        aside = _compile_aside(scn, noise, _child_env(), aside_log, marker)
                        try:
                            core_module = _firmware_core(fw, progress, aside, marker)
                        except BaseException:   # interrupted (or failed): the aside stops too
                            aside.kill()
                            aside.wait()
                            raise
                        _join_aside(aside, aside_log, progress)
                # the simulator's kernels, loaded (or compiled here when the core was built
                # already but they were not: an edit of a simulator-side kernel module)
                replay(scn, duration_s=0.01, noise=noise, core_module=core_module)
            stage = "starting the processes"
            extra = []
            if duration_s is not None:
                extra += ["--duration", repr(float(duration_s))]
            if noise is not None:
                extra += ["--noise" if noise else "--ideal"]
            if instance:
                extra += ["--instance", str(int(instance))]
            env = _child_env()
            sitl_extra = extra + (["--realtime"] if realtime else []) + (
                ["--ground"] if wait_gcs else [])
            veh_extra = extra + (["--wait-gcs"] if wait_gcs else []) + [
                "--bus", bus_mode, "--bus-key", str(key_file)]
            if realtime and rt_priority:
                sitl_extra += ["--rt-priority", str(SITL_RT_PRIORITY)]
                veh_extra += ["--rt-priority", str(VEHICLE_RT_PRIORITY)]
            if core_module is not None:
                veh_extra += ["--core-module", str(core_module.path)]
            if params_file:
                veh_extra += ["--params", str(Path(params_file).resolve())]
            if gcs_key is not None:
                veh_extra += ["--gcs-key", gcs_key]
            lf = open(out / "sitl.log", "w")  # noqa: SIM115 - closed in finally
            logs.append(lf)
            procs["sitl"] = _spawn(_child_cmd("sitl", scn.path, out, sitl_extra), lf, env)
            if bus_mode == "router":
                lf = open(out / "router.log", "w")  # noqa: SIM115
                logs.append(lf)
                procs["router"] = _spawn(
                    [sys.executable, "-P", "-m", "flightstack", "router", "--listen",
                     f"tcp/127.0.0.1:{scn.firmware.router_port}"], lf, env)
            for i in range(n):
                lf = open(out / f"vehicle_{i}.log", "w")  # noqa: SIM115
                logs.append(lf)
                procs[f"vehicle_{i}"] = _spawn(
                    _child_cmd("vehicle", scn.path, out, ["--id", str(i), *veh_extra]), lf, env)
            sigs.raise_now = False   # from here on a signal only asks the loop below to stop
            (out / "pids.json").write_text(json.dumps({k: p.pid for k, p in procs.items()}))
        except KeyboardInterrupt:
            pass
        shown = _ProgressOut(sys.stderr)
        while not sigs.received and procs["sitl"].poll() is None:
            if progress:
                shown.show(_progress(out, duration, t_start))
            for name, p in procs.items():
                if name != "sitl" and name not in failed_first and p.poll() not in (None, 0):
                    failed_first[name] = _log_tail(out / f"{name}.log")
                    no_space = no_space or p.returncode == EXIT_NO_SPACE
            if failed_first:
                # lockstep cannot go on without it: give the SITL a second to notice and end
                # the flight itself (its reason names the vehicle), then stop everyone
                t_fail = time.monotonic()
                while procs["sitl"].poll() is None and time.monotonic() - t_fail < 1.0:
                    time.sleep(0.05)
                break
            time.sleep(0.1)
        # the SITL may notice a dead vehicle (its link resets) before this loop polls it: name
        # a vehicle killed by a signal, not only the SITL's reason
        for name, p in procs.items():
            code = p.poll()
            if name != "sitl" and name not in failed_first and code is not None and code < 0:
                failed_first[name] = _log_tail(out / f"{name}.log")
        if progress:
            shown.end(_progress(out, duration, t_start))
        full = [name for name, p in procs.items() if p.poll() == EXIT_NO_SPACE]
        if full:
            no_space = True
            _say_no_space(out, full)
        for name, why in failed_first.items():
            if name in full:
                continue
            p = procs[name]
            print(f"{name} exited with status {p.returncode}: {why or '(empty log)'} (log "
                  f"{out / (name + '.log')})", file=sys.stderr)
        if sigs.received and not procs:
            doing = comp.doing() if comp is not None and stage == "loading the kernels" \
                else stage
            print(f"interrupted ({sigs.first_name}) while {doing}; no process was started",
                  file=sys.stderr, flush=True)
        elif sigs.received:
            print(f"interrupted ({sigs.first_name}): stopping every process ...",
                  file=sys.stderr, flush=True)
        elif "sitl" in procs and not failed_first and procs["sitl"].returncode == 0:
            # the SITL ended the flight; vehicles leave when their link closes
            deadline = time.monotonic() + 15.0
            for name, p in procs.items():
                if name == "router":   # serves until told to stop (below)
                    continue
                try:
                    p.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
    finally:
        _stop_all(procs, STOP_GRACE_S, out)
        for lf in logs:
            lf.close()
    # from here on signals are recorded and ignored: the record is being written
    stopped_by = sigs.first
    codes = {k: p.returncode for k, p in procs.items()}
    if not no_space and EXIT_NO_SPACE in codes.values():   # hit while stopping
        no_space = True
        _say_no_space(out, [k for k, c in codes.items() if c == EXIT_NO_SPACE])
    if codes.get("sitl", 0) not in (0, EXIT_NO_SPACE) and stopped_by is None \
            and not failed_first:
        print(f"sitl exited with status {codes['sitl']}: {_log_tail(out / 'sitl.log')}",
              file=sys.stderr)
    if stopped_by is None and procs:
        status = EXIT_OK if all(c == 0 for c in codes.values()) else EXIT_FAILED
    metrics = None
    if no_space:
        # nothing more is written on that disk (it would fail, or take the last bytes): the run
        # folder keeps what the processes wrote, the records as .rec where not converted
        _say_kept(out, n)
        if stopped_by is None:
            status = EXIT_DISK_FULL
    elif procs:
        try:
            metrics = gather(scn, out, n, draw=False, csv=csv)
        except RuntimeError as exc:
            if stopped_by is None or _flown(out):
                print(f"error: {exc}", file=sys.stderr)
                status = EXIT_FAILED if stopped_by is None else status
            else:   # the processes were still starting: not the SITL's fault
                print(f"the run was stopped ({sigs.first_name}) before the flight started: "
                      f"nothing was flown, no metrics.json", file=sys.stderr)
        except OSError as exc:
            why = "no space left" if is_no_space(exc) else str(exc)
            print(f"error: cannot write the run folder {out}: {why}", file=sys.stderr)
            status = EXIT_FAILED if stopped_by is None else status
    if metrics is not None and plots:
        if stopped_by is None and not sigs.received:
            from flightstack.report import draw_report

            sigs.raise_now = True   # metrics.json is written: Ctrl-C may cut the plots short
            try:
                draw_report(out)
            except KeyboardInterrupt:
                print("plots interrupted; `flightstack report DIR` redraws them", file=sys.stderr)
        else:
            pid = _draw_in_background(out)
            if pid is not None:
                print(f"plots: drawing in the background (pid {pid}, report.log); "
                      f"`flightstack report {out}` redraws them", file=sys.stderr)
    if sigs.received:
        # (stopped: `run` is ending, later signals only count; the previous handlers would
        # end it by the signal, exit -2 instead of 128 + the first one)
        return 128 + int(sigs.first), metrics
    sigs.restore()
    return status, metrics
