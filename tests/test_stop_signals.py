"""The stop-signal discipline of the child processes (flightstack.record.StopSignals).

A signal handler that raises while numba's dispatcher unboxes a compiled kernel's arguments or
boxes its result corrupts the call (SystemError "returned a result with an exception set", or a
SIGSEGV: the vehicle crash seen in the kill -9 and double-SIGINT tests, docs/reliability.md).
The children therefore run compiled code inside ``StopSignals.deferred()``.
"""

from __future__ import annotations

import os
import signal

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

