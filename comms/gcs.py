"""The ground-station link of one vehicle: UDP transport and .tlog writer (the codec is pymavlink).

DESIGN.md: vehicle i binds UDP 127.0.0.1:(18570 + i) and streams to 127.0.0.1:14550 (where
QGroundControl listens); a ground station that sends to 18570+i (MAVProxy
``--master=udpout:127.0.0.1:18570``) is answered at its own address from then on. Every packet
sent or received is appended to a ``.tlog`` (MAVProxy's format: an 8-byte big-endian count of
microseconds since the Unix epoch, then the raw MAVLink packet), so the run folder keeps what
the ground station saw. At most :data:`MAX_PEERS` ground-station addresses are served: a new
one beyond that replaces the one heard least recently (counted in ``peers_dropped``). Opened
explicitly (``with GcsLink(...) as link``), never in a constructor.

MAVLink 2 signing (optional, :class:`GcsKey` from :func:`read_gcs_key_file`): with a key the
link accepts only messages signed under it, with a timestamp newer than the last one of their
stream (link id, system, component) and, for a stream it has not heard yet, at most one minute
older than its own clock; every other frame (unsigned, MAVLink 1, another key, altered,
replayed) is dropped before its payload is decoded, counted (``unsigned``, ``bad_signature``,
``replayed``) and never handed to the autopilot, and a sender is not served telemetry until one
of its frames passes.
:meth:`GcsLink.sign_outgoing` makes the autopilot's packer sign everything it packs under the
same state. The link's signing clock is the wall clock (10 us units since 2015-01-01 00:00 UTC,
as the MAVLink signing spec advises and MAVProxy does), raised to it at every :meth:`poll`, so
it never goes backwards across restarts while the system clock does not.

With a ``clock_path`` the clock is also *persisted* (as an autopilot keeps it in its storage):
written atomically at most every :data:`CLOCK_SAVE_PERIOD_S` of wall time while it moves, and
when the link closes, as JSON ``{"timestamp": T, "key": FINGERPRINT}``. A link opened on that file
under the same key refuses every frame whose timestamp is not above ``T + CLOCK_SAVE_MARGIN``
(counted ``replayed``): a frame accepted before a restart, or captured up to then, cannot be
replayed after it, not even once on a stream the restarted link has not heard (which the
spec's one-minute rule alone would allow). A clock file of another key is ignored; a malformed
one is a `ConfigError` (the link would otherwise lose its replay protection silently).
"""

from __future__ import annotations

import hashlib
import json
import os
import select
import socket
import struct
import time
from pathlib import Path

from comms.mavlink import mav
from flightstack.errors import ConfigError
from flightstack.keyfile import read_hex_key

GCS_BASE_PORT = 18570
QGC_PORT = 14550
#: Ground-station addresses served at once (the most recently heard ones).
MAX_PEERS = 4
_TLOG_STAMP = struct.Struct(">Q")
#: A signing key is exactly this many bytes (the MAVLink 2 signing spec; SETUP_SIGNING's field).
GCS_KEY_BYTES = 32
#: The signing timestamp's epoch (2015-01-01 00:00:00 UTC, Unix s) and unit (10 us).
SIGNING_EPOCH_UNIX_S = 1_420_070_400
SIGNING_UNITS_PER_S = 100_000
#: A stream not heard before is accepted only if its timestamp is at most this much older than
#: the link's clock (the spec's one minute, as pymavlink checks it), in signing units.
NEW_STREAM_MAX_AGE = 60 * SIGNING_UNITS_PER_S
#: The persisted clock is written at most this often (wall s) while it moves ...
CLOCK_SAVE_PERIOD_S = 0.25
#: ... so a restarted link refuses timestamps up to the stored one plus this (signing units):
#: two periods, for frames accepted after the last write.
CLOCK_SAVE_MARGIN = int(2 * CLOCK_SAVE_PERIOD_S * SIGNING_UNITS_PER_S)
#: The outgoing link id (the vehicle has one link to ground stations).
LINK_ID = 0
#: pymavlink's BAD_DATA reason for a frame its signature check refused.
_INVALID_SIGNATURE = "Invalid signature"


class GcsKey:
    """A 32-byte MAVLink 2 signing secret; shown only by its fingerprint."""

    def __init__(self, secret: bytes) -> None:
        if len(secret) != GCS_KEY_BYTES:
            raise ValueError(f"a signing key is {GCS_KEY_BYTES} bytes, not {len(secret)}")
        self.secret = bytes(secret)
        #: first 8 hex digits of SHA-256 of the secret (never the secret itself)
        self.fingerprint = hashlib.sha256(self.secret).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"GcsKey({self.fingerprint})"

    @classmethod
    def from_passphrase(cls, passphrase: str) -> GcsKey:
        """The key MAVProxy's ``signing key PASSPHRASE`` uses: SHA-256 of the ASCII passphrase."""
        return cls(hashlib.sha256(passphrase.encode("ascii")).digest())


def read_gcs_key_file(path: str | Path) -> GcsKey:
    """The signing key in ``path``: 64 hexadecimal digits (32 bytes), surrounding whitespace
    ignored, mode 0600. Raises `ConfigError` naming the file if it is missing, not a regular
    file, readable or writable by group or others, not hex, or not 32 bytes.

    A MAVProxy passphrase's key is ``printf %s PASSPHRASE | sha256sum | cut -c1-64``."""
    p = Path(path)
    raw = read_hex_key(p, "gcs_key")
    if len(raw) != GCS_KEY_BYTES:
        raise ConfigError(str(p), "gcs_key", str(p),
                          f"{len(raw)} bytes; a MAVLink signing key is {GCS_KEY_BYTES} bytes "
                          f"({2 * GCS_KEY_BYTES} hex digits)")
    return GcsKey(raw)


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing time of ``unix_s``: 10 us units since 2015-01-01 00:00:00 UTC (0
    before that)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_UNITS_PER_S))


class _SigningParser(mav.MAVLink):
    """pymavlink's parser with its signature check made safe and explained.

    pymavlink (2.4.50) records a stream's timestamp *before* comparing the signature, so one
    forged frame with a far-future timestamp would make every later genuine frame of that stream
    look replayed. Here a frame that fails leaves the stream's timestamp as it was, and
    ``refusal`` says why the last check failed ("replayed": not newer than its stream, or a new
    stream over a minute old; "bad_signature": the signature does not verify).
    """

    refusal = ""
    #: timestamps up to this are refused on every stream (the persisted clock of a restart)
    floor = -1

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        stream = (msgbuf[-13], srcSystem, srcComponent)
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        if ts <= self.floor:
            self.refusal = "replayed"
            return False
        seen = self.signing.stream_timestamps.get(stream)
        stale = ts <= seen if seen is not None else ts + NEW_STREAM_MAX_AGE < \
            self.signing.timestamp
        ok = super().check_signature(msgbuf, srcSystem, srcComponent)
        if not ok:
            self.refusal = "replayed" if stale else "bad_signature"
            if seen is None:
                self.signing.stream_timestamps.pop(stream, None)
            else:
                self.signing.stream_timestamps[stream] = seen
        return ok


class GcsLink:
    """UDP link of vehicle ``vehicle_id`` to ground stations, with its .tlog."""

    def __init__(self, vehicle_id: int, tlog_path: str | Path | None, *,
                 base_port: int = GCS_BASE_PORT, qgc_port: int | None = QGC_PORT,
                 host: str = "127.0.0.1", key: GcsKey | None = None,
                 clock_path: str | Path | None = None) -> None:
        self.vehicle_id = vehicle_id
        self.port = base_port + vehicle_id
        self.host = host
        self.default_dest = (host, qgc_port) if qgc_port else None
        self.tlog_path = Path(tlog_path) if tlog_path else None
        self.sock: socket.socket | None = None
        self.tlog = None
        self.peers: list[tuple[str, int]] = []   # least recently heard first
        self.peers_dropped = 0
        self.parser = _SigningParser(None)
        self.parser.robust_parsing = True
        self.key = key
        self.bad = 0
        self.received = 0
        #: datagrams read from the socket (each may hold several frames, or none whole)
        self.datagrams = 0
        self.sent = 0
        #: refused by signing: no signature (or MAVLink 1), wrong signature, stale timestamp
        self.unsigned = 0
        self.bad_signature = 0
        self.replayed = 0
        #: failed writes of the persisted clock (a full disk; the flight goes on)
        self.clock_errors = 0
        self.clock_path = Path(clock_path) if clock_path is not None and key is not None \
            else None
        self._clock_saved = -1
        self._clock_saved_wall = 0.0
        if key is not None:
            sg = self.parser.signing
            sg.secret_key = key.secret
            sg.link_id = LINK_ID
            sg.allow_unsigned_callback = None   # no exception: every frame must be signed
            if self.clock_path is not None:
                self._load_clock()
            self.tick()

    def __enter__(self) -> GcsLink:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.host, self.port))
        s.setblocking(False)
        self.sock = s
        # readiness without an exception: poll() asks this before each recvfrom (a recvfrom on
        # an empty socket raises BlockingIOError, at every step of the flight)
        self._poller = select.poll()
        self._poller.register(s, select.POLLIN)
        if self.tlog_path is not None:
            self.tlog = open(self.tlog_path, "ab")  # noqa: SIM115 - closed in __exit__
        return self

    def __exit__(self, *exc) -> None:
        self.save_clock()
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None

    def _log(self, data: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(_TLOG_STAMP.pack(int(time.time() * 1e6)) + data)

    def sign_outgoing(self, packer: mav.MAVLink) -> None:
        """Make ``packer`` (the autopilot's MAVLink object) sign every message it packs, under
        this link's key and signing clock (one state for both directions). No key: no-op."""
        if self.key is None:
            return
        packer.signing = self.parser.signing
        packer.signing.sign_outgoing = True

    def tick(self, unix_s: float | None = None) -> None:
        """Raise the signing clock to the wall clock (``unix_s``, default now); it never goes
        back, and each signed packet still adds one unit."""
        if self.key is None:
            return
        now = signing_timestamp(time.time() if unix_s is None else unix_s)
        sg = self.parser.signing
        sg.timestamp = max(sg.timestamp, now)
        self._save_clock()

    def _load_clock(self) -> None:
        """Refuse what the persisted clock of this key covers (see the module docstring)."""
        p = self.clock_path
        try:
            raw = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            return
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(str(p), "signing clock", None, f"cannot read it: {e}") from None
        try:
            doc = json.loads(raw)
            stamp, fingerprint = doc["timestamp"], doc["key"]
            if not isinstance(stamp, int) or isinstance(stamp, bool) or stamp < 0 \
                    or not isinstance(fingerprint, str):
                raise ValueError("timestamp must be a non-negative integer, key a string")
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(str(p), "signing clock", None,
                              f"not a signing clock file ({e}); delete it only if no "
                              "replay protection across the restart is needed") from None
        if fingerprint != self.key.fingerprint:
            return
        self.parser.floor = stamp + CLOCK_SAVE_MARGIN
        sg = self.parser.signing
        sg.timestamp = max(sg.timestamp, self.parser.floor + 1)

    def save_clock(self) -> None:
        """Write the persisted signing clock now if it moved (no-op without a clock file)."""
        self._save_clock(force=True)

    def _save_clock(self, force: bool = False) -> None:
        """Write the signing clock (atomically) if it moved and, unless ``force``, the link is
        open and the period has passed."""
        if self.clock_path is None or (self.sock is None and not force):
            return
        stamp = int(self.parser.signing.timestamp)
        wall = time.monotonic()
        if stamp == self._clock_saved or (not force and
                                          wall - self._clock_saved_wall < CLOCK_SAVE_PERIOD_S):
            return
        tmp = self.clock_path.with_name(self.clock_path.name + ".tmp")
        try:
            tmp.write_text(json.dumps({"timestamp": stamp, "key": self.key.fingerprint}),
                           encoding="utf-8")
            os.replace(tmp, self.clock_path)
        except OSError:
            self.clock_errors += 1
            return
        self._clock_saved = stamp
        self._clock_saved_wall = wall

    def counters(self) -> dict:
        """The link's receive counters (``vehicle_<i>.json`` ``gcs``)."""
        return {"datagrams": self.datagrams, "received": self.received, "bad": self.bad,
                "peers_dropped": self.peers_dropped,
                "signed": self.key is not None, "unsigned": self.unsigned,
                "bad_signature": self.bad_signature, "replayed": self.replayed,
                "clock_errors": self.clock_errors}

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
        """Decoded messages received since the last call (non-blocking); malformed and refused
        frames counted. Raises the signing clock to the wall clock first (with a key), so that
        what the vehicle packs after a poll is stamped with the time."""
        out = []
        if self.sock is None:
            return out
        self.tick()
        ready = self._poller.poll
        for _ in range(max_packets):
            if not ready(0):   # nothing waiting (nor a pending error: POLLERR is reported)
                break
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:   # an earlier sendto hit a closed port
                continue
            out += self.receive(data, addr)
        return out

    def receive(self, data: bytes, addr: tuple[str, int] | None = None) -> list:
        """The messages of one datagram from ``addr``, counted and logged. With a key only the
        authentic ones, and ``addr`` becomes a peer only if one was; without, any datagram
        makes it one."""
        self.datagrams += 1
        self._log(data)
        self.tick()
        out = []
        for m in self.parser.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                self.received += 1
                out.append(m)
            elif getattr(m, "reason", "") != _INVALID_SIGNATURE:
                self.bad += 1
            elif _is_signed(m.data):
                if self.parser.refusal == "replayed":
                    self.replayed += 1
                else:
                    self.bad_signature += 1
            else:
                self.unsigned += 1
        self._end_datagram()
        if addr is not None and (out or self.key is None):
            self._add_peer(addr)
        return out

    def _add_peer(self, addr: tuple[str, int]) -> None:
        if addr in self.peers:
            self.peers.remove(addr)
        self.peers.append(addr)
        if len(self.peers) > MAX_PEERS:
            self.peers.pop(0)
            self.peers_dropped += 1


def _is_signed(frame: bytes | bytearray) -> bool:
    """A MAVLink 2 frame with the signed flag (incompat_flags bit 0)."""
    return len(frame) > 2 and frame[0] == mav.PROTOCOL_MARKER_V2 and bool(
        frame[2] & mav.MAVLINK_IFLAG_SIGNED)
