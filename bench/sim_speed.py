"""Speed of ``flightstack sim``: the compiled chain kernel against the same kernel in CPython.

Not a test. Run from the repository root::

    python bench/sim_speed.py [--scenario paper] [--duration 90] [--python-duration 0.5]

Prints, side by side, simulated seconds per wall second of

(a) the kernel ``flightstack.chain.fly`` compiled with numba (``flightstack.sim.kernel()``,
    i.e. ``flightstack.accel.compile_modules`` over the unchanged math modules): median of 3
    flights of ``--duration`` s, after a first call that compiles or loads numba's disk cache
    (its wall time is printed too);
(b) the same functions in plain CPython (``compiled=False``): one short flight of
    ``--python-duration`` s, extrapolated per simulated second,

and their ratio. Everything runs in this one process, on one core (the kernel is serial).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack.scenario import load_scenario  # noqa: E402
from flightstack.sim import fly_scenario, kernel  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--duration", type=float, default=90.0, help="compiled flight, s")
    ap.add_argument("--python-duration", type=float, default=0.5, help="CPython flight, s")
    ap.add_argument("--reps", type=int, default=3, help="compiled repetitions (median)")
    a = ap.parse_args(argv)
    scn = load_scenario(a.scenario)

    # first call: compile (or load numba's on-disk cache) + a 0.5 s flight
    t0 = time.perf_counter()
    kernel(True)
    _, info0 = fly_scenario(scn, duration_s=0.5)
    first_call = time.perf_counter() - t0

    walls = []
    for _ in range(a.reps):
        _, info = fly_scenario(scn, duration_s=a.duration)
        if not info["ok"]:
            print("compiled flight did not complete", file=sys.stderr)
            return 1
        walls.append(info["wall_s"])
    wall_c = statistics.median(walls)
    rate_c = a.duration / wall_c

    _, info_py = fly_scenario(scn, duration_s=a.python_duration, compiled=False)
    wall_py = info_py["wall_s"]
    rate_py = a.python_duration / wall_py

    n = info["n_vehicles"]
    print(f"scenario {a.scenario!r}: {n} vehicles, control {1.0 / info['dt_control_s']:.0f} Hz, "
          f"plant RK4 {1.0 / info['dt_plant_s']:.0f} Hz; one core")
    print(f"first call (compile or cache load + {info0['duration_s']:g} s flight): "
          f"{first_call:.2f} s wall")
    print(f"{'':28s}{'sim s / wall s':>16s}{'wall s per sim s':>18s}  measured on")
    print(f"{'(a) compiled (numba)':28s}{rate_c:16.2f}{1.0 / rate_c:18.5f}  "
          f"median of {a.reps} x {a.duration:g} s: "
          + ", ".join(f"{w:.3f}" for w in walls) + " s")
    print(f"{'(b) plain Python (CPython)':28s}{rate_py:16.4f}{1.0 / rate_py:18.2f}  "
          f"1 x {a.python_duration:g} s: {wall_py:.2f} s")
    print(f"ratio compiled / Python: {rate_c / rate_py:.0f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
