"""`record.request_fifo`: the realtime loops' scheduling class, in child processes (pytest's
own threads keep theirs): set for the calling thread, inherited or not by the threads it
starts later, refused without the privilege, out-of-range priorities refused outright."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from flightstack.record import request_fifo

CHILD = r"""
import json, os, resource, sys, threading
from flightstack.record import request_fifo
inherit = sys.argv[1] == "1"
if sys.argv[2] == "nobody":
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    os.setgroups([]); os.setgid(65534); os.setuid(65534)
said = request_fifo(7, inherit=inherit)
policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
seen = []
t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
t.start(); t.join()
print(json.dumps({"said": said, "policy": policy, "prio": os.sched_getparam(0).sched_priority,
                  "thread_policy": seen[0]}))
"""


def _child(inherit: bool, user: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, "1" if inherit else "0", user],
                         capture_output=True, text=True, timeout=60, check=True)
    return json.loads(out.stdout)


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs CAP_SYS_NICE")


@needs_root
@pytest.mark.parametrize("inherit", [True, False])
def test_fifo_for_the_calling_thread_and_as_asked_for_its_later_threads(inherit):
    r = _child(inherit, "root")
    assert r["said"] == "SCHED_FIFO 7"
    assert r["policy"] == os.SCHED_FIFO and r["prio"] == 7
    assert r["thread_policy"] == (os.SCHED_FIFO if inherit else os.SCHED_OTHER)


@needs_root
def test_refused_without_the_privilege_and_said_why():
    r = _child(True, "nobody")
    assert r["said"].startswith("normal (refused: ")
    assert r["policy"] == os.SCHED_OTHER and r["thread_policy"] == os.SCHED_OTHER


@pytest.mark.parametrize("bad", [0, 100, -1])
def test_priority_out_of_range_is_an_error(bad):
    with pytest.raises(ValueError, match="1..99"):
        request_fifo(bad)


def test_status_writer_writes_the_latest_figures_and_raises_its_failure(tmp_path):
    """The SITL's status.json thread (sitl.server.StatusWriter): the last figures handed
    over reach the file; a write that fails is raised by the next update (as the loop's own
    write was), not lost in the thread."""
    import time

    from sitl.server import STATUS_JSON, StatusWriter

    w = StatusWriter(tmp_path, 90.0, period_s=0.01)
    try:
        w.update(1.5, 0.75)
        deadline = time.monotonic() + 10.0
        while not (tmp_path / STATUS_JSON).is_file() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert json.loads((tmp_path / STATUS_JSON).read_text()) == {
            "t_s": 1.5, "duration_s": 90.0, "wall_s": 0.75}
    finally:
        w.close()
    gone = tmp_path / "gone"
    w = StatusWriter(gone, 90.0, period_s=0.01)
    try:
        w.update(0.1, 0.1)
        deadline = time.monotonic() + 10.0
        with pytest.raises(OSError):
            while time.monotonic() < deadline:
                w.update(0.2, 0.2)
                time.sleep(0.01)
    finally:
        w.close()
