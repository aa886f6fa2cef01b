"""The report plots of a run folder (``flightstack report DIR``): the paper's Fig. 3-9 equivalents.

Not a math module: it reads telemetry and writes PNGs with matplotlib's Agg canvas (no screen,
no pyplot global state). Huang et al. 2020, doi:10.1016/j.jfranklin.2020.01.014: Fig. 3-4
trajectories (``trajectories_3d``, ``profile_xz``, ``profile_yz``), Fig. 5-6 formation errors,
Fig. 7 forces and torques, Fig. 8 observer errors, Fig. 9 distances with the radii ``d`` (danger)
and ``delta`` (sensing). Vehicles are labelled ``UAV 1..N`` as in the paper (array index + 1).

A figure whose series are absent from the telemetry is not drawn; :func:`draw_report` returns
the files it wrote.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from flightstack.errors import ConfigError
from flightstack.telemetry import load_telemetry, obstacles_of, pair_list

DPI = 100
AXES = ("x", "y", "z")


def _fig(nrows: int, ncols: int = 1, size: tuple[float, float] = (9.0, 7.0),
         **kw: object) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    axs = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axs


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


#: Space left between a figure's edge and the outermost label, tick label or legend [in].
EDGE_PAD_IN = 0.08
#: Space between two neighbouring axes' decorations (labels, titles, tick labels) [in].
GAP_PAD_IN = 0.12
#: Space between the suptitle and the top row's decorations [in].
SUPTITLE_PAD_IN = 0.08


def fit_layout(fig: Figure) -> Figure:
    """Place a figure's grid of axes so that nothing is clipped or overlapping: the margins
    and the gaps between the rows and the columns are measured from what each axes has around
    it (tick labels, axis labels, title, a legend placed outside the axes: ``_legend``), then
    set once with ``subplots_adjust``. A legend inside its axes takes no room; one outside
    (:data:`LEGEND_OUTSIDE_GID`, to the right) widens the right margin of its column.

    Why not matplotlib's constrained layout: it measures the tight box of every artist of every
    axes, the curves included, in a draw pass of its own (40 % of a figure's time, profiled);
    this measures the decorations only (the curves lie inside the axes). Called once a figure
    is complete (its labels, titles and legends set); for axes in one ``GridSpec`` (every
    figure here). Returns ``fig``.
    """
    axes = [ax for ax in fig.axes if ax.get_visible() and ax.get_subplotspec() is not None]
    if not axes:
        return fig
    renderer = fig.canvas.get_renderer()
    dpi = fig.dpi
    w_in, h_in = fig.get_size_inches()
    grid = axes[0].get_subplotspec().get_gridspec()
    nrows, ncols = grid.get_geometry()
    # How far each axes' decorations reach beyond its frame, per side [in].
    left = np.zeros(ncols)
    right = np.zeros(ncols)
    top = np.zeros(nrows)
    bottom = np.zeros(nrows)
    for ax in axes:
        spec = ax.get_subplotspec()
        tight = ax.get_tightbbox(renderer, bbox_extra_artists=[], for_layout_only=True)
        frame = ax.get_window_extent(renderer)
        x1 = tight.x1
        leg = ax.get_legend()
        if leg is not None and leg.get_gid() == LEGEND_OUTSIDE_GID:
            # beside the axes, hanging down over the rows below: only its width counts
            x1 = max(x1, leg.get_window_extent(renderer).x1)
        left[spec.colspan.start] = max(left[spec.colspan.start], (frame.x0 - tight.x0) / dpi)
        right[spec.colspan.stop - 1] = max(right[spec.colspan.stop - 1],
                                           (x1 - frame.x1) / dpi)
        top[spec.rowspan.start] = max(top[spec.rowspan.start], (tight.y1 - frame.y1) / dpi)
        bottom[spec.rowspan.stop - 1] = max(bottom[spec.rowspan.stop - 1],
                                            (frame.y0 - tight.y0) / dpi)
    m_left = left[0] + EDGE_PAD_IN
    m_right = right[-1] + EDGE_PAD_IN
    m_bottom = bottom[-1] + EDGE_PAD_IN
    m_top = top[0] + EDGE_PAD_IN
    sup = fig._suptitle
    if sup is not None and sup.get_text():
        m_top = (1.0 - sup.get_position()[1]) * h_in + \
            sup.get_window_extent(renderer).height / dpi + SUPTITLE_PAD_IN + top[0]
    if ncols == 1:
        # A title is centred over its axes (an equal-aspect one too): the column's centre
        # must be half the widest title from either edge (the legend outside may push the
        # axes and its title to the left).
        half = max(ax.title.get_window_extent(renderer).width / dpi / 2.0
                   for ax in axes) + EDGE_PAD_IN
        centre = (m_left + w_in - m_right) / 2.0
        if centre < half:
            m_left += 2.0 * (half - centre)
        elif w_in - centre < half:
            m_right += 2.0 * (half - (w_in - centre))
    gap_w = max([right[c] + left[c + 1] for c in range(ncols - 1)] or [0.0]) + GAP_PAD_IN
    gap_h = max([bottom[r] + top[r + 1] for r in range(nrows - 1)] or [0.0]) + GAP_PAD_IN
    ax_w = (w_in - m_left - m_right - (ncols - 1) * gap_w) / ncols
    ax_h = (h_in - m_top - m_bottom - (nrows - 1) * gap_h) / nrows
    fig.subplots_adjust(left=m_left / w_in, right=1.0 - m_right / w_in,
                        bottom=m_bottom / h_in, top=1.0 - m_top / h_in,
                        wspace=gap_w / ax_w, hspace=gap_h / ax_h)
    return fig


def _colour(i: int) -> str:
    return f"C{i % 10}"


def _label(i: int) -> str:
    return f"UAV {i + 1}"


#: A legend with more entries than this goes outside the axes (right), so it covers no curve.
LEGEND_INSIDE_MAX = 8
#: The ``gid`` of a legend placed outside its axes (:func:`fit_layout` makes room for it).
LEGEND_OUTSIDE_GID = "legend-outside"
#: Above this many curves in a distance panel, the curves are drawn light and unlabelled, with
#: their minimum envelope and the closest pair's curve on top.
DIST_CURVES_MAX = 10


def _legend(ax: object, n_entries: int, outside: bool = False) -> None:
    if n_entries <= LEGEND_INSIDE_MAX and not outside:
        ax.legend(fontsize="small", loc="best")
        return
    leg = ax.legend(fontsize="small", ncol=max(1, (n_entries + 17) // 18), loc="upper left",
                    bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    leg.set_gid(LEGEND_OUTSIDE_GID)


def _swarm_limits(tel: Mapping[str, np.ndarray], pad: float) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners of the box holding the UAVs and the leader, padded."""
    pts = [np.asarray(tel["p_W"], float).reshape(-1, 3)]
    if "p_t" in tel:
        pts.append(np.asarray(tel["p_t"], float).reshape(-1, 3))
    allp = np.vstack(pts)
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if allp.size == 0:
        return np.full(3, -1.0), np.full(3, 1.0)
    return allp.min(axis=0) - pad, allp.max(axis=0) + pad


#: Profiles: the shorter axis range is at least this fraction of the longer one.
PROFILE_MIN_RATIO = 0.5


def _widened(a: tuple[float, float], b: tuple[float, float],
             ratio: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """The ranges ``a`` and ``b``, the shorter widened about its centre to ``ratio`` x the
    longer."""
    la, lb = a[1] - a[0], b[1] - b[0]
    if lb < ratio * la:
        c, half = (b[0] + b[1]) / 2, ratio * la / 2
        b = (c - half, c + half)
    elif la < ratio * lb:
        c, half = (a[0] + a[1]) / 2, ratio * lb / 2
        a = (c - half, c + half)
    return a, b


def _snapshot_indices(tel: Mapping[str, np.ndarray], centres: np.ndarray,
                      n_snap: int = 8) -> np.ndarray:
    """Sample indices at which an obstacle is drawn: evenly spaced in time, plus its closest
    approach to the swarm."""
    k = centres.shape[0]
    idx = set(np.linspace(0, k - 1, n_snap).round().astype(int).tolist())
    p = np.asarray(tel["p_W"], float)
    d = np.linalg.norm(p - centres[:, None, :], axis=-1).min(axis=1)
    if np.any(np.isfinite(d)):
        idx.add(int(np.nanargmin(d)))
    return np.array(sorted(idx))


def _title(meta: Mapping[str, object], what: str) -> str:
    scen = meta.get("scenario", "?")
    mode = meta.get("mode", "?")
    return f"{what} — scenario {scen} ({mode})"


def _draw_paths(ax: object, tel: Mapping[str, np.ndarray], cols: tuple[int, ...]) -> None:
    """UAV paths (start = dot) and the leader (black dashed) on the given columns."""
    p = tel["p_W"]
    for i in range(p.shape[1]):
        xs = [p[:, i, c] for c in cols]
        ax.plot(*xs, color=_colour(i), label=_label(i))
        ax.plot(*[x[:1] for x in xs], "o", color=_colour(i), ms=4)
    if "p_t" in tel:
        ax.plot(*[tel["p_t"][:, c] for c in cols], "k--", label="leader")


def _inside(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray, cols: tuple[int, ...]) -> np.ndarray:
    c = list(cols)
    return np.all((pts[:, c] >= lo[c]) & (pts[:, c] <= hi[c]), axis=1)


def trajectories_3d(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Fig. 3: 3-D paths of the UAVs and the leader (start = dot), each obstacle's centre path
    and its sphere at closest approach to the swarm; equal aspect (box scaled to the data)."""
    return _save(trajectories_3d_figure(tel, meta), out)


def trajectories_3d_figure(tel: Mapping[str, np.ndarray], meta: Mapping[str, object]) -> Figure:
    """The figure of :func:`trajectories_3d`."""
    fig = Figure(figsize=(9.0, 7.0), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    _draw_paths(ax, tel, (0, 1, 2))
    obstacles = obstacles_of(tel, meta)
    rmax = max([r for _, r in obstacles if r is not None] or [0.0])
    lo, hi = _swarm_limits(tel, 1.0 + rmax)
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    n_extra = 1
    for m, (c, r) in enumerate(obstacles):
        # Only what lies in the swarm's box (a parked obstacle far away would flatten the view).
        keep = _inside(c, lo, hi, (0, 1, 2)) & np.all(np.isfinite(c), axis=1)
        if not np.any(keep):
            continue
        name = "obstacle" if len(obstacles) == 1 else f"obstacle {m + 1}"
        ax.plot(c[keep, 0], c[keep, 1], c[keep, 2], ".", color="0.5", ms=2,
                label=f"{name} centre")
        n_extra += 1
        if r is not None and "p_W" in tel:
            d = np.linalg.norm(tel["p_W"] - c[:, None, :], axis=-1).min(axis=1)
            d[~keep] = np.inf
            k = int(np.argmin(d))
            ax.plot_wireframe(c[k, 0] + r * np.cos(u) * np.sin(v),
                              c[k, 1] + r * np.sin(u) * np.sin(v), c[k, 2] + r * np.cos(v),
                              color="0.6", lw=0.5, label=f"{name} at t = {tel['t'][k]:.1f} s")
            n_extra += 1
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(float(x) for x in np.maximum(hi - lo, 1e-6)))
    ax.set_xlabel("x (east), m")
    ax.set_ylabel("y (north), m")
    ax.set_zlabel("z (up), m")
    ax.set_title(_title(meta, "Trajectories (equal axes)"))
    _legend(ax, tel["p_W"].shape[1] + n_extra)
    return fit_layout(fig)


def _profile(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path,
             c0: int, name: str) -> Path:
    return _save(profile_figure(tel, meta, c0, name), out)


def profile_figure(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], c0: int,
                   name: str) -> Figure:
    """Paths projected on the (c0, z) plane; each obstacle's centre path and circles of its
    radius at evenly spaced times and at its closest approach (labelled with the time)."""
    from matplotlib.patches import Circle

    fig, axs = _fig(1, 1, (8.0, 6.0))
    ax = axs[0, 0]
    _draw_paths(ax, tel, (c0, 2))
    obstacles = obstacles_of(tel, meta)
    rmax = max([r for _, r in obstacles if r is not None] or [0.0])
    lo, hi = _swarm_limits(tel, 1.0 + rmax)
    cols = (c0, 2)
    n_extra = 1
    for m, (c, r) in enumerate(obstacles):
        keep = _inside(c, lo, hi, cols) & np.all(np.isfinite(c), axis=1)
        if not np.any(keep):
            continue
        label = "obstacle" if len(obstacles) == 1 else f"obstacle {m + 1}"
        ax.plot(c[keep, c0], c[keep, 2], ".", color="0.5", ms=2, label=f"{label} centre")
        n_extra += 1
        if r is None:
            continue
        idx = [k for k in _snapshot_indices(tel, c) if keep[k]]
        for q, k in enumerate(idx):
            ax.add_patch(Circle((c[k, c0], c[k, 2]), r, fill=False, color="0.45", lw=0.8,
                                alpha=0.7,
                                label=f"{label}, r = {r:g} m, at the times marked" if q == 0
                                else None))
            ax.annotate(f"{tel['t'][k]:.0f} s", (c[k, c0], c[k, 2]), fontsize="x-small",
                        color="0.35", ha="center", va="center")
        n_extra += 1
    # Equal axes; the shorter range is widened (centred) to at least PROFILE_MIN_RATIO of the
    # longer one, so that a flat or a tall swarm still fills the axes.
    (x0, x1), (z0, z1) = _widened((lo[c0], hi[c0]), (lo[2], hi[2]), PROFILE_MIN_RATIO)
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"{AXES[c0]}, m")
    ax.set_ylabel("z (up), m")
    ax.set_title(_title(meta, f"Trajectories, {name} profile"))
    ax.grid(True, alpha=0.3)
    _legend(ax, tel["p_W"].shape[1] + n_extra)
    return fit_layout(fig)


def profile_xz(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Fig. 4 (left): paths projected on the x-z plane."""
    return _profile(tel, meta, out, 0, "x-z")


def profile_yz(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Fig. 4 (right): paths projected on the y-z plane."""
    return _profile(tel, meta, out, 1, "y-z")


def _settle_line(ax: object, meta: Mapping[str, object]) -> None:
    s = meta.get("settle_window_s")
    t_end = meta.get("duration_s")
    # (a flight cut short of its scenario's window: no line beyond the data)
    if s is not None and (t_end is None or float(s) <= float(t_end)):
        ax.axvline(float(s), color="0.4", ls=":", lw=1)


def formation_errors(tel: Mapping[str, np.ndarray], meta: Mapping[str, object],
                     out: Path) -> Path:
    """Fig. 5-6: formation errors x, y, z (m) and yaw error (rad) per vehicle."""
    t, e, e_psi = tel["t"], tel["e_form_W"], tel["e_psi"]
    fig, axs = _fig(4, 1, (9.0, 9.0), sharex=True)
    for c in range(3):
        ax = axs[c, 0]
        for i in range(e.shape[1]):
            ax.plot(t, e[:, i, c], color=_colour(i), label=_label(i))
        ax.set_ylabel(f"e_{AXES[c]}, m")
    ax = axs[3, 0]
    for i in range(e_psi.shape[1]):
        ax.plot(t, e_psi[:, i], color=_colour(i), label=_label(i))
    ax.set_ylabel("e_psi, rad")
    ax.set_xlabel("t, s")
    for ax in axs[:, 0]:
        ax.grid(True, alpha=0.3)
        _settle_line(ax, meta)
    _legend(axs[0, 0], e.shape[1])
    fig.suptitle(_title(meta, "Formation errors X_i - X_t - h_i, psi_i - psi_d"
                        " (dotted: end of settle window)"))
    return _save(fit_layout(fig), out)


def _per_axis(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path,
              applied: str, commanded: str | None, unit: str, what: str,
              comp: tuple[str, ...] = AXES) -> Path:
    t, a = tel["t"], tel[applied]
    fig, axs = _fig(3, 1, (9.0, 8.0), sharex=True)
    for c in range(3):
        ax = axs[c, 0]
        for i in range(a.shape[1]):
            ax.plot(t, a[:, i, c], color=_colour(i), label=_label(i), lw=1.0)
            if commanded is not None:
                ax.plot(t, tel[commanded][:, i, c], color=_colour(i), ls="--", lw=0.8)
        ax.set_ylabel(f"{comp[c]}, {unit}")
        ax.grid(True, alpha=0.3)
    axs[2, 0].set_xlabel("t, s")
    _legend(axs[0, 0], a.shape[1])
    note = " (solid: applied, dashed: commanded)" if commanded is not None else ""
    fig.suptitle(_title(meta, what + note))
    return _save(fit_layout(fig), out)


def forces(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Fig. 7 (top): force u per world axis, applied solid, commanded (Eq. 45) dashed."""
    cmd = "u_W" if "u_W" in tel else None
    return _per_axis(tel, meta, out, "u_applied_W", cmd, "N", "Force u, world frame")


def torques(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Fig. 7 (bottom): body torque per axis, applied solid, commanded dashed."""
    cmd = "tau_B" if "tau_B" in tel else None
    return _per_axis(tel, meta, out, "tau_applied_B", cmd, "N m", "Torque tau, body frame")


def rotor_speeds(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Rotor speeds per vehicle (actual solid, commanded dashed) with the rotor limits."""
    t, w = tel["t"], tel["omega"]
    n = w.shape[1]
    ncols = 1 if n == 1 else 2
    nrows = (n + ncols - 1) // ncols
    fig, axs = _fig(nrows, ncols, (10.0, max(6.0, 2.4 * nrows + 1.0)), sharex=True)
    limits = [meta.get("omega_min_rad_s"), meta.get("omega_max_rad_s")]
    for i in range(nrows * ncols):
        ax = axs[i // ncols, i % ncols]
        if i >= n:
            ax.set_visible(False)
            continue
        for j in range(w.shape[2]):
            ax.plot(t, w[:, i, j], color=_colour(j), lw=1.0, label=f"rotor {j + 1}")
            if "omega_cmd" in tel:
                ax.plot(t, tel["omega_cmd"][:, i, j], color=_colour(j), ls="--", lw=0.6)
        for lim in limits:
            if lim is not None:
                ax.axhline(float(lim), color="r", ls=":", lw=1)
        ax.set_title(_label(i), fontsize="medium")
        ax.set_ylabel("omega, rad/s")
        ax.grid(True, alpha=0.3)
    for c in range(ncols):
        axs[nrows - 1, c].set_xlabel("t, s")
    _legend(axs[0, 0], w.shape[2])
    fig.suptitle(_title(meta, "Rotor speeds (dashed: commanded, red dotted: limits)"))
    return _save(fit_layout(fig), out)


def distances(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Fig. 9: UAV-UAV, UAV-leader, UAV-obstacle-surface distances with sensing/danger radii.

    A panel with more than DIST_CURVES_MAX curves (e.g. 28+ pairs) draws them light and
    unlabelled, the minimum over them bold, and the curve reaching that minimum in colour,
    named in the legend (outside the axes when long)."""
    return _save(distances_figure(tel, meta), out)


def distances_figure(tel: Mapping[str, np.ndarray], meta: Mapping[str, object]) -> Figure:
    """The figure of :func:`distances`."""
    t = tel["t"]
    radii = meta.get("radii") or {}
    n = tel["dist_leader"].shape[1]
    pairs = pair_list(n)
    panels = (
        ("dist_uav", "UAV-UAV", "uav", [f"UAV {i + 1}-{j + 1}" for i, j in pairs]),
        ("dist_leader", "UAV-leader", "leader", [_label(i) for i in range(n)]),
        ("dist_obstacle", "UAV-obstacle surface", "obstacle", [_label(i) for i in range(n)]),
    )
    fig, axs = _fig(3, 1, (10.0, 9.0), sharex=True)
    for ax, (key, what, kind, labels) in zip(axs[:, 0], panels, strict=True):
        d = np.asarray(tel[key], dtype=np.float64).reshape(t.shape[0], -1)
        if d.shape[1] != len(labels):  # e.g. one column per (vehicle, obstacle)
            labels = [f"{what} {c + 1}" for c in range(d.shape[1])]
        finite = np.isfinite(d)
        n_entries = 2
        envelope = False
        if d.shape[1] == 0 or not finite.any():
            note = "no pairs (one vehicle)" if kind == "uav" else "none"
            ax.text(0.5, 0.5, note, transform=ax.transAxes, ha="center")
        elif d.shape[1] <= DIST_CURVES_MAX:
            for c in range(d.shape[1]):
                ax.plot(t, d[:, c], color=_colour(c), lw=1.0, label=labels[c])
            n_entries += d.shape[1]
        else:
            ax.plot(t, d, color="0.75", lw=0.5, alpha=0.6)
            ax.plot([], [], color="0.75", lw=0.5, label=f"each of {d.shape[1]}")
            env = np.min(np.where(finite, d, np.inf), axis=1)
            env[~np.isfinite(env)] = np.nan
            ax.plot(t, env, color="k", lw=1.6, label="minimum")
            k, c = np.unravel_index(np.nanargmin(np.where(finite, d, np.nan)), d.shape)
            ax.plot(t, d[:, c], color="C3", lw=1.0,
                    label=f"closest: {labels[c]} ({d[k, c]:.2f} m at {t[k]:.1f} s)")
            n_entries += 3
            envelope = True
        for name, style in (("sensing", "--"), ("danger", ":")):
            r = radii.get(f"{name}_{kind}")
            if r is not None:
                ax.axhline(float(r), color="k", ls=style, lw=1.2, label=f"{name} {float(r):g} m")
        ax.set_ylabel(f"{what}, m")
        ax.set_title(what, fontsize="medium")
        ax.grid(True, alpha=0.3)
        _legend(ax, n_entries, outside=envelope)
    axs[2, 0].set_xlabel("t, s")
    fig.suptitle(_title(meta, "Distances (dashed: sensing radius, dotted: danger radius)"))
    return fit_layout(fig)


def observer_errors(tel: Mapping[str, np.ndarray], meta: Mapping[str, object],
                    out: Path) -> Path:
    """Fig. 8: estimation errors d_hat - d (N, world) and tau_d_hat - tau_d (N m, Euler coords)."""
    t = tel["t"]
    ef = tel["d_hat_W"] - tel["d_W"]
    et = tel["tau_d_hat"] - tel["tau_d"]
    fig, axs = _fig(3, 2, (12.0, 8.0), sharex=True)
    for c in range(3):
        for i in range(ef.shape[1]):
            axs[c, 0].plot(t, ef[:, i, c], color=_colour(i), lw=1.0, label=_label(i))
            axs[c, 1].plot(t, et[:, i, c], color=_colour(i), lw=1.0, label=_label(i))
        axs[c, 0].set_ylabel(f"force error {AXES[c]}, N")
        axs[c, 1].set_ylabel(f"torque error {('phi', 'theta', 'psi')[c]}, N m")
    for ax in axs.ravel():
        ax.grid(True, alpha=0.3)
    axs[0, 0].set_title("d_hat - d (world frame)", fontsize="medium")
    axs[0, 1].set_title("tau_d_hat - tau_d (Euler-angle coordinates)", fontsize="medium")
    axs[2, 0].set_xlabel("t, s")
    axs[2, 1].set_xlabel("t, s")
    _legend(axs[0, 0], ef.shape[1])
    fig.suptitle(_title(meta, "Disturbance observer errors"))
    return _save(fit_layout(fig), out)


def potential(tel: Mapping[str, np.ndarray], meta: Mapping[str, object], out: Path) -> Path:
    """Potential U (Eq. 10) and the tracking switch sigma_i (Eq. 42) per vehicle."""
    t = tel["t"]
    fig, axs = _fig(2, 1, (9.0, 6.0), sharex=True)
    axs[0, 0].plot(t, tel["U"], "k", lw=1.0, label="U")
    axs[0, 0].set_ylabel("U (Eq. 10), -")
    axs[0, 0].set_title(_title(meta, "Potential U and tracking switch sigma"))
    sigma = tel["sigma"]
    for i in range(sigma.shape[1]):
        # Offset each vehicle slightly so coincident steps stay readable.
        axs[1, 0].step(t, sigma[:, i] + 0.03 * i, where="post", color=_colour(i),
                       label=_label(i))
    axs[1, 0].set_ylabel("sigma_i (1: tracking), -")
    axs[1, 0].set_xlabel("t, s")
    axs[1, 0].set_ylim(-0.1, 1.1 + 0.03 * sigma.shape[1])
    for ax in axs[:, 0]:
        ax.grid(True, alpha=0.3)
    _legend(axs[0, 0], 1)
    _legend(axs[1, 0], sigma.shape[1])
    return _save(fit_layout(fig), out)


Plot = Callable[[Mapping[str, np.ndarray], Mapping[str, object], Path], Path]

# file name -> (function, series it needs)
FIGURES: dict[str, tuple[Plot, tuple[str, ...]]] = {
    "trajectories_3d.png": (trajectories_3d, ("p_W",)),
    "profile_xz.png": (profile_xz, ("p_W",)),
    "profile_yz.png": (profile_yz, ("p_W",)),
    "formation_errors.png": (formation_errors, ("e_form_W", "e_psi")),
    "forces.png": (forces, ("u_applied_W",)),
    "torques.png": (torques, ("tau_applied_B",)),
    "rotor_speeds.png": (rotor_speeds, ("omega",)),
    "distances.png": (distances, ("dist_uav", "dist_leader", "dist_obstacle")),
    "observer_errors.png": (observer_errors, ("d_W", "d_hat_W", "tau_d", "tau_d_hat")),
    "potential.png": (potential, ("U", "sigma")),
}


#: Worker processes that draw the figures (one figure per task); 1 draws them in this process.
REPORT_WORKERS = 2

_WORKER_DATA: tuple[Mapping[str, np.ndarray], Mapping[str, object], Path] | None = None


def _worker_init(arrays: Mapping[str, np.ndarray], meta: Mapping[str, object],
                 out_dir: Path) -> None:
    global _WORKER_DATA
    _WORKER_DATA = (arrays, meta, out_dir)


def _worker_draw(name: str) -> Path:
    assert _WORKER_DATA is not None
    arrays, meta, out_dir = _WORKER_DATA
    return FIGURES[name][0](arrays, meta, out_dir / name)


class PendingFigures:
    """Figures being drawn by worker processes (:func:`start_figures`); :meth:`wait` returns
    the files written, in FIGURES order."""

    def __init__(self, pool: object | None, futures: list, paths: list[Path]) -> None:
        self._pool = pool
        self._futures = futures
        self._paths = paths

    def wait(self) -> list[Path]:
        """Block until every figure is written (re-raising a worker's error); the files."""
        if self._pool is None:
            return self._paths
        try:
            return [f.result() for f in self._futures]
        finally:
            self._pool.shutdown()
            self._pool = None


def start_figures(tel: Mapping[str, np.ndarray], meta: Mapping[str, object],
                  out_dir: str | Path, workers: int | None = None) -> PendingFigures:
    """Start drawing every figure of :data:`FIGURES` whose series are present: in ``workers``
    forked processes (default :data:`REPORT_WORKERS`, at most ``os.cpu_count()``; they inherit
    the arrays, nothing is pickled but the names and paths), one figure per task, while the
    caller goes on (``sim`` writes the telemetry meanwhile). 1, a platform without ``fork`` or
    a daemonic process (a multiprocessing.Pool or Dask worker may not start children) draws
    them here, one by one, before returning. The files are the same either way.
    """
    import multiprocessing
    import os

    out_dir = Path(out_dir)
    if np.asarray(tel["t"]).shape[0] < 2:
        raise ConfigError(str(out_dir), "t", np.asarray(tel["t"]).shape,
                          "a report needs at least 2 samples")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in tel.items()}
    names = [name for name, (_, needs) in FIGURES.items() if all(k in arrays for k in needs)]
    if workers is None:
        workers = min(REPORT_WORKERS, os.cpu_count() or 1)
    workers = min(workers, len(names))
    if (workers > 1 and "fork" in multiprocessing.get_all_start_methods()
            and not multiprocessing.current_process().daemon):
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("fork")
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                   initializer=_worker_init, initargs=(arrays, meta, out_dir))
        return PendingFigures(pool, [pool.submit(_worker_draw, n) for n in names], [])
    return PendingFigures(None, [], [FIGURES[n][0](arrays, meta, out_dir / n) for n in names])


def draw_figures(tel: Mapping[str, np.ndarray], meta: Mapping[str, object],
                 out_dir: str | Path, workers: int | None = None) -> list[Path]:
    """Draw every figure of :data:`FIGURES` whose series are present; return the files written
    (:func:`start_figures`, waited for)."""
    return start_figures(tel, meta, out_dir, workers).wait()


def draw_report(run_dir: str | Path, workers: int | None = None) -> list[Path]:
    """Load the telemetry of ``run_dir`` and write the report PNGs there; return their paths
    (``workers``: see :func:`draw_figures`)."""
    tel, meta = load_telemetry(run_dir)
    return draw_figures(tel, meta, run_dir, workers=workers)


def main(argv: list[str] | None = None) -> int:
    """``python -m flightstack.report DIR``: draw the report of a run folder."""
    parser = argparse.ArgumentParser(prog="python -m flightstack.report", description=__doc__)
    parser.add_argument("run_dir", type=Path)
    args = parser.parse_args(argv)
    try:
        paths = draw_report(args.run_dir)
    except ConfigError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    for p in paths:
        sys.stdout.write(f"{p}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
