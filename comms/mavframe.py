"""A resynchronising MAVLink 2 stream framer for the HIL TCP link: bytes -> verified messages.

Why not pymavlink's own parser: once it has read a frame's length byte it waits for that many
bytes, and a frame whose length byte lies (claims more payload than it has) swallows the next
genuine frames -- on the lockstep HIL link the step's HIL_SENSOR, so the vehicle never answers
and the flight stalls until the SITL's step timeout. This framer

- accepts a start byte (0xFD) only if its header is possible: incompatibility flags 0 (the HIL
  link is unsigned), a message id of the dialect, and a length no bigger than that message's
  definition allows (its full payload, extensions included) -- else it is refused at once;
- verifies the CRC (with the message's CRC_EXTRA) before decoding; a frame that fails is refused
  and the search resumes at the byte after its start byte, so a genuine frame inside the bytes a
  bad one claimed is still found (MAVLink's own resynchronisation rule);
- never lets a candidate swallow a complete, CRC-valid frame: a candidate (complete or still
  waiting for bytes) in whose span a verified frame starts is refused. So a lying frame neither
  holds the genuine frames behind it nor, when its CRC passes by chance (1 in 65536 for a 16-bit
  CRC: it happened in the 100,000-frame soak), consumes them.

Pure (no I/O): :mod:`comms.hil` wraps it for both ends of the HIL link. Each refusal adds one
to ``bad``; bytes that cannot start a frame add one per run of such bytes.

Fast path (``fast=True``, the default; :mod:`comms.mavfast`): CRCs by fastcrc (or
:func:`binascii.crc_hqx`) without pymavlink's CRC object, and the hot messages of the HIL link
(``mavfast.HOT_IDS``) decoded by one ``struct`` call into a :class:`comms.mavfast.FastMessage`
(the pymavlink message's field names and values). Every other message, and every frame with
``fast=False``, is decoded by pymavlink's ``decode``. The rules above and the counters are the
same either way (``tests/test_hil_fastpath.py`` compares the two).
"""

from __future__ import annotations

from collections.abc import Iterable

from comms.mavfast import CRC_LEN, HEADER_LEN, HOT_IDS, STX_V2, FastUnpacker, frame_crc_fast
from comms.mavlink import mav

#: The largest frame MAVLink 2 allows without a signature (header, 255 payload bytes, CRC).
MAX_FRAME = HEADER_LEN + 255 + CRC_LEN


def _max_payload(msg_id: int) -> int:
    """Payload length of message ``msg_id``'s full definition (extensions included)."""
    return mav.mavlink_map[msg_id].unpacker.size


#: msg id -> (largest payload, CRC_EXTRA), for every message of the dialect.
DEFINITIONS: dict[int, tuple[int, int]] = {
    i: (_max_payload(i), cls.crc_extra) for i, cls in mav.mavlink_map.items()}


def frame_crc_pymavlink(frame: bytes | bytearray, crc_extra: int) -> int:
    """X.25 CRC of a frame's bytes after the start byte and before the CRC, with CRC_EXTRA,
    by pymavlink's ``x25crc`` (the codec of record; ``MavStream(fast=False)``)."""
    crc = mav.x25crc(bytes(frame[1:-CRC_LEN]))
    crc.accumulate(bytes((crc_extra,)))
    return crc.crc


#: The same CRC by :func:`comms.mavfast.crc_x25` (equal for every input:
#: tests/test_hil_fastpath.py).
frame_crc = frame_crc_fast


class MavStream:
    """One direction of a MAVLink 2 byte stream (any chunking) -> decoded messages.

    ``msg_ids``: the message ids this end accepts (others are refused at the header: the
    smaller the set, the fewer bytes a lying length byte can claim); None = the whole dialect.
    ``fast``: the fast CRC and the hot messages' fast decode (module docstring); False =
    pymavlink's CRC and ``decode`` for everything (the reference the fast path is tested and
    measured against).
    """

    def __init__(self, msg_ids: Iterable[int] | None = None, *, fast: bool = True) -> None:
        ids = DEFINITIONS if msg_ids is None else {i: DEFINITIONS[i] for i in msg_ids}
        self.defs: dict[int, tuple[int, int]] = dict(ids)
        self.mav = mav.MAVLink(None)
        self.buf = bytearray()
        self.bad = 0
        self.fast = fast
        self._crc = frame_crc_fast if fast else frame_crc_pymavlink
        self._unpackers: dict[int, FastUnpacker] = (
            {i: FastUnpacker(i) for i in HOT_IDS if i in self.defs} if fast else {})

    # ---------------------------------------------------------------------------------------
    def _header_ok(self, b: bytearray, i: int) -> int:
        """Frame length if the header at ``b[i:i + 10]`` is possible, else 0."""
        length, incompat = b[i + 1], b[i + 2]
        msg_id = b[i + 7] | (b[i + 8] << 8) | (b[i + 9] << 16)
        d = self.defs.get(msg_id)
        if incompat != 0 or d is None or length > d[0]:
            return 0
        return HEADER_LEN + length + CRC_LEN

    def _verified(self, b: bytearray, i: int) -> int:
        """Frame length if a complete frame with a valid CRC starts at ``b[i]``, else 0."""
        if len(b) - i < HEADER_LEN:
            return 0
        n = self._header_ok(b, i)
        if n == 0 or len(b) - i < n:
            return 0
        frame = b[i:i + n]
        msg_id = b[i + 7] | (b[i + 8] << 8) | (b[i + 9] << 16)
        crc = frame[-2] | (frame[-1] << 8)
        return n if crc == self._crc(frame, self.defs[msg_id][1]) else 0

    def _message(self, frame: bytearray):
        """The message of the complete candidate ``frame``, or None when its CRC fails (or
        pymavlink refuses it). Hot messages: CRC checked here, then the fast decode."""
        u = self._unpackers.get(frame[7] | (frame[8] << 8) | (frame[9] << 16))
        try:
            if u is not None:
                if frame[-2] | (frame[-1] << 8) != self._crc(frame, u.crc_extra):
                    return None
                return u.unpack(frame)
            return self.mav.decode(frame)
        except Exception:  # noqa: BLE001 - CRC or payload refused: outside input never raises
            return None

    def _frame_inside(self, b: bytearray, i: int, end: int) -> bool:
        """True if a verified frame starts in ``b[i + 1:end]``."""
        j = b.find(STX_V2, i + 1, end)
        while j >= 0:
            if self._verified(b, j):
                return True
            j = b.find(STX_V2, j + 1, end)
        return False

    def feed(self, data: bytes) -> list:
        """Append ``data``; return every message now complete, in stream order."""
        b = self.buf
        b += data
        out = []
        i = 0
        while i < len(b):
            j = b.find(STX_V2, i)
            if j < 0:          # nothing here can start a frame
                self.bad += 1
                i = len(b)
                break
            if j > i:
                self.bad += 1
                i = j
            if len(b) - i < HEADER_LEN:
                break          # wait for the header
            n = self._header_ok(b, i)
            if n == 0:
                self.bad += 1
                i += 1
                continue
            # a verified frame inside the span: this length byte lies (a 16-bit CRC passes
            # one lying frame in 65536, which would swallow the genuine frame)
            if self._frame_inside(b, i, min(i + n, len(b))):
                self.bad += 1
                i += 1
                continue
            if len(b) - i < n:
                break          # wait for the rest
            m = self._message(b[i:i + n])
            if m is None:
                self.bad += 1
                i += 1
                continue
            out.append(m)
            i += n
        del b[:i]
        return out

    def split_frames(self, data: bytes) -> list[bytes]:
        """Like :meth:`feed`, but each message's frame as it came (for tests and the soak)."""
        return [bytes(m.get_msgbuf()) for m in self.feed(data)]

    @property
    def pending(self) -> int:
        """Bytes held for a frame not complete yet (at most `MAX_FRAME`)."""
        return len(self.buf)
