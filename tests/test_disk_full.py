"""The run folder's disk fills during a flight: what `flightstack run` says, keeps and exits with.

A real `flightstack run` (paper scenario, 4 s, moved ports) writes to a small tmpfs mounted in a
private mount namespace held by a keeper process (`unshare -m ... sleep`); the run joins it with
`nsenter -m`, and this test reaches the same files through ``/proc/KEEPER/root``. About a second
into the flight another process (this test) fills the tmpfs. Run inside a private network
namespace (see tests/test_run.py); needs root (mount) and util-linux.

Unit tests of the pieces (no flight): a record whose write fails keeps whole rows only, and a
conversion to ``.npz`` that cannot be written leaves its record as it was.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from flights import kill_pids, paper_on_ports, pid_alive

from flightstack import record
from flightstack.record import RecordWriter, read_record, record_to_npz

HIL_PORT, BUS_PORT, GCS_PORT = 15760, 16660, 19870
#: the 4 s flight's estimate is 23.3 MB (run._disk_need_bytes): room to pass the check
TMPFS = "32m"
DURATION_S = 4.0
EXIT_DISK_FULL = 28

needs_mount = pytest.mark.skipif(
    os.geteuid() != 0 or not (shutil.which("unshare") and shutil.which("nsenter")),
    reason="needs root and unshare(1)/nsenter(1) for a private tmpfs")


def fill(path: Path) -> int:
    """Write ``path`` until the file system is full (1 MB, then 4 kB, then 64-byte writes);
    return the bytes written."""
    written = 0
    with open(path, "wb", buffering=0) as fh:
        for size in (1 << 20, 4096, 64):
            try:
                while True:
                    written += fh.write(b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
    return written


@pytest.fixture
def small_disk(tmp_path):
    """A TMPFS tmpfs in a mount namespace of its own: (the path inside it, the same folder as
    this process sees it, the nsenter prefix of a command run there). The keeper is killed by
    PID at the end (the tmpfs goes with it)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    keeper = subprocess.Popen(
        ["unshare", "-m", "--propagation", "private", "sh", "-c",
         f"mount -t tmpfs -o size={TMPFS} none {mnt} && touch {mnt}/.ready && exec sleep 900"],
        stdin=subprocess.DEVNULL)
    seen = Path(f"/proc/{keeper.pid}/root") / str(mnt).lstrip("/")
    try:
        deadline = time.monotonic() + 10
        while not (seen / ".ready").exists():
            assert keeper.poll() is None and time.monotonic() < deadline, "no tmpfs"
            time.sleep(0.02)
        yield mnt, seen, ["nsenter", "-t", str(keeper.pid), "-m", "--"]
    finally:
        keeper.kill()
        keeper.wait()


@needs_mount
@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_disk_full_in_flight_is_named_once_and_keeps_every_record(tmp_path, repo_root,
                                                                   small_disk):
    """GIVEN a 4 s run whose --out (a 32 MB tmpfs) passes the up-front check
    WHEN another process fills that disk at t > 1 s
    THEN within 5 s of the fill the console says once "No space left on device" with the run
    folder's path; every process is gone within 5 s; `run` exits 28 (disk full); it prints the
    recovery command and writes nothing more (no metrics.json, telemetry.npz); no log holds a
    traceback; no empty or temporary file is left; and every record (`sitl_truth`, each
    `vehicle_<i>`, as .rec or .npz) is readable, holds whole rows only, starts at t = 0 with
    no gap and reaches within 0.1 s of the flight's progress at the fill."""
    mnt, seen, nsenter = small_disk
    scn = paper_on_ports(tmp_path, repo_root, HIL_PORT, BUS_PORT, GCS_PORT)
    out_in, out = mnt / "run", seen / "run"
    proc = subprocess.Popen(
        [*nsenter, sys.executable, "-m", "flightstack", "run", "--scenario", str(scn),
         "--out", str(out_in), "--duration", str(DURATION_S), "--no-progress", "--no-plots"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        env=dict(os.environ, PYTHONPATH=str(repo_root)))
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(target=lambda: lines.extend((time.monotonic(), ln)
                                                          for ln in proc.stdout), daemon=True)
    reader.start()
    pids: dict = {}
    try:
        deadline = time.monotonic() + 300
        t_fill_s = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                t_fill_s = json.loads((out / "status.json").read_text())["t_s"]
            except (OSError, ValueError, KeyError):
                t_fill_s = None
            if t_fill_s is not None and t_fill_s > 1.0:
                break
            time.sleep(0.05)
        assert t_fill_s is not None and t_fill_s > 1.0, "".join(ln for _, ln in lines)
        pids = json.loads((out / "pids.json").read_text())
        t0 = time.monotonic()
        assert fill(seen / "filler") > 0
        proc.wait(timeout=60)
        gone_s = max(0.0, _wait_gone(pids.values(), 10.0, since=t0))
        reader.join(10)
        stdout = "".join(ln for _, ln in lines)

        # the console: the cause with the path, within 5 s, once; no line twice
        said = [t for t, ln in lines if "No space left on device" in ln]
        assert len(said) == 1, stdout
        assert said[0] - t0 <= 5.0, (said[0] - t0, stdout)
        assert f"error: {out_in}: No space left on device" in stdout, stdout
        texts = [ln for _, ln in lines]
        assert len(texts) == len(set(texts)), stdout
        assert f"`flightstack report {out_in}`" in stdout, stdout
        assert "Traceback" not in stdout and "did not stop" not in stdout, stdout
        # how it ended
        assert proc.returncode == EXIT_DISK_FULL, stdout
        assert gone_s <= 5.0, gone_s
        assert not any(pid_alive(p) for p in pids.values())
        # what is left: nothing empty or half written, nothing written after the fill
        for f in out.iterdir():
            assert not f.name.endswith(".tmp") and ".tmp." not in f.name, f.name
            if f.suffix in (".json", ".npz", ".rec"):
                assert f.stat().st_size > 0, f.name
            if f.suffix == ".log":
                assert "Traceback" not in f.read_text(errors="replace"), f.name
        assert not (out / "metrics.json").exists() and not (out / "telemetry.npz").exists()
        for name in ["sitl_truth", *(f"vehicle_{i}" for i in range(4))]:
            npz, rec = out / f"{name}.npz", out / f"{name}.rec"
            assert npz.is_file() != rec.is_file(), name      # exactly one of them
            if rec.is_file():
                head = rec.read_bytes().partition(b"\n")[0]
                width = sum(int(np.prod(s)) for _k, s in json.loads(head)["fields"])
                body = rec.stat().st_size - len(head) - 1
                assert body % (8 * width) == 0, (name, body, width)   # whole rows only
                arrays = read_record(rec)
            else:
                with np.load(npz) as z:
                    arrays = {k: z[k] for k in z.files}
            t = arrays["t"]
            assert all(len(v) == len(t) for v in arrays.values()), name
            assert t[0] == 0.0, name
            np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9, err_msg=name)   # no gap
            assert t[-1] >= t_fill_s - 0.1 - 1e-9, (name, t[-1], t_fill_s)
            assert t[-1] < DURATION_S - 0.5, (name, t[-1])   # the flight did stop
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        kill_pids(pids.values())


def _wait_gone(pids, limit_s: float, since: float) -> float:
    """Seconds from ``since`` until every PID of ``pids`` is gone (at most ``limit_s`` more)."""
    t_lim = time.monotonic() + limit_s
    while any(pid_alive(p) for p in pids) and time.monotonic() < t_lim:
        time.sleep(0.05)
    return time.monotonic() - since


def test_a_record_whose_write_fails_keeps_whole_rows_only(tmp_path, monkeypatch):
    """GIVEN a record with 7 rows written WHEN the next chunk's write stops part-way with ENOSPC
    (a row torn) THEN the error names the file, the file holds the 7 rows and the whole rows of
    the failed chunk that got in, bit for bit, nothing torn; later appends raise the same error
    and add nothing, even when the disk has room again."""
    rng = np.random.default_rng(2)
    log = {"t": rng.normal(size=10), "p_W": rng.normal(size=(10, 4, 3))}
    path = tmp_path / "x.rec"
    w = RecordWriter(path, {"t": (), "p_W": (4, 3)})
    w.append(log, 7)
    real_write = os.write
    budget = [8 * 13 * 2 + 40]          # two whole rows of the next chunk and part of a third

    def full_disk(fd, data):
        if budget[0] <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = real_write(fd, bytes(data[:budget[0]]))
        budget[0] -= n
        return n

    monkeypatch.setattr(record.os, "write", full_disk)
    with pytest.raises(OSError) as err:
        w.append({k: v[7:] for k, v in log.items()}, 3)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(path)
    monkeypatch.setattr(record.os, "write", real_write)   # room again
    with pytest.raises(OSError):
        w.append(log, 10)
    w.close()
    got = read_record(path)
    assert len(got["t"]) == 9 and w.rows == 9
    head = path.read_bytes().partition(b"\n")[0]
    assert path.stat().st_size == len(head) + 1 + 9 * 8 * 13
    np.testing.assert_array_equal(got["t"], log["t"][:9])
    np.testing.assert_array_equal(got["p_W"], log["p_W"][:9])


@pytest.mark.parametrize("where", ["write", "sync"])
def test_a_conversion_that_cannot_be_written_keeps_the_record(tmp_path, monkeypatch, where):
    """GIVEN a record WHEN its .npz cannot be written (ENOSPC while writing, or at the sync)
    THEN record_to_npz raises, the record is untouched (same bytes), and neither the .npz nor a
    temporary file is left."""
    log = {"t": np.arange(20) * 0.01, "x": np.ones((20, 3))}
    rec, npz = tmp_path / "v.rec", tmp_path / "v.npz"
    w = RecordWriter(rec, {"t": (), "x": (3,)})
    w.append(log, 20)
    w.close()
    before = rec.read_bytes()

    def enospc(*_a, **_k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    if where == "write":
        monkeypatch.setattr(record.np, "savez", lambda fh, **a: (fh.write(b"PK\3\4"), enospc()))
    else:
        monkeypatch.setattr(record.os, "fsync", enospc)
    with pytest.raises(OSError):
        record_to_npz(rec, npz)
    assert rec.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.rec"]
    monkeypatch.undo()
    assert record_to_npz(rec, npz) == 20 and not rec.exists()
    np.testing.assert_array_equal(np.load(npz)["x"], log["x"])
