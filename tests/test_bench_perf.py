"""bench/perf.py's pieces on real commands: the generated N-vehicle scenarios, and what it reads
of one short real ``flightstack run`` and ``flightstack sim`` (process tree from /proc, wait4
totals, metrics.json, status.json). Not a timing test: no figure is compared with a threshold
of speed; the assertions are what must hold of any correct reading.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from flights import paper_on_ports

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

import perf  # noqa: E402
from proctree import children, cpu_s, ctx_switches, kind  # noqa: E402

from flightstack.scenario import load_scenario  # noqa: E402

HIL_PORT = 24560
BUS_PORT = 27460
GCS_PORT = 28670
FLIGHT_S = 0.4


@pytest.mark.parametrize("n", [8, 16, 64])
def test_generated_scenarios_load_with_n_vehicles(tmp_path, n):
    path = perf.make_scenario(n, tmp_path)
    scn = load_scenario(path)
    assert len(scn.vehicles.mass_kg) == n
    adj = [list(r) for r in scn.topology.adjacency]
    # the ring: i hears i - 1 only; UAV 0 hears the leader
    assert all(adj[i][j] == (1 if j == (i - 1) % n else 0) for i in range(n) for j in range(n))
    assert list(scn.topology.leader) == [1] + [0] * (n - 1)


def test_paper_is_the_n4_scenario(tmp_path):
    assert perf.make_scenario(4, tmp_path) == REPO / "scenarios" / "paper.toml"


def test_proc_readers_on_this_process():
    import os

    me = os.getpid()
    assert cpu_s(me) > 0
    assert ctx_switches(me) > 0
    assert kind(me) is None   # pytest, not `python -m flightstack`
    assert me not in children(me)


@pytest.mark.slow
def test_sim_row(tmp_path):
    env = dict(__import__("os").environ, PYTHONPATH=str(REPO))
    r = perf.fly("sim", REPO / "scenarios" / "paper.toml", 4, FLIGHT_S, tmp_path, env)
    assert r["ok"], r.get("error")
    assert r["steps"] == round(FLIGHT_S / 0.002)
    (sim,) = [r["procs"]["sim"]["cpu_s"]]
    assert len(sim) == 1 and sim[0] > 0
    # sampled before the exit: never more than the exact total wait4 gives
    assert r["sampled_cpu_s"] <= r["rusage"]["cpu_s"] + 0.02
    assert r["rtf"] > 0 and r["rtf_steady"] == r["rtf"]


@pytest.mark.slow
@pytest.mark.mavlink
@pytest.mark.zenoh
def test_run_row(tmp_path):
    scn = paper_on_ports(tmp_path, REPO, HIL_PORT, BUS_PORT, GCS_PORT)
    env = dict(__import__("os").environ, PYTHONPATH=str(REPO))
    r = perf.fly("run", scn, 4, FLIGHT_S, tmp_path, env)
    assert r["ok"], r.get("error")
    pk = r["procs"]
    assert pk["run"]["count"] == 1 and pk["sitl"]["count"] == 1 and pk["vehicle"]["count"] == 4
    for k in ("run", "sitl", "vehicle"):
        assert all(c > 0 for c in pk[k]["cpu_s"]), k
        assert all(x > 0 for x in pk[k]["ctx_per_step"]), k
        assert all(m > 50 for m in pk[k]["hwm_mb"]), k   # a Python with numpy at least
    # every vehicle waits for the SITL each step (lockstep): at least one switch per step
    assert min(pk["vehicle"]["ctx_per_step"]) >= 1.0
    assert r["sampled_cpu_s"] <= r["rusage"]["cpu_s"] + 0.02 * 6
    assert len(r["overrun"]) == 4 and len(r["jitter_p99_us"]) == 4
    assert 0 < r["first_step_s"] < r["command_wall_s"]
    assert r["rtf"] > 0 and r["rtf_steady"] > 0
    lines = perf.resource_table([r])
    assert len(lines) == 3 and "| `run` | 4 |" in lines[2]
    table = perf.speed_table([r], [4])
    assert any(line.startswith("| `run` | ") and f"{r['rtf_steady']:.3g}" in line
               for line in table)
