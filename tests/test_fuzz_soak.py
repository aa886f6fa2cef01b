"""The live fuzz soak, short: bench/fuzz_soak.py flies the paper scenario clean and under a
flood of mutated HIL, GCS and bus frames (a few thousand per port), on moved ports; the HIL
frames travel over TCP, written by a relay between each vehicle and the SITL.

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
    """GIVEN a 1.5 s flight, clean and with >= 2000 refusable mutated frames per port -- HIL
    written into the TCP streams by the relays the vehicles dial, GCS datagrams, bus frames --
    WHEN both end THEN no process crashed, nothing non-finite was recorded or counted by the
    firmware, every record is bit-identical to the clean flight's, the relays forwarded the
    genuine frames and wrote the mutated ones, and the receivers read and refused them."""
    report_file = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, str(repo_root / "bench" / "fuzz_soak.py"),
                           "--frames", str(FRAMES), "--duration", "1.5", "--out",
                           str(tmp_path / "soak"), "--report", str(report_file),
                           "--hil-port", "24760", "--relay-port", "24810", "--bus-port",
                           "27660", "--gcs-port", "28870", "--timeout", "300"],
                          capture_output=True, text=True, timeout=700)
    assert report_file.is_file(), proc.stdout[-3000:] + proc.stderr[-3000:]
    rep = json.loads(report_file.read_text())
    checks = rep["checks"]
    assert all(checks.values()), checks
    assert proc.returncode == 0
    assert rep["arrays_compared"] > 100
    assert rep["inbound"]["hil_ports"] == [24810 + i for i in range(4)]
    pp = rep["per_port"]
    for port in pp.values():
        assert port["crashes"] == 0 and port["non_finite_recorded"] == 0
        assert port["non_finite_firmware"] == 0 and port["bit_identical"]
    hil = pp["hil_tcp"]
    assert min(hil["sent_per_vehicle"]) >= FRAMES
    assert min(hil["written_to_vehicle"]) > 0 and min(hil["written_to_sitl"]) > 0
    assert min(hil["genuine_frames_relayed"]) > 1000
    for h in rep["inbound"]["hil"]:
        assert not h["relay"]["error"] and not h["relay"]["to_vehicle"]["unframed"]
        assert h["relay"]["to_vehicle"]["torn_frames"] > 0
        assert h["vehicle_bad_frames"] > 0 and h["vehicle_refused"] > 0
        assert h["sitl_bad_frames"] > 0 and h["vehicle_imu_held"] == 0
    assert rep["inbound"]["sitl_stale_answers"] > 0
    gcs = pp["gcs_udp"]
    assert min(gcs["sent_per_vehicle"]) >= FRAMES and min(gcs["read_by_vehicle"]) > 0
    assert all(r <= n for r, n in zip(gcs["read_by_vehicle"], gcs["sent_per_vehicle"],
                                      strict=True))
    for g in rep["inbound"]["gcs"]:
        assert g["bad"] > 0 and g["refused"] > 0 and g["errors"] == 0
    assert pp["bus"]["sent_to_mesh"] >= FRAMES
    assert min(pp["bus"]["arrived_at_vehicle_beyond_clean"]) > 0
    for b in rep["inbound"]["bus"]:
        assert b["auth_failed"] > 0 and b["rejected"] > 0 and b["malformed"] > 0
        assert b["wrong_epoch"] > 0
