"""Where `flightstack sim`'s compiled kernel spends its time, by function, with Linux perf.

Not a test. Run from the repository root (needs the ``perf`` tool and the right to profile
one's own processes)::

    python bench/kernel_perf.py [--scenario paper] [--duration 200] [--record 3] [--top 30]

perf sees numba's machine code as anonymous ``[JIT]`` memory. This script compiles the kernels
into a fresh numba cache (so every library still holds its LLVM module; about 40 s), writes a
perf map (``/tmp/perf-<pid>.map``: every function defined in every compiled library at its
address, its size up to the next one), flies one warm-up step, freezes the garbage collector
(the compile's garbage is not the flight's), then flies ``--duration`` simulated seconds while
``perf record -p`` samples it for ``--record`` wall seconds (starting one second in, after
the trajectories are built), and prints ``perf report`` by symbol. ``NRT_incref`` /
``NRT_decref`` are numba's reference counts, ``NRT_MemInfo_alloc_aligned`` / ``malloc`` /
``_int_free`` its array allocation.
"""

from __future__ import annotations

import argparse
import gc
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def write_perf_map(kern) -> int:
    """``/tmp/perf-<pid>.map`` from every compiled library of ``kern``; returns the entries."""
    addr_name: dict[int, str] = {}
    for disp in kern.functions().values():
        for cres in getattr(disp, "overloads", {}).values():
            lib = cres.library
            try:
                mod = lib._final_module
            except AttributeError:
                continue
            for f in mod.functions:
                if f.is_declaration:
                    continue
                try:
                    addr = lib.get_pointer_to_function(f.name)
                except Exception:   # noqa: BLE001 - a symbol the engine does not export
                    continue
                if addr:
                    addr_name[addr] = f.name
    addrs = sorted(addr_name)
    with open(f"/tmp/perf-{os.getpid()}.map", "w") as fh:
        for a, b in zip(addrs, addrs[1:] + [addrs[-1] + 4096], strict=True):
            name = addr_name[a]
            # numba's mangled names: keep the qualified part
            short = name[3:].split("E")[0] if name.startswith("_ZN") else name
            fh.write(f"{a:x} {min(b - a, 1 << 20):x} {short}\n")
    return len(addrs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--duration", type=float, default=200.0, help="simulated s flown")
    ap.add_argument("--record", type=float, default=3.0, help="wall s sampled")
    ap.add_argument("--top", type=int, default=30)
    a = ap.parse_args(argv)
    os.environ["FLIGHTSTACK_CACHE_DIR"] = tempfile.mkdtemp(prefix="kernel-perf-")
    from flightstack.scenario import load_scenario
    from flightstack.sim import fly_scenario, kernel

    scn = load_scenario(a.scenario)
    kern = kernel(True)
    fly_scenario(scn, duration_s=0.01)
    print(f"perf map: {write_perf_map(kern)} functions", file=sys.stderr)
    gc.collect()
    gc.freeze()
    data = Path(tempfile.mkdtemp(prefix="kernel-perf-data-")) / "perf.data"
    rec: list[subprocess.CompletedProcess] = []

    def record() -> None:
        time.sleep(1.0)
        rec.append(subprocess.run(["perf", "record", "-F", "4000", "-p", str(os.getpid()),
                                   "-o", str(data), "--", "sleep", str(a.record)],
                                  capture_output=True, text=True))

    t = threading.Thread(target=record)
    t.start()
    _, info = fly_scenario(scn, duration_s=a.duration)
    t.join()
    print(f"flight: {a.duration:g} s simulated in {info['wall_s']:.2f} s "
          f"({a.duration / info['wall_s']:.1f}x)", file=sys.stderr)
    if info["wall_s"] < 1.0 + a.record:
        print("warning: the flight ended before the sampling did (raise --duration)",
              file=sys.stderr)
    if not rec or rec[0].returncode != 0:
        print(rec[0].stderr if rec else "perf did not run", file=sys.stderr)
        return 1
    rep = subprocess.run(["perf", "report", "-i", str(data), "--sort", "sym", "--stdio"],
                         capture_output=True, text=True)
    rows = [ln for ln in rep.stdout.splitlines() if ln.strip() and not ln.startswith("#")]
    print("\n".join(rows[: a.top]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
