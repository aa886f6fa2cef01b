"""``python -m flightstack``: the same as the ``flightstack`` console script.

A process ``flightstack run`` starts (``FLIGHTSTACK_PARENT_PID`` set) may be stopped while it
still imports numpy, numba and Zenoh: until :func:`flightstack.cli.main` installs the next
stop handling, a stop signal ends it at once with one log line and 128 + the signal's number
(nothing is open or recorded yet), not a KeyboardInterrupt traceback.
"""

import os
import signal
import sys


def _stopped_while_importing(signum, _frame) -> None:
    argv = sys.argv[1:]
    who = argv[0] if argv else "flightstack"
    if who == "vehicle" and "--id" in argv[:-1]:
        who = f"vehicle {argv[argv.index('--id') + 1]}"
    os.write(2, f"{who}: stopped by {signal.Signals(signum).name} while starting, before the "
                f"flight (nothing flown)\n".encode())
    os._exit(128 + signum)


if os.environ.get("FLIGHTSTACK_PARENT_PID"):
    for _sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(_sig, _stopped_while_importing)

from flightstack.cli import main  # noqa: E402 - after the handlers: this import takes seconds

raise SystemExit(main())
