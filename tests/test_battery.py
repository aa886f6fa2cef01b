"""Tests of flightstack.battery: the seeded scenario generator, its files, the runner, the CLI."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from flightstack import battery as bat
from flightstack import cli
from flightstack.scenario import load_scenario

SEED = 1
COUNT = 60  # >= every dimension's number of values, so each block covers them all


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("battery")
    return out, bat.write_battery(out, COUNT, SEED)


def _eval(exprs, t):
    return bat._eval3(exprs, t)


def test_generator_is_seeded_and_independent_of_count(written):
    """GIVEN seed 1 WHEN scenario j is generated alone, or as part of a battery THEN it is the
    same; GIVEN seed 2 THEN the battery differs."""
    _, specs = written
    for j in (0, 7, COUNT - 1):
        alone = bat.generate_spec(SEED, j)
        assert json.dumps(alone, sort_keys=True) == json.dumps(
            {k: v for k, v in specs[j].items() if k not in ("file", "obstacles_written")},
            sort_keys=True)
    other = [bat.generate_spec(2, j) for j in range(5)]
    assert any(o["offsets_m"] != s["offsets_m"] for o, s in zip(other, specs, strict=False))


def test_every_dimension_value_is_covered(written):
    """GIVEN 60 scenarios WHEN their dimensions are counted THEN every N from 2 to 16, graph,
    shape, leader motion, obstacle kind, start and disturbance occurs."""
    _, specs = written
    for key, values in (("n", bat.N_VALUES), ("graph", bat.GRAPHS), ("shape", bat.SHAPES),
                        ("leader", bat.LEADERS), ("obstacle", bat.OBSTACLES),
                        ("start", bat.STARTS), ("disturbance", bat.DISTURBANCES)):
        assert {s[key] for s in specs} == set(values), key
    assert any(s["leads"] > 1 for s in specs) and any(s["leads"] == 1 for s in specs)


def test_written_files_load_and_keep_the_generator_promises(written):
    """GIVEN the written files WHEN loaded THEN each is a valid scenario (H nonsingular, every
    UAV reachable from the leader), with slots >= 3 m apart and from the leader, its start of
    the stated kind, obstacles within chi per component and continuous, and (when placed as
    asked) RECOVERY_S after the last encounter."""
    out, specs = written
    assert (out / "scenarios" / bat.VEHICLE_FILE).is_file()
    index = json.loads((out / "scenarios" / "index.json").read_text())
    assert [s["name"] for s in index["scenarios"]] == [s["name"] for s in specs]
    for s in specs:
        scn = load_scenario(s["file"])
        n = s["n"]
        assert scn.n == n if hasattr(scn, "n") else len(scn.vehicles.mass_kg) == n
        assert abs(np.linalg.det(np.asarray(scn.topology.H))) > 1e-9
        assert bat._reachable(np.asarray(s["adjacency"]), np.asarray(s["leader_hears"])).all()
        h = np.asarray(scn.vehicles.offsets_m)
        assert bat._min_spacing(h) >= bat.MIN_SPACING_M - 1e-3, s["name"]
        assert 30.0 <= scn.duration_s <= 45.0 and scn.settle_window_s == scn.duration_s
        slots0 = _eval(s["leader_position_c1_m"], np.array([0.0]))[0] + h
        x0 = np.asarray(scn.vehicles.initial_position_m)
        off = np.linalg.norm(x0 - slots0, axis=1)
        d = np.linalg.norm(x0[:, None] - x0[None], axis=-1) + np.eye(n) * 99
        if s["start"] == "far":
            assert np.all((off >= 5.0 - 1e-3) & (off <= 15.0 + 1e-3)), s["name"]
        elif s["start"] == "near_slots":
            assert np.all(off <= bat.NEAR_M + 1e-3), s["name"]
        else:
            assert 1.3 - 1e-3 <= d.min() <= 1.6 + 1e-3, s["name"]
        assert d.min() >= 1.3 - 1e-3
        t = np.arange(0.0, scn.duration_s + 1e-9, 0.01)
        for ob in s["obstacles"]:
            p = _eval(ob["position_m"], t)
            v = np.diff(p, axis=0) / 0.01
            assert np.all(np.abs(v) <= ob["chi_mps"] + 1e-6), s["name"]
            assert 0.5 <= ob["radius_m"] <= 2.5
        if s["placement"] == "ok" and s["encounter_s"][1] is not None:
            assert s["encounter_s"][1] + bat.RECOVERY_S <= s["duration_s"] + 1e-9
            assert s["encounter_s"][0] >= bat.FIRST_ENCOUNTER_FRAC * s["duration_s"] - 1e-9
    placed = [s["placement"] for s in specs if s["obstacles"]]
    assert placed.count("ok") >= 0.8 * len(placed)


def test_obstacle_writers():
    """GIVEN two obstacles / none WHEN written as [[obstacles]] THEN two tables / none; as a
    single [obstacle] THEN the first one / a 1 m sphere parked at (1000, 1000, 1000)."""
    spec = bat.generate_spec(SEED, 0)
    obs = [{"radius_m": 1.0, "position_m": ["1", "2", "3 + 0.5*t"], "chi_mps": 0.5},
           {"radius_m": 2.0, "position_m": ["4", "5", "6"], "chi_mps": 0.4}]
    for fmt, o, want in (("array", obs, 2), ("array", [], 0), ("single", obs, 1),
                         ("single", [], 0)):
        text, written = bat.scenario_toml({**spec, "obstacles": o}, fmt)
        doc = tomllib.loads(text)
        assert written == want
        if fmt == "array":
            assert "obstacle" not in doc
            assert [x["radius_m"] for x in doc.get("obstacles", [])] == [1.0, 2.0][:want]
        else:
            assert "obstacles" not in doc
            if o:
                assert doc["obstacle"]["position_m"] == ["1", "2", "3 + 0.5*t"]
            else:
                assert doc["obstacle"]["position_m"] == ["1000.0", "1000.0", "1000.0"]


def test_summary_counts_and_worst_cases():
    """GIVEN hand-made result rows WHEN summarised THEN violations, the formed percentage and
    the worst cases by margin, stuck time and excursion are the constructed ones."""
    rows = [
        {"name": "a", "mode": "sim", "obstacle": "none",
         "danger_violation": False, "danger_margin_m": 1.0,
         "formation_time_0.1_s": 9.0, "stuck_time_s": 0.0, "peak_excursion_m": 0.5,
         "completed": True, "error": None},
        {"name": "b", "mode": "sim", "obstacle": "static",
         "danger_violation": True, "danger_margin_m": -0.3,
         "formation_time_0.1_s": None, "stuck_time_s": 7.0, "peak_excursion_m": 0.1,
         "completed": True, "error": None},
        {"name": "c", "mode": "sim", "obstacle": "none",
         "danger_violation": False, "danger_margin_m": 0.2,
         "formation_time_0.1_s": 12.0, "stuck_time_s": 1.0, "peak_excursion_m": 4.0,
         "completed": False, "error": None},
        {"name": "d", "mode": "sim", "error": "RuntimeError: x", "completed": False},
        {"name": "a", "mode": "sim-firmware", "danger_violation": True, "error": None},
    ]
    s = bat.summarise(rows)
    assert s["scenarios"] == 4 and s["flown"] == 3 and s["errors"] == ["d"]
    assert s["danger_violations"] == 1 and s["violating"] == ["b"]
    assert s["not_completed"] == ["c"]
    assert s["formed_0.1_pct"] == pytest.approx(200.0 / 3.0)
    assert s["max_stuck_time_s"] == 7.0 and s["max_peak_excursion_m"] == 4.0
    assert [r["name"] for r in s["worst_margin"]] == ["b", "c", "a"]
    assert [r["name"] for r in s["worst_stuck"]] == ["b", "c", "a"]
    assert [r["name"] for r in s["worst_excursion"]] == ["c", "a", "b"]
    assert s["firmware"] == {"flown": 1, "danger_violations": 1, "violating": ["a"]}
    assert s["by_dimension"]["obstacle"] == {
        "none": {"flown": 2, "violations": 0, "formed": 2},
        "static": {"flown": 1, "violations": 1, "formed": 0}}
    md = bat.summary_markdown(s, {"seed": 1, "command": "x", "wall_s": 1.0, "runner": "y"})
    assert "- obstacle: none: 2 / 0 / 2; static: 1 / 1 / 0" in md


@pytest.mark.parametrize(("args", "key"), [
    (["--count", "0"], "count"),
    (["--count", "3", "--firmware", "4"], "firmware"),
    (["--scheduler", "localhost"], "scheduler"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"], "workers"),
    (["--workers", "0"], "workers"),
])
def test_bad_battery_options_exit_2(args, key, tmp_path, capsys):
    """GIVEN a bad battery option WHEN the CLI runs THEN it exits 2 naming the option."""
    assert cli.main(["battery", *args, "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and key in err
    assert not (tmp_path / "b").exists()


def test_write_only_writes_loadable_files(tmp_path, capsys):
    """GIVEN --write-only WHEN the CLI runs THEN the files and index are written, nothing
    flown, and each file loads as a scenario."""
    out = tmp_path / "b"
    assert cli.main(["battery", "--count", "3", "--seed", "4", "--write-only", "--out",
                     str(out)]) == 0
    files = sorted((out / "scenarios").glob("battery-s4-*.toml"))
    assert [f.name for f in files] == [f"battery-s4-00{j}.toml" for j in range(3)]
    for f in files:
        load_scenario(f)
    assert not (out / "battery.csv").exists()


@pytest.mark.slow
def test_dask_cluster_gives_the_local_results(tmp_path):
    """GIVEN 2 tiny scenarios (0.3 s) WHEN flown on a loopback Dask LocalCluster and in this
    process THEN the metrics are identical (the flight is deterministic)."""
    from dask.distributed import LocalCluster

    specs = bat.write_battery(tmp_path, 2, SEED)
    jobs = [(s["file"], 0.3, False) for s in specs]
    local = [bat.fly_one(*j) for j in jobs]
    with LocalCluster(host="127.0.0.1", dashboard_address=None, n_workers=2,
                      threads_per_worker=1, processes=True) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = bat.run_jobs(jobs, scheduler=cluster.scheduler_address)
    keys = ("min_distance_m", "formation_time_s", "final_formation_error_m", "stuck_time_s",
            "peak_excursion_m", "peak_command_force_N", "completed", "n_samples")
    for a, b in zip(local, remote, strict=True):
        assert a["error"] is None and b["error"] is None
        assert {k: a[k] for k in keys} == {k: b[k] for k in keys}


#: The battery slice flown by the suite: the first SLICE scenarios of seed SEED, SLICE_S each.
SLICE = 10
SLICE_S = 8.0


@pytest.mark.slow
def test_battery_slice_keeps_every_danger_radius(tmp_path):
    """GIVEN the first 10 scenarios of seed 1 (every graph, obstacle kind, start and
    disturbance) flown their first 8 s (the start transient: close pairs, far starts crossing
    each other; the obstacle encounters come later) WHEN flown on the local cores THEN every one
    completes and no distance falls below its danger radius."""
    s = bat.run_battery(tmp_path, count=SLICE, seed=SEED, duration_s=SLICE_S, plots=False)
    rows = json.loads((tmp_path / "battery.json").read_text())
    assert len(rows) == SLICE and not s["errors"]
    bad = [(r["name"], r["danger_margin_m"]) for r in rows if r["danger_violation"]]
    assert not bad, f"danger radius violated (name, min distance - danger radius): {bad}"
    assert all(r["completed"] for r in rows)


@pytest.mark.slow
def test_run_battery_writes_table_summary_and_worst_case_plots(tmp_path):
    """GIVEN 3 scenarios flown 0.3 s, the first also through the firmware path WHEN the
    battery runs on 2 local processes THEN battery.csv/.json hold 4 rows with every column
    (the firmware one marked), summary.md the counts, and each worst case a run folder with
    the standard plots."""
    import csv

    s = bat.run_battery(tmp_path, count=3, seed=SEED, duration_s=0.3, firmware=1, workers=2)
    rows = json.loads((tmp_path / "battery.json").read_text())
    assert [r["mode"] for r in rows] == ["sim", "sim", "sim", "sim-firmware"]
    assert all(r["error"] is None and r["completed"] for r in rows), rows
    assert all(set(r) == set(bat.COLUMNS) for r in rows)
    with open(tmp_path / "battery.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 4 and tuple(table[0]) == bat.COLUMNS
    assert table[0]["name"] == rows[0]["name"] == "battery-s1-000"
    assert len((tmp_path / "battery.partial.jsonl").read_text().splitlines()) == 4
    md = (tmp_path / "summary.md").read_text()
    assert f"- danger-radius violations: {s['danger_violations']}" in md
    assert "firmware path (sensor noise on): 1 flown" in md
    worst = {r["name"] for key in ("worst_margin", "worst_stuck", "worst_excursion")
             for r in s[key][:1]}
    assert worst and {p.name for p in (tmp_path / "worst").iterdir()} == worst
    for name in worst:
        assert (tmp_path / "worst" / name / "distances.png").stat().st_size > 1000
        assert (tmp_path / "worst" / name / "metrics.json").is_file()
