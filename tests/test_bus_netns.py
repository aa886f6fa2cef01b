"""A real link cut between two network namespaces: stale detection and recovery on the bus.

Vehicle 1 runs in a child process in its own network namespace (``unshare -n``), joined to this
test's namespace by a veth pair (10.77.0.1 <-> 10.77.0.2); both publish one authenticated
state per 10 ms bus period. The link is cut with ``ip link set fsA down`` for 1 s, then brought
up. Vehicle 0 classifies its newest frame of vehicle 1 every period with the firmware's own rule
(`flightstack.firmware.link_state`): it must see "stale" within 3 bus periods of the last frame
before the cut (plus scheduling slack on a loaded machine) and "fresh" again after the link
returns, with no frame accepted out of order.

It creates interfaces, so it needs root and a private network namespace. In one already (the
namespace holds nothing but ``lo``, e.g. under ``unshare -n sh -c 'ip link set lo up && python -m
pytest tests/test_bus_netns.py'``) it runs there; otherwise, as root, it runs itself again in a
namespace of its own (``unshare -n``, bounded in time), so a plain ``pytest`` (CI, ``.ci/run``)
runs it too. Skipped, saying why, only without root or without ``unshare``/``ip``/``nsenter`` or
when the kernel refuses a new namespace.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from comms.bus import Bus
from comms.busconfig import config_from_file
from comms.busframe import NeighbourState
from comms.buskey import write_key_file
from flightstack.firmware import STALE_PERIODS, link_state

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
PERIOD_S = 0.01
PORT = 17590
A, B = "10.77.0.1", "10.77.0.2"


#: set in the environment of the test's own re-run inside ``unshare -n`` (no further re-run)
INNER_ENV = "FLIGHTSTACK_NETNS_INNER"
#: the re-run's bound (s): interpreter, Zenoh and the 8 s flight of frames, on a loaded machine
INNER_TIMEOUT_S = 180


def _why_not_root_netns() -> str:
    """'' if this process can make network namespaces and interfaces, else why not."""
    if os.geteuid() != 0:
        return "needs root (it creates a network namespace and a veth pair)"
    missing = [t for t in ("ip", "unshare", "nsenter") if shutil.which(t) is None]
    return f"needs {', '.join(missing)} (not found)" if missing else ""


def _private_netns() -> bool:
    """Root with the tools, in a namespace holding nothing but ``lo`` (and this test's veth)."""
    if _why_not_root_netns():
        return False
    out = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True, check=False)
    names = {ln.split(":")[1].strip().split("@")[0] for ln in out.stdout.splitlines() if ":" in ln}
    return names <= {"lo", "fsA"}


_CHILD = textwrap.dedent(
    """
    import sys, time
    from comms.bus import Bus
    from comms.busconfig import config_from_file
    from comms.buskey import read_key_file
    from comms.busframe import NeighbourState
    cfg, key, period = config_from_file(sys.argv[1]), read_key_file(sys.argv[2]), float(sys.argv[3])
    Z = (0.0, 0.0, 0.0)
    with Bus(1, cfg, [0], key=key, period_s=period) as bus:
        if not bus.wait_peers(20.0):
            sys.exit(3)
        t0 = time.monotonic()
        for k in range(3000):                  # bounded: 30 s at 10 ms
            bus.publish(NeighbourState(1, k, k * period, (float(k), 0.0, 0.0), Z, Z, Z, 1))
            if 0 not in bus.alive() and k > 50:
                break                          # vehicle 0 is gone: the test is over
            time.sleep(max(0.0, t0 + (k + 1) * period - time.monotonic()))
    """
)


def _json5(path: Path, listen: str, connect: str) -> Path:
    path.write_text(
        "{ mode: \"peer\", scouting: { multicast: { enabled: false }, delay: 0 },\n"
        f"  listen: {{ endpoints: [\"tcp/{listen}:{PORT}\"] }},\n"
        f"  connect: {{ endpoints: [\"tcp/{connect}:{PORT}\"], timeout_ms: -1,\n"
        "    exit_on_failure: false, retry: { period_init_ms: 100, period_max_ms: 500 } } }\n")
    return path


def _ip(*args: str, pid: int | None = None) -> None:
    cmd = (["nsenter", "-t", str(pid), "-n"] if pid else []) + ["ip", *args]
    subprocess.run(cmd, check=True, capture_output=True, timeout=10)


def test_link_cut_is_detected_within_3_periods_and_recovers(tmp_path, capsys):
    """GIVEN vehicles 0 and 1 in two namespaces over a veth pair, 10 ms bus period
    WHEN the link is down for 1 s THEN no frame arrives while it is down, vehicle 0's newest
    frame of 1 turns stale 3-4 periods after the last one (+ the sampling loop's longest pause:
    a loaded 2-core machine deschedules it), and fresh again once the link is back (within
    5 s); accepted seqs only ever increase, nothing is dropped as forged or out of window.
    Outside a private namespace (as root) the same test runs again inside a new one."""
    if _private_netns():
        _link_cut(tmp_path, capsys)
        return
    if os.environ.get(INNER_ENV):
        pytest.fail("the re-run inside `unshare -n` does not see a private network namespace")
    why = _why_not_root_netns()
    if why:
        pytest.skip(why)
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True,
                           timeout=10, check=False)
    if probe.returncode != 0:
        pytest.skip(f"the kernel refuses a new network namespace: {probe.stderr.strip()}")
    node = f"{Path(__file__).resolve()}::test_link_cut_is_detected_within_3_periods_and_recovers"
    script = 'ip link set lo up && exec "$0" -m pytest -q -s -p no:cacheprovider "$1"'
    env = dict(os.environ, **{INNER_ENV: "1"},
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    # a new session: on the timeout the whole re-run (pytest and its child) is killed by group
    res = subprocess.Popen(["unshare", "-n", "sh", "-c", script, sys.executable, node],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                           cwd=REPO, start_new_session=True)
    try:
        out, _ = res.communicate(timeout=INNER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(res.pid, signal.SIGKILL)
        out, _ = res.communicate()
        pytest.fail(f"the re-run in a private namespace took over {INNER_TIMEOUT_S} s:\n{out}")
    finally:
        if res.poll() is None:
            os.killpg(res.pid, signal.SIGKILL)
            res.wait()
    with capsys.disabled():
        print(f"\n(re-run in its own network namespace)\n{out}")
    assert res.returncode == 0, out
    assert " passed" in out and "skipped" not in out, out


def _link_cut(tmp_path: Path, capsys) -> None:
    """The test's body, in a private network namespace."""
    key_file = tmp_path / "bus.key"
    key = write_key_file(key_file)
    cfg_b = _json5(tmp_path / "b.json5", B, A)
    cfg_a = _json5(tmp_path / "a.json5", A, B)
    child_py = tmp_path / "child.py"
    child_py.write_text("import sys\nsys.stdin.readline()\n" + _CHILD)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen(["unshare", "-n", sys.executable, str(child_py), str(cfg_b),
                              str(key_file), str(PERIOD_S)],
                             stdin=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=REPO)
    samples: list[tuple[float, int]] = []   # (wall time, newest accepted seq of vehicle 1)
    cut_at = back_at = None
    try:
        # unshare has made the namespace once /proc/<pid>/ns/net differs from ours
        own = os.readlink("/proc/self/ns/net")
        deadline = time.monotonic() + 10.0
        while os.readlink(f"/proc/{child.pid}/ns/net") == own:
            assert time.monotonic() < deadline, "the child namespace did not appear"
            time.sleep(0.01)
        _ip("link", "add", "fsA", "type", "veth", "peer", "name", "fsB", "netns", str(child.pid))
        _ip("addr", "add", f"{A}/24", "dev", "fsA")
        _ip("link", "set", "fsA", "up")
        _ip("link", "set", "lo", "up", pid=child.pid)
        _ip("addr", "add", f"{B}/24", "dev", "fsB", pid=child.pid)
        _ip("link", "set", "fsB", "up", pid=child.pid)
        child.stdin.write(b"go\n")
        child.stdin.flush()
        z = (0.0, 0.0, 0.0)
        with Bus(0, config_from_file(cfg_a), [1], key=key, period_s=PERIOD_S) as bus:
            assert bus.wait_peers(20.0)
            t0 = time.monotonic()
            for k in range(800):                   # bounded: 8 s at 10 ms
                if child.poll() is not None:
                    break
                bus.publish(NeighbourState(0, k, k * PERIOD_S, z, z, z, z, 1))
                newest = bus.latest().get(1)
                now = time.monotonic()
                if newest is not None:
                    samples.append((now, newest.seq))
                if k == 100:
                    _ip("link", "set", "fsA", "down")
                    cut_at = time.monotonic()
                elif k == 200:
                    _ip("link", "set", "fsA", "up")
                    back_at = time.monotonic()
                time.sleep(max(0.0, t0 + (k + 1) * PERIOD_S - time.monotonic()))
            stats = bus.stats()
    finally:
        if child.poll() is None:
            try:
                child.wait(5.0)
            except subprocess.TimeoutExpired:
                os.kill(child.pid, signal.SIGKILL)
                child.wait(5.0)
        # the veth pair (its far end dies with the child's namespace, this end with it; delete
        # it anyway, so a namespace running more tests is left as it was)
        subprocess.run(["ip", "link", "del", "fsA"], capture_output=True, timeout=10,
                       check=False)
    assert cut_at is not None and back_at is not None, child.stderr.read().decode()
    # The firmware's rule on ages in bus periods. Vehicle 1 runs its own clock, one frame per
    # period, so the age of the newest frame at time t is the periods since that frame was first
    # seen, + 1 (the lockstep normal).
    first_seen: dict[int, float] = {}
    for t, seq in samples:
        first_seen.setdefault(seq, t)
    states = [(t, link_state(int((t - first_seen[seq]) / PERIOD_S) + 1, PERIOD_S), seq)
              for t, seq in samples]
    # the last frame that arrived before the link came back (none arrives while it is down)
    last_before = max(t for t in first_seen.values() if t < back_at)
    assert cut_at - 0.5 < last_before <= cut_at + 0.5
    assert not [t for t in first_seen.values() if cut_at + 0.1 < t < back_at]
    first_stale = next(t for t, st, _ in states if t > last_before and st != "fresh")
    detect_periods = (first_stale - last_before) / PERIOD_S
    # this loop samples once per period when the machine lets it: its longest pause between
    # two samples in the detection window bounds how late it can notice
    times = [t for t, _ in samples if last_before <= t <= first_stale]
    pause = max((b - a for a, b in zip(times, times[1:], strict=False)), default=0.0)
    seq_at_cut = max(seq for t, seq in samples if t <= cut_at)
    fresh_again = next((t for t, st, seq in states
                        if t > back_at and st == "fresh" and seq > seq_at_cut + 50), None)
    with capsys.disabled():
        print(f"\nlink cut 1 s: stale {detect_periods:.1f} periods after the last frame before "
              f"the cut (longest pause of the sampling loop {pause / PERIOD_S:.1f}); fresh again "
              f"{'never' if fresh_again is None else f'{fresh_again - back_at:.2f} s'} after "
              f"the link came back; bus {stats}")
    assert detect_periods <= STALE_PERIODS + 1 + pause / PERIOD_S + 1
    assert any(st == "stale" for t, st, _ in states if cut_at < t < back_at)
    assert fresh_again is not None and fresh_again - back_at < 5.0
    seqs = [seq for _, seq in samples]
    assert seqs == sorted(seqs)
    assert stats["auth_failed"] == stats["malformed"] == stats["seq_jump"] == 0
