"""`flightstack router`: a Zenoh router in a Python process (no `zenohd` binary is needed).

Vehicles opened with `comms.busconfig.client_config(endpoint)` (or a json5 file in client mode) meet
through it; it is how a swarm spans machines (docs/interfaces.md, "## Zenoh bus").
"""

from __future__ import annotations

import signal
import threading

import zenoh

from comms.busconfig import router_config

#: How often the blocking loop re-checks its stop conditions [s] (bounds the reaction time to a
#: stop_event set from another thread; signals set the event directly).
_POLL_S = 0.2


def run_router(listen_endpoint: str = "tcp/127.0.0.1:7447", stop_event=None) -> None:
    """Open a router-mode session on ``listen_endpoint`` and block until stopped.

    Stops when ``stop_event`` (a `threading.Event`) is set or, when called from the main thread,
    on SIGINT or SIGTERM (previous handlers are restored on return). Multicast scouting is off;
    an endpoint that cannot be bound raises `zenoh.ZError`.
    """
    stop = stop_event if stop_event is not None else threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda _sig, _frame: stop.set())
    try:
        with zenoh.open(router_config(listen_endpoint)):
            while not stop.wait(_POLL_S):
                pass
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
