"""Telemetry files of a run folder: ``telemetry.npz``, ``telemetry.csv`` and ``meta.json``.

Not a math module: it reads and writes files (numpy, json, csv). The simulator (``flightstack
sim``) and the multi-process ``flightstack run`` both hand a dict of numpy arrays sampled every
``dt_log_s`` to :func:`save_telemetry`; :mod:`flightstack.metrics` and :mod:`flightstack.report`
read them back with :func:`load_telemetry`.

Symbols (Huang et al. 2020, doi:10.1016/j.jfranklin.2020.01.014) -> series:
``X_i`` -> ``p_W[:, i]``, ``X_dot_i`` -> ``v_W[:, i]``, ``Theta_i`` -> ``Theta[:, i]``,
``u_i`` (Eq. 45) -> ``u_W``, ``tau_i`` -> ``tau_B`` (body) / ``tau_d`` (Euler-angle coordinates),
``d_i``, ``d_hat_i`` -> ``d_W``, ``d_hat_W``, ``U`` (Eq. 10) -> ``U``, ``sigma_i`` (Eq. 42) ->
``sigma``, ``X_t`` -> ``p_t``, ``X_o`` -> ``p_o``, ``X_i - X_t - h_i`` -> ``e_form_W``.

Shapes use K samples, N vehicles and P = N(N-1)/2 pairs ordered (0,1), (0,2), ..., (N-2,N-1).
The table :data:`SERIES` is the single description of every series; ``docs/telemetry.md``
restates it for readers.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from flightstack.errors import ConfigError

TELEMETRY_NPZ = "telemetry.npz"
TELEMETRY_CSV = "telemetry.csv"
META_JSON = "meta.json"

XYZ = ("x", "y", "z")
EULER = ("phi", "theta", "psi")


class Series(NamedTuple):
    """Description of one telemetry series.

    ``dims`` lists the axes after the sample axis K: ``"N"`` vehicles, ``"P"`` vehicle pairs,
    or an integer component count; ``components`` names the last axis when it is a vector.
    """

    dims: tuple
    unit: str
    frame: str
    description: str
    components: tuple = ()


SERIES: dict[str, Series] = {
    "t": Series((), "s", "-", "simulated time of the sample"),
    "p_W": Series(("N", 3), "m", "W (ENU)", "position X_i", XYZ),
    "v_W": Series(("N", 3), "m/s", "W (ENU)", "velocity X_dot_i", XYZ),
    "Theta": Series(("N", 3), "rad", "Euler ZYX", "attitude [phi, theta, psi]", EULER),
    "Theta_d": Series(("N", 3), "rad", "Euler ZYX", "attitude setpoint", EULER),
    "u_W": Series(("N", 3), "N", "W (ENU)", "commanded force u_i (Eq. 45)", XYZ),
    "u_applied_W": Series(("N", 3), "N", "W (ENU)", "force actually produced", XYZ),
    "thrust": Series(("N",), "N", "B z", "applied collective thrust"),
    "tau_B": Series(("N", 3), "N m", "B (FLU)", "commanded body torque", XYZ),
    "tau_applied_B": Series(("N", 3), "N m", "B (FLU)", "body torque actually produced", XYZ),
    "omega": Series(("N", 4), "rad/s", "rotor", "rotor speeds (actual)"),
    "omega_cmd": Series(("N", 4), "rad/s", "rotor", "rotor speeds (commanded)"),
    "rotor_sat": Series(("N", 4), "bool", "rotor", "mixer saturation flag per rotor"),
    "d_W": Series(("N", 3), "N", "W (ENU)", "true disturbance force d_i", XYZ),
    "d_hat_W": Series(("N", 3), "N", "W (ENU)", "estimated disturbance force", XYZ),
    "tau_d": Series(("N", 3), "N m", "Euler-angle coordinates", "true disturbance torque",
                    EULER),
    "tau_d_hat": Series(("N", 3), "N m", "Euler-angle coordinates",
                        "estimated disturbance torque", EULER),
    "U": Series((), "-", "-", "potential U (Eq. 10)"),
    "p_t": Series((3,), "m", "W (ENU)", "leader position X_t", XYZ),
    "v_t": Series((3,), "m/s", "W (ENU)", "leader velocity", XYZ),
    "p_o": Series(("M", 3), "m", "W (ENU)", "obstacle centres X_o (M obstacles)", XYZ),
    "e_form_W": Series(("N", 3), "m", "W (ENU)", "formation error X_i - X_t - h_i", XYZ),
    "e_form": Series(("N",), "m", "-", "norm of e_form_W"),
    "e_psi": Series(("N",), "rad", "-", "yaw error psi_i - psi_d"),
    "dist_uav": Series(("P",), "m", "-", "distance between UAV pairs (centres)"),
    "dist_leader": Series(("N",), "m", "-", "distance UAV - leader (centres)"),
    "dist_obstacle": Series(("N",), "m", "-",
                            "distance UAV centre - nearest obstacle SURFACE (inf: none)"),
    "sigma": Series(("N",), "-", "-", "1 when UAV i tracks the formation (sigma_i, Eq. 42)"),
}


def pair_list(n: int) -> list[tuple[int, int]]:
    """The vehicle pairs in the order of ``dist_uav``'s columns: (0,1), (0,2), ..., (n-2,n-1)."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def n_from_pairs(p: int) -> int:
    """Invert P = N(N-1)/2; raises ValueError when ``p`` is not a triangular number."""
    n = int(round((1.0 + math.sqrt(1.0 + 8.0 * p)) / 2.0))
    if n * (n - 1) // 2 != p:
        raise ValueError(f"{p} is not N(N-1)/2 for any N")
    return n


def jsonable(x: object) -> object:
    """Convert numpy scalars/arrays, tuples and Paths for ``json``; NaN and inf become None."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        f = float(x)
        return f if math.isfinite(f) else None
    if isinstance(x, Path):
        return str(x)
    return x


def _json_text(obj: object) -> str:
    return json.dumps(jsonable(obj), indent=2, allow_nan=False)


def as_stored(obj: object) -> object:
    """``obj`` as :func:`write_json` stores it and ``json.load`` reads it back (NaN/inf as
    None, numpy scalars as Python numbers, tuples as lists, paths as strings)."""
    return json.loads(_json_text(obj))


def write_json(path: Path, obj: object) -> Path:
    """Write ``obj`` as indented JSON with ``allow_nan=False`` (NaN/inf written as null)."""
    path = Path(path)
    path.write_text(_json_text(obj) + "\n")
    return path


def _column_suffixes(key: str, shape: tuple[int, ...]) -> list[str]:
    """Column-name suffixes of one series, C order over the axes after K.

    ``p_W`` (K,N,3) -> ``[0].x``...; ``omega`` (K,N,4) -> ``[0][3]``; ``dist_uav`` (K,P) ->
    ``[0-1]``; ``p_t`` (K,3) -> ``.x``; a scalar series -> ``""``.
    """
    spec = SERIES.get(key)
    parts: list[list[str]] = []
    for axis, size in enumerate(shape):
        last = axis == len(shape) - 1
        if spec is not None and last and spec.components and len(spec.components) == size:
            parts.append(["." + c for c in spec.components])
        elif spec is not None and axis < len(spec.dims) and spec.dims[axis] == "P":
            parts.append([f"[{i}-{j}]" for i, j in pair_list(n_from_pairs(size))])
        else:
            parts.append([f"[{i}]" for i in range(size)])
    names = [""]
    for options in parts:
        names = [a + b for a in names for b in options]
    return names


def _ordered_keys(tel: Mapping[str, np.ndarray]) -> list[str]:
    known = [k for k in SERIES if k in tel]
    return known + [k for k in tel if k not in SERIES]


def _check(tel: Mapping[str, object], where: str) -> dict[str, np.ndarray]:
    if "t" not in tel:
        raise ConfigError(where, "t", None, "telemetry needs the time series 't'")
    out = {k: np.asarray(v) for k, v in tel.items()}
    t = out["t"]
    if t.ndim != 1 or t.shape[0] < 1:
        raise ConfigError(where, "t", t.shape, "'t' must be a non-empty 1-D array")
    k_samples = t.shape[0]
    for k, a in out.items():
        if not k.isidentifier():
            raise ConfigError(where, k, None, "series names must be identifiers")
        if a.ndim < 1 or a.shape[0] != k_samples:
            raise ConfigError(where, k, a.shape, f"first axis must be the {k_samples} samples")
        if a.dtype == object:
            raise ConfigError(where, k, a.dtype, "series must be numeric or bool arrays")
    return out


def check_out_dir(out: Path) -> None:
    """Raise ConfigError unless ``out`` is (or can be made) a writable directory (the run
    folder of ``sim`` and ``run``, checked before anything is flown)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", "out", str(out), "exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".flightstack-write-test"
        probe.write_bytes(b"x")
        probe.unlink()
    except OSError as exc:
        raise ConfigError("--out", "out", str(out),
                          f"cannot write there: {exc.strerror or exc}") from None


def save_telemetry(run_dir: str | Path, tel: Mapping[str, np.ndarray],
                   meta: Mapping[str, object], csv: bool = False) -> Path:
    """Write ``telemetry.npz`` (compressed), ``meta.json`` and, with ``csv``, ``telemetry.csv``.

    Every reader (metrics, report) uses the npz; the CSV is a spreadsheet view written only on
    request (``--csv``: 26 MB and seconds of formatting for the 90 s paper flight).
    Every array's first axis is the K samples of ``tel['t']``. The CSV has one row per sample
    and one column per scalar series (``t``, ``p_W[2].x``, ``omega[0][3]``, ``dist_uav[0-1]``,
    ``Theta[1].psi``); bool series are written as 0/1. Returns the path of ``telemetry.npz``.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    arrays = _check(tel, str(run_dir / TELEMETRY_NPZ))
    npz_path = run_dir / TELEMETRY_NPZ
    write_npz(npz_path, arrays)
    write_json(run_dir / META_JSON, dict(meta))
    if csv:
        write_csv(run_dir / TELEMETRY_CSV, arrays)
    return npz_path


#: zlib level of ``telemetry.npz``'s members. ``np.savez_compressed`` uses zlib's default (6);
#: level 1 writes the 90 s paper flight's telemetry in a fraction of the time for a slightly
#: larger file (docs/performance.md, "The whole `flightstack sim` command").
NPZ_COMPRESS_LEVEL = 1


def write_npz(path: Path, arrays: Mapping[str, np.ndarray],
              level: int = NPZ_COMPRESS_LEVEL) -> Path:
    """Write ``arrays`` as a compressed ``.npz``: a zip archive of one ``NAME.npy`` member per
    array (numpy's format, no pickles), deflated at zlib ``level``, what ``np.savez_compressed``
    writes at its fixed level; ``np.load`` reads it."""
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=level) as zf:
        for name, a in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(a), allow_pickle=False)
    return Path(path)


def csv_columns(tel: Mapping[str, np.ndarray]) -> tuple[list[str], np.ndarray]:
    """The CSV header and the (K, C) float matrix of :func:`save_telemetry`'s CSV."""
    names: list[str] = []
    cols: list[np.ndarray] = []
    for key in _ordered_keys(tel):
        a = np.asarray(tel[key])
        flat = a.reshape(a.shape[0], -1).astype(np.float64)
        names.extend(key + s for s in _column_suffixes(key, a.shape[1:]))
        cols.append(flat)
    return names, np.concatenate(cols, axis=1)


def write_csv(path: Path, tel: Mapping[str, np.ndarray]) -> Path:
    """Write the spreadsheet view of ``tel`` (see :func:`save_telemetry`)."""
    names, matrix = csv_columns(tel)
    # %.10g: float64 series carry ~1e-10 relative resolution, ample for plots and spreadsheets.
    np.savetxt(path, matrix, fmt="%.10g", delimiter=",", header=",".join(names), comments="")
    return Path(path)


def load_telemetry(run_dir: str | Path,
                   required: Iterable[str] = ("t",)) -> tuple[dict[str, np.ndarray], dict]:
    """Read ``telemetry.npz`` and ``meta.json`` from ``run_dir``.

    Raises :class:`~flightstack.errors.ConfigError` naming the file when either file is
    missing or unreadable, or when a series of ``required`` is absent.
    """
    run_dir = Path(run_dir)
    npz_path = run_dir / TELEMETRY_NPZ
    meta_path = run_dir / META_JSON
    for p in (npz_path, meta_path):
        if not p.is_file():
            raise ConfigError(str(p), "-", None, "file not found (is this a run folder?)")
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            tel = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(str(npz_path), "-", None, f"not a readable .npz file: {exc}") from exc
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(str(meta_path), "-", None, f"not readable JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise ConfigError(str(meta_path), "-", type(meta).__name__, "must hold a JSON object")
    for key in ("t", *required):
        if key not in tel:
            raise ConfigError(str(npz_path), key, None, "series absent from telemetry")
    return _check(tel, str(npz_path)), meta


def require(tel: Mapping[str, np.ndarray], keys: Iterable[str],
            where: str = TELEMETRY_NPZ) -> None:
    """Raise :class:`ConfigError` for the first of ``keys`` absent from ``tel``."""
    for key in keys:
        if key not in tel:
            raise ConfigError(where, key, None, "series absent from telemetry")


def obstacles_of(tel: Mapping[str, np.ndarray],
                 meta: Mapping[str, object]) -> list[tuple[np.ndarray, float | None]]:
    """The obstacles of a run as ``[(centres (K, 3), radius or None), ...]``.

    ``p_o`` is (K, 3) (one obstacle) or (K, M, 3) (M obstacles, M may be 0); radii come from
    meta ``obstacle_radii_m`` (a list), else ``obstacle_radius_m`` (one radius for all).
    """
    if "p_o" not in tel:
        return []
    p_o = np.asarray(tel["p_o"], dtype=np.float64)
    centres = [p_o] if p_o.ndim == 2 else [p_o[:, m, :] for m in range(p_o.shape[1])]
    radii = meta.get("obstacle_radii_m")
    if not isinstance(radii, (list, tuple)) or len(radii) != len(centres):
        r = meta.get("obstacle_radius_m")
        radii = [r] * len(centres)
    return [(c, None if r is None else float(r)) for c, r in zip(centres, radii, strict=True)]
