"""HIL stream injector for bench/fuzz_soak.py, loaded into `flightstack run`'s children.

The HIL TCP port takes one vehicle, so a second client cannot reach the link; the soak puts
this folder on the children's PYTHONPATH instead and Python imports this ``sitecustomize`` at
start-up. Only when ``FLIGHTSTACK_FUZZ`` is set (JSON: ``{"per_call": K, "seed": S}``) it
wraps the two HIL decoders' ``feed`` (vehicle: :class:`comms.hil.HilDecoder`, SITL:
:class:`comms.hil.ActuatorDecoder`) so that, before each chunk the socket delivered, K mutated
frames enter the decoder's byte stream -- at a frame boundary (nothing pending), as bytes a
faulty or hostile peer would have written between the genuine frames -- and sometimes a torn
frame (a lying length byte) after it, so the next step's genuine bytes must resynchronise.

Every injected frame is one the checks must refuse: garbage, frames whose CRC, length or
message id is wrong, and CRC-valid frames whose stamp is a duplicate, a jump or (SITL side)
no step's (odd microseconds) with absurd or non-finite values. Nothing a genuine peer could
send is injected, so a flight whose injected frames are all refused is bit-identical to a clean
one. The injected count is added to the decoders' counters (``vehicle_<i>.json``
``hil_inbound.injected``, ``sitl.json`` ``inbound.injected``).
"""

from __future__ import annotations

import json
import os
import random


def _install(spec: dict) -> None:
    import comms.hil as hil
    import sitl.core as core
    from comms.hil import mav
    from comms.mavframe import DEFINITIONS

    per_call = int(spec.get("per_call", 10))
    rng = random.Random(int(spec.get("seed", 0)) * 7919 + os.getpid())
    tx = mav.MAVLink(None, srcSystem=1, srcComponent=51)
    nan, inf = float("nan"), float("inf")

    def absurd() -> float:
        return rng.choice((nan, inf, -inf, 1e30, -1e9, 1e7))

    def mutate(frame: bytes) -> bytes:
        """A CRC-valid frame made invalid: CRC flipped, torn (length lies), length beyond the
        definition, or an id this end does not read."""
        b = bytearray(frame)
        how = rng.randrange(4)
        if how == 0:
            b[-1 - rng.randrange(2)] ^= 1 + rng.randrange(255)
        elif how == 1:
            return bytes(b[:rng.randrange(1, len(b) - 1)])
        elif how == 2:
            msg_id = b[7] | (b[8] << 8) | (b[9] << 16)
            top = DEFINITIONS[msg_id][0]
            if top < 255:
                b[1] = rng.randrange(top + 1, 256)
            else:
                b[-1] ^= 0x55
        else:
            b[7] = (b[7] + 1 + rng.randrange(200)) & 0xFF
        return bytes(b)

    def garbage() -> bytes:
        b = bytearray(rng.randbytes(rng.randrange(1, 64)))
        if rng.random() < 0.5:
            b[rng.randrange(len(b))] = 0xFD
        return bytes(b)

    def vehicle_frame(dec) -> bytes:
        """One frame for the vehicle's decoder (its last HIL_SENSOR stamp t)."""
        t = dec._t_imu
        far = t + 2 * hil.JUMP_MAX_US + rng.randrange(10**9)
        kind = rng.randrange(7)
        if kind == 0:
            return garbage()
        if kind == 1:   # HIL_SENSOR: a repeated or a jumping stamp, values absurd or not
            m = mav.MAVLink_hil_sensor_message(rng.choice((t, far)), absurd(), 0.0, -9.8,
                                               absurd(), 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0,
                                               0.0, absurd(), 20.0, 0x1BFF, 0)
        elif kind == 2:   # HIL_GPS: stamp of the last step (time ok at most) and no fix / lat
            m = mav.MAVLink_hil_gps_message(rng.choice((t, far)), rng.choice((0, 1, 3)),
                                            rng.choice((910000000, -2000000000)), 85455940,
                                            490000, 50, 50, 0, 0, 0, 0, 0, 16, 0, 0)
        elif kind == 3:   # truth: the last step's stamp again, or a jump; quaternion absurd
            m = mav.MAVLink_hil_state_quaternion_message(
                rng.choice((t, far)), [absurd(), 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 473977420,
                85455940, 490000, 0, 0, 0, 0, 0, 0, 0, 0)
        elif kind == 4:   # leader, far in the future
            m = mav.MAVLink_follow_target_message(
                far // 1000 % (1 << 32), 7, 473977420, 85455940, absurd(), [absurd(), 0, 0],
                [0, 0, 0], [1, 0, 0, 0], [0, 0, 0], [0, 0, 0], 0)
        elif kind == 5:   # obstacle, far in the future
            m = mav.MAVLink_obstacle_distance_3d_message(
                far // 1000 % (1 << 32), 0, mav.MAV_FRAME_LOCAL_NED, 0, absurd(), 0.0, 0.0,
                0.0, 10.0)
        else:             # a message the vehicle does not read
            m = mav.MAVLink_param_set_message(1, 1, b"MPC_XY_P", absurd(), 9)
        b = m.pack(tx)
        return mutate(b) if rng.random() < 0.6 else b

    def sitl_frame(_dec) -> bytes:
        """One frame for the SITL's decoder: answers for no step (odd stamps)."""
        kind = rng.randrange(3)
        if kind == 0:
            return garbage()
        stamp = 2 * rng.randrange(1 << 40) + 1
        controls = [rng.choice((0.5, absurd(), 1.5, -0.2)) for _ in range(4)] + [0.0] * 12
        b = mav.MAVLink_hil_actuator_controls_message(stamp, controls, 160,
                                                      rng.choice((1, 3))).pack(tx)
        return mutate(b) if kind == 2 else b

    def wrap(cls, ready, make) -> None:
        orig = cls.feed

        def feed(self, data: bytes) -> list:
            out = []
            if ready(self) and self.stream.pending == 0:
                frames = [make(self) for _ in range(per_call)]
                self._fz_count = getattr(self, "_fz_count", 0) + len(frames)
                out += orig(self, b"".join(frames))
            out += orig(self, data)
            if ready(self) and self.stream.pending == 0 and rng.random() < 0.3:
                whole = make(self)
                torn = whole[:max(1, len(whole) // 2)]
                self._fz_count = getattr(self, "_fz_count", 0) + 1
                out += orig(self, torn)
            return out

        cls.feed = feed

    # the vehicle: from its fifth step on (the stamps of the first ones are not all settled)
    wrap(hil.HilDecoder, lambda d: d._t_imu is not None and d._t_imu >= 10_000, vehicle_frame)
    # the SITL: once the vehicle's HEARTBEAT is in
    wrap(hil.ActuatorDecoder, lambda d: d.heartbeats > 0, sitl_frame)

    veh_counters = hil.HilDecoder.counters

    def counters(self) -> dict:
        return {**veh_counters(self), "injected": getattr(self, "_fz_count", 0)}

    hil.HilDecoder.counters = counters
    sitl_counters = core.SitlCore.counters

    def core_counters(self) -> dict:
        return {**sitl_counters(self),
                "injected": [getattr(d, "_fz_count", 0) for d in self.decoders]}

    core.SitlCore.counters = core_counters


if os.environ.get("FLIGHTSTACK_FUZZ"):
    _install(json.loads(os.environ["FLIGHTSTACK_FUZZ"]))
