"""Speed of one firmware step: the Python stages against the compiled core, side by side.

Not a test. Run from the repository root::

    python bench/firmware_step.py [--duration 5] [--reps 3] [--scenario paper]

Flies the in-process replay (``flightstack.replay.replay``: SITL core, codecs, 4 vehicle
cores) once per mode and repetition, the modes in turn (round robin, so a change of the
machine's load hits both alike), after one untimed short flight per mode (numba's cache warm).
Times every ``VehicleCore.step`` call (``time.perf_counter_ns`` around it: the firmware step
with its autopilot bookkeeping and the HIL_ACTUATOR_CONTROLS encode, not the decode or the
bus) and the whole replay. Prints per mode the median over repetitions of the mean, p50 and
p99 step time (us), the replay's real-time factor, the ratios core / stages, and the largest
difference between the two modes' firmware logs (they agree to rounding, not bit for bit: the
core's Kalman propagation applies F's zeros and ones exactly where filterpy multiplies).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from flightstack.firmware import VehicleCore
from flightstack.replay import replay
from flightstack.scenario import load_scenario

MODES = ("stages", "core")


def fly(scn, duration: float, stages: bool) -> tuple[np.ndarray, float, list]:
    """One replay: (step times in ns, replay wall s, the vehicles' firmware logs)."""
    times: list[int] = []
    original = VehicleCore.step

    def timed(self, imu, neighbours):
        t0 = time.perf_counter_ns()
        out = original(self, imu, neighbours)
        times.append(time.perf_counter_ns() - t0)
        return out

    VehicleCore.step = timed
    try:
        t0 = time.perf_counter()
        _sitl, vehicles, _info = replay(scn, duration_s=duration, stages=stages)
        wall = time.perf_counter() - t0
    finally:
        VehicleCore.step = original
    return np.array(times, dtype=float), wall, [v.firmware.firmware_log() for v in vehicles]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--duration", type=float, default=5.0, help="simulated s per flight")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    scn = load_scenario(args.scenario)
    for mode in MODES:   # warm: compile or load each mode's kernels
        fly(scn, 0.05, mode == "stages")
    stats: dict[str, list[tuple[float, float, float, float]]] = {m: [] for m in MODES}
    logs: dict[str, list] = {}
    for _ in range(args.reps):
        for mode in MODES:
            ns, wall, lg = fly(scn, args.duration, mode == "stages")
            us = ns / 1000.0
            stats[mode].append((float(us.mean()), float(np.percentile(us, 50)),
                                float(np.percentile(us, 99)), args.duration / wall))
            logs[mode] = lg
    med = {m: [statistics.median(r[k] for r in stats[m]) for k in range(4)] for m in MODES}
    print(f"scenario {args.scenario!r}, {args.duration:g} s simulated, {args.reps} reps per mode,"
          " round robin; medians over reps")
    print(f"{'mode':8s} {'mean us':>9s} {'p50 us':>9s} {'p99 us':>9s} {'replay RTF':>11s}")
    for m in MODES:
        mean, p50, p99, rtf = med[m]
        print(f"{m:8s} {mean:9.1f} {p50:9.1f} {p99:9.1f} {rtf:11.3f}")
    s, c = med["stages"], med["core"]
    print(f"core / stages: mean {c[0] / s[0]:.3f}, p50 {c[1] / s[1]:.3f}, p99 {c[2] / s[2]:.3f},"
          f" replay RTF {c[3] / s[3]:.3f}")
    worst = 0.0
    for a, b in zip(logs["stages"], logs["core"], strict=True):
        for k in a:
            if a[k].size:
                worst = max(worst, float(np.max(np.abs(a[k] - b[k]))))
    print(f"largest difference between the modes' firmware logs: {worst:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
