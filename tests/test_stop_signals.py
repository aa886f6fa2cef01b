"""The stop-signal discipline of the child processes (flightstack.record.StopSignals).

A signal handler that raises while numba's dispatcher unboxes a compiled kernel's arguments or
boxes its result corrupts the call (SystemError "returned a result with an exception set", or a
SIGSEGV: the vehicle crash seen in the kill -9 and double-SIGINT tests, docs/reliability.md).
The children therefore run compiled code inside ``StopSignals.deferred()``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from flightstack.record import StopError, StopSignals


def test_deferred_holds_a_signal_and_raises_it_on_leaving():
    """GIVEN StopSignals installed WHEN SIGINT arrives inside (nested) deferred blocks
    THEN nothing raises inside; StopError('SIGINT') raises on leaving the outermost block,
    once; a later signal only counts."""
    sigs = StopSignals().install()
    try:
        with pytest.raises(StopError, match="SIGINT"):
            with sigs.deferred():
                with sigs.deferred():
                    os.kill(os.getpid(), signal.SIGINT)
                    for _ in range(1000):   # the handler runs here: it must not raise
                        pass
                inner_done = True
            assert False, "not reached"   # noqa: B011 - StopError raises at the block's end
        assert inner_done
        os.kill(os.getpid(), signal.SIGTERM)   # after the first raise: counted only
        assert sigs.received == ["SIGINT", "SIGTERM"]
    finally:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(s, signal.default_int_handler if s == signal.SIGINT
                          else signal.SIG_DFL)



DROPPED_CHILD = r"""
import ctypes, os, signal, sys, time
from numba.core.compiler_lock import global_compiler_lock
from flightstack.record import CommandSignals

sigs = CommandSignals().install()

def callback():
    # what llvmlite's object-cache callback is to numba: Python called from C, where ctypes
    # prints and drops an exception
    os.kill(os.getpid(), signal.SIGTERM)
    t = time.monotonic()
    while time.monotonic() - t < 0.2:
        pass

t0 = time.monotonic()
try:
    with global_compiler_lock:          # "numba is compiling"
        ctypes.CFUNCTYPE(None)(callback)()
        print("dropped", flush=True)
        while time.monotonic() - t0 < 20.0:   # the rest of a long compile
            time.sleep(0.01)
    print("not stopped", flush=True)
except KeyboardInterrupt:
    print(f"stopped {time.monotonic() - t0:.2f}", flush=True)
print("received", sigs.received, flush=True)
"""


def test_a_stop_dropped_inside_a_compile_callback_is_delivered_again():
    """GIVEN a SIGTERM whose KeyboardInterrupt lands in a Python callback called from C while
    numba's compiler lock is held (ctypes prints and drops it; seen in CI: a cold-compile SIGTERM
    took 43 s) THEN CommandSignals delivers it again while the compile goes on: the command
    stops within a few `REDELIVER_S`, the signal recorded once, and no traceback is printed."""
    from flightstack.record import REDELIVER_S

    out = subprocess.run([sys.executable, "-c", DROPPED_CHILD], capture_output=True, text=True,
                         timeout=60)
    lines = out.stdout.split("\n")
    assert lines[0] == "dropped", out.stdout + out.stderr
    # the first raise was dropped ("dropped" printed after the callback), and not said:
    # ctypes' "Exception ignored ... Traceback" goes nowhere (the command says one line)
    assert "Traceback" not in out.stderr and "Exception ignored" not in out.stderr, out.stderr
    assert lines[1].startswith("stopped "), out.stdout + out.stderr
    assert float(lines[1].split()[1]) < 0.2 + 4 * REDELIVER_S
    assert lines[2] == f"received [{int(signal.SIGTERM)}]"
