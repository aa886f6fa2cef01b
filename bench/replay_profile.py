"""Where a firmware-path replay spends its time, by source file, under cProfile.

Not a test. Profiles ``replay`` of the paper scenario (4 vehicles and the SITL in one process,
sensor noise on; kernels compiled or loaded before the profile starts) and prints the share of
the HIL codec (pymavlink, ``comms/mavframe.py``, ``comms/mavfast.py``, ``comms/hil.py``: each
file's own time, not its callees') and the files that took the most. Another tree is profiled
by importing it first::

    python bench/replay_profile.py [--duration 2]
    PYTHONPATH=TREE python bench/replay_profile.py      # TREE: e.g. `git archive main` unpacked

cProfile's overhead per Python call inflates call-heavy code (pymavlink's among it): compare
shares between trees, not against wall times.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats

CODEC_FILES = ("comms/mavframe.py", "comms/mavfast.py", "comms/hil.py")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds")
    ap.add_argument("--top", type=int, default=12, help="files listed")
    args = ap.parse_args(argv)
    import comms.hil
    from flightstack.kernels import firmware_kernel, kernel
    from flightstack.replay import replay
    from flightstack.scenario import load_scenario

    kernel(True)
    firmware_kernel(True)
    scn = load_scenario("paper")
    prof = cProfile.Profile()
    prof.enable()
    replay(scn, duration_s=args.duration, noise=True)
    prof.disable()
    st = pstats.Stats(prof)
    total = st.total_tt
    per_file: dict[str, float] = {}
    for (fn, _line, _name), (_cc, _nc, tt, _ct, _callers) in st.stats.items():
        key = "pymavlink" if "pymavlink" in fn else fn
        per_file[key] = per_file.get(key, 0.0) + tt
    codec = sum(t for f, t in per_file.items()
                if f == "pymavlink" or f.endswith(CODEC_FILES))
    print(f"tree: {comms.hil.__file__.rsplit('/comms/', 1)[0]}; {args.duration:g} s replay, "
          f"{total:.2f} s profiled")
    print(f"HIL codec (pymavlink + {', '.join(CODEC_FILES)}): {codec:.2f} s = "
          f"{100 * codec / total:.1f} %; pymavlink alone: {per_file.get('pymavlink', 0.0):.2f} s"
          f" = {100 * per_file.get('pymavlink', 0.0) / total:.1f} %")
    for f, t in sorted(per_file.items(), key=lambda kv: -kv[1])[:args.top]:
        print(f"  {100 * t / total:5.1f} %  {t:6.2f} s  {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
