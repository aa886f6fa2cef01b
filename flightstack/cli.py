"""The ``flightstack`` console script (argparse).

Subcommands follow DESIGN.md's command line: ``sim`` (one process, deterministic reference) and
``report`` work; ``run``, ``sitl``, ``vehicle`` and ``router`` are declared but not implemented.
Exit status: 0 success, 2 bad input (``error: FILE: KEY = VALUE: REASON``), 1 failure.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

from flightstack import __version__
from flightstack.errors import ConfigError
from flightstack.record import PARENT_ENV, CommandSignals, StopError

#: Subcommands that are declared but not implemented yet -> the issue that tracks them.


def _positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(x) or x <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return x


def _nonneg_int(text: str) -> int:
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if x < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return x


def _fifo_priority(text: str) -> int:
    x = _nonneg_int(text)
    if not 1 <= x <= 99:
        raise argparse.ArgumentTypeError(f"must be in 1..99 (SCHED_FIFO), got {text!r}")
    return x


def _instance(text: str) -> int:
    from flightstack.ports import MAX_INSTANCE

    x = _nonneg_int(text)
    if x > MAX_INSTANCE:
        raise argparse.ArgumentTypeError(f"must be <= {MAX_INSTANCE}, got {text!r}")
    return x


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``flightstack`` (exposed for tests and docs)."""
    p = argparse.ArgumentParser(
        prog="flightstack",
        description="Finite-time formation tracking with collision avoidance for quadrotor "
                    "swarms (Huang et al. 2020).")
    p.add_argument("--version", action="version", version=f"flightstack {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    scen_help = ("scenario: a packaged one ('paper', 'hexagon_ring') or a TOML file "
                 "(default: paper)")

    def sensors(sp: argparse.ArgumentParser) -> None:
        g = sp.add_mutually_exclusive_group()
        g.add_argument("--ideal", dest="noise", action="store_false", default=None,
                       help="ideal sensors (no noise or bias)")
        g.add_argument("--noise", dest="noise", action="store_true",
                       help="sensor noise on (default: the scenario's sitl.noise)")

    def outputs(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--csv", action="store_true",
                        help="also write telemetry.csv (a spreadsheet view of telemetry.npz)")
        sp.add_argument("--no-plots", action="store_true",
                        help="do not draw the plots (`flightstack report DIR` draws them)")

    r = sub.add_parser("run", help="the main job: SITL + one process per vehicle + Zenoh bus")
    r.add_argument("--scenario", default="paper", help=scen_help)
    r.add_argument("--out", type=Path, metavar="DIR",
                   help="run folder (default: runs/<scenario>-<UTC timestamp>)")
    r.add_argument("--duration", type=_positive_float, metavar="S")
    r.add_argument("--realtime", action="store_true",
                   help="pace the SITL to the wall clock (default: lockstep, as fast as it goes)")
    r.add_argument("--no-rt-priority", action="store_true",
                   help="with --realtime: leave the SITL and the vehicles at normal priority "
                        "(default: their loops in SCHED_FIFO where the kernel allows it)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--params", metavar="FILE",
                   help="parameter file for every vehicle (NAME VALUE, MAVProxy's `param save`)")
    r.add_argument("--bus", choices=("peer", "router"),
                   help="Zenoh topology: peer mesh on loopback, or clients of a router process "
                        "(default: the scenario's firmware.bus_mode, peer)")
    r.add_argument("--wait-gcs", action="store_true",
                   help="vehicles start disarmed on the ground (SITL ground plane on) and wait "
                        "for a ground station to arm them")
    r.add_argument("--instance", type=_instance, default=0, metavar="K",
                   help="move every port by 100 K (HIL, GCS, bus, router) so that runs with "
                        "different instances fly side by side (default 0)")
    r.add_argument("--bus-key", metavar="FILE",
                   help="swarm key file (hex, mode 0600) instead of a fresh key per run "
                        "(default: the scenario's firmware.bus_key, else <out>/bus.key)")
    r.add_argument("--gcs-key", metavar="FILE",
                   help="MAVLink 2 signing key file of the ground-station links (64 hex "
                        "digits, mode 0600): every vehicle signs what it sends and drops "
                        "unsigned or badly signed frames (default: the scenario's "
                        "firmware.gcs_key, else unsigned)")
    outputs(r)
    sensors(r)

    s = sub.add_parser("sim", help="the scenario in one process (deterministic reference)")
    s.add_argument("--scenario", default="paper", help=scen_help)
    s.add_argument("--out", type=Path, metavar="DIR",
                   help="run folder (default: runs/<scenario>-<UTC timestamp>)")
    s.add_argument("--duration", type=_positive_float, metavar="S",
                   help="simulated seconds (default: the scenario's duration_s)")
    s.add_argument("--dt", type=_positive_float, metavar="S",
                   help="control period (default: the scenario's timing.dt_control_s)")
    s.add_argument("--variant", choices=("engineered", "literal"),
                   help="default: the scenario's variant")
    s.add_argument("--ideal-force", action="store_true",
                   help="diagnostic: u applied directly as a force (not available yet; exits 2)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--firmware", action="store_true",
                   help="replay the firmware path in one process (SITL + vehicle cores, "
                        "MAVLink and bus codecs, in memory): the oracle of `run`")
    outputs(s)
    sensors(s)

    b = sub.add_parser("battery", help="generate a seeded scenario battery, fly it, summarise")
    b.add_argument("--count", type=_nonneg_int, default=200, metavar="N",
                   help="number of scenarios (default: 200)")
    b.add_argument("--seed", type=_nonneg_int, default=1, metavar="S",
                   help="generator seed (default: 1)")
    b.add_argument("--out", type=Path, metavar="DIR",
                   help="output folder (default: runs/battery-s<seed>-<UTC timestamp>)")
    b.add_argument("--duration", type=_positive_float, metavar="S",
                   help="fly every scenario S seconds (cut short like `sim --duration`; "
                        "the files keep their own duration)")
    b.add_argument("--firmware", type=_nonneg_int, default=0, metavar="K",
                   help="also fly the first K scenarios through the firmware path, noise on")
    b.add_argument("--write-only", action="store_true", help="only write the scenario files")
    b.add_argument("--scheduler", metavar="ADDRESS",
                   help="a Dask scheduler (e.g. tcp://127.0.0.1:8786) instead of local processes")
    b.add_argument("--workers", type=_nonneg_int, metavar="W",
                   help="local worker processes (default: os.cpu_count())")
    b.add_argument("--no-plots", action="store_true",
                   help="do not re-fly the worst cases with plots")

    rep = sub.add_parser("report", help="draw the plots of a run folder")
    rep.add_argument("dir", type=Path, metavar="DIR")

    si = sub.add_parser("sitl", help="the SITL process (PX4 simulator MAVLink API, TCP 4560+i)")
    si.add_argument("--scenario", default="paper", help=scen_help)
    si.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                    help="where sitl_truth.npz and sitl.json go (default: .)")
    si.add_argument("--duration", type=_positive_float, metavar="S")
    si.add_argument("--realtime", action="store_true")
    si.add_argument("--ground", action="store_true", help="a ground plane at z = 0")
    si.add_argument("--rt-priority", type=_fifo_priority, metavar="P",
                    help="step in SCHED_FIFO at priority P (1-99) once the vehicles are "
                         "connected (`run --realtime` sets it)")
    si.add_argument("--instance", type=_instance, default=0, metavar="K",
                   help="move every port by 100 K (HIL, GCS, bus, router) so that runs with "
                        "different instances fly side by side (default 0)")
    sensors(si)

    v = sub.add_parser("vehicle", help="one vehicle's firmware process")
    v.add_argument("--id", type=_nonneg_int, required=True, metavar="I")
    v.add_argument("--scenario", default="paper", help=scen_help)
    v.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="where vehicle_<I>.npz / .json go (default: .)")
    v.add_argument("--duration", type=_positive_float, metavar="S")
    v.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh json5 config (default: peer on loopback, no multicast)")
    v.add_argument("--wait-gcs", action="store_true",
                   help="start disarmed and wait for a ground station to arm")
    v.add_argument("--bus", choices=("peer", "router"),
                   help="peer on loopback, or a client of the router on firmware.router_port")
    v.add_argument("--params", metavar="FILE",
                   help="parameter file (NAME VALUE lines, MAVProxy's `param save` format)")
    v.add_argument("--instance", type=_instance, default=0, metavar="K",
                   help="move every port by 100 K (HIL, GCS, bus, router) so that runs with "
                        "different instances fly side by side (default 0)")
    v.add_argument("--bus-key", metavar="FILE",
                   help="swarm key file (hex, mode 0600; default: the scenario's "
                        "firmware.bus_key; one of them is required)")
    v.add_argument("--gcs-key", metavar="FILE",
                   help="MAVLink 2 signing key file of the ground-station link (64 hex "
                        "digits, mode 0600; default: the scenario's firmware.gcs_key, else "
                        "unsigned)")
    v.add_argument("--rt-priority", type=_fifo_priority, metavar="P",
                   help="fly the loop and the bus in SCHED_FIFO at priority P (1-99) "
                        "(`run --realtime` sets it)")
    v.add_argument("--core-module", metavar="FILE",
                   help="the firmware core built ahead of time (`run` builds it and passes it; "
                        "default: the one cached for this vehicle's core, else numba's JIT "
                        "compiles the core)")
    sensors(v)

    ro = sub.add_parser("router", help="a Zenoh router for swarms across machines")
    ro.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT")
    return p


def _fmt(v: object, none: str = "n/a") -> str:
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x, none)}" for k, x in v.items())
    return str(v)


def format_summary(metrics: dict) -> str:
    """A few lines summarising a metrics dict (keys of DESIGN.md's ``metrics.json``).

    ``None`` reads "never" for formation times (never settled) and "n/a" elsewhere.
    """
    rows = [
        ("completed", "completed", "n/a"),
        ("formation time [s] (by error bound [m])", "formation_time_s", "never"),
        ("final formation error [m]", "final_formation_error_m", "n/a"),
        ("min distance [m]", "min_distance_m", "n/a"),
        ("collision", "collision", "n/a"),
        ("observer RMS", "observer_rms", "n/a"),
        ("wall time [s]", "wall_s", "n/a"),
        ("realtime factor", "realtime_factor", "n/a"),
    ]
    return "\n".join(f"  {label}: {_fmt(metrics[k], none)}" for label, k, none in rows
                     if k in metrics)


def _default_out(args: argparse.Namespace, name: str) -> Path:
    """``--out``, or ``runs/<name>-<UTC timestamp>`` under the current directory."""
    if args.out is not None:
        return args.out
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{name}-{stamp}"


def _cmd_sim(args: argparse.Namespace) -> int:
    """``sim`` (and ``sim --firmware``) under :class:`flightstack.record.CommandSignals`:
    SIGINT, SIGTERM or SIGHUP end the flight (the run folder holds what was flown) and exit
    128 + the signal's number; before anything was flown they exit so at once."""
    sigs = CommandSignals().install()
    try:
        return _sim(args, sigs)
    except KeyboardInterrupt as exc:
        why = f" {exc}" if str(exc) else ""
        print(f"interrupted ({sigs.first_name or 'SIGINT'}){why}", file=sys.stderr)
        return 128 + int(sigs.first or signal.SIGINT)
    finally:
        if not sigs.received:
            # (once stopped, the command is ending: later signals only count, as the
            # handlers do now; the previous ones would end it by the signal, exit -2)
            sigs.restore()


def _sim(args: argparse.Namespace, sigs) -> int:
    from flightstack.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    out = _default_out(args, scenario.name)
    # (not from flightstack.run: that imports the SITL server, pymavlink and the HIL codecs,
    # none of which `sim` uses)
    from flightstack.sim import run_sim
    from flightstack.telemetry import check_out_dir

    check_out_dir(Path(out))

    if args.firmware:
        from flightstack.replay import run_replay

        if args.dt is not None or args.variant not in (None, "engineered"):
            raise ConfigError("--firmware", "firmware", True,
                              "the firmware path flies the scenario's timing and the "
                              "engineered variant (no --dt / --variant literal)")
        metrics = run_replay(scenario, out, duration_s=args.duration, noise=args.noise,
                             progress=not args.no_progress, csv=args.csv,
                             plots=not args.no_plots, signals=sigs)
    else:
        if args.noise is not None:
            raise ConfigError("--noise/--ideal", "noise", args.noise,
                              "sim has ideal sensors; sensor models need --firmware or run")
        metrics = run_sim(scenario, out, duration_s=args.duration, dt_control_s=args.dt,
                          variant=args.variant, ideal_force=args.ideal_force,
                          progress=not args.no_progress, csv=args.csv,
                          plots=not args.no_plots, signals=sigs)
    print(f"flightstack sim: scenario {scenario.name}, run folder {out}")
    print(format_summary(metrics))
    if sigs.received:
        if metrics.get("stop_reason"):
            print(f"{metrics['stop_reason']}: the flight stopped at t = "
                  f"{_fmt(metrics.get('duration_s'))} s; {out} holds what was flown "
                  f"(`flightstack report {out}` draws the plots)", file=sys.stderr)
        return 128 + int(sigs.first)
    if metrics.get("completed") is False:
        print(f"error: the flight did not complete (the chain stopped on an invalid state); "
              f"{out} holds what was logged", file=sys.stderr)
        return 1
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from flightstack.run import run
    from flightstack.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    out = _default_out(args, f"{scenario.name}-run")
    status, metrics = run(scenario, out, duration_s=args.duration, noise=args.noise,
                          realtime=args.realtime, progress=not args.no_progress,
                          wait_gcs=args.wait_gcs, bus_mode=args.bus, params_file=args.params,
                          instance=args.instance, bus_key=args.bus_key,
                          gcs_key=args.gcs_key, csv=args.csv, plots=not args.no_plots,
                          rt_priority=not args.no_rt_priority)
    print(f"flightstack run: scenario {scenario.name}, run folder {out}")
    if metrics is not None:
        print(format_summary(metrics))
        lp = metrics.get("loop", {})
        print(f"  loop: {lp.get('rate_hz')} Hz, overrun ratio {_fmt(lp.get('overrun_ratio'))}, "
              f"jitter p99 {_fmt(lp.get('jitter_p99_us'))} us")
        if not metrics.get("completed") and status == 0:
            status = 1
    return status


def _cmd_battery(args: argparse.Namespace) -> int:
    from flightstack.battery import check_scheduler_address, run_battery

    if args.count < 1:
        raise ConfigError("--count", "count", args.count, "must be >= 1")
    if args.firmware > args.count:
        raise ConfigError("--firmware", "firmware", args.firmware,
                          f"must not exceed --count = {args.count}")
    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers", "workers", args.workers, "must be >= 1")
    if args.scheduler is not None:
        check_scheduler_address(args.scheduler)
        if args.workers is not None:
            raise ConfigError("--workers", "workers", args.workers,
                              "the Dask cluster decides the workers (no --workers with "
                              "--scheduler)")
    if args.out is None:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        args.out = Path("runs") / f"battery-s{args.seed}-{stamp}"
    command = " ".join(["flightstack battery", *sys.argv[2:]]) if sys.argv[1:2] == \
        ["battery"] else "flightstack battery"
    s = run_battery(args.out, count=args.count, seed=args.seed, duration_s=args.duration,
                    firmware=args.firmware, write_only=args.write_only,
                    scheduler=args.scheduler, workers=args.workers, plots=not args.no_plots,
                    command=command, log=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(f"flightstack battery: {args.out}")
    if s.get("written_only"):
        print(f"  wrote {s['scenarios']} scenario files to {args.out / 'scenarios'}")
        return 0
    print((args.out / "summary.md").read_text())
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    if not args.dir.is_dir():
        print(f"error: {args.dir}: not a run folder (no such directory)", file=sys.stderr)
        return 2
    from flightstack.report import draw_report
    from flightstack.run import RUN_JSON, recover

    if not (args.dir / "metrics.json").is_file() and (args.dir / RUN_JSON).is_file():
        print(f"{args.dir}: no metrics.json (the run's parent was killed): gathering the "
              f"records the processes left ...", file=sys.stderr, flush=True)
        try:
            metrics = recover(args.dir)
        except RuntimeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(f"recovered: metrics.json of t = 0 .. {_fmt(metrics.get('duration_s'))} s "
              f"(completed: {_fmt(metrics.get('completed'))})", file=sys.stderr)
    for path in draw_report(args.dir):
        print(path)
    return 0


def _child(args: argparse.Namespace) -> int:
    """``sitl``, ``vehicle`` and ``router``: the processes ``run`` starts (or a user by hand)."""
    import faulthandler

    from flightstack.record import die_with_parent

    # a fatal signal (SIGSEGV, SIGABRT, ...) prints every thread's Python stack to the child's
    # log (stderr), so a crash in a native library names the call it happened in; a stderr
    # without a file descriptor (called in-process with stderr captured, as tests do) has none
    try:
        faulthandler.enable()
    except ValueError:   # io.UnsupportedOperation: no fileno()
        pass
    die_with_parent()
    if args.command == "router":
        import zenoh

        from comms.router import run_router

        print(f"flightstack router: listening on {args.listen} (Ctrl-C stops)", flush=True)
        try:
            run_router(args.listen)
        except (zenoh.ZError, ValueError) as exc:
            why = str(exc).split(" at /", 1)[0]   # without Zenoh's Rust source location
            print(f"error: router --listen {args.listen}: cannot listen there: {why} (an "
                  f"endpoint is PROTOCOL/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447)",
                  file=sys.stderr)
            return 2
        return 0
    from flightstack.ports import with_instance
    from flightstack.scenario import load_scenario

    scn = with_instance(load_scenario(args.scenario), args.instance)
    if args.command == "sitl":
        from sitl.server import serve

        return serve(scn, args.out, duration_s=args.duration, noise=args.noise,
                     realtime=args.realtime, ground=True if args.ground else None,
                     rt_priority=args.rt_priority)
    from flightstack.vehicle import vehicle_main

    return vehicle_main(scn, args.id, args.out, duration_s=args.duration, noise=args.noise,
                        zenoh_config=args.zenoh_config, wait_gcs=args.wait_gcs,
                        params_file=args.params, bus_mode=args.bus, bus_key=args.bus_key,
                        gcs_key=args.gcs_key, core_module=args.core_module,
                        rt_priority=args.rt_priority)


def stop_in_chain(exc: BaseException | None) -> bool:
    """True when ``exc`` is a stop (KeyboardInterrupt, StopError) or was raised from one.

    A stop signal raises KeyboardInterrupt wherever the child is; while a module imports it can
    land in a class body's ``__set_name__`` (a dataclass field), which Python 3.11 re-raises as
    ``RuntimeError: Error calling __set_name__`` with the KeyboardInterrupt as its cause."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, (KeyboardInterrupt, StopError)):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _exit_now(code: int) -> None:
    """End a child process without the interpreter's teardown (docs/reliability.md: Zenoh's and
    numba's threads at interpreter exit under a signal); its records are closed already."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    if argv is None and args.command in ("sitl", "vehicle"):
        # this process is the SITL or a vehicle (its own command line says so; not a caller
        # of main(argv) such as a test): before numba or filterpy is imported, the package
        # __init__s that bring scipy in deferred (flightstack.leanimports; docs/performance.md,
        # "Memory of the `run` processes")
        from flightstack.leanimports import install

        install(filterpy=args.command == "vehicle")
    if args.command in ("sitl", "vehicle", "router") and os.environ.get(PARENT_ENV):
        # started by `run`: leave without the interpreter's teardown. Until the child installs
        # its own stop handling (after importing numba, Zenoh, ...) a stop signal raises here:
        # one log line and 128 + the signal's number, no traceback
        starting = CommandSignals().install()
        try:
            code = _child(args)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            code = 2
        except BaseException as exc:   # noqa: BLE001 - a stop, however wrapped; else re-raised
            if not stop_in_chain(exc):
                raise
            name = starting.first_name or str(exc)
            who = f"vehicle {args.id}" if args.command == "vehicle" else args.command
            print(f"{who}: stopped by {name} while starting, before the flight (nothing "
                  f"flown)", file=sys.stderr)
            code = 128 + int(signal.Signals[name] if name in signal.Signals.__members__
                             else signal.SIGINT)
        _exit_now(code)
    try:
        if args.command == "sim":
            return _cmd_sim(args)
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "battery":
            return _cmd_battery(args)
        if args.command in ("sitl", "vehicle", "router"):
            return _child(args)
        return _cmd_report(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
