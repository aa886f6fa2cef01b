"""The ground-station link of one vehicle: UDP transport and .tlog writer (the codec is pymavlink).

DESIGN.md: vehicle i binds UDP 127.0.0.1:(18570 + i) and streams to 127.0.0.1:14550 (where
QGroundControl listens); a ground station that sends to 18570+i (MAVProxy
``--master=udpout:127.0.0.1:18570``) is answered at its own address from then on. Every packet
sent or received is appended to a ``.tlog`` (MAVProxy's format: an 8-byte big-endian count of
microseconds since the Unix epoch, then the raw MAVLink packet), so the run folder keeps what
the ground station saw. At most :data:`MAX_PEERS` ground-station addresses are served: a new
one beyond that replaces the one heard least recently (counted in ``peers_dropped``). Opened
explicitly (``with GcsLink(...) as link``), never in a constructor.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

GCS_BASE_PORT = 18570
QGC_PORT = 14550
#: Ground-station addresses served at once (the most recently heard ones).
MAX_PEERS = 4
_TLOG_STAMP = struct.Struct(">Q")


class GcsLink:
    """UDP link of vehicle ``vehicle_id`` to ground stations, with its .tlog."""

    def __init__(self, vehicle_id: int, tlog_path: str | Path | None, *,
                 base_port: int = GCS_BASE_PORT, qgc_port: int | None = QGC_PORT,
                 host: str = "127.0.0.1") -> None:
        self.vehicle_id = vehicle_id
        self.port = base_port + vehicle_id
        self.host = host
        self.default_dest = (host, qgc_port) if qgc_port else None
        self.tlog_path = Path(tlog_path) if tlog_path else None
        self.sock: socket.socket | None = None
        self.tlog = None
        self.peers: list[tuple[str, int]] = []   # least recently heard first
        self.peers_dropped = 0
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.bad = 0
        self.received = 0
        self.sent = 0

    def __enter__(self) -> GcsLink:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.host, self.port))
        s.setblocking(False)
        self.sock = s
        if self.tlog_path is not None:
            self.tlog = open(self.tlog_path, "ab")  # noqa: SIM115 - closed in __exit__
        return self

    def __exit__(self, *exc) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None

    def _log(self, data: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(_TLOG_STAMP.pack(int(time.time() * 1e6)) + data)

    def send(self, data: bytes) -> None:
        """Send one packet to every known ground station (QGC's port until one talks to us)."""
        if self.sock is None:
            raise RuntimeError("GcsLink is not open")
        dests = self.peers or ([self.default_dest] if self.default_dest else [])
        for d in dests:
            try:
                self.sock.sendto(data, d)
            except OSError:  # nobody listening (ICMP port unreachable): not an error for UDP
                pass
        self._log(data)
        self.sent += 1

    def _end_datagram(self) -> None:
        """A datagram holds whole frames: bytes left over (a frame whose length byte claims
        more than the datagram carried) are dropped and counted, so they cannot swallow the
        frames of the next datagrams (pymavlink's parser would wait for them)."""
        p = self.parser
        if p.buf_len() > 0:
            self.bad += 1
            p.buf = bytearray()
            p.buf_index = 0
            p.expected_length = mav.HEADER_LEN_V1 + 2

    def poll(self, max_packets: int = 64) -> list:
        """Decoded messages received since the last call (non-blocking); malformed counted."""
        out = []
        if self.sock is None:
            return out
        for _ in range(max_packets):
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:   # an earlier sendto hit a closed port
                continue
            if addr in self.peers:
                self.peers.remove(addr)
            self.peers.append(addr)
            if len(self.peers) > MAX_PEERS:
                self.peers.pop(0)
                self.peers_dropped += 1
            self._log(data)
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                else:
                    self.received += 1
                    out.append(m)
            self._end_datagram()
        return out
