"""In-process replay of the firmware path (``flightstack sim --firmware``): the oracle of ``run``.

The SITL core and N vehicle cores exchange the very bytes ``run`` sends over TCP (MAVLink) and
Zenoh (the bus codec, authenticated under a key drawn for the replay), but through memory, in
lockstep: step k of every vehicle uses the bus messages of step k-1, as ``run`` does. Same code,
same bytes, same order -> same telemetry. A frame the decoder refuses (values no vehicle can
have) is dropped and the sender's last accepted message used instead, as ``Bus.wait_for`` does.
"""

from __future__ import annotations

import time

from comms.busframe import BusKey, CodecError, decode_state, encode_state, new_epoch
from flightstack.firmware import VehicleCore
from flightstack.kernels import firmware_kernel, kernel
from sitl.core import SitlCore


def replay(scn, *, duration_s: float | None = None, noise: bool | None = None,
           progress=None, signals=None, stages: bool = False, core_module=None):
    """Fly ``scn`` through the firmware path in one process.

    Returns ``(sitl_core, vehicle_cores, info)``; ``progress(t_s)`` is called now and then.
    With ``signals`` (a :class:`flightstack.record.CommandSignals`) the flight runs deferred
    and a stop signal ends it before the next world step: ``info["stopped"]`` is then the
    signal's name (else None). A signal while numba compiles raises KeyboardInterrupt.
    ``stages``: the firmware runs its Python stages (the reference) instead of the compiled
    core (:mod:`flightstack.fwcore`). ``core_module``: the core built ahead of time
    (:mod:`flightstack.aot`) the vehicles fly, as `run`'s vehicle processes do.
    """
    import contextlib
    kern = firmware_kernel(True)   # what each vehicle process compiles (no plant, no chain)
    sitl = SitlCore(scn, duration_s=duration_s, noise=noise)
    # the vehicles' sensors are as noisy as the SITL makes them
    vehicles = [VehicleCore(scn, i, kern, duration_s=duration_s, noise=sitl.world.noise,
                            stages=stages, core_module=core_module) for i in range(sitl.n)]

    def tick(s: SitlCore) -> None:
        if s.world.k % 500 == 0:
            progress(s.world.t)

    def stop() -> bool:
        return bool(signals.received)

    t0 = time.perf_counter()
    with signals.deferred() if signals is not None else contextlib.nullcontext():
        ok = lockstep(sitl, vehicles, tick=tick if progress is not None else None,
                      stop=stop if signals is not None else None)
        stopped = signals.first_name if signals is not None and signals.received else None
        if stopped is not None:
            signals.raise_now = False   # handled here: the flight ends, its record is kept
    info = {"wall_s": time.perf_counter() - t0, "ok": ok, "t_end_s": sitl.world.t,
            "stopped": stopped}
    return sitl, vehicles, info


def lockstep(sitl: SitlCore, vehicles: list[VehicleCore], *, tick=None, before=None,
             after=None, stop=None) -> bool:
    """Fly ``sitl`` and ``vehicles`` in lockstep, in memory, until the SITL is done (the loop of
    :func:`replay`); False when the world could not go on or ``stop()`` (asked before each
    world step) answered True.

    Each world step: ``tick(sitl)``, then the SITL's bytes of the step to every vehicle; per
    IMU sample of vehicle ``i`` (``v = vehicles[i]``): ``before(i, v, imu)``, its step with the
    bus messages of the previous position step (encoded and decoded under a key drawn here),
    ``after(i, v, imu, res)`` (``res`` the step's :class:`~flightstack.firmware.StepOut`); then
    the plants advance with the answers.
    """
    n = len(vehicles)
    key = BusKey.generate()
    epochs = [new_epoch() for _ in range(n)]
    prev: dict[int, bytes] = {}
    accepted: dict[int, object] = {}   # sender -> its last accepted NeighbourState
    while True:
        if stop is not None and stop():
            return False
        if tick is not None:
            tick(sitl)
        out_bytes = sitl.begin_step()
        new: dict[int, bytes] = {}
        for i, v in enumerate(vehicles):
            imus = v.feed(out_bytes[i])
            for imu in imus:
                if before is not None:
                    before(i, v, imu)
                pos_step = v.firmware.is_position_step
                neigh = {}
                if pos_step:
                    for j, b in prev.items():
                        if j == i:
                            continue
                        try:
                            accepted[j] = decode_state(b, key).msg
                        except CodecError:
                            pass
                        if j in accepted:
                            neigh[j] = accepted[j]
                res = v.step(imu, neigh)
                if after is not None:
                    after(i, v, imu, res)
                if res.publish is not None:
                    new[i] = encode_state(res.publish, key, epochs[i])
                sitl.take_actuators(i, res.actuator_bytes)
        if new:
            prev = new
        if sitl.done:
            return True
        if not sitl.end_step():
            return False


def collect(scn, sitl: SitlCore, vehicles, info: dict, mode: str, wall_s: float) -> tuple:
    """Telemetry and meta of a firmware-path flight (``run`` and the replay share it)."""
    from flightstack.gather import assemble, run_meta

    world = sitl.world
    fws = [v.firmware for v in vehicles]
    tel = assemble(world.truth_log(), [f.firmware_log() for f in fws], world.cfg.h,
                   world.cfg.psi_d, world.apf, [ob.radius_m for ob in scn.obstacles])
    meta_info = dict(world.info)
    meta_info.update(wall_s=wall_s, ok=info["ok"])
    meta = run_meta(scn, meta_info, mode)
    meta["law"] = scn.firmware.law
    meta["noise"] = world.noise
    return tel, meta


def run_replay(scn, out_dir, *, duration_s: float | None = None, noise: bool | None = None,
               progress: bool = True, csv: bool = False, plots: bool = True,
               signals=None) -> dict:
    """``flightstack sim --firmware``: replay the firmware path and write the run folder.

    ``signals`` (a :class:`flightstack.record.CommandSignals`): a stop signal in flight ends it
    and the run folder holds what was flown, ``metrics.json`` with ``completed`` false and
    ``stop_reason`` ``interrupted (SIGINT)``, no plots; before anything was flown it raises
    KeyboardInterrupt naming that."""
    import sys
    from pathlib import Path

    from flightstack.gather import write_run_folder

    def show(t_s: float) -> None:
        print(f"\r  t = {t_s:6.2f} s", end="", file=sys.stderr, flush=True)

    kernel(True)  # compile (or load the cache) before timing: the SITL's kernels
    firmware_kernel(True)  # and the vehicles'
    try:
        sitl, vehicles, info = replay(scn, duration_s=duration_s, noise=noise,
                                      progress=show if progress else None, signals=signals)
    except KeyboardInterrupt:
        if progress:
            print(file=sys.stderr)
        raise KeyboardInterrupt("before the flight was recorded (numba compiling or loading "
                                "the kernels); nothing was written") from None
    if progress:
        print(file=sys.stderr)
    if signals is not None:
        signals.raise_now = False   # from here on a signal only counts: the folder is written
    stopped = info["stopped"]
    if stopped is not None and sitl.world.n_logged == 0:
        raise KeyboardInterrupt("before the first sample; nothing was flown")
    tel, meta = collect(scn, sitl, vehicles, info, "sim-firmware", info["wall_s"])
    if stopped is None:
        return write_run_folder(Path(out_dir), tel, meta, draw=plots, csv=csv)
    meta["duration_s"] = float(tel["t"][-1])   # what was flown
    meta["stop_reason"] = f"interrupted ({stopped})"
    return write_run_folder(Path(out_dir), tel, meta, {"stop_reason": meta["stop_reason"]},
                            draw=False, csv=csv)
