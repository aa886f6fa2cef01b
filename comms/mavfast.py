"""Fast paths of the HIL link's hot MAVLink 2 messages, byte-identical to pymavlink.

pymavlink (:mod:`comms.mavlink`) stays the codec of record: every layout used here -- the
``struct`` format, the field order on the wire, the array lengths, CRC_EXTRA -- is read from its
message classes, nothing is written out by hand. What the fast path skips is pymavlink's generic
machinery around the same ``struct`` call (a message object, a header object, its loop that
regroups the unpacked tuple into fields on every decode), which is most of its time per message
(docs/performance.md, "The HIL path"). ``tests/test_hil_fastpath.py`` checks over seeded random
messages that :class:`FastPacker` writes the very bytes pymavlink's ``pack`` writes and that
:class:`FastUnpacker` returns the fields pymavlink's ``decode`` returns.

- :func:`crc_x25`: MAVLink's CRC-16/MCRF4XX (X.25) without a per-byte Python loop: fastcrc's
  ``mcrf4xx`` when pymavlink itself uses it (pymavlink depends on fastcrc), else the same CRC
  from :func:`binascii.crc_hqx` (the non-reflected CRC-CCITT, polynomial 0x1021) over the
  bit-reversed bytes, bit-reversed back: for the reflected CRC with initial value 0xFFFF
  (symmetric under bit reversal) ``crc(d) = rev16(crc_hqx(rev8(d), 0xFFFF))``.
- :class:`FastUnpacker`: one message type's payload -> a :class:`FastMessage` (a tuple with
  the pymavlink message's attribute names and values, ``get_type()``, ``get_msgbuf()`` ...).
- :class:`FastPacker`: one message type's fields (pymavlink's constructor order) -> the frame.

Pure: no I/O, no numba (codec layer, docs/architecture.md).
"""

from __future__ import annotations

import binascii
import struct
from collections import namedtuple
from operator import itemgetter

from comms.mavlink import mav

STX_V2 = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
#: MAVLink 2 header after the start byte: length, incompat, compat, seq, sysid, compid, msg id
#: (low 16 bits, high 8 bits) -- pymavlink's ``MAVLink_header.pack`` layout without the 0xFD.
_HEADER = struct.Struct("<BBBBBBHB")

#: Every byte value bit-reversed (bit 0 <-> bit 7 ...), for :meth:`bytes.translate`.
REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
#: Every 16-bit value bit-reversed.
_REV16 = tuple((REV8[x & 0xFF] << 8) | REV8[x >> 8] for x in range(1 << 16))
_crc_hqx = binascii.crc_hqx


def crc_x25_hqx(data: bytes | bytearray, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX of ``data`` continuing from ``crc``, by :func:`binascii.crc_hqx`.

    The reflected CRC run on ``data`` equals the bit reversal of the non-reflected one run on
    the bit-reversed bytes from the bit-reversed initial value.
    """
    return _REV16[_crc_hqx(data.translate(REV8), _REV16[crc])]


_mcrf4xx = getattr(mav, "mcrf4xx", None)
if _mcrf4xx is not None:
    #: CRC-16/MCRF4XX of a bytes-like ``data`` continuing from ``crc`` (default 0xFFFF):
    #: fastcrc's, the function pymavlink's ``x25crc`` calls, without its object around it
    crc_x25 = _mcrf4xx
    CRC_IMPL = "fastcrc.crc16.mcrf4xx"
else:   # pymavlink without fastcrc: its own CRC is then a per-byte Python loop
    crc_x25 = crc_x25_hqx
    CRC_IMPL = "binascii.crc_hqx over bit-reversed bytes"


def frame_crc_fast(frame: bytes | bytearray, crc_extra: int) -> int:
    """X.25 CRC of a frame's bytes after the start byte and before the CRC, with CRC_EXTRA."""
    return crc_x25(frame[1:-CRC_LEN] + bytes((crc_extra,)), 0xFFFF)


#: The hot messages of the HIL link (every lockstep step or the world rate), on the fast path
#: both ways; any other message goes through pymavlink.
HOT_IDS = (mav.MAVLINK_MSG_ID_HIL_SENSOR, mav.MAVLINK_MSG_ID_HIL_GPS,
           mav.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, mav.MAVLINK_MSG_ID_FOLLOW_TARGET,
           mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D, mav.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS)


# --------------------------------------------------------------------------------------------
# the message layout, from pymavlink's class


def _segments(cls) -> list[tuple[int, int, bool]]:
    """Where each field of ``cls`` (in ``fieldnames`` order) lies in the unpacked wire tuple:
    ``(start, stop, is_array)``, consecutive scalars with consecutive wire positions merged.

    pymavlink's ``decode``: field ``i`` is wire field ``orders[i]``, which starts at the sum of
    the wire lengths before it; an array (length > 1) is returned as a list.
    """
    lengths = cls.lengths
    segs: list[tuple[int, int, bool]] = []
    for order in cls.orders:
        tip = sum(lengths[:order])
        n = lengths[order]
        if n > 1:
            segs.append((tip, tip + n, True))
        elif segs and not segs[-1][2] and segs[-1][1] == tip:
            segs[-1] = (segs[-1][0], tip + 1, False)
        else:
            segs.append((tip, tip + 1, False))
    return segs


def _supported(cls) -> bool:
    """The fast path handles numeric fields only (pymavlink strips char arrays' NULs)."""
    return "s" not in cls.unpacker.format


class FastMessage(tuple):
    """A decoded message: its fields (pymavlink's names and values, arrays as lists), then its
    frame as received. The subset of pymavlink's message interface the HIL link uses."""

    __slots__ = ()
    # class attributes start with "_": MAVLink field names never do (HIL_GPS has a field "id")
    _type = ""
    _msg_id = 0
    _fieldnames: list[str] = []

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return self._msg_id

    def get_msgbuf(self) -> bytearray:
        return self[-1]

    def get_fieldnames(self) -> list[str]:
        return self._fieldnames

    def get_seq(self) -> int:
        return self[-1][4]

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self[-1][5]

    def get_srcComponent(self) -> int:  # noqa: N802 - pymavlink's name
        return self[-1][6]

    def get_crc(self) -> int:
        b = self[-1]
        return b[-2] | (b[-1] << 8)

    def get_signed(self) -> bool:
        return False

    def to_dict(self) -> dict:
        d = {"mavpackettype": self._type}
        d.update(zip(self._fieldnames, self[:-1], strict=True))
        return d

    def __repr__(self) -> str:
        return f"{self._type} {self.to_dict()}"


def _message_class(cls) -> type:
    """A :class:`FastMessage` subclass with ``cls``'s field names as attributes."""
    names = list(cls.fieldnames)
    if "msgbuf" in names:   # the name the frame takes below
        raise ValueError(f"{cls.msgname}: a field is named msgbuf")
    base = namedtuple(f"_{cls.msgname}", [*names, "msgbuf"])
    return type(f"Fast_{cls.msgname}", (base, FastMessage),
                {"__slots__": (), "_type": cls.msgname, "_msg_id": cls.id, "_fieldnames": names,
                 "__repr__": FastMessage.__repr__})


class FastUnpacker:
    """Decode one message type's verified frames as pymavlink's ``decode`` would."""

    def __init__(self, msg_id: int) -> None:
        cls = mav.mavlink_map[msg_id]
        if not _supported(cls):
            raise ValueError(f"{cls.msgname}: not on the fast path")
        self.msg_id = msg_id
        self.crc_extra = cls.crc_extra
        self.size = cls.unpacker.size
        self._unpack = cls.unpacker.unpack
        self.message = _message_class(cls)
        segs = _segments(cls)
        n_wire = sum(cls.lengths)
        self._direct = segs == [(0, n_wire, False)]   # fields in wire order, no arrays
        self._segs = tuple(segs)

    def unpack(self, frame: bytearray) -> FastMessage:
        """The message of ``frame`` (a complete MAVLink 2 frame of this type, CRC verified
        by the caller); MAVLink 2's truncated trailing zero bytes are restored first."""
        payload = frame[HEADER_LEN:-CRC_LEN]
        short = self.size - len(payload)
        if short > 0:
            payload += bytes(short)
        t = self._unpack(payload)
        if self._direct:
            return tuple.__new__(self.message, (*t, frame))
        vals: list = []
        for a, b, is_array in self._segs:
            if is_array:
                vals.append(list(t[a:b]))
            else:
                vals.extend(t[a:b])
        vals.append(frame)
        return tuple.__new__(self.message, vals)


class FastPacker:
    """Pack one message type as pymavlink's ``MAVLink_<name>_message(*fields).pack(mav)``
    (every field given, extensions included, in the constructor's order):
    the same ``struct`` call, MAVLink 2 trailing-zero truncation (at least one payload byte),
    header from ``mav`` (``seq``, ``srcSystem``, ``srcComponent``; ``pack`` does not advance
    ``seq``), CRC with CRC_EXTRA. A ``mav`` that signs its frames goes through pymavlink."""

    def __init__(self, msg_id: int) -> None:
        cls = mav.mavlink_map[msg_id]
        if not _supported(cls):
            raise ValueError(f"{cls.msgname}: not on the fast path")
        self.cls = cls
        self.msg_id = msg_id
        self._pack = cls.unpacker.pack
        self._extra = bytes((cls.crc_extra,))
        # wire field j is field fieldnames.index(...) of the constructor; arrays of length > 1
        # are indexed element by element, as the generated pack methods do
        pos = {name: k for k, name in enumerate(cls.fieldnames)}
        wire = [(pos[name], n) for name, n in zip(cls.ordered_fieldnames, cls.lengths,
                                                  strict=True)]
        self._direct = wire == [(k, 1) for k in range(len(cls.fieldnames))]
        #: per wire field: its constructor position and, for an array, a getter of its
        #: elements 0..n-1 (an IndexError for a shorter sequence, as pymavlink's ``a[j]``)
        self._wire = tuple((k, itemgetter(*range(n)) if n > 1 else None) for k, n in wire)

    def payload(self, fields) -> bytes:
        """The full (untruncated) payload of ``fields`` (constructor order)."""
        if self._direct:
            return self._pack(*fields)
        vals: list = []
        for k, elements in self._wire:
            if elements is None:
                vals.append(fields[k])
            else:
                vals.extend(elements(fields[k]))
        return self._pack(*vals)

    def pack(self, link, *fields) -> bytes:
        """The frame of a message with ``fields`` from MAVLink object ``link``."""
        if link.signing.sign_outgoing:
            return self.cls(*fields).pack(link)
        p = self.payload(fields)
        body = p.rstrip(b"\x00") or p[:1]
        head = _HEADER.pack(len(body), 0, 0, link.seq, link.srcSystem, link.srcComponent,
                            self.msg_id & 0xFFFF, self.msg_id >> 16)
        crc = crc_x25(head + body + self._extra, 0xFFFF)
        return b"\xfd" + head + body + crc.to_bytes(2, "little")
