"""Tests of flightstack.report: the PNG plots of a run folder."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from flightstack.errors import ConfigError
from flightstack.report import FIGURES, draw_report, main
from flightstack.telemetry import SERIES, save_telemetry


def random_telemetry(n: int, k: int, seed: int = 0) -> tuple[dict, dict]:
    """Every documented series with its documented shape, random but plausible values."""
    rng = np.random.default_rng(seed)
    p = n * (n - 1) // 2
    sizes = {"N": n, "P": p, "M": 1}
    tel = {"t": np.linspace(0.0, 0.01 * (k - 1), k)}
    for key, spec in SERIES.items():
        if key == "t":
            continue
        shape = (k, *(sizes.get(d, d) for d in spec.dims))
        tel[key] = rng.normal(size=shape)
    tel["rotor_sat"] = tel["rotor_sat"] > 1.0
    tel["sigma"] = (tel["sigma"] > 0).astype(float)
    for key in ("dist_uav", "dist_leader", "dist_obstacle"):
        tel[key] = np.abs(tel[key]) + 0.5
    meta = {"scenario": "random", "mode": "sim", "n_vehicles": n, "settle_window_s": 0.1,
            "radii": {"danger_uav": 1.0, "sensing_uav": 2.5, "danger_leader": 1.0,
                      "sensing_leader": 2.5, "danger_obstacle": 1.0, "sensing_obstacle": 2.5},
            "omega_min_rad_s": 0.0, "omega_max_rad_s": 900.0, "obstacle_radii_m": [2.2]}
    return tel, meta


def check_pngs(paths, run_dir):
    assert sorted(p.name for p in paths) == sorted(FIGURES)
    for p in paths:
        assert p.parent == run_dir and p.stat().st_size > 1000, p
        img = imread(p)
        # Every figure is at least 6 x 6 inches at 100 dpi.
        assert img.ndim == 3 and img.shape[0] >= 500 and img.shape[1] >= 600, (p, img.shape)
        assert img.std() > 0.01, f"{p} looks blank"


@pytest.mark.parametrize(("n", "k"), [(4, 300), (1, 2), (7, 3)])
def test_all_pngs_written(tmp_path, n, k):
    """GIVEN telemetry of N vehicles and K samples (including N=1 and K=2) WHEN the report is
    drawn THEN every PNG exists, is non-empty, and opens as a non-blank image of sensible size.
    (No time bound: speed is measured in bench/, not asserted in tests.)"""
    tel, meta = random_telemetry(n, k)
    save_telemetry(tmp_path, tel, meta, csv=False)
    paths = draw_report(tmp_path)
    check_pngs(paths, tmp_path)


def test_missing_series_skips_only_its_figure(tmp_path):
    """GIVEN telemetry without rotor speeds WHEN the report is drawn THEN every other figure is
    written and rotor_speeds.png is not."""
    tel, meta = random_telemetry(2, 20)
    del tel["omega"]
    save_telemetry(tmp_path, tel, meta, csv=False)
    names = {p.name for p in draw_report(tmp_path)}
    assert names == set(FIGURES) - {"rotor_speeds.png"}
    assert not (tmp_path / "rotor_speeds.png").exists()


def test_one_sample_is_rejected(tmp_path):
    """GIVEN telemetry of a single sample WHEN the report is drawn THEN ConfigError."""
    tel, meta = random_telemetry(2, 1)
    save_telemetry(tmp_path, tel, meta, csv=False)
    with pytest.raises(ConfigError):
        draw_report(tmp_path)


def test_module_main_exit_codes(tmp_path, capsys):
    """GIVEN a run folder and an empty folder WHEN `python -m flightstack.report` runs THEN it
    exits 0 listing the PNGs, and 2 with an error naming the missing file."""
    tel, meta = random_telemetry(2, 10)
    save_telemetry(tmp_path / "run", tel, meta, csv=False)
    assert main([str(tmp_path / "run")]) == 0
    assert "distances.png" in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty")]) == 2
    assert "telemetry.npz" in capsys.readouterr().err
