"""Tests of flightstack.scenario: scenario files -> validated frozen dataclasses."""

from __future__ import annotations

import dataclasses
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.errors import ConfigError
from flightstack.expr import Expr
from flightstack.scenario import load_scenario, resolve_scenario_path
from flightstack.scenariochecks import check_topology, eval_vector
from flightstack.sections import Scenario, Topology
from flightstack.tomlfields import param, parse_section

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"

# Section 5's printed H (Eq. (40)), rows i / columns j.
H_PRINTED = np.array([[2, 0, 0, -1], [-1, 1, 0, 0], [-1, -1, 2, 0], [0, -1, -1, 2]], dtype=float)


def make_variant(tmp_path: Path, old: str | None = None, new: str = "", *,
                 regex: bool = False) -> Path:
    """Copy paper.toml (and its vehicle file) into tmp_path, replacing the first occurrence of
    ``old`` outside a comment line by ``new``."""
    text = PAPER.read_text()
    if old is not None:
        pattern = old if regex else re.escape(old)
        for m in re.finditer(pattern, text, flags=re.MULTILINE):
            start = m.start() + (1 if text[m.start()] == "\n" else 0)
            line = text[text.rfind("\n", 0, start) + 1:]
            if not line.lstrip().startswith("#"):
                text = text[:m.start()] + new + text[m.end():]
                break
        else:
            raise AssertionError(f"test setup: {old!r} not in paper.toml outside comments")
    shutil.copy(REPO / "scenarios" / "quad_1200g.toml", tmp_path / "quad_1200g.toml")
    out = tmp_path / "scen.toml"
    out.write_text(text)
    return out


def load_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    err = info.value
    # Every message names the file, the key and the reason (DESIGN.md exit-2 contract).
    assert err.file == str(path)
    assert str(err).startswith(f"{path}: {err.key} = ")
    assert err.reason and str(err).endswith(err.reason)
    return err


# --- the paper's scenario ---------------------------------------------------------------------


def test_paper_resolves_to_the_packaged_file():
    """GIVEN the name "paper" WHEN resolved THEN it is scenarios/paper.toml of the package."""
    assert resolve_scenario_path("paper").resolve() == PAPER.resolve()


def test_paper_reproduces_the_printed_h(paper_scenario):
    """GIVEN paper.toml WHEN loaded THEN H = L + B equals Section 5's printed matrix exactly."""
    topo = paper_scenario.topology
    np.testing.assert_array_equal(topo.H, H_PRINTED)
    np.testing.assert_array_equal(topo.B, np.diag([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(topo.laplacian.sum(axis=1), np.zeros(4))
    assert np.linalg.matrix_rank(topo.H) == 4


def test_paper_values_and_shapes(paper_scenario):
    """GIVEN paper.toml WHEN loaded THEN Section 5's values land in typed fields of right shape."""
    s = paper_scenario
    assert isinstance(s, Scenario)
    assert (s.name, s.n, s.variant) == ("paper", 4, "engineered")
    assert (s.duration_s, s.settle_window_s) == (90.0, 30.0)
    assert s.timing.plant_substeps == 4 and s.timing.log_every == 5
    np.testing.assert_array_equal(s.vehicles.mass_kg, [1.2] * 4)
    np.testing.assert_array_equal(s.vehicles.inertia_kgm2, [0.015, 0.015, 0.026])
    np.testing.assert_array_equal(s.vehicles.offsets_m[0], [-3.0, 3.0, 0.0])
    np.testing.assert_array_equal(s.vehicles.initial_position_m[:, 0], [4.0, -2.0, 2.0, 8.0])
    assert s.vehicles.offsets_m.shape == s.vehicles.initial_position_m.shape == (4, 3)
    assert s.attitude.lam == 0.6 and s.position.k == 0.6
    assert s.observer_force.k13 == 70.0 and s.observer_torque.k23 == 100.0
    assert s.apf.kappa_obstacle == 5.5 and s.obstacles[0].radius_m == 2.2
    assert all(isinstance(e, Expr) for e in (*s.disturbances.force_N, *s.leader.position_m))
    assert s.vehicle_file.name == "quad_1200g.toml"
    assert s.airframe is not None


def test_paper_leader_expressions(paper_scenario):
    """GIVEN the printed and C^1 leader WHEN evaluated just after 40 s THEN x is 12 m vs 16 m.

    Hand values: printed 16 - 4 cos(0) = 12, C^1 reading 20 - 4 cos(0) = 16; z = 2 t = 80.
    Tolerance 1e-6 m: the sample is 1e-9 s after the switch.
    """
    t = np.array([40.0 + 1e-9])
    np.testing.assert_allclose(eval_vector(paper_scenario.leader.position_m, t),
                               [[12.0, 0.0, 80.0]], atol=1e-6)
    np.testing.assert_allclose(eval_vector(paper_scenario.leader.position_c1_m, t),
                               [[16.0, 0.0, 80.0]], atol=1e-6)


def test_scenario_is_frozen(paper_scenario):
    """GIVEN a loaded scenario WHEN a field or an array entry is assigned THEN it is refused."""
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper_scenario.position.beta1 = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        paper_scenario.vehicles.mass_kg[0] = 5.0
    with pytest.raises(ValueError):
        paper_scenario.topology.H[0, 0] = 5.0


def test_engineered_table_is_optional(tmp_path):
    """GIVEN paper.toml without [engineered] WHEN loaded THEN the defaults equal paper.toml's."""
    full = load_scenario(make_variant(tmp_path))
    text = PAPER.read_text()
    cut = text.index("[engineered]")
    path = make_variant(tmp_path)
    path.write_text(text[:cut])
    bare = load_scenario(path)
    assert bare.engineered == full.engineered


def test_settle_window_defaults_to_duration(tmp_path):
    """GIVEN no settle_window_s WHEN loaded THEN the window is the whole flight."""
    s = load_scenario(make_variant(tmp_path, r"^settle_window_s = .*$", "", regex=True))
    assert s.settle_window_s == s.duration_s == 90.0


# --- errors -----------------------------------------------------------------------------------


def test_typo_key_names_the_dotted_key_and_suggests(tmp_path):
    """GIVEN `betal` for `beta1` in [position] WHEN loaded THEN ConfigError position.betal."""
    path = make_variant(tmp_path, "beta1 = 10.5", "betal = 10.5")
    err = load_error(path)
    assert err.key == "position.betal"
    assert "unknown key" in err.reason and "'beta1'" in err.reason


def test_wrong_shape_names_key_and_n(tmp_path):
    """GIVEN three offsets for four UAVs WHEN loaded THEN ConfigError on vehicles.offsets_m."""
    path = make_variant(tmp_path, ", [-3.0, -3.0, 0.0]]", "]")
    err = load_error(path)
    assert err.key == "vehicles.offsets_m"
    assert "length 3" in err.reason and "N = 4" in err.reason


def test_wrong_inner_shape(tmp_path):
    """GIVEN a 2-vector inertia WHEN loaded THEN ConfigError on vehicles.inertia_kgm2."""
    err = load_error(make_variant(tmp_path, "[0.015, 0.015, 0.026]", "[0.015, 0.026]"))
    assert err.key == "vehicles.inertia_kgm2" and "shape (3,)" in err.reason


def test_ragged_array(tmp_path):
    """GIVEN a ragged offsets array WHEN loaded THEN ConfigError naming it ragged."""
    err = load_error(make_variant(tmp_path, "[[-3.0, 3.0, 0.0],", "[[-3.0, 3.0],"))
    assert err.key == "vehicles.offsets_m" and "ragged" in err.reason


def test_bad_expression_names_the_component(tmp_path):
    """GIVEN an import inside the obstacle's x WHEN loaded THEN ConfigError on position_m[0]."""
    path = make_variant(tmp_path, '["where(t <= 57, 16, 3 - 0.4*(t - 57))"',
                        '["__import__(\'os\').system(\'true\')"')
    err = load_error(path)
    assert err.key == "obstacle.position_m[0]" and "not allowed" in err.reason


def test_expression_not_finite_over_the_flight(tmp_path):
    """GIVEN a disturbance log(t - 50) WHEN loaded THEN ConfigError: not finite at t = 0."""
    err = load_error(make_variant(tmp_path, '"0.1*sin(t)"', '"log(t - 50)"'))
    assert err.key == "disturbances.torque_Nm[0]" and "not finite at t = 0" in err.reason


def test_missing_file():
    """GIVEN a path that does not exist WHEN loaded THEN ConfigError naming the file."""
    with pytest.raises(ConfigError) as info:
        load_scenario("/nonexistent/scen.toml")
    assert info.value.file == "/nonexistent/scen.toml"
    assert "not found" in info.value.reason and "paper" in info.value.reason


def test_invalid_toml(tmp_path):
    """GIVEN a file that is not TOML WHEN loaded THEN ConfigError naming TOML."""
    path = make_variant(tmp_path, "[timing]", "[timing")
    assert "not valid TOML" in load_error(path).reason


def test_missing_key_without_default(tmp_path):
    """GIVEN [position] without k WHEN loaded THEN ConfigError position.k required."""
    err = load_error(make_variant(tmp_path, "\nk = 0.6\n", "\n"))
    assert err.key == "position.k" and "missing" in err.reason


@pytest.mark.parametrize(("old", "new", "key", "reason"), [
    ("zeta = 50.0", 'zeta = "50"', "position.zeta", "must be a number"),
    ("zeta = 50.0", "zeta = true", "position.zeta", "must be a number"),
    ("zeta = 50.0", "zeta = inf", "position.zeta", "finite"),
    ("zeta = 50.0", "zeta = nan", "position.zeta", "finite"),
    ("alpha1 = 0.7", "alpha1 = 1.5", "position.alpha1", "< 1"),
    ("lambda = 0.6", "lambda = 0.0", "attitude.lambda", "> 0"),
    ("chi_mps = 0.4", "chi_mps = -0.4", "obstacle.chi_mps", ">= 0"),
    ("mass_kg = [1.2, 1.2, 1.2, 1.2]", "mass_kg = [1.2, -1.2, 1.2, 1.2]",
     "vehicles.mass_kg", "> 0"),
    ("mass_kg = [1.2, 1.2, 1.2, 1.2]", 'mass_kg = [1.2, "a", 1.2, 1.2]',
     "vehicles.mass_kg", "must be numbers"),
    ('variant = "engineered"', 'variant = "fast"', "scenario.variant", "one of"),
    ("duration_s = 90.0", "duration_s = -90.0", "scenario.duration_s", "> 0"),
    ("settle_window_s = 30.0", "settle_window_s = 100.0", "scenario.settle_window_s",
     "must not exceed"),
    ("dt_plant_s = 0.0005", "dt_plant_s = 0.0007", "timing.dt_plant_s", "must divide"),
    ("dt_log_s = 0.01", "dt_log_s = 0.003", "timing.dt_log_s", "multiple"),
    ("sensing_uav_m = 2.5", "sensing_uav_m = 0.5", "apf.sensing_uav_m", "exceed"),
    ("leader_c1 = true", "leader_c1 = 1", "engineered.leader_c1", "true or false"),
    ("hysteresis = 0.2", "hysteresis = -0.2", "engineered.hysteresis", ">= 0"),
    ("ua3_min = 3.0", "ua3_minimum = 3.0", "engineered.ua3_minimum", "unknown key"),
    ('vehicle = "quad_1200g.toml"', 'vehicle = "nope.toml"', "scenario.vehicle", "not found"),
    # Assumption 2 at t = 0, a feasible formation, Eq. (38) (issue: start states validated)
    ("[4.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [8.0, 0.0, 0.0]]",
     "[4.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [4.3, 0.0, 0.0], [8.0, 0.0, 0.0]]",
     "vehicles.initial_position_m", "UAVs 1 and 3 start 0.3 m apart"),
    ("[4.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [8.0, 0.0, 0.0]]",
     "[0.2, 0.0, 0.0], [-2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [8.0, 0.0, 0.0]]",
     "vehicles.initial_position_m", "from the leader"),
    ("offsets_m = [[-3.0, 3.0, 0.0], [3.0, 3.0, 0.0]",
     "offsets_m = [[-3.0, 3.0, 0.0], [-2.5, 3.0, 0.0]",
     "vehicles.offsets_m", "slots of UAVs 1 and 2"),
    ("offsets_m = [[-3.0, 3.0, 0.0]", "offsets_m = [[0.0, 0.5, 0.0]",
     "vehicles.offsets_m", "slot is 0.5 m from the leader"),
    ('"where(t <= 57, 16, 3 - 0.4*(t - 57))"', '"where(t <= 57, 16, 3 - 0.8*(t - 57))"',
     "obstacle.chi_mps", "above chi"),
    ("[apf]", "[apff]", "apff", "unknown section"),
    ("[observer.torque]", "[observer.torqe]", "observer.torqe", "unknown table"),
    ('force_N = ["sin(t)', 'force_N = ["sin(t)", "0"]\nx = ["', "disturbances.x",
     "unknown key"),
    ('torque_Nm = ["0.1*sin(t)", "0.1*cos(t)", "0.2*sin(2*t)"]',
     'torque_Nm = ["0.1*sin(t)", "0.1*cos(t)"]', "disturbances.torque_Nm", "3 expressions"),
])
def test_bad_values_name_file_key_reason(tmp_path, old, new, key, reason):
    """GIVEN one bad value WHEN loaded THEN ConfigError names its dotted key and the reason."""
    err = load_error(make_variant(tmp_path, old, new))
    assert err.key == key
    assert reason in err.reason


@pytest.mark.parametrize(("adjacency", "leader", "reason"), [
    ("[[1, 0, 0, 1], [1, 0, 0, 0], [1, 1, 0, 0], [0, 1, 1, 0]]", "[1, 0, 0, 0]", "diagonal"),
    ("[[0, 0, 0, 2], [1, 0, 0, 0], [1, 1, 0, 0], [0, 1, 1, 0]]", "[1, 0, 0, 0]", "0 or 1"),
    ("[[0, 0, 0, 1], [1, 0, 0, 0], [1, 1, 0, 0], [0, 1, 1, 0]]", "[0, 0, 0, 0]", "singular"),
    ("[[0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 1, 0]]", "[1, 0, 0, 0]", "UAV(s) 3"),
    ("[[0, 0, 1], [1, 0, 0], [1, 1, 0]]", "[1, 0, 0, 0]", "N = 3"),
    ("[[0, 0, 0, 1], [1, 0, 0, 0], [1, 1, 0, 0]]", "[1, 0, 0, 0]", "shape (N, N)"),
])
def test_bad_topology(tmp_path, adjacency, leader, reason):
    """GIVEN a bad graph WHEN loaded THEN ConfigError on the topology naming the problem."""
    text = PAPER.read_text()
    text = re.sub(r"^adjacency = \[\[.*?\]\]$", f"adjacency = {adjacency}", text,
                  flags=re.MULTILINE | re.DOTALL)
    text = re.sub(r"^leader = \[.*\]$", f"leader = {leader}", text, flags=re.MULTILINE)
    path = make_variant(tmp_path)
    path.write_text(text)
    err = load_error(path)
    assert err.key.startswith("topology")
    assert reason in err.reason


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 6), data=st.data())
def test_topology_accepted_iff_h_nonsingular(n, data):
    """GIVEN a random 0/1 digraph with zero diagonal and leader pins
    WHEN checked THEN it is accepted exactly when H = L + B is nonsingular."""
    bits = st.integers(0, 1)
    adj = np.array(data.draw(st.lists(st.lists(bits, min_size=n, max_size=n),
                                      min_size=n, max_size=n)), dtype=float)
    np.fill_diagonal(adj, 0.0)
    lead = data.draw(st.lists(bits, min_size=n, max_size=n))
    topo = parse_section(Topology, {"adjacency": adj.tolist(), "leader": lead}, "f", "topology")
    # H entries are small integers: its rank is exact in float64.
    nonsingular = np.linalg.matrix_rank(topo.H) == n
    try:
        check_topology("f", topo)
        accepted = True
    except ConfigError:
        accepted = False
    assert accepted == nonsingular


# --- the generic section mechanism ------------------------------------------------------------


@dataclass(frozen=True)
class _Example:
    count: int = param(ge=1)
    flag: bool = param(default=False)
    mode: str = param(default="a", choices=("a", "b"))
    gain: float | None = param(default=None, gt=0.0)
    signal: Expr = param(default=None)
    gain_pct: float = param(default=5.0, key="gain-pct", ge=0.0, le=100.0)


def test_generic_section_parses_types_defaults_and_renamed_keys():
    """GIVEN a section dataclass WHEN parsed from a table THEN types, defaults, key= all apply."""
    ex = parse_section(_Example, {"count": 2, "signal": "2*t", "gain-pct": 50}, "f", "ex")
    assert (ex.count, ex.flag, ex.mode, ex.gain, ex.gain_pct) == (2, False, "a", None, 50.0)
    np.testing.assert_allclose(ex.signal.evaluate(np.array([1.5])), [3.0])
    assert ex.signal.key == "ex.signal"


@pytest.mark.parametrize(("table", "key", "reason"), [
    ({}, "ex.count", "missing"),
    ({"count": 1.5}, "ex.count", "integer"),
    ({"count": 0}, "ex.count", ">= 1"),
    ({"count": 1, "gain": -1}, "ex.gain", "> 0"),
    ({"count": 1, "mode": "c"}, "ex.mode", "one of a, b"),
    ({"count": 1, "gain_pct": 5}, "ex.gain_pct", "did you mean 'gain-pct'"),
    ({"count": 1, "gain-pct": 101}, "ex.gain-pct", "<= 100"),
    ({"count": 1, "signal": "t.x"}, "ex.signal", "attribute"),
])
def test_generic_section_errors(table, key, reason):
    """GIVEN a bad table WHEN parsed THEN ConfigError names the dotted key and the reason."""
    with pytest.raises(ConfigError) as info:
        parse_section(_Example, table, "f.toml", "ex")
    assert info.value.key == key and reason in info.value.reason
    assert info.value.file == "f.toml"


def test_section_must_be_a_table():
    """GIVEN a scalar where a table belongs WHEN parsed THEN ConfigError on the section."""
    with pytest.raises(ConfigError, match="must be a table"):
        parse_section(_Example, 3, "f.toml", "ex")


def test_every_key_is_documented():
    """GIVEN docs/scenarios.md WHEN every section dataclass's TOML keys are listed
    THEN each appears as `key` in that section's part of the page (docs do not drift)."""
    from flightstack import sections as sc
    from flightstack.tomlfields import toml_key

    doc = (REPO / "docs" / "scenarios.md").read_text()
    sections = {"scenario": sc.ScenarioHeader, "timing": sc.Timing, "topology": sc.Topology,
                "vehicles": sc.Vehicles, "disturbances": sc.Disturbances, "leader": sc.Leader,
                "obstacle": sc.Obstacle, "apf": sc.Apf, "observer.force": sc.ObserverForce,
                "observer.torque": sc.ObserverTorque, "position": sc.PositionGains,
                "attitude": sc.AttitudeGains, "engineered": sc.EngineeredParams,
                "sitl": sc.SitlParams, "firmware": sc.FirmwareParams}
    missing = []
    for name, cls in sections.items():
        start = doc.index(f"### [{name}]")
        end = doc.find("\n### ", start + 1)
        part = doc[start:end if end > 0 else len(doc)]
        for f in dataclasses.fields(cls):
            if f.init and f"`{toml_key(f)}`" not in part:
                missing.append(f"{name}.{toml_key(f)}")
    assert not missing, f"keys missing from docs/scenarios.md: {missing}"


def test_obstacles_array_none_and_both(tmp_path):
    """GIVEN [[obstacles]] with two spheres / no obstacle table / both forms WHEN loaded THEN two
    obstacles in order / none / a ConfigError naming both."""
    base = (REPO / "scenarios" / "paper.toml").read_text()
    start = base.index("[obstacle]")
    end = base.index("[apf]")
    two = ('[[obstacles]]\nradius_m = 1.5\nposition_m = ["40", "0", "0"]\nchi_mps = 0.0\n\n'
           '[[obstacles]]\nradius_m = 2.0\nposition_m = ["-40", "0.1*t", "0"]\n'
           'chi_mps = 0.1\n\n')
    (tmp_path / "quad_1200g.toml").write_text((REPO / "scenarios" / "quad_1200g.toml")
                                              .read_text())
    f = tmp_path / "two.toml"
    f.write_text(base[:start] + two + base[end:])
    s = load_scenario(f)
    assert [o.radius_m for o in s.obstacles] == [1.5, 2.0] and s.chi_mps == 0.1
    f.write_text(base[:start] + base[end:])
    assert load_scenario(f).obstacles == ()
    f.write_text(base[:start] + two + base[start:])
    with pytest.raises(ConfigError, match="not both"):
        load_scenario(f)
    bad = two.replace("chi_mps = 0.1", "chi_mps = 0.05")
    f.write_text(base[:start] + bad + base[end:])
    with pytest.raises(ConfigError) as e:
        load_scenario(f)
    assert e.value.key == "obstacles[1].chi_mps"


def test_leader_c1_defaults_to_printed_path(tmp_path):
    base = (REPO / "scenarios" / "paper.toml").read_text()
    i = base.index("position_c1_m")
    j = base.index("[obstacle]")
    (tmp_path / "quad_1200g.toml").write_text((REPO / "scenarios" / "quad_1200g.toml")
                                              .read_text())
    f = tmp_path / "c1.toml"
    f.write_text(base[:i] + "\n" + base[j:])
    s = load_scenario(f)
    assert s.leader.position_c1_m == s.leader.position_m
