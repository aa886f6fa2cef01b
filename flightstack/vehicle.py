"""``flightstack vehicle --id I``: one vehicle's firmware process.

Opens its Zenoh bus (peer on loopback by default, or ``--zenoh-config FILE``), waits until every
other vehicle is reachable, connects to the SITL's TCP 4560+i (or the port
``$FLIGHTSTACK_HIL_DIAL_BASE_PORT`` + i names: :func:`flightstack.ports.hil_dial_port`), sends
HEARTBEAT, then runs one control step per HIL_SENSOR: bus messages of step k-1 (waited for,
bounded), the firmware step (:class:`flightstack.firmware.VehicleCore`), publish step k, answer
HIL_ACTUATOR_CONTROLS.
Loop timing is counted per step in fixed size (:class:`flightstack.chunklog.LoopTiming`). Its
ground-station link (:class:`comms.gcs.GcsLink`, UDP 18570+i, sysid i+1) is served between
steps by :class:`flightstack.autopilot.Autopilot` and logged to ``gcs_<i>.tlog``; the loop gives
it the wall clock that paces the HEARTBEAT (also while the SITL is silent), and no error raised
by a ground station's message ends the flight (caught, counted, logged). On exit for any reason
(SITL closed the link, SIGINT/SIGTERM, an error) it writes ``vehicle_<i>.npz`` (its telemetry) and
``vehicle_<i>.json`` (counters).
"""

from __future__ import annotations

import json
import os
import select
import socket
import sys
import time
from pathlib import Path

import zenoh

from comms.bus import Bus
from comms.busconfig import client_config, config_from_file, loopback_peer_config
from comms.buskey import read_key_file
from comms.gcs import GcsLink, read_gcs_key_file
from flightstack import aot
from flightstack.chunklog import LoopTiming
from flightstack.errors import ConfigError
from flightstack.firmware import VehicleCore
from flightstack.paramfile import load_params
from flightstack.ports import hil_dial_port
from flightstack.record import (
    EXIT_NO_SPACE,
    RecordWriter,
    StopError,
    StopSignals,
    chunk_samples,
    first_chunk,
    is_no_space,
    loaded_modules,
    record_to_npz,
    request_fifo,
    write_text_atomic,
)

#: While no HIL data arrives, the ground-station link is served this often (s, wall clock).
GCS_IDLE_S = 0.2
#: At most this many GCS errors are printed to the vehicle's log (all are counted).
GCS_ERRORS_PRINTED = 20


def serve_gcs(gcs: GcsLink, ap, t_s: float) -> None:
    """Answer every message the ground stations sent since the last call.

    A message that makes the autopilot raise (a defect: every field is checked before use) is
    counted in ``ap.counters["errors"]`` and logged; the flight goes on.
    """
    for m in gcs.poll():
        try:
            replies = ap.pack(ap.handle(m, t_s, time.monotonic()))
        except StopError:      # SIGINT / SIGTERM arrived while handling: stop as asked
            raise
        except Exception as exc:  # noqa: BLE001 - ground-station input never ends the flight
            ap.counters["errors"] += 1
            if ap.counters["errors"] <= GCS_ERRORS_PRINTED:
                print(f"gcs: {m.get_type()} raised {type(exc).__name__}: {exc}",
                      file=sys.stderr, flush=True)
            continue
        for b in replies:
            gcs.send(b)


def _hold_signals(sigs: StopSignals) -> None:
    """From here on no signal raises; the one signal that raises may land on this very call
    (the loop ended on a closed link as the stop signal arrived): take it here."""
    try:
        sigs.begin_writing()
    except StopError:
        sigs.begin_writing()


def _reason_in_flight() -> str:
    """The reason the exception being handled (if any) gives for leaving the loop."""
    exc = sys.exc_info()[1]
    if exc is None:
        return ""
    return str(exc) if isinstance(exc, StopError) else f"{type(exc).__name__}: {exc}"


def _save_record(fw, rec: RecordWriter, rec_path: Path, out: Path, info: dict) -> bool:
    """Flush the telemetry still in memory and convert the record to ``vehicle_<i>.npz``;
    True if the disk is full (the record then stays as ``.rec`` for ``run`` to convert)."""
    try:
        fw.flush_log()
        rec.close()
        info["samples"] = record_to_npz(rec_path, out / f"vehicle_{info['id']}.npz")
    except (OSError, ValueError) as exc:
        info["ok"] = False
        if str(exc) not in info["reason"]:
            info["reason"] += f"; record not converted: {exc}"
        return is_no_space(exc)
    return False


def _write_info(out: Path, info: dict, core, gcs, bus_stats: dict, timing: LoopTiming | None,
                sigs: StopSignals, reason: str | None = None) -> bool:
    """Write ``vehicle_<i>.json`` (counters, events, parameters in effect); True if the disk
    is full. ``reason``: a provisional reason (written before the bus closes)."""
    info["signals"] = sigs.received
    if core is not None:
        fw, ap = core.firmware, core.autopilot
        info.update(events=list(ap.events), events_summary=ap.events.summary(),
                    texts_dropped=ap.texts_dropped, armed=ap.armed, mode=ap.mode.name,
                    gcs={**ap.counters, **(gcs.counters() if gcs else {})},
                    params_in_effect={"pos": fw.pos_p._asdict(), "att": fw.att_p._asdict(),
                                      "apf": fw.apf._asdict(), "fobs": fw.fobs_p._asdict(),
                                      "tobs": fw.tobs_p._asdict()},
                    params_changed={n: fw.params.get(n) for n in fw.params.names
                                    if fw.params.get(n) != fw.params.spec(n).default})
        info.update(steps=fw.k, counters=vars(fw.counters), bad_packets=core.decoder.bad,
                    hil_inbound=core.decoder.counters(), link_events=list(fw.link_events),
                    link_events_summary=fw.link_events.summary(),
                    loop=(timing or LoopTiming(fw.dt_nominal)).stats(),
                    bus={k: v for k, v in bus_stats.items() if not isinstance(v, dict)})
    info["wall_s"] = time.perf_counter() - info["t_start"]
    info["modules"] = loaded_modules()
    shown = dict(info, reason=reason) if reason is not None and not info["reason"] else info
    shown = {k: v for k, v in shown.items() if k != "t_start"}
    try:
        write_text_atomic(out / f"vehicle_{info['id']}.json",
                          json.dumps(shown, indent=2, default=str) + "\n")
    except OSError as exc:   # the log is on the full disk too
        return is_no_space(exc)
    return False


def _connect(port: int, timeout_s: float) -> socket.socket:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.settimeout(None)
            return s
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def vehicle_main(scn, vehicle_id: int, out_dir, *, duration_s: float | None = None,
                 noise: bool | None = None, zenoh_config: str | None = None,
                 peer_timeout_s: float = 120.0, wait_gcs: bool = False,
                 params_file: str | None = None, bus_mode: str | None = None,
                 bus_key: str | None = None, gcs_key: str | None = None,
                 core_module: str | None = None, rt_priority: int | None = None) -> int:
    """Fly vehicle ``vehicle_id`` until the SITL ends the flight; return the exit status.

    ``core_module``: the firmware core built ahead of time (:mod:`flightstack.aot`; `run`
    builds it and passes its path); without it the module cached for the core's argument types,
    if one was built. Flying one, this process imports no numba. A module that does not load,
    or was built for other argument types, is told in the log, and numba's JIT compiles the
    core instead (as it does when none is built).

    ``bus_key``: the swarm key file; default the scenario's ``firmware.bus_key`` (relative to
    the scenario's folder). Without either the vehicle refuses to start (ConfigError).
    ``gcs_key``: the MAVLink 2 signing key file of the ground-station link; default the
    scenario's ``firmware.gcs_key``; without either the link is unsigned.
    ``rt_priority``: fly the loop's thread in ``SCHED_FIFO`` at this priority
    (`record.request_fifo`; `run --realtime` asks it), set before the bus opens so that Zenoh's
    threads inherit it. Refused by the kernel, the vehicle flies at normal priority, says so.
    """
    # the SITL's port, or the one $FLIGHTSTACK_HIL_DIAL_BASE_PORT names (a relay's); a bad
    # value is refused before anything is written (ConfigError: exit 2)
    hil_port = hil_dial_port(scn, vehicle_id)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sigs = StopSignals().install()
    i = vehicle_id
    rec_path = out / f"vehicle_{i}.rec"
    rec = None
    no_space = False
    info: dict = {"id": i, "pid": os.getpid(), "ok": False, "reason": "", "hil_port": hil_port}
    core = None
    gcs: GcsLink | None = None
    timing: LoopTiming | None = None
    bus_stats: dict = {}
    info["t_start"] = time.perf_counter()
    try:
        # the signing key first: a bad file is refused before anything is compiled or opened
        gcs_key_path = gcs_key or (str(Path(scn.path).parent / scn.firmware.gcs_key)
                                   if scn.firmware.gcs_key else None)
        signing = read_gcs_key_file(gcs_key_path) if gcs_key_path else None
        info["gcs_key"] = ({"path": str(gcs_key_path), "fingerprint": signing.fingerprint}
                           if signing else None)
        mod = None
        if core_module:
            try:
                mod = aot.load(core_module)
            except (OSError, ImportError, ValueError) as exc:
                print(f"vehicle {i}: the ahead-of-time core did not load ({exc}); numba's JIT "
                      "compiles it instead", file=sys.stderr, flush=True)
        kern = None   # the ahead-of-time core if there is one, else numba's (Firmware.kern)
        # the sensors' noise: as told (--noise/--ideal), else the scenario's sitl.noise
        noisy = scn.sitl.noise if noise is None else bool(noise)
        with sigs.deferred():   # compiled kernels inside (record.StopSignals)
            core = VehicleCore(scn, i, kern, duration_s=duration_s, noise=noisy,
                               wait_gcs=wait_gcs, core_module=mod)
        fw = core.firmware
        info["core"] = fw.core_source
        if fw.core_module_refused:
            info["core_refused"] = fw.core_module_refused
            print(f"vehicle {i}: {fw.core_module_refused}", file=sys.stderr, flush=True)
        ap = core.autopilot
        timing = LoopTiming(fw.dt_nominal)
        rec = RecordWriter(rec_path, {k: v.shape[1:] for k, v in fw.log.items()})
        # written after the answer, not in the step (deferred), and at its own phase: the
        # SITL and the vehicles do not all write a chunk at the same step (record.first_chunk)
        chunk = chunk_samples(fw.dt_nominal * fw.log_every)
        fw.attach_sink(rec, chunk, first=first_chunk(chunk, i + 1, fw.n + 1), deferred=True)
        if params_file:
            refused = load_params(fw.params, params_file)
            info["params_file"] = {"path": str(params_file), "refused": refused}
        n = fw.n
        key_path = bus_key or (str(Path(scn.path).parent / scn.firmware.bus_key)
                               if scn.firmware.bus_key else None)
        if key_path is None:
            raise ConfigError(str(scn.path), "firmware.bus_key", "",
                              "no swarm key: pass --bus-key FILE or set firmware.bus_key "
                              "(`flightstack run` makes one per run)")
        key = read_key_file(key_path)
        info["bus_key"] = {"path": str(key_path), "fingerprint": key.fingerprint}
        if zenoh_config:
            cfg = config_from_file(zenoh_config)
        elif (bus_mode or scn.firmware.bus_mode) == "router":
            cfg = client_config(f"tcp/127.0.0.1:{scn.firmware.router_port}")
        else:
            cfg = loopback_peer_config(i, n, scn.firmware.bus_base_port)
        info["bus_mode"] = "file" if zenoh_config else (bus_mode or scn.firmware.bus_mode)
        needed = [j for j in range(n) if j != i]
        gcs = GcsLink(i, out / f"gcs_{i}.tlog", base_port=scn.firmware.gcs_base_port,
                      qgc_port=scn.firmware.gcs_stream_port or None, key=signing,
                      clock_path=out / f"vehicle_{i}.signing")
        gcs.sign_outgoing(ap.mav)
        if signing:
            print(f"gcs: MAVLink 2 signing on (key {signing.fingerprint}): unsigned or badly "
                  f"signed frames are dropped", flush=True)
        if rt_priority is not None:
            # before the bus opens: Zenoh's threads, started by this one, inherit the class
            info["sched"] = request_fifo(rt_priority)
            print(f"vehicle {i}: loop and bus scheduled {info['sched']}", flush=True)
        with Bus(i, cfg, needed, key=key, period_s=fw.dt_nominal * fw.pos_div) as bus, gcs:
            if not bus.wait_peers(peer_timeout_s):
                raise StopError(f"peers {needed} not reachable on the bus within "
                                f"{peer_timeout_s:g} s")
            info["ready_s"] = time.perf_counter() - info["t_start"]
            sock = _connect(hil_port, peer_timeout_s)
            try:
                sock.sendall(core.heartbeat())
                t_s = 0.0
                while True:
                    # a stop signal raises only in the two blocking waits (select, recv);
                    # everything that calls compiled kernels runs deferred (record.StopSignals)
                    if not select.select([sock], [], [], GCS_IDLE_S)[0]:
                        # the SITL is silent (waiting for another vehicle, or stalled): keep
                        # the ground-station link alive
                        with sigs.deferred():
                            serve_gcs(gcs, ap, t_s)
                            for b in ap.pack(ap.liveness(time.monotonic())):
                                gcs.send(b)
                        continue
                    data = sock.recv(65536)
                    t_arr = time.perf_counter()
                    if not data:
                        info["reason"] = "SITL closed the link"
                        break
                    with sigs.deferred():
                        for imu in core.feed(data):
                            t_s = imu.t_usec * 1e-6
                            serve_gcs(gcs, ap, t_s)
                            neigh = {}
                            if fw.is_position_step and fw.bus_seq > 0:
                                neigh = bus.wait_for(fw.bus_seq - 1, fw.bus_timeout_s)
                            res = core.step(imu, neigh)
                            if res.publish is not None:
                                bus.publish(res.publish)
                            sock.sendall(res.actuator_bytes)
                            t_done = time.perf_counter()
                            timing.add(t_arr, t_done)
                            fw.flush_if_due()
                            snap = core.snapshot(imu.t_usec, (t_done - t_arr) / fw.dt_nominal)
                            ap.watch(snap)
                            for b in ap.pack(ap.telemetry(snap, wall_s=time.monotonic())):
                                gcs.send(b)
            finally:
                # the record and the counters first, then the Zenoh session's close: what is
                # recorded never waits on (or dies in) the bus's teardown
                _hold_signals(sigs)
                sock.close()
                bus_stats = bus.stats()
                if rec is not None:
                    no_space = _save_record(core.firmware, rec, rec_path, out, info) or no_space
                    rec = None
                no_space = _write_info(out, info, core, gcs, bus_stats, timing, sigs,
                                       reason=_reason_in_flight()) or no_space
        info["ok"] = True
    except StopError as exc:
        info["reason"] = str(exc)
    except zenoh.ZError as exc:
        info["reason"] = f"cannot open the Zenoh bus ({info.get('bus_mode')}): {exc}"
    except (OSError, ValueError) as exc:
        no_space = is_no_space(exc) or no_space
        info["reason"] = f"{type(exc).__name__}: {exc}"
    finally:
        _hold_signals(sigs)
        if core is not None and rec is not None:
            no_space = _save_record(core.firmware, rec, rec_path, out, info) or no_space
        no_space = _write_info(out, info, core, gcs, bus_stats, timing, sigs) or no_space
        try:
            print(f"vehicle {i}: {info['reason'] or 'done'}", flush=True,
                  file=sys.stdout if info["ok"] else sys.stderr)
        except OSError:   # the log is on the full disk too
            pass
    if no_space:
        return EXIT_NO_SPACE
    return 0 if info["ok"] else 1
