"""Incremental records of the processes of ``flightstack run``; signals and parent death.

A process of the run (the SITL, a vehicle) keeps only the last ``chunk`` telemetry samples in
memory and appends them to an append-only *record file* (``sitl_truth.rec``,
``vehicle_<i>.rec``) every ``chunk`` samples (at most 0.1 s of simulated time): one JSON header
line naming the fields and their per-sample shapes, then float64 rows (little-endian, C order,
fields concatenated in header order). A process killed at any instant (``kill -9`` included)
leaves a record complete up to its last flushed chunk; a trailing partial row is ignored on
reading. At a clean end the process converts its record into the ``.npz`` of the run folder
(written to a temporary name, then renamed) and removes the ``.rec``; ``flightstack run``
converts whatever ``.rec`` a killed process left.

Also here: the signal discipline of the child processes (:class:`StopSignals`), that of a
command calling compiled kernels in its own process (:class:`CommandSignals`: ``sim``, the
parent of ``run``) and :func:`die_with_parent` (Linux ``prctl(PR_SET_PDEATHSIG)``).
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import signal
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

RECORD_FORMAT = "flightstack-record/1"

#: Simulated time covered by one flushed chunk at most [s].
CHUNK_S = 0.1

#: Exit status of a child process that could not write its record (disk full, read-only).
EXIT_NO_SPACE = 28

#: Environment variable naming the PID of the ``flightstack run`` parent of a child process.
PARENT_ENV = "FLIGHTSTACK_PARENT_PID"


def chunk_samples(dt_log_s: float) -> int:
    """Samples per flushed chunk: as many as fit in :data:`CHUNK_S` of simulated time (>= 1)."""
    return max(1, int(CHUNK_S / dt_log_s + 1e-9))


def first_chunk(chunk: int, slot: int, slots: int) -> int:
    """The first chunk's size (samples) of the process in ``slot`` of ``slots`` processes
    that log in step with each other (a `run`: the SITL slot 0, vehicle i slot i + 1).

    ``chunk - slot * chunk // slots``, at least 1: the processes' chunk writes fall at
    ``slots`` different phases of the chunk period instead of all at the same step, where the
    processes of a realtime `run` woke together and stole each other's CPU (docs/performance.md).
    """
    if not 0 <= slot < slots:
        raise ValueError(f"slot {slot} not in 0..{slots - 1}")
    return max(1, chunk - slot * chunk // slots)


class RecordWriter:
    """Append-only record file; ``append(log, n)`` writes rows ``0..n-1`` of ``log``.

    Written unbuffered (each chunk reaches the file system in the call, none waits in a buffer
    to be written out of order later). A write that fails (ENOSPC, EROFS, ...) leaves the file
    holding whole rows only: a row torn by the failure is cut off (``ftruncate``), and the
    record takes no more rows (a gap would follow). The OSError, naming the file, is raised
    from that append and from every later one; the caller decides. :attr:`failed` keeps it.
    """

    def __init__(self, path: str | Path, shapes: Mapping[str, tuple[int, ...]]) -> None:
        self.path = Path(path)
        self.names = list(shapes)
        self.shapes = {k: tuple(int(d) for d in shapes[k]) for k in self.names}
        self.rows = 0
        self.failed: OSError | None = None
        self._row_bytes = 8 * sum(int(np.prod(s)) for s in self.shapes.values())
        header = {"format": RECORD_FORMAT,
                  "fields": [[k, list(self.shapes[k])] for k in self.names]}
        head = json.dumps(header).encode() + b"\n"
        self._head_bytes = len(head)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            self._write(head)
        except OSError as exc:
            os.close(self._fd)
            self._fd = -1
            self.path.unlink(missing_ok=True)   # no headless file
            raise self._named(exc) from None

    def _named(self, exc: OSError) -> OSError:
        return OSError(exc.errno, exc.strerror, str(self.path))

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def append(self, log: Mapping[str, np.ndarray], n: int) -> None:
        if self.failed is not None:
            raise self.failed
        if n <= 0:
            return
        block = np.concatenate([np.asarray(log[k][:n], dtype="<f8").reshape(n, -1)
                                for k in self.names], axis=1)
        try:
            self._write(np.ascontiguousarray(block).tobytes())
        except OSError as exc:
            self.failed = self._named(exc)
            self._cut_to_whole_rows()
            raise self.failed from None
        self.rows += n

    def _cut_to_whole_rows(self) -> None:
        """After a failed write: drop the torn row (keep every whole row that did get in)."""
        try:
            size = os.fstat(self._fd).st_size
            whole = (max(0, size - self._head_bytes) // self._row_bytes
                     if self._row_bytes else 0)
            os.ftruncate(self._fd, self._head_bytes + whole * self._row_bytes)
            self.rows = whole
        except OSError:   # the reader ignores a torn tail anyway
            pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``path`` through a temporary file renamed over it: a full disk leaves the previous
    version (or nothing), never an empty or cut file; the temporary file is removed."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_record(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a record file (complete rows only); ValueError if it is not one."""
    raw = Path(path).read_bytes()
    head, sep, body = raw.partition(b"\n")
    if not sep:
        raise ValueError(f"{path}: no record header (empty or truncated file)")
    try:
        header = json.loads(head)
    except ValueError as exc:
        raise ValueError(f"{path}: bad record header: {exc}") from None
    if not isinstance(header, dict) or header.get("format") != RECORD_FORMAT:
        raise ValueError(f"{path}: not a {RECORD_FORMAT} file")
    fields = [(str(k), tuple(int(d) for d in s)) for k, s in header["fields"]]
    width = sum(int(np.prod(s)) for _k, s in fields)
    n = len(body) // (8 * width) if width else 0
    mat = np.frombuffer(body[: n * 8 * width], dtype="<f8").reshape(n, width)
    out: dict[str, np.ndarray] = {}
    col = 0
    for k, s in fields:
        w = int(np.prod(s))
        out[k] = mat[:, col:col + w].reshape((n, *s)).astype(np.float64)
        col += w
    return out


def record_to_npz(rec: str | Path, npz: str | Path) -> int:
    """Convert a record file into ``npz`` and remove the record; returns the number of samples.

    The ``.npz`` is written to a temporary name, synced to the disk (a full disk can surface
    only at the sync) and checked to list every array before it is renamed into place; only then
    is the record removed. Any failure (OSError: ENOSPC ...) removes the temporary file and
    leaves the record as it was."""
    rec, npz = Path(rec), Path(npz)
    arrays = read_record(rec)
    tmp = npz.with_name(npz.name + ".tmp.npz")
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        with np.load(tmp) as z:
            if sorted(z.files) != sorted(arrays):
                raise OSError(errno.EIO, "incomplete after writing", str(tmp))
        os.replace(tmp, npz)
    except BaseException:
        tmp.unlink(missing_ok=True)   # no half-written file beside the intact record
        raise
    rec.unlink(missing_ok=True)
    return len(next(iter(arrays.values()))) if arrays else 0


def load_record(npz: str | Path) -> dict[str, np.ndarray] | None:
    """The arrays of ``X.npz``, or of ``X.rec`` (converted to ``X.npz`` first) when only the record
    survives; None when neither (or only an unreadable one) exists."""
    npz = Path(npz)
    rec = npz.with_suffix(".rec")
    if not npz.is_file() and rec.is_file():
        try:
            record_to_npz(rec, npz)
        except ValueError as exc:
            print(f"warning: {rec}: {exc}", file=sys.stderr)
            return None
        except OSError as exc:   # cannot write the .npz (a full disk): read the record as is
            print(f"warning: {rec}: not converted ({exc}); read as it is", file=sys.stderr)
            try:
                return read_record(rec)
            except (OSError, ValueError) as exc2:
                print(f"warning: {rec}: {exc2}", file=sys.stderr)
                return None
    if not npz.is_file():
        return None
    try:
        with np.load(npz) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        print(f"warning: {npz}: unreadable ({type(exc).__name__}: {exc})", file=sys.stderr)
        return None


#: Top-level packages whose modules in a child process :func:`loaded_modules` reports (the
#: children import matplotlib not at all, scipy and filterpy in part: flightstack.leanimports).
WATCHED_PACKAGES = ("scipy", "matplotlib", "filterpy", "numba", "llvmlite")

#: At most this many module names of a watched package are listed (the count is exact).
WATCHED_NAMES_MAX = 40


def loaded_modules() -> dict:
    """What this process has imported, for its ``.json``: the number of modules in
    ``sys.modules``; per :data:`WATCHED_PACKAGES` the number of its modules and their sorted
    names (the first :data:`WATCHED_NAMES_MAX`); the deferred packages whose ``__init__`` has
    not run (:func:`flightstack.leanimports.deferred_packages`)."""
    from flightstack.leanimports import deferred_packages

    names = [n for n, m in list(sys.modules.items()) if m is not None]
    out: dict = {"count": len(names)}
    for pkg in WATCHED_PACKAGES:
        mine = sorted(n for n in names if n.split(".")[0] == pkg)
        out[pkg] = len(mine)
        out[f"{pkg}_modules"] = mine[:WATCHED_NAMES_MAX]
    out["deferred"] = deferred_packages()
    return out


def is_no_space(exc: BaseException) -> bool:
    """True for the OSErrors of a full or read-only file system."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EROFS, errno.EDQUOT)


class StopError(Exception):
    """Raised (once) by :class:`StopSignals` to leave a process's main loop."""


class StopSignals:
    """SIGINT/SIGTERM/SIGHUP discipline of a child process.

    The first signal raises :class:`StopError` in the main thread (to break out of blocking
    socket calls) unless the record is being written or the process is inside
    :meth:`deferred`; every later signal, and any signal while ``writing`` is set, only counts.
    So a second Ctrl-C (the terminal's group SIGINT followed by the parent's) never interrupts
    the writing of the record.

    Why :meth:`deferred`: a signal handler that raises while numba's dispatcher is unboxing the
    arguments or boxing the result of a compiled kernel (it runs Python code there) leaves the
    dispatcher with an exception it does not expect: ``SystemError: CPUDispatcher(...) returned
    a result with an exception set``, or a SIGSEGV (docs/reliability.md). Compiled code
    therefore runs only inside ``with sigs.deferred():``, where a stop signal is held and
    raised on leaving it; only the blocking waits between steps are interruptible.
    """

    def __init__(self) -> None:
        self.received: list[str] = []
        self.writing = False
        self._raised = False
        self._defer = 0
        self._pending: str | None = None
        self._guard = _Deferral(self)

    def install(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, _frame) -> None:
        name = signal.Signals(signum).name
        self.received.append(name)
        if self._raised or self.writing:
            return
        if self._defer:
            if self._pending is None:
                self._pending = name
            return
        self._raised = True
        raise StopError(name)

    def deferred(self) -> _Deferral:
        """Context manager: no signal raises inside; a stop signal that arrived meanwhile
        raises :class:`StopError` on leaving (unless the record is being written)."""
        return self._guard

    def begin_writing(self) -> None:
        """From here on no signal raises (call first thing in the ``finally`` that writes)."""
        self.writing = True
        self._raised = True

    def _leave(self, clean: bool) -> None:
        """Leaving the outermost deferred block: raise the stop held there (if left cleanly)."""
        if self._pending is not None and clean:
            name, self._pending = self._pending, None
            if not (self._raised or self.writing):
                self._raised = True
                raise StopError(name)


class _Deferral:
    """The (reentrant) context manager of :meth:`StopSignals.deferred` and
    :meth:`CommandSignals.deferred`: counts the depth; leaving the outermost block calls the
    owner's ``_leave(clean)`` (``clean``: left without an exception), which raises a held stop."""

    def __init__(self, owner) -> None:
        self._owner = owner

    def __enter__(self) -> None:
        self._owner._defer += 1

    def __exit__(self, exc_type, _exc, _tb) -> bool:
        self._owner._defer -= 1
        if self._owner._defer == 0:
            self._owner._leave(exc_type is None)
        return False


def compiling_now() -> bool:
    """True while this thread holds numba's compiler lock: numba is compiling a kernel or loading
    it from its disk cache (Python code, not a compiled call). Imports nothing."""
    lock = sys.modules.get("numba.core.compiler_lock")
    return lock is not None and lock.global_compiler_lock.is_locked()


def compiler_lock_held_elsewhere() -> bool:
    """True while another thread than the calling one holds numba's compiler lock (the main
    thread compiling, asked from a watcher thread). False without numba. Imports nothing."""
    mod = sys.modules.get("numba.core.compiler_lock")
    lock = getattr(getattr(mod, "global_compiler_lock", None), "_lock", None)
    if lock is None:
        return False
    if not lock.acquire(blocking=False):
        return True
    lock.release()
    return False


#: A KeyboardInterrupt raised while numba compiles is delivered again this often until the
#: compile stops (`CommandSignals`), at most `REDELIVER_TRIES` times.
REDELIVER_S = 0.5
REDELIVER_TRIES = 60


#: Signals that stop a command (SIGINT: Ctrl-C; SIGTERM: kill, systemd; SIGHUP: the terminal).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class CommandSignals:
    """SIGINT/SIGTERM/SIGHUP of a command that calls compiled kernels in its own process
    (``sim``, ``sim --firmware``, the parent of ``run``).

    While ``raise_now`` is set, the first signal raises KeyboardInterrupt (a BaseException: it
    passes numba's ``except Exception`` untouched), except inside :meth:`deferred`, where it is
    held and raised on leaving the block (the reason: :class:`StopSignals`). Inside
    :meth:`deferred` it still raises at once while numba compiles or loads a kernel
    (:func:`compiling_now`), so a cold compile stops promptly. Every later signal, and every
    signal once ``raise_now`` is cleared, is only recorded (``received``, signal numbers).

    numba's compile calls back into Python from C (llvmlite's object cache): a KeyboardInterrupt
    raised inside such a callback is printed and dropped by ctypes, and the compile goes on (a
    SIGTERM at `compiling kernels: 3/` once took 43 s to stop a `sim`). So a raise during a
    compile is watched: while numba still compiles `REDELIVER_S` later, the interrupt is
    delivered again (``_thread.interrupt_main``, not recorded twice) until it lands.
    """

    def __init__(self) -> None:
        self.received: list[int] = []
        self.raise_now = True
        self._defer = 0
        self._held = False
        self._again = False
        self._previous: dict = {}
        self._previous_unraisable = None
        self._guard = _Deferral(self)

    def install(self) -> CommandSignals:
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handler)
        self._previous_unraisable = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        return self

    def restore(self) -> None:
        """Put back the handlers :meth:`install` replaced."""
        for sig, h in self._previous.items():
            signal.signal(sig, h)
        self._previous = {}
        if getattr(self, "_previous_unraisable", None) is not None:
            sys.unraisablehook = self._previous_unraisable
            self._previous_unraisable = None

    def _unraisable(self, unraisable) -> None:
        """A stop's KeyboardInterrupt dropped by ctypes (raised in a callback from C) is said
        by nothing: it is delivered again (:meth:`_watch_compile`), and the command says in
        one line what it stopped. Everything else goes to the hook this one replaced."""
        if (self.received and unraisable.exc_type is not None
                and issubclass(unraisable.exc_type, KeyboardInterrupt)):
            return
        (self._previous_unraisable or sys.__unraisablehook__)(unraisable)

    def _handler(self, signum, _frame) -> None:
        if self._again:   # the watcher's delivery of a raise numba's compile dropped
            self._again = False
            if compiling_now():   # else the first raise landed after all: nothing to add
                raise KeyboardInterrupt
            return
        self.received.append(signum)
        if not self.raise_now:
            return
        compiling = compiling_now()
        if self._defer and not compiling:
            self._held = True
            return
        self.raise_now = False
        if compiling:
            self._watch_compile(signum)
        raise KeyboardInterrupt

    def _watch_compile(self, signum: int) -> None:
        import _thread
        import threading
        import time

        def watch() -> None:
            for _ in range(REDELIVER_TRIES):
                time.sleep(REDELIVER_S)
                if not compiler_lock_held_elsewhere():
                    return   # the compile stopped: the interrupt landed
                self._again = True
                _thread.interrupt_main(signum)

        threading.Thread(target=watch, name="stop-watch", daemon=True).start()

    def deferred(self) -> _Deferral:
        """Context manager: a stop signal arriving inside is held (unless numba is compiling)
        and raises KeyboardInterrupt on leaving the outermost block (while ``raise_now``)."""
        return self._guard

    @property
    def first(self) -> int | None:
        """The number of the first signal received (None: none yet)."""
        return self.received[0] if self.received else None

    @property
    def first_name(self) -> str:
        """The name of the first signal received ('' when none)."""
        return signal.Signals(self.first).name if self.received else ""

    def _leave(self, clean: bool) -> None:
        """Leaving the outermost deferred block: raise the stop held there (while
        ``raise_now``, if left cleanly)."""
        if self._held:
            self._held = False
            if self.raise_now and clean:
                self.raise_now = False
                raise KeyboardInterrupt


        return False


def die_with_parent() -> None:
    """Ask the kernel to send SIGTERM to this process when its parent dies (Linux).

    Only when started by ``flightstack run`` (``FLIGHTSTACK_PARENT_PID`` in the environment);
    exits at once if that parent is already gone (it died before the request was made).
    """
    ppid = os.environ.get(PARENT_ENV)
    if not ppid or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != int(ppid):
        os._exit(1)


#: Highest SCHED_FIFO priority Linux accepts.
FIFO_PRIORITY_MAX = 99


def request_fifo(priority: int, *, inherit: bool = True) -> str:
    """Put the calling thread in Linux's ``SCHED_FIFO`` class at ``priority`` (1..99).

    What a fixed-rate flight loop asks of the kernel (PX4 on Linux schedules its tasks so):
    the thread runs as soon as it is woken, ahead of every normal thread, and is not
    time-sliced. Only the calling thread changes, and the threads it starts from then on
    (``inherit``): a vehicle asks before it opens its Zenoh session, whose threads carry the
    neighbours' states its loop waits for. ``inherit=False`` sets ``SCHED_RESET_ON_FORK``:
    threads and processes started later begin in the normal class.

    Returns what was set (``"SCHED_FIFO 50"``) or, when the kernel refuses (no
    ``CAP_SYS_NICE``, a container's limit, not Linux), why (``"normal (refused: ...)"``): the
    caller flies on either way and reports it.
    """
    if not 1 <= int(priority) <= FIFO_PRIORITY_MAX:
        raise ValueError(f"real-time priority {priority}: must be in 1..{FIFO_PRIORITY_MAX}")
    policy = getattr(os, "SCHED_FIFO", None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return "normal (refused: no SCHED_FIFO on this platform)"
    if not inherit:
        policy |= getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(int(priority)))
    except OSError as exc:
        return f"normal (refused: {exc.strerror or exc})"
    return f"SCHED_FIFO {int(priority)}"
