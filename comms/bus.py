"""The Zenoh neighbour bus: vehicle <-> vehicle state messages (DESIGN.md, "Zenoh bus").

The thin **transport** (STYLE.md 4): `Bus`, opened only by ``with Bus(...) as bus:``. It
publishes this vehicle's state, keeps the last few messages of every other vehicle by sequence
number, counts lost / stale / malformed / forged / rejected messages, and lets the lockstep
loop wait for the messages of one step (`Bus.wait_for`). Kept apart from it:

* the pure **codec**, `comms.busframe` (authenticated 140-byte state frames, hello frames, key
  expressions, the per-sender acceptance rules);
* the Zenoh **configs** a `Bus` is opened with, `comms.busconfig`;
* the swarm **key file**, `comms.buskey`.

Wire format and rules are documented in ``docs/interfaces.md`` ("## Zenoh bus"), the threat
model in ``docs/security.md``.
"""

from __future__ import annotations

import threading
import time

import zenoh

from comms.busframe import (
    ALIVE_WILDCARD,
    HELLO_WILDCARD,
    STATE_WILDCARD,
    AuthError,
    BusKey,
    CodecError,
    Hello,
    NeighbourState,
    RejectedError,
    SenderGuard,
    Verdict,
    _check_u,
    alive_key,
    decode_hello,
    decode_state,
    encode_hello,
    encode_state,
    hello_key,
    new_epoch,
    state_key,
    vehicle_id_from_key,
)

_U16_MAX = 0xFFFF
_U32_MAX = 0xFFFFFFFF


#: Handshake re-send period of `Bus.wait_peers` [s].
HELLO_PERIOD_S = 0.05
#: Receive modes of `Bus` (``rx=``): Python callbacks on Zenoh's threads, or Zenoh ring
#: channels drained by the thread that waits (`Bus.wait_for`, `wait_peers`, `latest`, `stats`).
RX_MODES = ("callback", "ring")
#: Publishers put each sample on the wire at once (Zenoh's ``express``) instead of batching it
#: with others in the transmission queue (docs/performance.md, "The bus hot path").
EXPRESS = False
#: Ring capacity in frames (``rx="ring"``): when full, Zenoh drops the oldest. One lockstep step
#: brings N-1 frames; 256 covers a swarm of 64 for 4 steps or a burst of forged frames.
RING_CAPACITY = 256
#: ``rx="ring"``: the first and the longest sleep between two drains while waiting [s].
RING_POLL_MIN_S = 20e-6
RING_POLL_MAX_S = 500e-6


class Bus:
    """One vehicle's end of the neighbour bus. Nothing opens before ``with Bus(...) as bus:``.

    ``key`` is the swarm key (`BusKey`): every frame this bus puts is tagged with it, every
    frame it receives must verify under it. ``epoch`` (default: random, `new_epoch`) names this
    session in its frames. ``period_s``, if given, is the bus period [s]: a state frame of seq k
    stamped more than `busframe.TIME_TOLERANCE_PERIODS` periods from k * period_s is rejected.

    On entry: opens the session, declares subscribers on `STATE_WILDCARD` and `HELLO_WILDCARD`
    (remote samples only: its own are never seen), a liveliness subscriber on `ALIVE_WILDCARD`,
    a publisher on ``state_key(vehicle_id)`` and ``hello_key(vehicle_id)``, and the liveliness
    token ``alive_key(vehicle_id)``. On exit everything is undeclared and the session closed.

    ``rx``: "callback" (default) decodes state frames in a Python callback on Zenoh's threads
    and wakes `wait_for` through a condition; "ring" has Zenoh queue them in a ring channel
    (`RING_CAPACITY`, oldest dropped when full) that `wait_for`, `latest` and `stats` drain on
    the calling thread, hellos before states (no Python code on Zenoh's threads but the
    liveliness callback). Both apply the same rules; docs/performance.md compares them.

    Receiving, per frame, in this order; the first rule that fails drops it:
    undecodable frames (length, magic, version, kind) and frames whose vehicle id differs from
    their key's: `malformed`; tag does not verify: `auth_failed`; values no vehicle can have
    (non-finite, |p| > 1e6 m, |v| > 1e3 m/s, ...) or stamped far from their step: `rejected`;
    then the sender guard (`SenderGuard`): not the sender's current epoch: `wrong_epoch`;
    ``seq <= last``: `stale`; more than `busframe.SEQ_WINDOW` steps ahead: `seq_jump`. An
    accepted frame whose seq jumps above last + 1 adds the gap to `lost`; per sender the last
    ``history`` accepted messages are kept by seq.
    """

    def __init__(
        self, vehicle_id: int, config: zenoh.Config, needed_ids, *, key: BusKey,
        history: int = 16, period_s: float | None = None, epoch: int | None = None,
        rx: str = "callback", express: bool = EXPRESS,
    ) -> None:
        _check_u("vehicle_id", vehicle_id, _U16_MAX)
        if history < 1:
            raise ValueError("history must be >= 1")
        if not isinstance(key, BusKey):
            raise TypeError("key must be a BusKey (see read_key_file)")
        if rx not in RX_MODES:
            raise ValueError(f"rx = {rx!r}: must be one of {', '.join(RX_MODES)}")
        self.rx = rx
        self.express = bool(express)
        self._ring = self._ring_hello = None
        self.vehicle_id = int(vehicle_id)
        self.needed_ids = tuple(sorted({int(j) for j in needed_ids} - {self.vehicle_id}))
        self.epoch = new_epoch() if epoch is None else int(epoch)
        self._key = key
        self._config = config
        self._history = int(history)
        self._cond = threading.Condition()
        self._guard = SenderGuard(self.vehicle_id, self.epoch, period_s=period_s)
        self._msgs: dict[int, dict[int, NeighbourState]] = {j: {} for j in self.needed_ids}
        self._latest: dict[int, NeighbourState] = {}
        self._alive: set[int] = set()
        self._heard: set[int] = set()
        self._heard_me: set[int] = set()
        self._hello_due = False
        self._hello_seq = 0
        self._counts = {
            "received": 0, "lost": 0, "stale": 0, "malformed": 0, "auth_failed": 0,
            "rejected": 0, "seq_jump": 0, "wrong_epoch": 0, "timeouts": 0, "missed": 0,
            "hellos": 0, "frames": 0,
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
            # ring: a Zenoh ring channel drained by the waiting thread; else a callback
            handler_state = (zenoh.handlers.RingChannel(RING_CAPACITY) if self.rx == "ring"
                             else self._on_state)
            handler_hello = (zenoh.handlers.RingChannel(RING_CAPACITY) if self.rx == "ring"
                             else self._on_hello)
            sub_state = s.declare_subscriber(STATE_WILDCARD, handler_state,
                                             allowed_origin=remote)
            sub_hello = s.declare_subscriber(HELLO_WILDCARD, handler_hello,
                                             allowed_origin=remote)
            self._entities.extend((sub_state, sub_hello))
            if self.rx == "ring":
                self._ring, self._ring_hello = sub_state, sub_hello
            self._entities.append(
                s.liveliness().declare_subscriber(ALIVE_WILDCARD, self._on_alive, history=True)
            )
            self._pub_state = s.declare_publisher(state_key(self.vehicle_id),
                                                  express=self.express)
            self._entities.append(self._pub_state)
            self._pub_hello = s.declare_publisher(hello_key(self.vehicle_id),
                                                  express=self.express)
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
        self._pub_state = self._pub_hello = self._ring = self._ring_hello = None
        if self._session is not None:
            self._session.close()
            self._session = None

    @property
    def is_open(self) -> bool:
        """True between ``__enter__`` and ``__exit__``."""
        return self._session is not None

    # -- callbacks (Zenoh threads; never raise) ----------------------------------------------
    def _count(self, name: str) -> None:
        with self._cond:
            self._counts[name] += 1

    def _decode(self, sample, decode, vehicle_id_of):
        """Decode ``sample`` with ``decode(bytes, key)``; check that its key names the vehicle
        ``vehicle_id_of(decoded)`` says. A frame that fails is counted (auth_failed, rejected,
        malformed) and None is returned."""
        key = str(sample.key_expr)
        try:
            out = decode(sample.payload.to_bytes(), self._key)
            if vehicle_id_from_key(key) != vehicle_id_of(out):
                raise CodecError(f"key {key} carries vehicle {vehicle_id_of(out)}")
        except AuthError:
            self._count("auth_failed")
            return None
        except RejectedError:
            self._count("rejected")
            return None
        except CodecError:
            self._count("malformed")
            return None
        return out

    def _on_state(self, sample) -> None:
        self._count("frames")
        frame = self._decode(sample, decode_state, lambda f: f.msg.vehicle_id)
        if frame is None:
            return
        msg = frame.msg
        j = msg.vehicle_id
        if j == self.vehicle_id:
            return
        with self._cond:
            self._counts["received"] += 1
            verdict, lost = self._guard.check_state(frame)
            if verdict is not Verdict.ACCEPT:
                self._counts[verdict.value] += 1
                return
            self._heard.add(j)
            self._counts["lost"] += lost
            self._latest[j] = msg
            buf = self._msgs.setdefault(j, {})
            buf[msg.seq] = msg
            if len(buf) > self._history:
                del buf[min(buf)]
            self._cond.notify_all()

    def _drain(self) -> None:
        """``rx="ring"``: take every hello, then every state frame waiting in the rings (no-op
        in callback mode). Hellos first: a hello that arrived before a state (the sender's
        epoch) is always applied before it; Zenoh fills both rings in arrival order, but Python
        callbacks would run out of order with a ring, so hellos use a ring too."""
        ring, ring_hello = self._ring, self._ring_hello
        if ring is None:
            return
        while (sample := ring_hello.try_recv()) is not None:
            self._on_hello(sample)
        while (sample := ring.try_recv()) is not None:
            self._on_state(sample)

    def _on_hello(self, sample) -> None:
        self._count("frames")
        hello = self._decode(sample, decode_hello, lambda h: h.vehicle_id)
        if hello is None:
            return
        j = hello.vehicle_id
        if j == self.vehicle_id:
            return
        with self._cond:
            self._counts["hellos"] += 1
            if not self._guard.on_hello(hello):
                self._counts["wrong_epoch"] += 1
                return
            self._heard.add(j)
            if hello.heard.get(self.vehicle_id) == self.epoch:
                self._heard_me.add(j)
            else:
                # j has not heard this session yet: answer with a hello at our next
                # publish/wait_peers.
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
            heard = {j: self._guard.epoch[j] for j in self._heard if j in self._guard.epoch}
            frame = encode_hello(Hello(self.vehicle_id, self._hello_seq, self.epoch, heard),
                                 self._key)
        self._pub_hello.put(frame)

    def publish(self, msg: NeighbourState) -> None:
        """Encode ``msg`` and put it on this vehicle's state key (``msg.vehicle_id`` must match).

        Also answers a pending handshake (a peer that has not heard us yet) with one hello.
        """
        self._require_open()
        if msg.vehicle_id != self.vehicle_id:
            raise ValueError(f"Bus {self.vehicle_id} cannot publish vehicle {msg.vehicle_id}")
        frame = encode_state(msg, self._key, self.epoch)
        with self._cond:
            self._guard.published(msg.seq)
        self._pub_state.put(frame)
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
            next_hello = min(deadline, time.monotonic() + HELLO_PERIOD_S)
            if self._ring is not None:
                while True:
                    self._drain()
                    with self._cond:
                        ready = self._peers_ready()
                    left = next_hello - time.monotonic()
                    if ready or left <= 0:
                        break
                    time.sleep(min(RING_POLL_MAX_S, left))
            else:
                with self._cond:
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
        last = self._guard.last_seq.get(j)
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
        if self._ring is not None:
            timed_out = self._wait_ring(seq, deadline)
        with self._cond:
            if self._ring is None:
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

    def _wait_ring(self, seq: int, deadline: float) -> bool:
        """``rx="ring"``: drain until every needed ``seq`` is resolved, sleeping between drains
        (from `RING_POLL_MIN_S`, doubling up to `RING_POLL_MAX_S`); True if ``deadline`` passed."""
        pause = RING_POLL_MIN_S
        while True:
            self._drain()
            with self._cond:
                if all(self._resolved(j, seq) for j in self.needed_ids):
                    return False
            left = deadline - time.monotonic()
            if left <= 0:
                return True
            time.sleep(min(pause, left))
            pause = min(2.0 * pause, RING_POLL_MAX_S)

    def latest(self) -> dict[int, NeighbourState]:
        """The newest message received from every sender so far (no waiting)."""
        self._drain()
        with self._cond:
            return dict(self._latest)

    def alive(self) -> frozenset[int]:
        """Vehicles whose liveliness token is currently seen (ours excluded only if not seen)."""
        with self._cond:
            return frozenset(self._alive)

    def stats(self) -> dict:
        """Counters: received, lost, stale, malformed, auth_failed, rejected, seq_jump,
        wrong_epoch, timeouts, missed, hellos, frames; and last_seq.

        ``frames`` counts every state and hello sample handed to this session (its own
        included, before any check): what reached it, refused or not.
        ``received`` counts authentic, plausible state frames of other vehicles (accepted or
        not by the sender guard); ``last_seq`` maps each sender to its last accepted seq.
        (``rx="ring"``: frames Zenoh dropped from a full ring are not seen, so not counted.)
        """
        self._drain()
        with self._cond:
            out: dict = dict(self._counts)
            out["last_seq"] = dict(self._guard.last_seq)
            return out
