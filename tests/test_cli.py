"""Tests of the ``flightstack`` command line (flightstack.cli)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import types
from pathlib import Path

import pytest

from flightstack import __version__, cli

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``python -m flightstack ARGS`` in a fresh interpreter importing this source tree."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "flightstack", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120, check=False)


def bad_scenario(tmp_path: Path) -> Path:
    """paper.toml with `zeta` misspelt `zetta` in [position]."""
    text = PAPER.read_text().replace("\nzeta = 50.0", "\nzetta = 50.0", 1)
    assert "zetta" in text
    shutil.copy(REPO / "scenarios" / "quad_1200g.toml", tmp_path / "quad_1200g.toml")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def test_bad_scenario_file_exits_2_naming_file_and_key(tmp_path):
    """GIVEN a scenario file with a typo'd key WHEN `flightstack sim` runs on it
    THEN exit 2, stderr `error: FILE: KEY = VALUE: REASON`, no traceback, no run folder."""
    path = bad_scenario(tmp_path)
    res = run_cli("sim", "--scenario", str(path), "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert res.stderr.startswith(f"error: {path}: position.zetta = 50.0: unknown key")
    assert "did you mean 'zeta'" in res.stderr
    assert not (tmp_path / "run").exists()


def test_missing_scenario_exits_2(tmp_path):
    """GIVEN a scenario path that does not exist WHEN `flightstack sim` THEN exit 2, message."""
    res = run_cli("sim", "--scenario", "nope.toml", cwd=tmp_path)
    assert res.returncode == 2
    assert "error: nope.toml" in res.stderr and "not found" in res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("args", [
    ["sim", "--duration", "-1"],
    ["sim", "--duration", "0"],
    ["sim", "--duration", "nan"],
    ["sim", "--dt", "abc"],
    ["sim", "--variant", "fast"],
    ["vehicle", "--id", "-1"],
    ["frobnicate"],
    [],
])
def test_bad_command_line_values_exit_2(args, capsys):
    """GIVEN a bad option value WHEN parsed THEN exit 2 with a message naming the problem."""
    with pytest.raises(SystemExit) as info:
        cli.main(args)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err


@pytest.mark.parametrize("args, key", [
    (["vehicle", "--id", "9"], "--id"),
    (["sim", "--firmware", "--variant", "literal", "--duration", "0.1"], "--firmware"),
    (["sim", "--noise", "--duration", "0.1"], "--noise"),
])
def test_bad_firmware_options_exit_2(args, key, capsys, tmp_path):
    """GIVEN a vehicle id outside the scenario, the literal variant on the firmware path, or
    sensor noise for the ideal-sensor sim WHEN run THEN exit 2 naming the option, no traceback."""
    assert cli.main([*args, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and key in err and "Traceback" not in err


def test_version(capsys):
    """GIVEN --version WHEN run THEN the package version is printed and the exit status is 0."""
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"flightstack {__version__}"


def test_module_entry_point_version(tmp_path):
    """GIVEN `python -m flightstack --version` WHEN run THEN exit 0 and the version."""
    res = run_cli("--version", cwd=tmp_path)
    assert res.returncode == 0 and __version__ in res.stdout


@pytest.fixture
def fake_sim(monkeypatch):
    """Replace flightstack.sim by a recorder (the real one flies the whole chain)."""
    calls = []

    def run_sim(scenario, out_dir, *, duration_s=None, dt_control_s=None, variant=None,
                ideal_force=False, progress=True):
        calls.append(dict(scenario=scenario, out_dir=Path(out_dir), duration_s=duration_s,
                          dt_control_s=dt_control_s, variant=variant, ideal_force=ideal_force,
                          progress=progress))
        return {"schema": 1, "formation_time_s": {"0.1": 9.81, "0.01": None},
                "final_formation_error_m": 0.0031, "collision": False,
                "min_distance_m": {"uav_uav": 2.1}, "observer_rms": {"force_N": None},
                "wall_s": 12.3, "realtime_factor": 7.3}

    monkeypatch.setitem(sys.modules, "flightstack.sim",
                        types.SimpleNamespace(run_sim=run_sim))
    return calls


def test_sim_passes_options_and_prints_summary(fake_sim, tmp_path, capsys):
    """GIVEN `sim` with every option WHEN run THEN run_sim gets them and a summary is printed."""
    out = tmp_path / "r"
    code = cli.main(["sim", "--out", str(out), "--duration", "5", "--dt", "0.004",
                     "--variant", "literal", "--ideal-force", "--no-progress"])
    assert code == 0
    (call,) = fake_sim
    assert call["scenario"].name == "paper"
    assert call["out_dir"] == out
    assert (call["duration_s"], call["dt_control_s"], call["variant"]) == (5.0, 0.004, "literal")
    assert call["ideal_force"] is True and call["progress"] is False
    text = capsys.readouterr().out
    assert "0.1: 9.81" in text and "0.01: never" in text
    assert "collision: no" in text and "realtime factor: 7.3" in text
    assert "force_N: n/a" in text


def test_sim_default_run_folder_is_timestamped(fake_sim, tmp_path, monkeypatch):
    """GIVEN no --out WHEN `sim` runs THEN the run folder is runs/<scenario>-<UTC timestamp>."""
    monkeypatch.chdir(tmp_path)
    assert cli.main(["sim"]) == 0
    (call,) = fake_sim
    assert call["out_dir"].parent == Path("runs")
    assert re.fullmatch(r"paper-\d{8}T\d{6}Z", call["out_dir"].name)
    assert call["duration_s"] is None and call["variant"] is None


def test_config_error_from_run_sim_exits_2(monkeypatch, capsys):
    """GIVEN run_sim raising ConfigError WHEN `sim` runs THEN exit 2 with `error: ...`."""
    from flightstack.errors import ConfigError

    def run_sim(*_a, **_k):
        raise ConfigError("--dt", "dt", 1.0, "control period must be in (0, 0.05] s")

    monkeypatch.setitem(sys.modules, "flightstack.sim", types.SimpleNamespace(run_sim=run_sim))
    assert cli.main(["sim", "--dt", "1"]) == 2
    assert capsys.readouterr().err.startswith("error: --dt: dt = 1.0: control period")


def test_report_calls_draw_report(monkeypatch, tmp_path, capsys):
    """GIVEN a run folder WHEN `report DIR` THEN draw_report(DIR) runs and its files print."""
    seen = []

    def draw_report(run_dir):
        seen.append(Path(run_dir))
        return [Path(run_dir) / "a.png"]

    monkeypatch.setitem(sys.modules, "flightstack.report",
                        types.SimpleNamespace(draw_report=draw_report))
    assert cli.main(["report", str(tmp_path)]) == 0
    assert seen == [tmp_path]
    assert str(tmp_path / "a.png") in capsys.readouterr().out


def test_report_missing_folder_exits_2(tmp_path, capsys):
    """GIVEN a folder that does not exist WHEN `report` THEN exit 2 naming it."""
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    assert "nope" in capsys.readouterr().err


def test_sim_that_did_not_complete_exits_1(monkeypatch, capsys):
    """GIVEN run_sim reporting completed = False WHEN `sim` runs THEN summary, then exit 1."""
    def run_sim(*_a, **_k):
        return {"completed": False, "final_formation_error_m": 4.0e3}

    monkeypatch.setitem(sys.modules, "flightstack.sim", types.SimpleNamespace(run_sim=run_sim))
    assert cli.main(["sim", "--no-progress"]) == 1
    cap = capsys.readouterr()
    assert "completed: no" in cap.out and "did not complete" in cap.err


def test_run_refuses_a_bad_parameter_file(tmp_path, capsys):
    """GIVEN a parameter file with an out-of-range value WHEN `run --params` is given it
    THEN exit 2 before any process starts, naming the file, the parameter and why."""
    bad = tmp_path / "bad.parm"
    bad.write_text("POS_ETA1 1e9\n")
    assert cli.main(["run", "--params", str(bad), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "POS_ETA1" in err and "outside" in err
    assert not (tmp_path / "run" / "pids.json").exists()
