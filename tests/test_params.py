"""The MAVLink parameter table (flightstack.params, .paramtable, .paramfile, .paramdoc): names,
defaults, PARAM_SET, files, docs.

The oracle for defaults and targets is :func:`flightstack.sim.build` (the engineered variant):
applying the untouched table to NaN-filled NamedTuples must give build's tuples field by field.
The oracle for the file format is pymavlink's ``MAVParmDict`` (what MAVProxy's ``param
save``/``param load`` call).
"""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flightstack import params as prm
from flightstack.errors import ConfigError
from flightstack.paramdoc import parameters_markdown, write_parameters_md
from flightstack.paramfile import load_params, save_params
from flightstack.paramtable import TUPLE_PREFIXES, ParamTable

#: ``%f`` keeps 6 decimals: a saved value is within half a unit of the 6th decimal (+ float
#: rounding of the decimal string), hence this round-trip tolerance.
FILE_TOL = 5e-7 + 1e-12


@pytest.fixture(scope="module")
def scn(paper_scenario):
    return paper_scenario


@pytest.fixture(scope="module")
def specs(scn):
    return prm.param_specs(scn)


@pytest.fixture(scope="module")
def built(scn):
    from flightstack.sim import build

    return build(scn, variant="engineered")


def _blank_tuples():
    from flightstack.apf import APFParams
    from flightstack.attitude_law import AttitudeParams
    from flightstack.observers import ForceObserverParams, TorqueObserverParams
    from flightstack.position_law import PositionParams

    return tuple(cls(*([math.nan] * len(cls._fields)))
                 for cls in (PositionParams, AttitudeParams, APFParams, ForceObserverParams,
                             TorqueObserverParams))


def _built_tuples(built):
    _, _, _, _, apf, fobs, tobs, pos, att, *_ = built
    return pos, att, apf, fobs, tobs


def _writable(specs):
    return [s for s in specs if not s.read_only]


def _value_strategy(spec):
    if spec.integer:
        return st.integers(int(spec.min), int(spec.max)).map(float)
    return st.floats(spec.min, spec.max, allow_nan=False, allow_infinity=False)


# --------------------------------------------------------------------------------------------
# The table itself


def test_names_groups_order_and_indices(specs):
    """GIVEN the paper scenario's table
    WHEN its names, groups, order and indices are inspected
    THEN names are <= 16 upper-case characters, unique, prefixed by their group, sorted by
    (group, name), and index / by_index / count agree."""
    names = [s.name for s in specs]
    assert len(set(names)) == len(names)
    for s in specs:
        assert len(s.name) <= prm.PARAM_ID_LEN, s.name
        assert re.fullmatch(r"[A-Z][A-Z0-9]*_[A-Z0-9_]+", s.name), s.name
        assert s.name.split("_", 1)[0] == s.group
    assert [(s.group, s.name) for s in specs] == sorted((s.group, s.name) for s in specs)
    table = ParamTable(specs)
    assert table.count == len(specs) == len(table.names)
    assert table.names == names
    for i, name in enumerate(names):
        assert table.index(name) == i
        assert table.by_index(i) == (name, table.get(name))
    with pytest.raises(IndexError):
        table.by_index(table.count)
    with pytest.raises(IndexError):
        table.by_index(-1)


def test_defaults_within_range_and_whole_for_integers(specs):
    """GIVEN the table WHEN each default is checked THEN min <= default <= max, min < max,
    and integer parameters have whole defaults and whole bounds."""
    for s in specs:
        assert s.min < s.max, s.name
        assert s.min <= s.default <= s.max, s.name
        if s.integer:
            assert s.default == round(s.default) and s.min == round(s.min) \
                and s.max == round(s.max), s.name


def test_ranges_and_units_reuse_scenario_metadata(scn, specs):
    """GIVEN each parameter sourced from a scenario field with param() metadata
    WHEN its range and unit are compared with the metadata
    THEN the inclusive range lies inside the metadata's open/closed bounds and a unit the
    metadata gives is the parameter's unit; every parameter has a range note."""
    checked = 0
    for s in specs:
        assert prm.range_note(s.name)
        src = prm.source_of(s.name)
        if not isinstance(src, str):
            continue
        md = prm.source_metadata(scn, src)
        if md.get("unit"):
            assert s.unit == md["unit"], s.name
        bounds = {"gt": s.min, "ge": s.min, "lt": s.max, "le": s.max}
        for key, ok in (("gt", float.__gt__), ("ge", float.__ge__), ("lt", float.__lt__),
                        ("le", float.__le__)):
            if md.get(key) is not None:
                assert ok(float(bounds[key]), float(md[key])), (s.name, key, md[key])
                checked += 1
    assert checked >= 40  # most parameters do carry scenario bounds


def test_apply_untouched_reproduces_sim_build(specs, built):
    """GIVEN the untouched table and NaN-filled NamedTuples
    WHEN apply() fills them
    THEN each of PositionParams, AttitudeParams, APFParams, Force/TorqueObserverParams equals
    flightstack.sim.build's engineered tuple field by field, exactly and with the same type
    (no field left NaN: every field has a parameter)."""
    table = ParamTable(specs)
    got = table.apply(*_blank_tuples())
    want = _built_tuples(built)
    for g, w in zip(got, want, strict=True):
        assert type(g) is type(w)
        for f in w._fields:
            gv, wv = getattr(g, f), getattr(w, f)
            assert type(gv) is type(wv), (type(w).__name__, f, type(gv), type(wv))
            assert gv == wv, (type(w).__name__, f, gv, wv)  # exact: same arithmetic as build


def test_scalar_targets_match_sim_build(scn, specs, built):
    """GIVEN the untouched table WHEN the firmware's scalar targets are read
    THEN they equal what build() / the scenario use (loop rate to its 1 uHz rounding)."""
    cfg = built[1]
    af = scn.airframe
    table = ParamTable(specs)
    assert table.value_of("fw.position_divider") == cfg.pos_div
    assert table.value_of("fw.observer_lpf_wn") == scn.firmware.observer_lpf_wn
    assert table.value_of("fw.bus_timeout_s") == scn.firmware.bus_timeout_s
    # rate rounded to 1e-6 Hz: 1/rate matches dt to ~1e-9 relative at 500 Hz
    assert 1.0 / table.value_of("loop.rate_hz") == pytest.approx(cfg.dt_control, rel=1e-9)
    assert table.value_of("mot.thrust_max_frac") * (4.0 * af.kf * af.omega_max**2) \
        == cfg.thrust_max
    assert table.value_of("mot.omega_min") == cfg.omega_min
    assert table.value_of("mot.omega_max") == cfg.omega_max
    assert table.value_of("mot.pwm_min_us") == af.pwm_min_us
    assert table.value_of("mot.pwm_max_us") == af.pwm_max_us
    assert table.value_of("mot.order") == 0.0
    assert table.value_of("att.tilt_max") == math.radians(scn.engineered.tilt_max_deg)
    with pytest.raises(KeyError):
        table.value_of("mot.nonexistent")


def test_out_of_range_scenario_value_is_a_config_error(scn):
    """GIVEN a scenario whose tilt_max_deg (85) lies outside ATT_TILT_MAX's range
    WHEN the table is built THEN ConfigError names the scenario key and the parameter."""
    bad = dataclasses.replace(scn, engineered=dataclasses.replace(scn.engineered,
                                                                  tilt_max_deg=85.0))
    with pytest.raises(ConfigError) as exc:
        prm.param_specs(bad)
    assert exc.value.key == "engineered.tilt_max_deg"
    assert "ATT_TILT_MAX" in exc.value.reason


# --------------------------------------------------------------------------------------------
# PARAM_SET


@pytest.mark.parametrize("name, value, words", [
    ("POS_K", 1.0, "outside"),
    ("POS_K", 0.0, "outside"),
    ("ATT_TILT_MAX", 90.0, "outside"),
    ("POS_BETA1", math.nan, "not finite"),
    ("POS_BETA1", math.inf, "not finite"),
    ("POS_BETA1", "abc", "not a number"),
    ("NO_SUCH_PARAM", 1.0, "unknown"),
    ("LOOP_RATE", 250.0, "read-only"),
    ("MOT_OMEGA_MAX", 800.0, "read-only"),
    ("FW_POS_DIV", 2.0, "read-only"),
    ("MOT_ORDER", 1.5, "not an integer"),
    ("POS_LOCAL_APF", 0.5, "not an integer"),
    ("APF_D_UAV", 3.0, "APF_D_UAV < APF_DELTA_UAV"),
    ("APF_DELTA_OBS", 0.5, "APF_D_OBS < APF_DELTA_OBS"),
])
def test_set_refuses_and_keeps_old_value(specs, name, value, words):
    """GIVEN the default table
    WHEN PARAM_SET brings an out-of-range / non-finite / non-number / unknown / read-only /
    non-integer / constraint-breaking value
    THEN it is refused with a reason naming the problem, the value, the version and apply()'s
    output are unchanged."""
    table = ParamTable(specs)
    before = {n: table.get(n) for n in table.names}
    out_before = table.apply(*_blank_tuples())
    ok, reason = table.set(name, value)
    assert not ok
    assert words in reason
    assert {n: table.get(n) for n in table.names} == before
    assert table.version == 0
    out_after = table.apply(*_blank_tuples())
    for a, b in zip(out_before, out_after, strict=True):
        assert tuple(a) == tuple(b)


def test_tilt_max_set_changes_exactly_its_field(specs):
    """GIVEN the default table WHEN ATT_TILT_MAX is set to 30 deg
    THEN apply() gives tilt_max = radians(30) and every other field of the five tuples is
    unchanged; version goes 0 -> 1."""
    table = ParamTable(specs)
    base = table.apply(*_blank_tuples())
    assert table.set("ATT_TILT_MAX", 30) == (True, "")
    assert table.version == 1
    new = table.apply(*_blank_tuples())
    assert new[1].tilt_max == math.radians(30.0)
    for a, b in zip(base, new, strict=True):
        diff = [f for f in a._fields if getattr(a, f) != getattr(b, f)]
        assert diff == (["tilt_max"] if a is base[1] else [])


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_any_valid_set_changes_only_its_target(specs, data):
    """GIVEN any writable parameter targeting a kernel NamedTuple and any in-range value
    (different from the current one)
    WHEN it is set
    THEN the set succeeds, version increments, and apply() differs from before in at most the
    target field, which holds value * scale (typed as the field)."""
    kernel_specs = [s for s in _writable(specs) if s.target.split(".")[0] in TUPLE_PREFIXES]
    spec = data.draw(st.sampled_from(kernel_specs))
    value = data.draw(_value_strategy(spec))
    table = ParamTable(specs)
    # a sensing radius at or below its danger radius is refused by design (tested above)
    assume(" would break " not in table.check(spec.name, value)[1])
    base = table.apply(*_blank_tuples())
    assert table.set(spec.name, value) == (True, "")
    assert table.version == 1
    new = table.apply(*_blank_tuples())
    prefix, _, fld = spec.target.partition(".")
    k = TUPLE_PREFIXES.index(prefix)
    for i, (a, b) in enumerate(zip(base, new, strict=True)):
        diff = {f for f in a._fields if getattr(a, f) != getattr(b, f)}
        assert diff <= ({fld} if i == k else set())
    got = getattr(new[k], fld)
    want = value * spec.scale
    assert got == (bool(want) if isinstance(got, bool) else want)


def test_float32_rounding_of_a_bound_snaps_to_it(specs):
    """GIVEN ATT_ALPHA2 in [0.01, 0.99] WHEN a ground station sends float32(0.99) (> 0.99)
    or float32(0.01) THEN the set succeeds and stores the bound itself; 0.995 is refused."""
    table = ParamTable(specs)
    hi32 = float(np.float32(0.99))
    assert hi32 > 0.99  # the case the snap exists for
    assert table.set("ATT_ALPHA2", hi32) == (True, "")
    assert table.get("ATT_ALPHA2") == 0.99
    assert table.set("ATT_ALPHA2", float(np.float32(0.01)))[0]
    assert table.get("ATT_ALPHA2") == 0.01
    assert not table.set("ATT_ALPHA2", 0.995)[0]
    assert table.get("ATT_ALPHA2") == 0.01


# --------------------------------------------------------------------------------------------
# Files (MAVProxy format)


def test_save_is_mavproxy_format(specs, tmp_path):
    """GIVEN a table with a few changed values WHEN it is saved
    THEN every line is '%-16.16s %f' sorted by name, byte for byte what pymavlink's
    MAVParmDict.save (MAVProxy's `param save`) writes for the same values."""
    from pymavlink.mavparm import MAVParmDict

    table = ParamTable(specs)
    table.set("POS_BETA1", 3.1234567)
    table.set("MOT_ORDER", 2)
    ours = tmp_path / "ours.parm"
    save_params(table, ours)
    text = ours.read_text()
    lines = text.splitlines()
    assert len(lines) == table.count
    assert [ln[:16].rstrip() for ln in lines] == sorted(table.names)
    for ln in lines:
        assert re.fullmatch(r"[A-Z0-9_]{1,16} {0,15} -?\d+\.\d{6}", ln), ln
        assert ln[16] == " "
    ref = MAVParmDict()
    for name in table.names:
        ref[name] = table.get(name)
    theirs = tmp_path / "theirs.parm"
    ref.save(str(theirs))
    assert text == theirs.read_text()
    assert "POS_BETA1        3.123457\n" in text


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_save_load_round_trip(specs, tmp_path_factory, data):
    """GIVEN a table with random in-range values in its writable parameters
    WHEN it is saved and loaded into a fresh default table
    THEN nothing is refused (read-only lines equal the current value and are skipped), and
    every value comes back within the %f precision (integers exactly)."""
    table = ParamTable(specs)
    for s in _writable(specs):
        if data.draw(st.booleans()):
            ok, _ = table.set(s.name, data.draw(_value_strategy(s)))
            # a constraint pair may refuse a draw; the table stays valid either way
    path = tmp_path_factory.mktemp("rt") / "p.parm"
    save_params(table, path)
    fresh = ParamTable(specs)
    refused = load_params(fresh, path)
    assert refused == []
    for name in table.names:
        if fresh.spec(name).integer:
            assert fresh.get(name) == table.get(name), name
        else:
            assert abs(fresh.get(name) - table.get(name)) <= FILE_TOL, name


def test_pymavlink_reads_our_file(specs, tmp_path, capsys):
    """GIVEN a saved table WHEN pymavlink's MAVParmDict.load (MAVProxy's reader) reads it
    THEN it finds every parameter with its value to %f precision."""
    from pymavlink.mavparm import MAVParmDict

    table = ParamTable(specs)
    path = tmp_path / "p.parm"
    save_params(table, path)
    ref = MAVParmDict()
    assert ref.load(str(path))
    assert sorted(ref.keys()) == sorted(table.names)
    for name in table.names:
        assert abs(ref[name] - table.get(name)) <= FILE_TOL


def test_load_with_comments_blank_lines_commas_and_hex(specs, tmp_path):
    """GIVEN a hand-written file with comment lines, trailing comments, blank lines, a comma
    separator and a hex value WHEN it is loaded THEN every line is applied, nothing refused."""
    path = tmp_path / "hand.parm"
    path.write_text("# tuned on the bench\n\n"
                    "POS_BETA1        2.500000   # faster\n"
                    "   \n"
                    "ATT_TILT_MAX,30\n"
                    "MOT_ORDER 0x2\n"
                    "#MOT_SPIN_MIN 0.2\n")
    table = ParamTable(specs)
    assert load_params(table, path) == []
    assert table.get("POS_BETA1") == 2.5
    assert table.get("ATT_TILT_MAX") == 30.0
    assert table.get("MOT_ORDER") == 2.0
    assert table.get("MOT_SPIN_MIN") == 0.1  # commented out: untouched
    assert table.version == 3


def test_load_reports_refused_lines_and_applies_the_rest(specs, tmp_path):
    """GIVEN a file with an unknown name, an out-of-range value, a changed read-only value,
    a malformed line and two good lines WHEN it is loaded
    THEN the four bad lines come back as (name, reason), keep their old values, and the two
    good lines are applied."""
    path = tmp_path / "mixed.parm"
    path.write_text("NOT_A_PARAM      1.000000\n"
                    "POS_K            1.500000\n"
                    "POS_ETA2         0.200000\n"
                    "LOOP_RATE        250.000000\n"
                    "POS_ZETA 1 2\n"
                    "ATT_ETA5         0.300000\n")
    table = ParamTable(specs)
    refused = load_params(table, path)
    names = [n for n, _ in refused]
    assert names == ["POS_ZETA 1 2", "NOT_A_PARAM", "POS_K", "LOOP_RATE"]
    reasons = dict(refused)
    assert "unknown" in reasons["NOT_A_PARAM"]
    assert "outside" in reasons["POS_K"]
    assert "read-only" in reasons["LOOP_RATE"]
    assert "invalid line" in reasons["POS_ZETA 1 2"]
    assert table.get("POS_K") == 0.6
    assert table.get("LOOP_RATE") == 500.0
    assert table.get("POS_ZETA") == 50.0
    assert table.get("POS_ETA2") == 0.2
    assert table.get("ATT_ETA5") == 0.3


def test_load_moves_a_constraint_pair_in_any_order(specs, tmp_path):
    """GIVEN a file moving APF_D_UAV to 3 m and APF_DELTA_UAV to 4 m (the first alone would
    break d < delta) WHEN it is loaded in either line order THEN both are applied."""
    for text in ("APF_D_UAV 3\nAPF_DELTA_UAV 4\n", "APF_DELTA_UAV 4\nAPF_D_UAV 3\n"):
        path = tmp_path / "pair.parm"
        path.write_text(text)
        table = ParamTable(specs)
        assert load_params(table, path) == []
        assert (table.get("APF_D_UAV"), table.get("APF_DELTA_UAV")) == (3.0, 4.0)


# --------------------------------------------------------------------------------------------
# docs/parameters.md


def test_docs_parameters_md_is_generated_from_the_table(scn, specs, repo_root, tmp_path):
    """GIVEN the paper scenario WHEN docs/parameters.md is regenerated
    THEN the committed file equals it, and it has one table row per parameter."""
    out = tmp_path / "parameters.md"
    write_parameters_md(scn, out)
    text = out.read_text()
    assert (repo_root / "docs" / "parameters.md").read_text() == text, \
        "docs/parameters.md is stale: python -m flightstack.params > docs/parameters.md"
    rows = [ln for ln in text.splitlines() if ln.startswith("| `")]
    assert [r.split("`")[1] for r in rows] == [s.name for s in specs]
    for r in rows:  # 7 cells: escaped bars inside a cell do not split it
        assert len(re.split(r"(?<!\\)\|", r)) == 9, r


def test_module_main_prints_the_markdown(scn, repo_root):
    """GIVEN `python -m flightstack.params` WHEN run THEN it prints the Markdown, exit 0."""
    res = subprocess.run([sys.executable, "-m", "flightstack.params"], cwd=repo_root,
                         capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout == parameters_markdown(scn)


def test_motor_targets_fit_the_output_stage(scn, specs):
    """GIVEN mixers.output.OutputParams (the output stage the MOT_* parameters feed)
    WHEN it is built from the table's mot.* targets, with each writable MOT_* parameter at
    either end of its range
    THEN every OutputParams field has a parameter and validate_output_params accepts them."""
    output = pytest.importorskip("mixers.output")
    table = ParamTable(specs)
    fields = output.OutputParams._fields
    for f in fields:
        table.value_of(f"mot.{f}")  # KeyError if no parameter feeds the field
    for s in specs:
        if s.read_only or s.target.partition(".")[2] not in fields:
            continue
        for v in (s.min, s.max):
            t = ParamTable(specs)
            if not t.set(s.name, v)[0]:
                continue  # an end refused by a constraint pair (PWM min < max)
            p = output.OutputParams(**{f: t.value_of(f"mot.{f}") for f in fields})
            output.validate_output_params(p)
