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


def test_parallel_report_equals_serial(tmp_path, monkeypatch):
    """GIVEN one run folder WHEN the report is drawn by 2 worker processes and by this process
    THEN the same files are written, byte for byte, and the workers are other processes."""
    import os

    import flightstack.report as report

    tel, meta = random_telemetry(3, 200)
    save_telemetry(tmp_path, tel, meta, csv=False)
    serial = {p.name: p.read_bytes() for p in draw_report(tmp_path, workers=1)}
    for p in tmp_path.glob("*.png"):
        p.unlink()
    pids = tmp_path / "pids"
    pids.mkdir()

    def noting(draw):
        def draw_and_note(tel, meta, out):
            (pids / str(os.getpid())).touch()
            return draw(tel, meta, out)
        return draw_and_note

    # the forked workers inherit the patched table
    monkeypatch.setattr(report, "FIGURES",
                        {k: (noting(f), needs) for k, (f, needs) in report.FIGURES.items()})
    paths = draw_report(tmp_path, workers=2)
    assert [p.name for p in paths] == list(serial)
    assert {p.name: p.read_bytes() for p in paths} == serial
    workers = {int(p.name) for p in pids.iterdir()}
    assert workers and os.getpid() not in workers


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


def _bbox(fig, artist):
    fig.canvas.draw()
    return artist.get_window_extent(fig.canvas.get_renderer())


def test_distances_at_16_uavs_keep_the_legend_off_the_curves():
    """GIVEN 16 UAVs (120 pairs) WHEN the distances figure is drawn THEN the UAV-UAV panel has
    a short legend (each pair light, the minimum envelope, the closest pair named with its
    minimum) outside the axes, and the envelope is the minimum over the pairs; GIVEN 3 UAVs
    THEN every pair has its own legend entry."""
    from flightstack.report import distances_figure

    tel, meta = random_telemetry(16, 50)
    tel["dist_uav"][:] = 5.0
    tel["dist_uav"][20, 37] = 1.25  # pair 37 is the closest, at t = 0.2 s
    fig = distances_figure(tel, meta)
    ax = fig.axes[0]
    leg = ax.get_legend()
    texts = [x.get_text() for x in leg.get_texts()]
    assert len(texts) == 5, texts
    assert texts[0] == "each of 120" and texts[1] == "minimum"
    i, j = [(i, j) for i in range(16) for j in range(i + 1, 16)][37]
    assert texts[2] == f"closest: UAV {i + 1}-{j + 1} (1.25 m at 0.2 s)"
    lb, ab = _bbox(fig, leg), _bbox(fig, ax)
    assert lb.x0 >= ab.x1, "legend overlaps the axes"
    env = [ln for ln in ax.get_lines() if ln.get_label() == "minimum"][0]
    np.testing.assert_allclose(env.get_ydata(), tel["dist_uav"].min(axis=1))
    fig = distances_figure(*random_telemetry(3, 50))
    texts = [x.get_text() for x in fig.axes[0].get_legend().get_texts()]
    assert texts[:3] == ["UAV 1-2", "UAV 1-3", "UAV 2-3"]


def test_obstacles_accept_one_or_several_and_radii_from_meta():
    """GIVEN p_o as (K, 3) with obstacle_radius_m, (K, 2, 3) with obstacle_radii_m, (K, 2, 3)
    with only obstacle_radius_m, and (K, 0, 3) WHEN the obstacles are read THEN they come back
    with their radii (the list when it matches, else the single radius), none for M = 0."""
    from flightstack.telemetry import obstacles_of

    k = 10
    one = obstacles_of({"p_o": np.ones((k, 3))}, {"obstacle_radius_m": 2.2})
    assert len(one) == 1 and one[0][1] == 2.2 and one[0][0].shape == (k, 3)
    p2 = np.stack([np.zeros((k, 3)), np.ones((k, 3))], axis=1)
    two = obstacles_of({"p_o": p2}, {"obstacle_radii_m": [0.5, 1.5], "obstacle_radius_m": 9.0})
    assert [r for _, r in two] == [0.5, 1.5]
    np.testing.assert_array_equal(two[1][0], np.ones((k, 3)))
    assert [r for _, r in obstacles_of({"p_o": p2}, {"obstacle_radius_m": 1.0})] == [1.0, 1.0]
    assert obstacles_of({"p_o": np.zeros((k, 0, 3))}, {"obstacle_radii_m": []}) == []


def test_profile_draws_obstacle_circles_and_3d_has_equal_aspect():
    """GIVEN a swarm climbing 40 m over 10 m of x, a 2 m obstacle crossing it and one parked
    1000 m away WHEN the x-z profile and the 3-D view are drawn THEN the profile holds circles of
    radius 2 m only (the far obstacle is outside the swarm's box and not drawn), and the 3-D
    box aspect is proportional to the data ranges."""
    from matplotlib.patches import Circle

    from flightstack.report import profile_figure, trajectories_3d_figure

    tel, meta = random_telemetry(4, 200)
    t = tel["t"]
    tel["p_W"] = np.zeros((200, 4, 3))
    tel["p_W"][:, :, 0] = np.linspace(0.0, 10.0, 200)[:, None] + np.arange(4) * 3.0
    tel["p_W"][:, :, 2] = np.linspace(0.0, 40.0, 200)[:, None]
    tel["p_t"] = tel["p_W"][:, 0, :] - [3.0, 0.0, 0.0]
    crossing = np.column_stack([np.linspace(-5, 20, 200), np.zeros(200), np.full(200, 20.0)])
    far = np.full((200, 3), 1000.0)
    tel["p_o"] = np.stack([crossing, far], axis=1)
    meta["obstacle_radii_m"] = [2.0, 1.0]
    fig = profile_figure(tel, meta, 0, "x-z")
    circles = [p for p in fig.axes[0].patches if isinstance(p, Circle)]
    assert circles and all(c.get_radius() == 2.0 for c in circles)
    # the closest approach of the crossing obstacle to the swarm is among the circles
    d = np.linalg.norm(tel["p_W"] - crossing[:, None, :], axis=-1).min(axis=1)
    k = int(np.argmin(d))
    assert any(np.allclose(c.center, (crossing[k, 0], crossing[k, 2])) for c in circles)
    assert t.shape[0] == 200
    fig3 = trajectories_3d_figure(tel, meta)
    ax = fig3.axes[0]
    ranges = np.array([np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())])
    aspect = np.asarray(ax.get_box_aspect(), float)
    np.testing.assert_allclose(aspect / aspect.max(), ranges / ranges.max(), rtol=1e-6)
    assert ax.get_xlim()[1] < 100.0  # the far obstacle did not stretch the view


@pytest.mark.parametrize("n", [4, 16])
def test_legends_titles_and_labels_lie_inside_the_canvas(tmp_path, monkeypatch, n):
    """GIVEN N = 4 and N = 16 vehicles (16: the legends go outside the axes, to the right)
    WHEN every figure is drawn THEN each legend, axes title and axis label lies inside the
    figure's canvas (nothing clipped by the fixed layout, report.fit_layout)."""
    import flightstack.report as report

    drawn = {}
    save = report._save

    def keeping(fig, path):
        drawn[path.name] = fig
        return save(fig, path)

    monkeypatch.setattr(report, "_save", keeping)
    tel, meta = random_telemetry(n, 60)
    save_telemetry(tmp_path, tel, meta, csv=False)
    draw_report(tmp_path, workers=1)
    assert sorted(drawn) == sorted(FIGURES)
    outside = 0
    for name, fig in drawn.items():
        renderer = fig.canvas.get_renderer()
        canvas = fig.bbox
        for ax in fig.axes:
            if not ax.get_visible():
                continue
            parts = [ax.title, ax.xaxis.label, ax.yaxis.label]
            leg = ax.get_legend()
            if leg is not None:
                parts.append(leg)
                outside += leg.get_window_extent(renderer).x0 >= \
                    ax.get_window_extent(renderer).x1
            for part in parts:
                if isinstance(part, report.Figure) or not part.get_visible():
                    continue
                box = part.get_window_extent(renderer)
                if box.width == 0:   # an empty title or label
                    continue
                assert (box.x0 >= canvas.x0 and box.x1 <= canvas.x1 and box.y0 >= canvas.y0
                        and box.y1 <= canvas.y1), (name, getattr(part, "get_text",
                                                                 lambda: "legend")(), box)
    # 16 vehicles put the legends of the per-vehicle figures outside their axes
    assert (outside > 0) == (n == 16)
