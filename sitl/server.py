"""``flightstack sitl``: the SITL process serving PX4's simulator MAVLink API on TCP 4560+i.

One process for all vehicles. Vehicle i connects to 127.0.0.1:(hil_base_port + i) and sends a
HEARTBEAT; once every vehicle is there the SITL steps in **lockstep** (default): each step ends
with the step's messages to every vehicle and the next begins when every vehicle has answered
with HIL_ACTUATOR_CONTROLS for that ``time_usec``. ``--realtime`` also paces the steps to the
wall clock. The SITL owns simulated time; a vehicle that disconnects or does not answer within
``sitl.step_timeout_s`` ends the flight, and everything recorded so far is written
(``sitl_truth.npz``, ``sitl.json``) whatever the reason, SIGINT/SIGTERM included.
"""

from __future__ import annotations

import json
import os
import select
import socket
import sys
import threading
import time
from pathlib import Path

from flightstack.record import (
    EXIT_NO_SPACE,
    RecordWriter,
    StopError,
    StopSignals,
    chunk_samples,
    is_no_space,
    loaded_modules,
    record_to_npz,
    request_fifo,
    write_text_atomic,
)
from sitl.core import SitlCore

STATUS_JSON = "status.json"
TRUTH_NPZ = "sitl_truth.npz"
TRUTH_REC = "sitl_truth.rec"
SITL_JSON = "sitl.json"


def _write_status(out: Path, t_s: float, duration_s: float, wall_s: float) -> None:
    write_text_atomic(out / STATUS_JSON,
                      json.dumps({"t_s": t_s, "duration_s": duration_s, "wall_s": wall_s}))


class StatusWriter:
    """``status.json`` (`run`'s progress bar) written every ``period_s`` by a thread of its own.

    The step loop only hands over the figures (:meth:`update`): writing the file through a
    rename costs ~0.2 ms on ext4, which a realtime step cannot spare, and the thread starts
    after the loop's thread asked for SCHED_FIFO without inheritance, so it writes in the
    normal class, when a core is free. A write that fails (full disk) is raised by the next
    :meth:`update`, as the loop's own write did.
    """

    def __init__(self, out: Path, duration_s: float, period_s: float = 0.25) -> None:
        self._out, self._duration_s, self._period_s = out, duration_s, period_s
        self._latest: tuple[float, float] | None = None
        self._error: OSError | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sitl-status", daemon=True)
        self._thread.start()

    def update(self, t_s: float, wall_s: float) -> None:
        if self._error is not None:
            raise self._error
        self._latest = (t_s, wall_s)   # one assignment: the thread reads a whole tuple

    def _run(self) -> None:
        written = None
        while not self._stop.wait(self._period_s):
            latest = self._latest
            if latest is None or latest is written:
                continue
            try:
                _write_status(self._out, latest[0], self._duration_s, latest[1])
            except OSError as exc:
                self._error = exc
                return
            written = latest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def serve(scn, out_dir, *, duration_s: float | None = None, noise: bool | None = None,
          realtime: bool = False, connect_timeout_s: float = 180.0,
          ground: bool | None = None, rt_priority: int | None = None) -> int:
    """Run the SITL until the flight ends; return the exit status (0 ok, 1 failure).

    ``rt_priority``: step in ``SCHED_FIFO`` at this priority once every vehicle is connected
    (`record.request_fifo`; `run --realtime` asks it); refused, at normal priority, said so.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sigs = StopSignals().install()
    with sigs.deferred():   # builds the world with compiled kernels (record.StopSignals)
        core = SitlCore(scn, duration_s=duration_s, noise=noise, ground=ground)
    world = core.world
    try:
        rec = RecordWriter(out / TRUTH_REC, {k: v.shape[1:] for k, v in world.log.items()})
    except OSError as exc:
        print(f"sitl: cannot write the record in {out}: {exc}", file=sys.stderr, flush=True)
        return EXIT_NO_SPACE if is_no_space(exc) else 1
    # a full chunk is written while the vehicles compute, not before the step's messages
    # leave (deferred: flush_if_due below)
    world.attach_sink(rec, chunk_samples(world.info["dt_log_s"]), deferred=True)
    no_space = False
    n = core.n
    base = scn.firmware.hil_base_port
    timeout = scn.sitl.step_timeout_s
    listeners: list[socket.socket] = []
    conns: list[socket.socket] = []
    status: StatusWriter | None = None
    info: dict = {"ok": False, "reason": "", "n_vehicles": n, "realtime": realtime,
                  "noise": core.world.noise, "pid": os.getpid()}
    t_wall0 = time.perf_counter()
    try:
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", base + i))
            except OSError as exc:
                s.close()
                raise StopError(f"cannot listen on HIL TCP 127.0.0.1:{base + i} (vehicle {i}): "
                                f"{exc.strerror}") from None
            s.listen(1)
            listeners.append(s)
        print(f"sitl: listening on TCP 127.0.0.1:{base}..{base + n - 1}", flush=True)
        deadline = time.monotonic() + connect_timeout_s
        for i, s in enumerate(listeners):
            s.settimeout(max(0.1, deadline - time.monotonic()))
            try:
                c, _addr = s.accept()
            except TimeoutError:
                info["reason"] = f"vehicle {i} did not connect within {connect_timeout_s:g} s"
                raise StopError(info["reason"]) from None
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conns.append(c)
        for i, c in enumerate(conns):  # HEARTBEAT first, as PX4's simulator expects
            c.settimeout(max(0.1, deadline - time.monotonic()))
            while core.decoders[i].heartbeats == 0:
                data = c.recv(65536)
                if not data:
                    raise StopError(f"vehicle {i} closed its link before its HEARTBEAT")
                core.decoders[i].feed(data)
            # blocking from here on: sendall writes the whole step, and recv runs only on a
            # socket poll found readable (no per-step switch of the blocking mode: two
            # syscalls per vehicle and step)
            c.setblocking(True)
        if rt_priority is not None:
            info["sched"] = request_fifo(rt_priority, inherit=False)
            print(f"sitl: stepping {info['sched']}", flush=True)
        print(f"sitl: {n} vehicles connected, flying {core.world.info['duration_s']:g} s "
              f"({'realtime' if realtime else 'lockstep'})", flush=True)
        info["fly_start_wall_s"] = time.perf_counter() - t_wall0
        t_fly0 = time.perf_counter()
        status = StatusWriter(out, core.world.info["duration_s"])
        fds = [c.fileno() for c in conns]
        fd_to_i = {fd: i for i, fd in enumerate(fds)}
        # the sockets still to answer the step are registered (a poll object is built once:
        # select.select rebuilt its fd sets from a list of sockets at every call)
        poller = select.poll()
        # compiled kernels run deferred: a stop signal raises only in the blocking calls
        # (sendall, poll, recv, sleep; record.StopSignals)
        with sigs.deferred():
            outs = core.begin_step()
        while True:
            if realtime:
                # the step's messages are ready (built before the wait): they leave at its tick
                lag = core.world.t - (time.perf_counter() - t_fly0)
                if lag > 0:
                    time.sleep(lag)
            for i, c in enumerate(conns):
                try:
                    c.sendall(outs[i])
                except OSError as exc:
                    raise StopError(f"vehicle {i} link error at t = {core.world.t:.3f} s: "
                                     f"{exc}") from None
            # the SITL's own work while the vehicles compute the step: a full chunk of the
            # truth record, the figures of the status file (written by its thread)
            with sigs.deferred():
                world.flush_if_due()
            status.update(core.world.t, time.perf_counter() - t_fly0)
            pending = set(range(n))
            for fd in fds:
                poller.register(fd, select.POLLIN)
            # the first answer may wait for the vehicles to load their compiled kernels
            wait = connect_timeout_s if core.world.k == 0 else timeout
            while pending:
                # readable, or an error or hang-up (reported unasked): recv tells which
                ready = poller.poll(wait * 1000.0)
                if not ready:
                    raise StopError(f"vehicles {sorted(pending)} did not answer step "
                                     f"{core.world.k} within {wait:g} s")
                for fd, _event in ready:
                    i = fd_to_i[fd]
                    c = conns[i]
                    try:
                        data = c.recv(65536)
                    except OSError as exc:
                        raise StopError(f"vehicle {i} link error at t = {core.world.t:.3f} "
                                         f"s: {exc}") from None
                    if not data:
                        raise StopError(f"vehicle {i} disconnected at t = {core.world.t:.3f} s")
                    with sigs.deferred():
                        answered = core.take_actuators(i, data)
                    if answered:
                        pending.discard(i)
                        poller.unregister(fd)
            if core.done:
                info["ok"] = True
                info["reason"] = "completed"
                break
            with sigs.deferred():
                stepped = core.end_step()
            if not stepped:
                info["reason"] = f"non-finite state at t = {core.world.t:.3f} s"
                break
            with sigs.deferred():
                outs = core.begin_step()
    except StopError as exc:
        info["reason"] = info["reason"] or str(exc)
    except OSError as exc:
        if is_no_space(exc):
            no_space = True
            info["reason"] = f"cannot write the run folder at t = {world.t:.3f} s: {exc}"
        else:
            info["reason"] = f"link error: {exc}"
    except Exception as exc:  # a bug must still leave the record (reported, with traceback)
        import traceback

        traceback.print_exc()
        info["reason"] = f"internal error: {exc!r}"
    finally:
        # no signal interrupts what follows; the one signal that raises may land on this very
        # call (the loop ended on a closed link as the stop signal arrived): take it here
        try:
            sigs.begin_writing()
        except StopError:
            sigs.begin_writing()
        if status is not None:
            status.close()
        for c in conns + listeners:
            c.close()
        wall = time.perf_counter() - t_wall0
        info.update(t_end_s=world.t, steps=world.k, wall_s=wall,
                    fly_wall_s=wall - info.get("fly_start_wall_s", wall),
                    stale_answers=core.stale_answers,
                    bad_packets=[d.bad for d in core.decoders], inbound=core.counters(),
                    signals=sigs.received, modules=loaded_modules())
        try:
            world.flush_log()
            rec.close()
            info["samples"] = record_to_npz(out / TRUTH_REC, out / TRUTH_NPZ)
            write_text_atomic(out / SITL_JSON, json.dumps(info, indent=2) + "\n")
            _write_status(out, world.t, world.info["duration_s"], info["fly_wall_s"])
        except OSError as exc:
            no_space = no_space or is_no_space(exc)
            info["ok"] = False
            if str(exc) not in info["reason"]:
                info["reason"] += f"; record not converted: {exc}"
            info["reason"] += f" ({TRUTH_REC} kept)" if (out / TRUTH_REC).is_file() else ""
        try:
            print(f"sitl: {info['reason']} (t = {world.t:.3f} s)", flush=True,
                  file=sys.stdout if info["ok"] else sys.stderr)
        except OSError:   # the log is on the full disk too
            pass
    if no_space:
        return EXIT_NO_SPACE
    return 0 if info["ok"] else 1
