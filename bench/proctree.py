"""A command and its process tree, sampled from ``/proc`` until it exits (bench helper).

Used by bench/run_memory.py and bench/perf.py. Linux only. What is read, and why:

- the tree: ``/proc/<pid>/task/<pid>/children`` from the command's PID down (``flightstack
  run`` starts the SITL and the vehicles as its own children, so they are the command's
  grandchildren: ``os.wait4`` cannot give their figures one by one);
- CPU: ``utime + stime`` of ``/proc/<pid>/stat`` (all threads of the process, also the ones
  that ended), in clock ticks;
- context switches: ``voluntary_ctxt_switches + nonvoluntary_ctxt_switches`` of
  ``/proc/<pid>/task/<tid>/status`` summed over the live threads (the process's own
  ``status`` counts its main thread only; Zenoh's threads switch too);
- memory: ``VmHWM`` (the kernel's peak resident set) and ``VmRSS`` of ``/proc/<pid>/status``.

Each figure is the last sample before the process vanished, so what a process does in its last
``interval`` seconds (writing its record, exiting) can be missing from its CPU and switch counts.
The command itself is reaped with ``os.wait4``: its ``rusage`` (itself and every descendant it
waited for, all threads: exact totals) is kept beside the samples so the two can be compared.
"""

from __future__ import annotations

import dataclasses
import os
import resource
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")
#: Seconds between samples of the tree.
INTERVAL_S = 0.1


def children(root: int) -> list[int]:
    """Every descendant PID of ``root`` (its children's children too), parents first."""
    out, todo = [], [root]
    while todo:
        pid = todo.pop(0)
        try:
            kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        except OSError:
            continue
        out += [int(k) for k in kids]
        todo += [int(k) for k in kids]
    return out


def kind(pid: int) -> str | None:
    """``"vehicle"``, ``"sitl"``, ``"router"``, ``"run"``, ``"sim"``, ... for a ``python -m
    flightstack CMD`` process (CMD, its subcommand), else None."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    for j, a in enumerate(argv[:-1]):
        if a == b"flightstack" and j > 0 and argv[j - 1] == b"-m":
            return argv[j + 1].decode()
    return None


def vehicle_id(pid: int) -> int | None:
    """The ``--id`` of a ``flightstack vehicle`` process, else None."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    if b"--id" in argv:
        j = argv.index(b"--id")
        return int(argv[j + 1]) if j + 1 < len(argv) else None
    return None


def _status_kb(text: str, key: str) -> int | None:
    for line in text.splitlines():
        if line.startswith(key):
            return int(line.split()[1])
    return None


def rss_kb(pid: int) -> int | None:
    """``VmRSS`` of ``pid`` in kB, or None (gone)."""
    try:
        return _status_kb(Path(f"/proc/{pid}/status").read_text(), "VmRSS:")
    except OSError:
        return None


def cpu_s(pid: int) -> float | None:
    """user + system CPU seconds of ``pid`` (all its threads), or None (gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()   # after "pid (comm) "
    return (int(fields[11]) + int(fields[12])) / CLK_TCK   # utime, stime (fields 14, 15)


def ctx_switches(pid: int) -> int | None:
    """Voluntary + involuntary context switches summed over the live threads of ``pid``."""
    total, seen = 0, False
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for tid in tids:
        try:
            text = Path(f"/proc/{pid}/task/{tid}/status").read_text()
        except OSError:
            continue
        v = _status_kb(text, "voluntary_ctxt_switches:")
        nv = _status_kb(text, "nonvoluntary_ctxt_switches:")
        if v is not None and nv is not None:
            total += v + nv
            seen = True
    return total if seen else None


@dataclasses.dataclass
class Proc:
    """The last sample of one process of the tree."""

    pid: int
    kind: str | None
    vehicle: int | None = None
    cpu_s: float = 0.0
    ctx: int = 0
    threads: int = 0
    hwm_kb: int = 0       # VmHWM (kernel peak), last seen
    rss_peak_kb: int = 0  # largest VmRSS sampled
    first_seen_s: float = 0.0
    last_seen_s: float = 0.0


@dataclasses.dataclass
class TreeRun:
    """A command run to its end with its tree sampled: exit code, wall time, samples, rusage."""

    returncode: int
    wall_s: float
    procs: dict[int, Proc]
    rusage: resource.struct_rusage
    stderr: str
    marks: dict[str, float]   # name -> seconds after the start (see ``watch``)
    sampler_cpu_s: float      # CPU this process spent sampling

    def of_kind(self, k: str) -> list[Proc]:
        return sorted((p for p in self.procs.values() if p.kind == k),
                      key=lambda p: (p.vehicle if p.vehicle is not None else -1, p.pid))


def _sample(pid: int, procs: dict[int, Proc], t: float) -> None:
    p = procs.get(pid)
    if p is None:
        p = procs[pid] = Proc(pid, None, first_seen_s=t)
    # read at every sample: a child seen between its fork and its exec shows its parent's argv
    k = kind(pid)
    if k is not None:
        p.kind = k
        p.vehicle = vehicle_id(pid) if k == "vehicle" else None
    c = cpu_s(pid)
    if c is None:
        return
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return
    if "State:\tZ" in status:   # a zombie: its figures are final but its tasks are gone
        p.cpu_s = max(p.cpu_s, c)
        return
    p.cpu_s = c
    x = ctx_switches(pid)
    if x is not None:
        p.ctx = x
    p.threads = _status_kb(status, "Threads:") or p.threads
    p.hwm_kb = _status_kb(status, "VmHWM:") or p.hwm_kb
    p.rss_peak_kb = max(p.rss_peak_kb, _status_kb(status, "VmRSS:") or 0)
    p.last_seen_s = t


def run_tree(cmd: list[str], *, env: dict | None = None, cwd: str | Path | None = None,
             interval_s: float = INTERVAL_S, timeout_s: float = 3600.0,
             watch: dict[str, Path] | None = None,
             on_sample: Callable[[float], None] | None = None) -> TreeRun:
    """Run ``cmd`` (stdout discarded, stderr kept), sampling its tree every ``interval_s``.

    ``watch``: name -> file; ``marks[name]`` is when that file was first seen (its mtime, as
    seconds after the start), e.g. the SITL's ``status.json``, written after its first step.
    ``on_sample(t)``: called after each sample (t: seconds after the start).
    Kills the process group (the command runs in a new session) after ``timeout_s``.
    """
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    with tempfile.TemporaryFile() as err:
        t_start_wall = time.time()
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err,
                             start_new_session=True)
        procs: dict[int, Proc] = {}
        marks: dict[str, float] = {}
        done = None   # (status, rusage) once reaped
        try:
            while done is None:
                t = time.perf_counter() - t0
                for pid in [p.pid, *children(p.pid)]:
                    _sample(pid, procs, t)
                for name, f in (watch or {}).items():
                    if name not in marks:
                        try:
                            marks[name] = f.stat().st_mtime - t_start_wall
                        except OSError:
                            pass
                if on_sample is not None:
                    on_sample(t)
                pid, status, ru = os.wait4(p.pid, os.WNOHANG)
                if pid == p.pid:
                    done = (status, ru)
                    break
                if t > timeout_s:
                    os.killpg(p.pid, 9)
                time.sleep(interval_s)
        finally:
            if done is None:   # interrupted: stop the whole tree (its own session)
                os.killpg(p.pid, 9)
                _, status, ru = os.wait4(p.pid, 0)
                done = (status, ru)
        status, ru = done
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read().decode(errors="replace")
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    spent = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    return TreeRun(p.returncode, wall, procs, ru, text, marks, spent)
