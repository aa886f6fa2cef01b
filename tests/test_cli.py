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

# flightstack.run is imported before the fakes of flightstack.sim below: `sim` imports run ->
# sitl.world, which needs the real sim.build.
import flightstack.run  # noqa: F401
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
    ["vehicle", "--id", "0", "--rt-priority", "0"],
    ["sitl", "--rt-priority", "100"],
    ["sitl", "--rt-priority", "high"],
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
                ideal_force=False, progress=True, csv=False, plots=True, signals=None):
        calls.append(dict(scenario=scenario, out_dir=Path(out_dir), duration_s=duration_s,
                          dt_control_s=dt_control_s, variant=variant, ideal_force=ideal_force,
                          progress=progress, csv=csv, plots=plots))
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
    assert call["csv"] is False and call["plots"] is True   # the defaults: npz only, plots
    text = capsys.readouterr().out
    assert "0.1: 9.81" in text and "0.01: never" in text
    assert "collision: no" in text and "realtime factor: 7.3" in text
    assert "force_N: n/a" in text


def test_sim_csv_and_no_plots_reach_run_sim(fake_sim, tmp_path):
    """GIVEN `sim --csv --no-plots` WHEN run THEN run_sim is asked for the CSV and no plots."""
    assert cli.main(["sim", "--out", str(tmp_path / "r"), "--csv", "--no-plots"]) == 0
    (call,) = fake_sim
    assert call["csv"] is True and call["plots"] is False


def test_run_has_csv_and_no_plots_options():
    """GIVEN `run --csv --no-plots` WHEN parsed THEN both options are set (off by default)."""
    args = cli.build_parser().parse_args(["run", "--csv", "--no-plots"])
    assert args.csv is True and args.no_plots is True
    args = cli.build_parser().parse_args(["run"])
    assert args.csv is False and args.no_plots is False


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


def _variant(tmp_path: Path, name: str, old: str, new: str) -> Path:
    """paper.toml with one line replaced, beside a copy of its vehicle file."""
    text = PAPER.read_text()
    assert old in text
    shutil.copy(REPO / "scenarios" / "quad_1200g.toml", tmp_path / "quad_1200g.toml")
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old, new, expect", [
    ("mass_kg = [1.2, 1.2, 1.2, 1.2]", "mass_kg = [1.2, 2.0, 1.2, 1.2]",
     "vehicles.mass_kg[1] = 2.0: cannot fly: thrust-to-weight 1.14 < 1.5"),
    ("mass_kg = [1.2, 1.2, 1.2, 1.2]", "mass_kg = [1.2, 1e6, 1.2, 1.2]",
     "vehicles.mass_kg[1] = 1000000.0: outside the physical range [0.01, 1000] kg"),
    ("mass_kg = [1.2, 1.2, 1.2, 1.2]", "mass_kg = [1.2, 1e-300, 1.2, 1.2]",
     "vehicles.mass_kg[1] = 1e-300: outside the physical range"),
    ("inertia_kgm2 = [0.015, 0.015, 0.026]", "inertia_kgm2 = [0.015, 1e9, 0.026]",
     "vehicles.inertia_kgm2[1] = 1000000000.0: outside the physical range"),
    ('vehicle = "quad_1200g.toml"', 'vehicle = "/etc/passwd"',
     "scenario.vehicle = '/etc/passwd': /etc/passwd is not a vehicle file: not valid TOML"),
    ('vehicle = "quad_1200g.toml"', 'vehicle = "nope.toml"',
     "scenario.vehicle = 'nope.toml': vehicle file not found: {tmp}/nope.toml"),
])
def test_what_cannot_fly_exits_2(tmp_path, old, new, expect):
    """GIVEN a scenario whose vehicle cannot fly (thrust-to-weight, physical ranges) or whose
    vehicle file is not one WHEN `flightstack sim` THEN exit 2 with one clear line."""
    path = _variant(tmp_path, "v.toml", old, new)
    res = run_cli("sim", "--scenario", str(path), "--duration", "0.1", "--out",
                  str(tmp_path / "run"), cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith(f"error: {path}: " + expect.format(tmp=tmp_path.resolve()))
    assert "Traceback" not in res.stderr and not (tmp_path / "run").exists()


def test_airframe_out_of_physical_range_exits_2(tmp_path):
    """GIVEN a vehicle file with kf a million times too large THEN exit 2 naming the key."""
    path = _variant(tmp_path, "v.toml", "x", "x")
    vf = tmp_path / "quad_1200g.toml"
    vf.write_text(vf.read_text().replace("kf = 1.42e-5", "kf = 14.2", 1))
    res = run_cli("sim", "--scenario", str(path), "--duration", "0.1", cwd=tmp_path)
    assert res.returncode == 2
    assert "airframe.kf = 14.2: outside the physical range [1e-09, 0.01]" in res.stderr


def test_equal_masses_start_at_the_same_hover_speed_as_before():
    """GIVEN the paper (equal masses) THEN every rotor starts at sqrt(m g / (4 kf)) of the mean
    mass, bit for bit (the per-vehicle hover speed changes nothing for equal masses)."""
    import math

    from flightstack.scenario import load_scenario
    from flightstack.sim import build

    scn = load_scenario("paper")
    state0 = build(scn, duration_s=0.1)[0]
    w = math.sqrt(float(scn.vehicles.mass_kg.mean()) * scn.g / (4.0 * scn.airframe.kf))
    assert (state0.omega == w).all()


@pytest.mark.parametrize("what", ["scenario", "params"])
def test_non_utf8_files_exit_2(tmp_path, what):
    """GIVEN a scenario or parameter file that is not UTF-8 THEN exit 2, one line."""
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"name = \"x\xff\"\n" if what == "scenario" else b"POS_K 1.0\xff\n")
    args = (["sim", "--scenario", str(bad)] if what == "scenario"
            else ["run", "--params", str(bad), "--duration", "0.1", "--out", str(tmp_path / "r")])
    res = run_cli(*args, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith(f"error: {bad}: <file> = ") and "not UTF-8 text" in res.stderr
    assert "Traceback" not in res.stderr


def test_duplicate_parameter_exits_2(tmp_path):
    """GIVEN a params file naming POS_K twice WHEN `run --params` THEN exit 2 before flying."""
    parm = tmp_path / "dup.parm"
    parm.write_text("POS_K 1.0\nPOS_K 2.0\n")
    res = run_cli("run", "--params", str(parm), "--duration", "0.1", "--out",
                  str(tmp_path / "r"), cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith(f"error: {parm}: POS_K = '1.0': duplicate (line 2; first on "
                                 f"line 1)")
    assert not (tmp_path / "r" / "pids.json").exists()


@pytest.mark.parametrize("kind", ["file", "readonly"])
def test_unusable_out_exits_2(tmp_path, kind):
    """GIVEN --out naming a file, or a directory that cannot be written THEN exit 2, one line."""
    if kind == "file":
        out = tmp_path / "afile"
        out.write_text("x")
        why = "exists and is not a directory"
    else:
        if os.geteuid() == 0:   # root writes anywhere; /proc is read-only for everyone
            out = Path("/proc/flightstack-out")
        else:
            ro = tmp_path / "ro"
            ro.mkdir()
            ro.chmod(0o500)
            out = ro / "run"
        why = "cannot write there"
    for cmd in ("sim", "run"):
        res = run_cli(cmd, "--out", str(out), "--duration", "0.1", cwd=tmp_path)
        assert res.returncode == 2, res.stderr
        assert res.stderr.startswith(f"error: --out: out = '{out}': {why}"), res.stderr


@pytest.mark.parametrize("endpoint", ["bogus", "tcp/127.0.0.1:99999"])
def test_router_bad_listen_exits_2(tmp_path, endpoint):
    """GIVEN `router --listen` with an address Zenoh cannot listen on THEN exit 2, no traceback."""
    res = run_cli("router", "--listen", endpoint, cwd=tmp_path)
    assert res.returncode == 2
    assert f"error: router --listen {endpoint}: cannot listen there" in res.stderr
    assert "Traceback" not in res.stderr


def test_instance_moves_every_port():
    """GIVEN --instance 2 THEN HIL, GCS, bus and router ports move by 200, the rest not."""
    from flightstack.ports import run_ports, with_instance
    from flightstack.scenario import load_scenario

    scn = load_scenario("paper")
    a, b = run_ports(scn, "peer"), run_ports(with_instance(scn, 2), "peer")
    assert [p.port + 200 for p in a] == [p.port for p in b]
    assert with_instance(scn, 2).firmware.router_port == scn.firmware.router_port + 200
    assert with_instance(scn, 2).firmware.gcs_stream_port == scn.firmware.gcs_stream_port


def test_hil_dial_port_defaults_to_the_sitl_port_and_follows_the_environment():
    """GIVEN no FLIGHTSTACK_HIL_DIAL_BASE_PORT THEN vehicle i dials hil_base_port + i (moved
    by --instance); GIVEN it THEN that base + i, the SITL's port unchanged; GIVEN a value that
    is no port THEN a ConfigError naming the variable."""
    from flightstack.errors import ConfigError
    from flightstack.ports import HIL_DIAL_ENV, hil_dial_port, run_ports, with_instance
    from flightstack.scenario import load_scenario

    scn = load_scenario("paper")
    base = scn.firmware.hil_base_port
    assert [hil_dial_port(scn, i, {}) for i in range(3)] == [base, base + 1, base + 2]
    assert hil_dial_port(with_instance(scn, 1), 2, {}) == base + 102
    env = {HIL_DIAL_ENV: "24610"}
    assert [hil_dial_port(scn, i, env) for i in range(3)] == [24610, 24611, 24612]
    assert run_ports(scn, "peer")[0].port == base   # what the SITL binds
    for bad in ("x", "80", "65535"):
        with pytest.raises(ConfigError, match=HIL_DIAL_ENV):
            hil_dial_port(scn, 1, {HIL_DIAL_ENV: bad})
