"""Speed of the firmware path, measured side by side in one run.

    python bench/run_speed.py [--duration S]

Prints, for the paper scenario over the same simulated span:
- real-time factors of `sim` (one process, compiled chain), the in-process firmware replay, and
  `run` in lockstep (SITL + 4 vehicle processes + Zenoh: peer mesh, and clients of a router
  process), and their ratios;
- `run --realtime`: per-vehicle overrun ratio and p99 loop jitter;
- where the time of one firmware step goes (cProfile of the replay, by part).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PARTS = {
    "MAVLink codec (pymavlink + comms/hil, frames)": ("pymavlink", "comms/hil.py",
                                                      "comms/frames.py"),
    "bus codec (comms/bus)": ("comms/bus.py",),
    "estimator (filterpy + flightstack/estimator)": ("filterpy", "flightstack/estimator.py"),
    "laws + observers (compiled kernels, firmware glue)": ("flightstack/distributed.py",
                                                           "flightstack/observers.py",
                                                           "flightstack/firmware.py",
                                                           "flightstack/chain.py",
                                                           "flightstack/euler.py"),
    "physics + sensors (sitl/)": ("sitl/",),
}


def _rtf_run(duration: float, realtime: bool, bus: str = "peer") -> dict:
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "flightstack", "run", "--out", d, "--duration",
               str(duration), "--no-progress", "--bus", bus] + (["--realtime"] if realtime
                                                                  else [])
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        return json.loads((Path(d) / "metrics.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args()
    from flightstack.replay import replay
    from flightstack.scenario import load_scenario
    from flightstack.sim import fly_scenario

    scn = load_scenario("paper")
    dur = args.duration
    fly_scenario(scn, duration_s=0.01)
    replay(scn, duration_s=0.01)
    _tel, info = fly_scenario(scn, duration_s=dur)
    rtf_sim = dur / info["wall_s"]
    t0 = time.perf_counter()
    replay(scn, duration_s=dur)
    rtf_replay = dur / (time.perf_counter() - t0)
    m_lock = _rtf_run(dur, realtime=False)
    m_router = _rtf_run(dur, realtime=False, bus="router")
    m_real = _rtf_run(dur, realtime=True)
    rtf_run = m_lock["realtime_factor"]
    print(f"simulated span: {dur:g} s, paper scenario, 4 vehicles")
    print(f"  sim (1 process, compiled chain)        {rtf_sim:8.2f} x real time")
    print(f"  replay (1 process, firmware path)      {rtf_replay:8.2f} x real time")
    print(f"  run lockstep (5 processes, TCP, Zenoh) {rtf_run:8.2f} x real time")
    print(f"  run lockstep, Zenoh clients of a router    {m_router['realtime_factor']:8.2f} x "
          f"real time")
    print(f"  ratios: sim/run {rtf_sim / rtf_run:.1f}, replay/run {rtf_replay / rtf_run:.2f}, "
          f"router/peer {m_router['realtime_factor'] / rtf_run:.2f}")
    lp = m_real["loop"]
    print(f"  run --realtime: RTF {m_real['realtime_factor']:.3f}, worst vehicle overrun ratio "
          f"{lp['overrun_ratio']:.4%}, worst p99 jitter {lp['jitter_p99_us']:.0f} us")
    for i, v in enumerate(lp["per_vehicle"]):
        print(f"    vehicle {i}: overrun {v['overrun_ratio']:.4%}, jitter p99 "
              f"{v['jitter_p99_us']:.0f} us, compute p50/p99 {v['compute_p50_us']:.0f}/"
              f"{v['compute_p99_us']:.0f} us")
    prof = cProfile.Profile()
    prof.enable()
    replay(scn, duration_s=2.0)
    prof.disable()
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values())
    steps = 4 * 1001
    print(f"where one vehicle step's time goes (replay, cProfile self time, {steps} steps):")
    for part, keys in PARTS.items():
        t = sum(v[2] for (f, _l, _n), v in st.stats.items() if any(k in f for k in keys))
        print(f"  {part:52s} {1e6 * t / steps:7.1f} us  ({t / total:5.1%})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
