"""Check a run folder's ground-station logs against the output stage.

    python tools/check_gcs_outputs.py RUN_DIR

For every vehicle: the range of SERVO_OUTPUT_RAW (servo1..4, us) and the largest difference
between ACTUATOR_OUTPUT_STATUS (float32) and the output stage's normalised commands recorded in
telemetry.npz at the same instant. Exit status 1 if a PWM lies outside [MOT_PWM_MIN,
MOT_PWM_MAX] of the run's meta.json/vehicle file or a difference is not zero.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil


def main(argv: list[str]) -> int:
    run = Path(argv[0])
    tel = np.load(run / "telemetry.npz")
    meta = json.loads((run / "meta.json").read_text())
    t_log = tel["t"]
    n = tel["p_W"].shape[1]
    pwm_lo = float(meta.get("pwm_min_us", 1000.0))
    pwm_hi = float(meta.get("pwm_max_us", 2000.0))
    bad = False
    for i in range(n):
        ml = mavutil.mavlink_connection(str(run / f"gcs_{i}.tlog"), dialect="ardupilotmega")
        ns = na = 0
        lo, hi, worst = np.inf, -np.inf, 0.0
        while True:
            m = ml.recv_match(type=["SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS"])
            if m is None:
                break
            if m.get_type() == "SERVO_OUTPUT_RAW":
                pwm = [m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw]
                lo, hi = min(lo, min(pwm)), max(hi, max(pwm))
                ns += 1
            else:
                j = int(np.argmin(np.abs(t_log - m.time_usec * 1e-6)))
                d = np.abs(np.float32(m.actuator[:4]) - np.float32(tel["out_norm"][j, i]))
                worst = max(worst, float(d.max()))
                na += 1
        ok = pwm_lo <= lo and hi <= pwm_hi and worst == 0.0
        bad |= not ok
        print(f"vehicle {i}: SERVO_OUTPUT_RAW {ns} samples, PWM [{lo:g}, {hi:g}] us; "
              f"ACTUATOR_OUTPUT_STATUS {na} samples, max |diff| {worst:g}  "
              f"{'ok' if ok else 'FAIL'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
