"""The Zenoh neighbour bus: vehicle <-> vehicle state messages (DESIGN.md, "Zenoh bus").

Two layers, kept apart (STYLE.md 4):

* a pure **codec** (no Zenoh needed): `NeighbourState` <-> 116-byte little-endian frames,
  `Hello` handshake frames, and the key expressions;
* a thin **transport**, `Bus`, opened only by ``with Bus(...) as bus:``. It publishes this
  vehicle's state, keeps the last few messages of every other vehicle by sequence number,
  counts lost / stale / malformed messages, and lets the lockstep loop wait for the messages of
  one step (`Bus.wait_for`).

Config builders: `loopback_peer_config` (the embedded default: a peer mesh on 127.0.0.1 only),
`client_config` and `router_config` (a swarm through `flightstack router`), and
`config_from_file` (a user's json5 file, e.g. to span machines).

Wire format and rules are documented in ``docs/interfaces.md`` ("## Zenoh bus").
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time
from pathlib import Path
from typing import NamedTuple

import zenoh

from flightstack.errors import ConfigError

# ---------------------------------------------------------------------------------------------
# Codec (pure)
# ---------------------------------------------------------------------------------------------

#: First two bytes of every frame.
MAGIC = b"FS"
#: Wire version. Bump it when a frame's layout or a field's meaning changes (docs/interfaces.md).
WIRE_VERSION = 1
#: Frame kinds (byte 3).
KIND_STATE = 1
KIND_HELLO = 2

#: Flag bits of `NeighbourState.flags` (u16). Bits not defined here are reserved and sent as 0.
FLAG_VALID = 0x0001  # the sender's laws returned a valid output at this step
FLAG_IN_FIELD = 0x0002  # the sender is inside an APF sensing field (sigma = 0)

# Common header: magic (2s), version u8, kind u8, vehicle_id u16, flags u16, seq u32.
_HEADER = struct.Struct("<2sBBHHI")
# State frame: header, t_s f64, then p_W, v_W, r, a (12 f64).
_STATE = struct.Struct("<2sBBHHId12d")
# Hello frame: header, count u16, then `count` u16 vehicle ids.
_HELLO_COUNT = struct.Struct("<H")

#: Size of a state frame in bytes (12 header + 8 + 96).
STATE_SIZE = _STATE.size
_U16_MAX = 0xFFFF
_U32_MAX = 0xFFFFFFFF

#: Subscribe to every vehicle's state.
STATE_WILDCARD = "swarm/*/state"
#: Subscribe to every vehicle's liveliness token.
ALIVE_WILDCARD = "swarm/*/alive"
#: Subscribe to every vehicle's handshake frames.
HELLO_WILDCARD = "swarm/*/hello"


class CodecError(ValueError):
    """A frame that cannot be encoded or decoded (length, magic, version, kind, range, NaN/inf)."""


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


class Hello(NamedTuple):
    """Handshake frame: `vehicle_id` says which vehicles' frames it has received (`heard`)."""

    vehicle_id: int
    seq: int
    heard: frozenset[int]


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


def _vec3(name: str, value) -> tuple[float, float, float]:
    try:
        x, y, z = (float(c) for c in value)
    except (TypeError, ValueError) as exc:
        raise CodecError(f"{name} = {value!r} is not 3 numbers") from exc
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise CodecError(f"{name} = {value!r} is not finite")
    return (x, y, z)


def encode_state(msg: NeighbourState) -> bytes:
    """The 116-byte wire frame of ``msg``; raises `CodecError` on out-of-range or non-finite."""
    _check_u("vehicle_id", msg.vehicle_id, _U16_MAX)
    _check_u("seq", msg.seq, _U32_MAX)
    _check_u("flags", msg.flags, _U16_MAX)
    t_s = float(msg.t_s)
    if not math.isfinite(t_s):
        raise CodecError(f"t_s = {msg.t_s!r} is not finite")
    vecs = (
        _vec3("p_W", msg.p_W) + _vec3("v_W", msg.v_W) + _vec3("r", msg.r) + _vec3("a", msg.a)
    )
    return _STATE.pack(
        MAGIC, WIRE_VERSION, KIND_STATE, msg.vehicle_id, msg.flags, msg.seq, t_s, *vecs
    )


def _check_header(buf: bytes, kind: int) -> tuple[int, int, int]:
    """Validate the common header; returns (vehicle_id, flags, seq)."""
    if len(buf) < _HEADER.size:
        raise CodecError(f"frame of {len(buf)} bytes is shorter than the header ({_HEADER.size})")
    magic, version, got_kind, vehicle_id, flags, seq = _HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise CodecError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if version != WIRE_VERSION:
        raise CodecError(f"wire version {version} (this build reads {WIRE_VERSION})")
    if got_kind != kind:
        raise CodecError(f"frame kind {got_kind} (expected {kind})")
    return vehicle_id, flags, seq


def decode_state(buf: bytes) -> NeighbourState:
    """Parse a state frame; raises `CodecError` on wrong length, magic, version, kind, NaN/inf."""
    buf = bytes(buf)
    vehicle_id, flags, seq = _check_header(buf, KIND_STATE)
    if len(buf) != STATE_SIZE:
        raise CodecError(f"state frame of {len(buf)} bytes (expected {STATE_SIZE})")
    values = _STATE.unpack(buf)[6:]
    for v in values:
        if not math.isfinite(v):
            raise CodecError("state frame holds a non-finite number")
    return NeighbourState(
        vehicle_id=vehicle_id,
        seq=seq,
        t_s=values[0],
        p_W=values[1:4],
        v_W=values[4:7],
        r=values[7:10],
        a=values[10:13],
        flags=flags,
    )


def encode_hello(msg: Hello) -> bytes:
    """Handshake frame: header (kind 2, flags 0), count u16, sorted u16 vehicle ids."""
    _check_u("vehicle_id", msg.vehicle_id, _U16_MAX)
    _check_u("seq", msg.seq, _U32_MAX)
    ids = sorted(msg.heard)
    for vid in ids:
        _check_u("heard id", vid, _U16_MAX)
    if len(ids) > _U16_MAX:
        raise CodecError("too many heard ids")
    head = _HEADER.pack(MAGIC, WIRE_VERSION, KIND_HELLO, msg.vehicle_id, 0, msg.seq)
    return head + _HELLO_COUNT.pack(len(ids)) + struct.pack(f"<{len(ids)}H", *ids)


def decode_hello(buf: bytes) -> Hello:
    """Parse a handshake frame; raises `CodecError` if malformed."""
    buf = bytes(buf)
    vehicle_id, _flags, seq = _check_header(buf, KIND_HELLO)
    off = _HEADER.size
    if len(buf) < off + _HELLO_COUNT.size:
        raise CodecError("hello frame without a count")
    (count,) = _HELLO_COUNT.unpack_from(buf, off)
    off += _HELLO_COUNT.size
    if len(buf) != off + 2 * count:
        raise CodecError(f"hello frame of {len(buf)} bytes does not hold {count} ids")
    ids = struct.unpack_from(f"<{count}H", buf, off)
    return Hello(vehicle_id=vehicle_id, seq=seq, heard=frozenset(ids))


# ---------------------------------------------------------------------------------------------
# Configs
# ---------------------------------------------------------------------------------------------

#: Reconnection policy for explicit `connect` endpoints (zenoh 1.10): retry forever in the
#: background (`timeout_ms: -1`; 0 would mean "try once, never retry"), never abort the open
#: (`exit_on_failure: false`), first retry after 100 ms, backing off x1.5 up to 1 s. Zenoh's own
#: default backs off 1 s -> 4 s, which makes a peer that starts early wait seconds for a late one.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5}


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    cfg.insert_json5(key, json.dumps(value))


def _endpoint(port: int) -> str:
    if not 1 <= port <= 65535:
        raise ValueError(f"port {port} out of range 1..65535")
    return f"tcp/127.0.0.1:{port}"


def loopback_peer_config(vehicle_id: int, n_vehicles: int, base_port: int = 7450) -> zenoh.Config:
    """The embedded default: peer ``vehicle_id`` of a full mesh of ``n_vehicles`` on 127.0.0.1.

    Listens on tcp/127.0.0.1:(base_port + vehicle_id) and connects to every other vehicle's
    tcp/127.0.0.1:(base_port + j); multicast scouting is off, so nothing leaves loopback. Peers
    may start in any order: connects to endpoints not yet listening are retried in the
    background (`CONNECT_RETRY`), and the first of two peers to listen is reached immediately by
    the second one's own connect.
    """
    if not 0 <= vehicle_id < n_vehicles:
        raise ValueError(f"vehicle_id {vehicle_id} not in 0..{n_vehicles - 1}")
    cfg = zenoh.Config()
    _insert(cfg, "mode", "peer")
    _insert(cfg, "scouting/multicast/enabled", False)
    # No start-up scouting pause: readiness is established by Bus.wait_peers, not by a delay.
    _insert(cfg, "scouting/delay", 0)
    _insert(cfg, "listen/endpoints", [_endpoint(base_port + vehicle_id)])
    # A port already taken must fail the open loudly rather than leave a deaf peer.
    _insert(cfg, "listen/exit_on_failure", True)
    others = [_endpoint(base_port + j) for j in range(n_vehicles) if j != vehicle_id]
    _insert(cfg, "connect/endpoints", others)
    _insert(cfg, "connect/timeout_ms", -1)
    _insert(cfg, "connect/exit_on_failure", False)
    _insert(cfg, "connect/retry", CONNECT_RETRY)
    return cfg


def client_config(router_endpoint: str = "tcp/127.0.0.1:7447") -> zenoh.Config:
    """A client of the router at ``router_endpoint`` (multicast scouting off).

    The client retries the router forever in the background, so it may start before the router.
    """
    cfg = zenoh.Config()
    _insert(cfg, "mode", "client")
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "connect/endpoints", [router_endpoint])
    _insert(cfg, "connect/timeout_ms", -1)
    _insert(cfg, "connect/exit_on_failure", False)
    _insert(cfg, "connect/retry", CONNECT_RETRY)
    return cfg


def router_config(listen_endpoint: str = "tcp/127.0.0.1:7447") -> zenoh.Config:
    """A router listening on ``listen_endpoint`` only (multicast scouting off)."""
    cfg = zenoh.Config()
    _insert(cfg, "mode", "router")
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "listen/endpoints", [listen_endpoint])
    _insert(cfg, "listen/exit_on_failure", True)
    return cfg


def config_from_file(path: str | Path) -> zenoh.Config:
    """Load a user's Zenoh json5 config; raises `ConfigError` naming the file on any problem.

    The file is used as written, with one safety default: if it leaves
    ``scouting/multicast/enabled`` unset, it is set to false (Zenoh's own default would scout
    224.0.0.224 on every interface). Set it to true in the file to scout on purpose.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(str(p), "zenoh_config", str(p), "no such file")
    try:
        cfg = zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        reason = str(exc).split(" at /", 1)[0].strip()
        raise ConfigError(
            str(p), "zenoh_config", str(p), f"not a valid Zenoh config: {reason}"
        ) from None
    if json.loads(cfg.get_json("scouting/multicast/enabled")) is None:
        _insert(cfg, "scouting/multicast/enabled", False)
    return cfg


# ---------------------------------------------------------------------------------------------
# Transport
# ---------------------------------------------------------------------------------------------

#: Handshake re-send period of `Bus.wait_peers` [s].
HELLO_PERIOD_S = 0.05


class Bus:
    """One vehicle's end of the neighbour bus. Nothing opens before ``with Bus(...) as bus:``.

    On entry: opens the session, declares subscribers on `STATE_WILDCARD` and `HELLO_WILDCARD`
    (remote samples only: its own are never seen), a liveliness subscriber on `ALIVE_WILDCARD`,
    a publisher on ``state_key(vehicle_id)`` and ``hello_key(vehicle_id)``, and the liveliness
    token ``alive_key(vehicle_id)``. On exit everything is undeclared and the session closed.

    Receiving (Zenoh's threads): per sender, the last ``history`` messages by seq. A message
    whose seq is not above the sender's last seen seq is counted `stale` and dropped; a jump
    above last+1 adds the gap to `lost` (the first message of a sender opens its sequence, so
    nothing before it counts as lost); undecodable frames, and frames whose vehicle id differs
    from their key's, are counted `malformed` and dropped.
    """

    def __init__(
        self, vehicle_id: int, config: zenoh.Config, needed_ids, history: int = 16
    ) -> None:
        _check_u("vehicle_id", vehicle_id, _U16_MAX)
        if history < 1:
            raise ValueError("history must be >= 1")
        self.vehicle_id = int(vehicle_id)
        self.needed_ids = tuple(sorted({int(j) for j in needed_ids} - {self.vehicle_id}))
        self._config = config
        self._history = int(history)
        self._cond = threading.Condition()
        self._msgs: dict[int, dict[int, NeighbourState]] = {j: {} for j in self.needed_ids}
        self._last_seq: dict[int, int] = {}
        self._latest: dict[int, NeighbourState] = {}
        self._alive: set[int] = set()
        self._heard: set[int] = set()
        self._heard_me: set[int] = set()
        self._hello_due = False
        self._hello_seq = 0
        self._counts = {
            "received": 0, "lost": 0, "stale": 0, "malformed": 0, "timeouts": 0, "missed": 0,
            "hellos": 0,
        }
        self._session = None
        self._entities: list = []
        self._pub_state = None
        self._pub_hello = None

    # -- context manager ---------------------------------------------------------------------
    def __enter__(self) -> Bus:
        if self._session is not None:
            raise RuntimeError("Bus is already open")
        self._session = zenoh.open(self._config)
        try:
            s = self._session
            remote = zenoh.Locality.REMOTE
            # State subscriber first, hello second: declarations travel in order, so a peer
            # that routes our hello to us also routes our state (see wait_peers).
            self._entities.append(
                s.declare_subscriber(STATE_WILDCARD, self._on_state, allowed_origin=remote)
            )
            self._entities.append(
                s.declare_subscriber(HELLO_WILDCARD, self._on_hello, allowed_origin=remote)
            )
            self._entities.append(
                s.liveliness().declare_subscriber(ALIVE_WILDCARD, self._on_alive, history=True)
            )
            self._pub_state = s.declare_publisher(state_key(self.vehicle_id))
            self._entities.append(self._pub_state)
            self._pub_hello = s.declare_publisher(hello_key(self.vehicle_id))
            self._entities.append(self._pub_hello)
            self._entities.append(s.liveliness().declare_token(alive_key(self.vehicle_id)))
        except BaseException:
            self._close()
            raise
        return self

    def __exit__(self, *exc_info) -> None:
        self._close()

    def _close(self) -> None:
        # Undeclare callbacks before closing: a session still holding a callback subscriber at
        # interpreter exit hangs the process (DESIGN.md).
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass
        self._entities.clear()
        self._pub_state = self._pub_hello = None
        if self._session is not None:
            self._session.close()
            self._session = None

    @property
    def is_open(self) -> bool:
        """True between ``__enter__`` and ``__exit__``."""
        return self._session is not None

    # -- callbacks (Zenoh threads; never raise) ----------------------------------------------
    def _on_state(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = decode_state(sample.payload.to_bytes())
            if vehicle_id_from_key(key) != msg.vehicle_id:
                raise CodecError(f"key {key} carries vehicle {msg.vehicle_id}")
        except CodecError:
            with self._cond:
                self._counts["malformed"] += 1
            return
        j = msg.vehicle_id
        if j == self.vehicle_id:
            return
        with self._cond:
            self._counts["received"] += 1
            self._heard.add(j)
            last = self._last_seq.get(j)
            if last is not None and msg.seq <= last:
                self._counts["stale"] += 1
                return
            if last is not None and msg.seq > last + 1:
                self._counts["lost"] += msg.seq - last - 1
            self._last_seq[j] = msg.seq
            self._latest[j] = msg
            buf = self._msgs.setdefault(j, {})
            buf[msg.seq] = msg
            if len(buf) > self._history:
                del buf[min(buf)]
            self._cond.notify_all()

    def _on_hello(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            hello = decode_hello(sample.payload.to_bytes())
            if vehicle_id_from_key(key) != hello.vehicle_id:
                raise CodecError(f"key {key} carries vehicle {hello.vehicle_id}")
        except CodecError:
            with self._cond:
                self._counts["malformed"] += 1
            return
        j = hello.vehicle_id
        if j == self.vehicle_id:
            return
        with self._cond:
            self._counts["hellos"] += 1
            self._heard.add(j)
            if self.vehicle_id in hello.heard:
                self._heard_me.add(j)
            else:
                # j has not heard us yet: answer with a hello at our next publish/wait_peers.
                self._hello_due = True
            self._cond.notify_all()

    def _on_alive(self, sample) -> None:
        try:
            j = vehicle_id_from_key(str(sample.key_expr))
        except CodecError:
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(j)
            else:
                self._alive.discard(j)
            self._cond.notify_all()

    # -- sending -----------------------------------------------------------------------------
    def _require_open(self) -> None:
        if self._session is None:
            raise RuntimeError("Bus is not open: use `with Bus(...) as bus:`")

    def _send_hello(self) -> None:
        with self._cond:
            self._hello_due = False
            self._hello_seq = (self._hello_seq + 1) & _U32_MAX
            frame = encode_hello(Hello(self.vehicle_id, self._hello_seq, frozenset(self._heard)))
        self._pub_hello.put(frame)

    def publish(self, msg: NeighbourState) -> None:
        """Encode ``msg`` and put it on this vehicle's state key (``msg.vehicle_id`` must match).

        Also answers a pending handshake (a peer that has not heard us yet) with one hello.
        """
        self._require_open()
        if msg.vehicle_id != self.vehicle_id:
            raise ValueError(f"Bus {self.vehicle_id} cannot publish vehicle {msg.vehicle_id}")
        self._pub_state.put(encode_state(msg))
        if self._hello_due:
            self._send_hello()

    # -- waiting -----------------------------------------------------------------------------
    def _peers_ready(self) -> bool:
        return all(
            j in self._alive and j in self._heard and j in self._heard_me for j in self.needed_ids
        )

    def wait_peers(self, timeout_s: float) -> bool:
        """Block until every needed vehicle is alive and reachable both ways, or ``timeout_s``.

        Handshake: every `HELLO_PERIOD_S` this bus puts a hello listing the vehicles it has
        heard. Vehicle j is ready when (1) its liveliness token is seen, (2) a frame from j has
        arrived (j -> us works), and (3) a hello from j lists us (j received our hello, so our
        session routes our keys to j; our state subscription is declared before the hello one,
        so j's routing of our hello implies its routing of our state). On success one last hello
        is sent so that peers still waiting see that we heard them. Returns True when ready.
        """
        self._require_open()
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        while True:
            self._send_hello()
            with self._cond:
                next_hello = min(deadline, time.monotonic() + HELLO_PERIOD_S)
                while not self._peers_ready():
                    left = next_hello - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                ready = self._peers_ready()
            if ready:
                self._send_hello()
                return True
            if time.monotonic() >= deadline:
                return False

    def _resolved(self, j: int, seq: int) -> bool:
        """Sender j's message ``seq`` is here, or can never come (j is already past it)."""
        buf = self._msgs.get(j)
        if buf is not None and seq in buf:
            return True
        last = self._last_seq.get(j)
        return last is not None and last > seq

    def wait_for(self, seq: int, timeout_s: float) -> dict[int, NeighbourState]:
        """For each needed vehicle, its message with exactly ``seq``; blocks up to ``timeout_s``.

        Lockstep: the control step k calls ``wait_for(k - 1, ...)``. Returns at once when the
        messages are already here (no polling: `threading.Condition.wait`). A sender that is
        already past ``seq`` without it (lost, or evicted from the history) is not waited for.
        Every needed vehicle whose message ``seq`` is missing at the end is filled with the
        latest message received from it (omitted if none): +1 `missed` per such vehicle, and
        +1 `timeouts` if the call waited the whole ``timeout_s``.
        """
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        with self._cond:
            timed_out = False
            while not all(self._resolved(j, seq) for j in self.needed_ids):
                left = deadline - time.monotonic()
                if left <= 0:
                    timed_out = True
                    break
                self._cond.wait(left)
            out: dict[int, NeighbourState] = {}
            for j in self.needed_ids:
                msg = self._msgs.get(j, {}).get(seq)
                if msg is None:
                    self._counts["missed"] += 1
                    msg = self._latest.get(j)
                if msg is not None:
                    out[j] = msg
            if timed_out:
                self._counts["timeouts"] += 1
            return out

    def latest(self) -> dict[int, NeighbourState]:
        """The newest message received from every sender so far (no waiting)."""
        with self._cond:
            return dict(self._latest)

    def alive(self) -> frozenset[int]:
        """Vehicles whose liveliness token is currently seen (ours excluded only if not seen)."""
        with self._cond:
            return frozenset(self._alive)

    def stats(self) -> dict:
        """Counters: received, lost, stale, malformed, timeouts, missed, hellos; and last_seq.

        ``last_seq`` maps each sender heard so far to the highest seq received from it.
        """
        with self._cond:
            out: dict = dict(self._counts)
            out["last_seq"] = dict(self._last_seq)
            return out
