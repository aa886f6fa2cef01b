"""The SITL behind its HIL codec: the world's samples as bytes, actuator bytes back to the plant.

No I/O: :mod:`sitl.server` moves these bytes over TCP 4560+i, :mod:`flightstack.replay` in
memory, so both step one identical world.
"""

from __future__ import annotations

import numpy as np

from comms.frames import LocalTangent
from comms.hil import ActuatorDecoder, HilEncoder, vehicle_reads_state
from sitl.sensors import eph_cm
from sitl.world import World


class SitlCore:
    """World + one HIL encoder / actuator decoder per vehicle."""

    def __init__(self, scn, *, duration_s: float | None = None, noise: bool | None = None,
                 compiled: bool = True, ground: bool | None = None) -> None:
        self.world = World(scn, duration_s=duration_s, noise=noise, compiled=compiled,
                           ground=ground)
        sp = scn.sitl
        self.tangent = LocalTangent(sp.home_lat_deg, sp.home_lon_deg, sp.home_alt_m)
        n = self.world.n
        # HIL_STATE_QUATERNION only to vehicles that read it (every vehicle flies the
        # scenario's [firmware] table)
        self.send_state = vehicle_reads_state(scn.firmware)
        self.encoders = [HilEncoder(i, self.tangent, send_state=self.send_state)
                         for i in range(n)]
        self.decoders = [ActuatorDecoder() for _ in range(n)]
        self.eph = eph_cm(self.world.sensor_model, self.world.noise)
        self.range_m = sp.obstacle_range_m
        self.omega_cmd = np.zeros((n, 4))
        self.armed = np.zeros(n, dtype=bool)
        self.answered = np.zeros(n, dtype=bool)
        self.stale_answers = 0
        #: answers of the current step refused for a value (the last valid command flown)
        self.held_answers = [0] * n
        self.omega_min = scn.airframe.omega_min
        self.omega_max = scn.airframe.omega_max
        self._omega_span = self.omega_max - self.omega_min

    @property
    def n(self) -> int:
        return self.world.n

    @property
    def done(self) -> bool:
        """True once the last sample (t = duration) has been sent and answered."""
        return self.world.k >= self.world.n_steps

    def begin_step(self) -> list[bytes]:
        """Record the truth at t_k and return each vehicle's bytes of this step."""
        self.world.record()
        self.answered[:] = False
        return [enc.step(s, self.eph, self.range_m)
                for enc, s in zip(self.encoders, self.world.samples(), strict=True)]

    def take_actuators(self, i: int, data: bytes) -> bool:
        """Decode vehicle i's bytes; True once its answer to the current step has arrived.

        Only the first answer with the step's ``time_usec`` counts; others are stale. An answer
        whose fields are out of range (:func:`comms.hil.actuators_valid`) still ends the wait
        (the vehicle will not send another) and the step keeps the last valid command.
        """
        t_now = self.world.t_usec
        for m in self.decoders[i].feed(data):
            if m.t_usec != t_now or self.answered[i]:
                self.stale_answers += 1
                continue
            self.answered[i] = True
            if not m.valid:
                # this step's answer with a field out of range: the step flies vehicle i's
                # last valid command (rotor speeds and armed state as they are)
                self.held_answers[i] += 1
                continue
            self.armed[i] = m.armed
            if m.armed:
                # comms.hil.speed_from_hil_command on the 4 floats (np.clip on a 4-vector costs
                # more than the rest of the answer): w_min + clip(c, 0, 1) (w_max - w_min)
                lo, span = self.omega_min, self._omega_span
                self.omega_cmd[i] = [lo + min(max(c, 0.0), 1.0) * span
                                     for c in m.controls[:4].tolist()]
            else:
                self.omega_cmd[i] = 0.0
        return bool(self.answered[i])

    def counters(self) -> dict:
        """Refused inbound data per vehicle (for ``sitl.json``)."""
        return {"bad_frames": [d.bad for d in self.decoders],
                "refused_answers": [d.refused for d in self.decoders],
                "held_answers": list(self.held_answers), "stale_answers": self.stale_answers}

    def end_step(self) -> bool:
        """Advance the plants with the answers; False when the flight cannot go on."""
        return self.world.step(self.omega_cmd)
