"""``flightstack sim``: the scenario flown in one process through the full coupled chain.

Builds the kernel parameters and the world signals (leader, obstacle, disturbances) from a
:class:`flightstack.scenario.Scenario` (:func:`flightstack.chainsetup.build`), flies
:func:`flightstack.chain.fly` compiled with numba (:mod:`flightstack.kernels`), and writes the
run folder: ``telemetry.npz``/``.csv``, ``meta.json``, ``metrics.json``, PNG plots.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from flightstack import accel
from flightstack.chainsetup import (  # noqa: F401 (re-exported: the names callers use)
    LEADER_DIFF_S,
    Setup,
    alloc_telemetry,
    build,
    obstacle_grid,
)
from flightstack.errors import ConfigError
from flightstack.kernels import KERNEL_MODULES, kernel  # noqa: F401 (re-exported)
from flightstack.setup import obstacle_speed_bound, safety_params  # noqa: F401 (re-exported)

#: Simulated time one compiled call of the chain flies [s]: the flight is a sequence of such
#: calls (bit-identical to one call, :class:`flightstack.chain.FlightCarry`), and a stop signal
#: waits at most for the end of the call it arrives in (about 33 ms for the paper scenario).
FLY_CHUNK_S = 1.0


def compiling(show: bool = True):
    """Context manager: report numba's compilations of the kernel on stderr (``show``), or
    nothing. Compiles nothing itself; the first calls of the kernel's functions inside do.
    Entered, it gives the :class:`flightstack.accel.compile_progress` (None without ``show``)."""
    if not show:
        return contextlib.nullcontext()
    return accel.compile_progress()   # every kernel set: the simulator's and the firmware's


def fly_scenario(scn, *, duration_s=None, dt_control_s=None, variant=None, compiled=True,
                 signals=None, announce=None):
    """Fly ``scn``; return ``(telemetry dict, info dict)`` (info has wall_s, ok, stopped).

    The chain flies :data:`FLY_CHUNK_S` of simulated time per call. With ``signals`` (a
    :class:`flightstack.record.CommandSignals`) every call runs deferred, and a stop signal ends
    the flight after the call it arrived in (or at once while numba compiles): ``stopped`` is
    then the signal's name (else None) and the telemetry what was flown. ``announce`` (a
    callable, or None) is called once the flight is set up, right before its first step: a
    signal after the announcement stops a flight, not its set-up.
    """
    b = build(scn, duration_s=duration_s, dt_control_s=dt_control_s, variant=variant)
    info = b.info
    tel = alloc_telemetry(b.n_log, b.state0.p_W.shape[0], b.traj.obs.shape[1])
    k = kernel(compiled)
    guard = signals.deferred() if signals is not None else contextlib.nullcontext()
    chunk = max(1, int(round(FLY_CHUNK_S / b.cfg.dt_control)))
    n_done, ok, stopped = 0, True, None
    if announce is not None:
        announce()
    t0 = time.perf_counter()
    try:
        with guard:
            carry = k.fly_start(b.state0, b.cfg)
        while ok and carry.k <= b.cfg.n_steps:
            with guard:
                carry, ok = k.fly_steps(carry, carry.k + chunk, b.cfg, b.traj, b.plant, b.apf,
                                        b.fobs, b.tobs, b.pos, b.att, b.saf, b.airframe[0],
                                        b.airframe[1], b.airframe[2], tel)
                n_done = carry.n_log
    except KeyboardInterrupt:
        if signals is None:
            raise
        stopped = signals.first_name or "SIGINT"
    wall = time.perf_counter() - t0
    out = {name: np.asarray(getattr(tel, name))[:n_done] for name in tel._fields}
    if stopped is not None and n_done:
        info["duration_s"] = float(out["t"][-1])   # what was flown
    info.update({"wall_s": wall, "ok": bool(ok), "n_logged": int(n_done), "stopped": stopped,
                 "realtime_factor": info["duration_s"] / wall if wall > 0 else None})
    return out, info


def run_sim(scenario, out_dir, *, duration_s=None, dt_control_s=None, variant=None,
            ideal_force=False, progress=True, csv=False, plots=True, signals=None) -> dict:
    """Fly ``scenario`` (a Scenario) and write the run folder ``out_dir``; return the metrics.

    ``csv``: also write ``telemetry.csv``; ``plots``: draw the report (else ``flightstack report
    DIR`` draws it later). ``signals`` (a :class:`flightstack.record.CommandSignals`): a stop
    signal in flight ends it (:func:`fly_scenario`) and the run folder holds what was flown,
    ``metrics.json`` with ``completed`` false and ``stop_reason`` ``interrupted (SIGINT)``, no
    plots; while compiling (nothing flown) it raises KeyboardInterrupt naming what it stopped.
    """
    from flightstack.gather import run_meta
    from flightstack.metrics import compute_metrics, write_metrics
    from flightstack.telemetry import as_stored, save_telemetry

    if ideal_force:
        raise ConfigError("--ideal-force", "ideal_force", True,
                          "the ideal-force diagnostic is not implemented; the coupled chain is")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if progress:
        print(f"flying {scenario.name} ({variant or scenario.variant}) ...", file=sys.stderr)
    # Compile (or load from numba's disk cache) with a 10 ms flight first, so that wall_s and
    # realtime_factor measure the flight, not the compilation (reported as compile_s).
    t0 = time.perf_counter()
    with compiling(progress) as comp:
        _, warm = fly_scenario(scenario, duration_s=0.01, dt_control_s=dt_control_s,
                               variant=variant, signals=signals)
        if warm["stopped"] is not None:   # raised inside: no "compiled N of M" summary
            doing = comp.doing() if comp is not None else "loading the kernels"
            raise KeyboardInterrupt(f"while {doing}; nothing was flown")
    compile_s = time.perf_counter() - t0
    flown = duration_s if duration_s is not None else scenario.duration_s

    def announce() -> None:
        print(f"flying {flown:g} s of simulated time (Ctrl-C stops and keeps what was flown) "
              f"...", file=sys.stderr, flush=True)

    tel, info = fly_scenario(scenario, duration_s=duration_s, dt_control_s=dt_control_s,
                             variant=variant, signals=signals,
                             announce=announce if progress else None)
    if signals is not None:
        signals.raise_now = False   # from here on a signal only counts: the folder is written
    stopped = info["stopped"]
    if stopped is not None and not info["n_logged"]:
        raise KeyboardInterrupt("before the first sample; nothing was flown")
    compile_and_fly = time.perf_counter() - t0
    meta = run_meta(scenario, {**info, "compile_s": compile_s,
                               "wall_with_compile_s": compile_and_fly}, "sim")
    if stopped is not None:
        meta["stop_reason"] = f"interrupted ({stopped})"
    # the plots are drawn by worker processes while the telemetry is written, from the same
    # arrays and the meta as meta.json will hold it (what `flightstack report DIR` reads)
    pending = None
    if plots and stopped is None:
        from flightstack.report import start_figures  # (matplotlib: not for --no-plots)

        pending = start_figures(tel, as_stored(meta), out)
    save_telemetry(out, tel, meta, csv=csv)
    metrics = compute_metrics(tel, meta)
    metrics["completed"] = info["ok"] and stopped is None
    if stopped is not None:
        metrics["stop_reason"] = meta["stop_reason"]
    write_metrics(out, metrics)
    if pending is not None:
        pending.wait()
    (out / "sim.log").write_text(json.dumps(info, indent=2) + "\n")
    return metrics
