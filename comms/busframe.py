"""The neighbour bus codec (pure: no Zenoh, no I/O): authenticated frames and sender guard.

Wire version 2 (docs/interfaces.md, "## Zenoh bus"; threat model in docs/security.md):

* every frame carries the sender's **epoch** (a random u64 drawn when its `Bus` opens) and ends
  with a 16-byte **tag**, HMAC-SHA256 under the swarm key over a domain string and every byte
  before the tag, truncated to 16 bytes. A frame whose tag does not verify raises `AuthError`
  and nothing in it is parsed further;
* state frames (kind 1): `NeighbourState` <-> 140 bytes; the decoder also refuses values no
  vehicle can have (`RejectedError`: non-finite, |p| > `P_MAX_M`, |v| > `V_MAX_MS`, ...);
* hello frames (kind 2): the handshake, listing the (vehicle id, epoch) pairs heard;
* `SenderGuard`: the per-sender acceptance rules (epoch, stale seq, bounded seq jump, sim time
  against the lockstep step) as a pure state machine, used by `comms.bus.Bus` under its lock.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import secrets
import struct
from typing import NamedTuple

#: First two bytes of every frame.
MAGIC = b"FS"
#: Wire version. Bump it when a frame's layout or a field's meaning changes (docs/interfaces.md).
WIRE_VERSION = 2
#: Frame kinds (byte 3).
KIND_STATE = 1
KIND_HELLO = 2

#: Flag bits of `NeighbourState.flags` (u16). Bits not defined here are reserved and sent as 0.
FLAG_VALID = 0x0001  # the sender's laws returned a valid output at this step
FLAG_IN_FIELD = 0x0002  # the sender is inside an APF sensing field (sigma = 0)

#: Authentication tag length [bytes] (HMAC-SHA256 truncated).
TAG_SIZE = 16
#: Shortest accepted key [bytes]; `BusKey.generate` makes 32.
KEY_MIN_BYTES = 16
KEY_BYTES = 32
#: Prefixed to every authenticated byte string: a tag made for another use of the same key
#: (or another wire version) never verifies here.
AUTH_DOMAIN = b"flightstack-bus/2\x00"

# Common header: magic (2s), version u8, kind u8, vehicle_id u16, flags u16, seq u32, epoch u64.
_HEADER = struct.Struct("<2sBBHHIQ")
HEADER_SIZE = _HEADER.size  # 20
# State body: t_s, then p_W, v_W, r, a (13 f64).
_BODY = struct.Struct("<13d")
# Hello: count u16, then `count` (vehicle id u16, epoch u64) pairs.
_HELLO_COUNT = struct.Struct("<H")
_HELLO_PAIR = struct.Struct("<HQ")

#: Size of a state frame in bytes (20 header + 104 body + 16 tag).
STATE_SIZE = HEADER_SIZE + _BODY.size + TAG_SIZE
_U16_MAX = 0xFFFF
_U32_MAX = 0xFFFFFFFF
_U64_MAX = 0xFFFFFFFFFFFFFFFF

#: Plausibility bounds of a decoded state (any component beyond them: `RejectedError`).
P_MAX_M = 1.0e6
V_MAX_MS = 1.0e3
#: r and a are accelerations of the distributed law [m/s^2].
A_MAX_MS2 = 1.0e5
#: Simulated time bound [s] (a u32 seq at 500 Hz spans 99 days = 8.6e6 s).
T_MAX_S = 1.0e8

#: Subscribe to every vehicle's state.
STATE_WILDCARD = "swarm/*/state"
#: Subscribe to every vehicle's liveliness token.
ALIVE_WILDCARD = "swarm/*/alive"
#: Subscribe to every vehicle's handshake frames.
HELLO_WILDCARD = "swarm/*/hello"


class CodecError(ValueError):
    """A frame that cannot be encoded or decoded (length, magic, version, kind, range)."""


class AuthError(CodecError):
    """A frame whose tag does not verify under the swarm key (forged, corrupted, other key)."""


class RejectedError(CodecError):
    """An authentic frame holding values no vehicle can have (non-finite, out of bounds)."""


class NeighbourState(NamedTuple):
    """One vehicle's state at one control step, as its neighbours receive it.

    vehicle_id: sender, 0..65535.  seq: the sender's control step k, 0..2**32-1.
    t_s: simulated time of step k [s].  p_W [m], v_W [m/s]: position and velocity in the world
    frame (ENU).  r, a: the sender's terms for the distributed law (see docs/interfaces.md).
    flags: u16 bit field (`FLAG_VALID`, `FLAG_IN_FIELD`; other bits reserved, 0).
    """

    vehicle_id: int
    seq: int
    t_s: float
    p_W: tuple[float, float, float]  # noqa: N815 (frame-carrying name, docs/architecture.md)
    v_W: tuple[float, float, float]  # noqa: N815
    r: tuple[float, float, float]
    a: tuple[float, float, float]
    flags: int = 0


class StateFrame(NamedTuple):
    """A decoded, authenticated state frame: the state and the sender's epoch."""

    msg: NeighbourState
    epoch: int


class Hello(NamedTuple):
    """Handshake frame of `vehicle_id` (session `epoch`): the senders it has received a frame
    from, as ``{vehicle id: that sender's epoch}`` (`heard`)."""

    vehicle_id: int
    seq: int
    epoch: int
    heard: dict[int, int]


class BusKey:
    """A swarm key (>= 16 bytes) and the tag function keyed with it. ``repr`` hides the key."""

    __slots__ = ("_mac", "fingerprint")

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, bytes | bytearray) or len(key) < KEY_MIN_BYTES:
            raise ValueError(f"a bus key is at least {KEY_MIN_BYTES} bytes")
        self._mac = hmac.new(bytes(key), AUTH_DOMAIN, hashlib.sha256)
        #: first 8 hex digits of SHA-256 of the key: names a key in logs without revealing it
        self.fingerprint = hashlib.sha256(bytes(key)).hexdigest()[:8]

    @classmethod
    def generate(cls) -> BusKey:
        """A fresh random 32-byte key (`secrets`)."""
        return cls(secrets.token_bytes(KEY_BYTES))

    def tag(self, data: bytes) -> bytes:
        """The 16-byte tag of ``data``: HMAC-SHA256(key, AUTH_DOMAIN + data)[:16]."""
        m = self._mac.copy()
        m.update(data)
        return m.digest()[:TAG_SIZE]

    def __repr__(self) -> str:
        return f"BusKey(fingerprint={self.fingerprint})"


def new_epoch() -> int:
    """A random u64 session nonce (never 0, so 0 can mean "none")."""
    return secrets.randbits(64) or 1


def state_key(vehicle_id: int) -> str:
    """Key expression of vehicle ``vehicle_id``'s state: ``swarm/<i>/state``."""
    return f"swarm/{int(vehicle_id)}/state"


def alive_key(vehicle_id: int) -> str:
    """Key expression of vehicle ``vehicle_id``'s liveliness token: ``swarm/<i>/alive``."""
    return f"swarm/{int(vehicle_id)}/alive"


def hello_key(vehicle_id: int) -> str:
    """Key expression of vehicle ``vehicle_id``'s handshake frames: ``swarm/<i>/hello``."""
    return f"swarm/{int(vehicle_id)}/hello"


def vehicle_id_from_key(key: str) -> int:
    """The ``<i>`` of ``swarm/<i>/...``; raises `CodecError` if it is not a decimal u16."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != "swarm" or not parts[1].isdigit():
        raise CodecError(f"key {key!r} is not swarm/<id>/<topic>")
    vid = int(parts[1])
    if vid > _U16_MAX:
        raise CodecError(f"key {key!r}: vehicle id out of u16 range")
    return vid


def _check_u(name: str, value: int, top: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= top:
        raise CodecError(f"{name} = {value!r} is not an integer in [0, {top}]")


def _check_key(key: BusKey) -> None:
    if not isinstance(key, BusKey):
        raise TypeError(f"key must be a BusKey, not {type(key).__name__}")


def encode_state(msg: NeighbourState, key: BusKey, epoch: int) -> bytes:
    """The 140-byte authenticated frame of ``msg`` from session ``epoch``.

    Raises `CodecError` on an out-of-range id/seq/flags/epoch, a vector that is not 3 numbers,
    or a non-finite float.
    """
    _check_key(key)
    _check_u("vehicle_id", msg.vehicle_id, _U16_MAX)
    _check_u("seq", msg.seq, _U32_MAX)
    _check_u("flags", msg.flags, _U16_MAX)
    _check_u("epoch", epoch, _U64_MAX)
    try:
        vals = (float(msg.t_s), *msg.p_W, *msg.v_W, *msg.r, *msg.a)
        if len(vals) != 13 or len(msg.p_W) != 3 or len(msg.v_W) != 3 or len(msg.r) != 3:
            raise CodecError(f"{msg!r}: p_W, v_W, r, a must be 3 numbers each")
        body = _HEADER.pack(MAGIC, WIRE_VERSION, KIND_STATE, msg.vehicle_id, msg.flags,
                            msg.seq, epoch) + _BODY.pack(*vals)
    except (TypeError, ValueError, struct.error) as exc:
        if isinstance(exc, CodecError):
            raise
        raise CodecError(f"{msg!r} is not encodable: {exc}") from exc
    if not all(map(math.isfinite, vals)):
        raise CodecError(f"{msg!r} holds a non-finite number")
    return body + key.tag(body)


def _open(buf: bytes, kind: int, key: BusKey) -> tuple[int, int, int, int]:
    """Check header and tag; returns (vehicle_id, flags, seq, epoch). Nothing else is read."""
    _check_key(key)
    if len(buf) < HEADER_SIZE + TAG_SIZE:
        raise CodecError(f"frame of {len(buf)} bytes is shorter than header + tag "
                         f"({HEADER_SIZE + TAG_SIZE})")
    magic, version, got_kind, vehicle_id, flags, seq, epoch = _HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise CodecError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if version != WIRE_VERSION:
        raise CodecError(f"wire version {version} (this build reads {WIRE_VERSION})")
    if got_kind != kind:
        raise CodecError(f"frame kind {got_kind} (expected {kind})")
    if kind == KIND_STATE and len(buf) != STATE_SIZE:
        raise CodecError(f"state frame of {len(buf)} bytes (expected {STATE_SIZE})")
    body, tag = buf[:-TAG_SIZE], buf[-TAG_SIZE:]
    if not hmac.compare_digest(key.tag(body), tag):
        raise AuthError(f"frame from vehicle {vehicle_id}: tag does not verify")
    return vehicle_id, flags, seq, epoch


def _check_values(v: tuple) -> None:
    """`check_plausible` on the 13 floats t, p, v, r, a in wire order."""
    if not all(map(math.isfinite, v)):
        raise RejectedError("state holds a non-finite number")
    if not 0.0 <= v[0] <= T_MAX_S:
        raise RejectedError(f"t_s = {v[0]!r} is outside [0, {T_MAX_S:g}] s")
    if max(v[1:4]) > P_MAX_M or min(v[1:4]) < -P_MAX_M:
        raise RejectedError(f"p_W = {v[1:4]!r}: beyond {P_MAX_M:g} m")
    if max(v[4:7]) > V_MAX_MS or min(v[4:7]) < -V_MAX_MS:
        raise RejectedError(f"v_W = {v[4:7]!r}: beyond {V_MAX_MS:g} m/s")
    if max(v[7:13]) > A_MAX_MS2 or min(v[7:13]) < -A_MAX_MS2:
        raise RejectedError(f"r, a = {v[7:13]!r}: beyond {A_MAX_MS2:g} m/s^2")


def check_plausible(msg: NeighbourState) -> None:
    """Raise `RejectedError` if ``msg`` holds a value no vehicle can have.

    Non-finite anywhere; t_s outside [0, `T_MAX_S`]; any component of p_W beyond `P_MAX_M`, of
    v_W beyond `V_MAX_MS`, of r or a beyond `A_MAX_MS2`.
    """
    _check_values((float(msg.t_s), *msg.p_W, *msg.v_W, *msg.r, *msg.a))


def decode_state(buf: bytes, key: BusKey) -> StateFrame:
    """Verify and parse a state frame.

    Raises `CodecError` (length, magic, version, kind), `AuthError` (tag), `RejectedError`
    (values, see `check_plausible`); all are `CodecError`.
    """
    buf = bytes(buf)
    vehicle_id, flags, seq, epoch = _open(buf, KIND_STATE, key)
    v = _BODY.unpack_from(buf, HEADER_SIZE)
    _check_values(v)
    return StateFrame(NeighbourState(vehicle_id, seq, v[0], v[1:4], v[4:7], v[7:10], v[10:13],
                                     flags), epoch)


def encode_hello(msg: Hello, key: BusKey) -> bytes:
    """Handshake frame: header (kind 2, flags 0), count u16, sorted (id u16, epoch u64), tag."""
    _check_key(key)
    _check_u("vehicle_id", msg.vehicle_id, _U16_MAX)
    _check_u("seq", msg.seq, _U32_MAX)
    _check_u("epoch", msg.epoch, _U64_MAX)
    pairs = sorted(msg.heard.items())
    if len(pairs) > _U16_MAX:
        raise CodecError("too many heard ids")
    parts = [_HEADER.pack(MAGIC, WIRE_VERSION, KIND_HELLO, msg.vehicle_id, 0, msg.seq,
                          msg.epoch), _HELLO_COUNT.pack(len(pairs))]
    for vid, ep in pairs:
        _check_u("heard id", vid, _U16_MAX)
        _check_u("heard epoch", ep, _U64_MAX)
        parts.append(_HELLO_PAIR.pack(vid, ep))
    body = b"".join(parts)
    return body + key.tag(body)


def decode_hello(buf: bytes, key: BusKey) -> Hello:
    """Verify and parse a handshake frame; `CodecError` if malformed, `AuthError` if forged."""
    buf = bytes(buf)
    vehicle_id, flags, seq, epoch = _open(buf, KIND_HELLO, key)
    off = HEADER_SIZE
    end = len(buf) - TAG_SIZE
    if end < off + _HELLO_COUNT.size:
        raise CodecError("hello frame without a count")
    (count,) = _HELLO_COUNT.unpack_from(buf, off)
    off += _HELLO_COUNT.size
    if end != off + _HELLO_PAIR.size * count:
        raise CodecError(f"hello frame of {len(buf)} bytes does not hold {count} pairs")
    heard: dict[int, int] = {}
    for _ in range(count):
        vid, ep = _HELLO_PAIR.unpack_from(buf, off)
        off += _HELLO_PAIR.size
        heard[vid] = ep
    if flags != 0 or len(heard) != count:
        raise RejectedError("hello frame with flags set or a repeated id")
    return Hello(vehicle_id=vehicle_id, seq=seq, epoch=epoch, heard=heard)


# ---------------------------------------------------------------------------------------------
# Acceptance rules (pure)
# ---------------------------------------------------------------------------------------------

#: A state frame may be at most this many steps ahead of max(last accepted seq of its sender,
#: the receiver's own last published seq, 0). Lockstep peers are within 1-2 steps of each other.
SEQ_WINDOW = 8
#: A state frame of seq k must be stamped within this many bus periods of k * period.
TIME_TOLERANCE_PERIODS = 4.0


class Verdict(enum.Enum):
    """What `SenderGuard.check_state` decided about one authentic state frame."""

    ACCEPT = "accept"
    STALE = "stale"          # seq not above the sender's last accepted one (duplicate, replay)
    SEQ_JUMP = "seq_jump"    # seq too far ahead (a poisoning attempt or a broken sender)
    EPOCH = "wrong_epoch"    # not the sender's current session (or no hello from it yet)
    TIME = "rejected"        # stamped far from its step's simulated time


class SenderGuard:
    """Per-sender acceptance state: the epoch learned from its hellos and the last seq.

    * **epoch**: learned from the sender's first authentic hello. A hello with another epoch
      replaces it (the sender restarted) only if it lists this receiver with the receiver's
      *current* epoch, which no frame recorded before this receiver opened can do (a replay of
      an old session's hello is ignored). State frames of any other epoch are `Verdict.EPOCH`.
    * **seq**: ``seq <= last`` is `Verdict.STALE`; ``seq > max(last, own_seq, 0) + window`` is
      `Verdict.SEQ_JUMP` (dropped, never adopted), so one frame cannot push a sender's sequence
      ahead of its genuine frames.
    * **time**: with ``period_s`` set, ``|t_s - seq * period_s| > tolerance * period_s`` is
      `Verdict.TIME`.
    """

    def __init__(self, own_id: int, own_epoch: int, *, window: int = SEQ_WINDOW,
                 period_s: float | None = None,
                 tolerance_periods: float = TIME_TOLERANCE_PERIODS) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        if period_s is not None and not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError("period_s must be a positive number")
        self.own_id, self.own_epoch = int(own_id), int(own_epoch)
        self.window = int(window)
        self.period_s = period_s
        self.tolerance_s = None if period_s is None else float(tolerance_periods) * period_s
        self.own_seq = -1
        self.epoch: dict[int, int] = {}
        self.last_seq: dict[int, int] = {}

    def on_hello(self, hello: Hello) -> bool:
        """Learn the sender's epoch; returns True if the hello is current (its epoch is now the
        sender's), False if it is an old session's (ignored)."""
        j = hello.vehicle_id
        known = self.epoch.get(j)
        if known == hello.epoch:
            return True
        if known is None or hello.heard.get(self.own_id) == self.own_epoch:
            self.epoch[j] = hello.epoch
            self.last_seq.pop(j, None)   # a new session opens a new sequence
            return True
        return False

    def published(self, seq: int) -> None:
        """Record this receiver's own last published seq (the reference of the jump bound)."""
        self.own_seq = max(self.own_seq, int(seq))

    def check_state(self, frame: StateFrame) -> tuple[Verdict, int]:
        """Judge an authentic state frame; returns (verdict, steps lost before it if accepted).

        Accepting updates the sender's last seq; nothing else changes the state.
        """
        msg, j = frame.msg, frame.msg.vehicle_id
        if self.epoch.get(j) != frame.epoch:
            return Verdict.EPOCH, 0
        last = self.last_seq.get(j)
        if last is not None and msg.seq <= last:
            return Verdict.STALE, 0
        ref = max(-1 if last is None else last, self.own_seq, 0)
        if msg.seq > ref + self.window:
            return Verdict.SEQ_JUMP, 0
        if self.tolerance_s is not None and \
                abs(msg.t_s - msg.seq * self.period_s) > self.tolerance_s:
            return Verdict.TIME, 0
        self.last_seq[j] = msg.seq
        return Verdict.ACCEPT, (0 if last is None else msg.seq - last - 1)
