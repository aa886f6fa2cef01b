"""The live fuzz soak, short: bench/fuzz_soak.py flies the paper scenario clean and under a
flood of mutated HIL, GCS and bus frames (a few thousand per port), on moved ports.

Run inside a private network namespace (the script also re-executes itself in one). The full
numbers (100,000 frames per port) are in docs/reliability.md.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.mavlink, pytest.mark.zenoh]

FRAMES = 2000


def test_short_soak_refuses_everything_and_flies_bit_identical(tmp_path, repo_root):
    """GIVEN a 1.5 s flight, clean and with >= 2000 refusable mutated frames per HIL port and
    the GCS and bus floods WHEN both end THEN no process crashed, no recorded float is
    non-finite, every record is bit-identical to the clean flight's, and the refusals were
    counted where they were made."""
    report_file = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, str(repo_root / "bench" / "fuzz_soak.py"),
                           "--frames", str(FRAMES), "--duration", "1.5", "--out",
                           str(tmp_path / "soak"), "--report", str(report_file),
                           "--hil-port", "24760", "--bus-port", "27660", "--gcs-port", "28870",
                           "--timeout", "300"],
                          capture_output=True, text=True, timeout=700)
    assert report_file.is_file(), proc.stdout[-3000:] + proc.stderr[-3000:]
    rep = json.loads(report_file.read_text())
    checks = rep["checks"]
    assert checks["no_crash"] and checks["all_finite"] and checks["bit_identical"], rep
    assert rep["arrays_compared"] > 100
    assert min(rep["hil_frames_per_port"]) >= FRAMES
    for h in rep["inbound"]["hil"]:
        assert h["vehicle_bad_frames"] > 0 and h["vehicle_refused"] > 0
        assert h["sitl_bad_frames"] > 0 and h["vehicle_imu_held"] == 0
    assert rep["inbound"]["sitl_stale_answers"] > 0
    for g in rep["inbound"]["gcs"]:
        assert g["sent"] > 0 and g["bad"] > 0 and g["refused"] > 0 and g["errors"] == 0
    for b in rep["inbound"]["bus"]:
        assert b["auth_failed"] > 0 and b["rejected"] > 0 and b["malformed"] > 0
        assert b["wrong_epoch"] > 0
