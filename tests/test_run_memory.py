"""``flightstack run``'s up-front memory check (flightstack.run.memory_need_mb): the flight's
processes, and the report step that grows with vehicles x logged samples (docs/reliability.md)."""

from __future__ import annotations

import pytest

from flightstack import run
from flightstack.errors import ConfigError


def test_need_is_the_flight_or_the_report_step_whichever_is_larger():
    """GIVEN the measured per-process figures WHEN the need is computed THEN a short flight needs
    the SITL, N vehicles and run; a long one the run parent's base plus its report step, growing
    with N x samples; both monotone in N."""
    short = run.memory_need_mb(4, 9002)
    assert short == pytest.approx(run.RUN_RSS_MB + run.SITL_RSS_MB + 4 * run.VEHICLE_RSS_MB)
    hour = 360_002
    long = run.memory_need_mb(4, hour)
    assert long == pytest.approx(run.RUN_RSS_MB + 4 * hour * run.REPORT_MB_PER_VEHICLE_SAMPLE)
    assert long > short
    assert all(run.memory_need_mb(n + 1, s) > run.memory_need_mb(n, s)
               for n in range(1, 40) for s in (100, hour))


def test_a_swarm_or_flight_that_does_not_fit_is_refused_with_what_fits(paper_scenario,
                                                                      monkeypatch):
    """GIVEN 3 GB available WHEN 4 vehicles fly 90 s THEN it passes; WHEN they fly 10 hours
    (the report step alone would need ~27 GB) or 64 vehicles fly 90 s THEN it is refused naming
    the need, the measurement and how many vehicles fit for that duration."""
    monkeypatch.setattr(run, "_mem_available_mb", lambda: 3072.0)
    run._check_memory(paper_scenario, 4, 90.0)
    with pytest.raises(ConfigError, match=r"4 vehicles for 36000 s need about 2[0-9]\.\d GB"):
        run._check_memory(paper_scenario, 4, 36000.0)
    with pytest.raises(ConfigError) as e:
        run._check_memory(paper_scenario, 64, 90.0)
    most = max(n for n in range(1, 64) if run.memory_need_mb(n, 9002) <= 3072.0)
    assert f"holds about {most} for 90 s" in str(e.value) and "measured" in str(e.value)
    monkeypatch.setattr(run, "_mem_available_mb", lambda: None)   # no /proc/meminfo: no check
    run._check_memory(paper_scenario, 64, 90.0)
