"""The bus codec (comms/busframe.py, pure): authenticated frames and the sender guard.

No sockets: every test here runs without Zenoh.
"""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from comms.busframe import (
    A_MAX_MS2,
    HEADER_SIZE,
    P_MAX_M,
    SEQ_WINDOW,
    STATE_SIZE,
    TAG_SIZE,
    V_MAX_MS,
    AuthError,
    BusKey,
    CodecError,
    Hello,
    NeighbourState,
    RejectedError,
    SenderGuard,
    StateFrame,
    Verdict,
    decode_hello,
    decode_state,
    encode_hello,
    encode_state,
)

KEY = BusKey(bytes(range(32)))
OTHER_KEY = BusKey(bytes(range(1, 33)))
EPOCH = 0x0123456789ABCDEF
Z3 = (0.0, 0.0, 0.0)
U32 = 0xFFFFFFFF


def _bounded(top: float):
    return st.floats(-top, top, allow_nan=False, allow_infinity=False, width=64)


def _vec(top: float):
    return st.tuples(_bounded(top), _bounded(top), _bounded(top))


states = st.builds(
    NeighbourState,
    vehicle_id=st.integers(0, 0xFFFF),
    seq=st.integers(0, U32),
    t_s=st.floats(0.0, 1e8, allow_nan=False, width=64),
    p_W=_vec(P_MAX_M),
    v_W=_vec(V_MAX_MS),
    r=_vec(A_MAX_MS2),
    a=_vec(A_MAX_MS2),
    flags=st.integers(0, 0xFFFF),
)
epochs = st.integers(0, 2**64 - 1)


def _state(vid: int, seq: int, p=(1.0, 2.0, 3.0), t_s: float | None = None) -> NeighbourState:
    return NeighbourState(vid, seq, 0.002 * seq if t_s is None else t_s, p, (0.1, 0.2, 0.3),
                          Z3, Z3, 1)


def _forge(vid: int, seq: int, floats, key: BusKey = KEY, epoch: int = EPOCH) -> bytes:
    """A frame tagged with ``key`` but holding arbitrary floats (the encoder refuses NaN)."""
    body = struct.pack("<2sBBHHIQ13d", b"FS", 2, 1, vid, 1, seq, epoch, *floats)
    return body + key.tag(body)


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------


@given(states, epochs)
def test_state_round_trip(msg, epoch):
    """GIVEN any plausible state and epoch WHEN encoded and decoded THEN identical (float64 on
    the wire: tolerance 0) and the frame is 140 bytes."""
    buf = encode_state(msg, KEY, epoch)
    assert len(buf) == STATE_SIZE == 140
    assert decode_state(buf, KEY) == StateFrame(msg, epoch)


def test_state_layout_is_the_documented_little_endian_struct():
    """GIVEN a state WHEN encoded THEN bytes follow docs/interfaces.md: magic, version 2, kind,
    id, flags, seq, epoch, t, 12 f64, then HMAC-SHA256(key, domain + the 124 bytes)[:16]."""
    import hashlib
    import hmac

    msg = NeighbourState(258, 0x01020304, 1.5, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0),
                         (7.0, 8.0, 9.0), (10.0, 11.0, 12.0), 0x0102)
    buf = encode_state(msg, KEY, 0x1122334455667788)
    assert buf[:2] == b"FS" and buf[2] == 2 and buf[3] == 1
    assert buf[4:6] == b"\x02\x01" and buf[6:8] == b"\x02\x01"
    assert buf[8:12] == b"\x04\x03\x02\x01"
    assert buf[12:20] == bytes.fromhex("8877665544332211")
    assert struct.unpack_from("<13d", buf, 20) == (1.5,) + tuple(float(i) for i in range(1, 13))
    want = hmac.new(bytes(range(32)), b"flightstack-bus/2\x00" + buf[:124],
                    hashlib.sha256).digest()[:16]
    assert buf[124:] == want and HEADER_SIZE == 20 and TAG_SIZE == 16


def test_every_single_bit_flip_is_rejected():
    """GIVEN a valid state frame and a valid hello WHEN any one of their bits is flipped THEN
    decoding raises: CodecError for the magic/version/kind bytes, AuthError for every other."""
    frames = [(encode_state(_state(3, 77), KEY, EPOCH), decode_state),
              (encode_hello(Hello(3, 5, EPOCH, {0: 9, 1: 10}), KEY), decode_hello)]
    for buf, decode in frames:
        decode(buf, KEY)
        for bit in range(8 * len(buf)):
            bad = bytearray(buf)
            bad[bit // 8] ^= 1 << (bit % 8)
            expected = CodecError if bit // 8 < 4 else AuthError
            with pytest.raises(expected):
                decode(bytes(bad), KEY)


def test_wrong_key_is_rejected():
    """GIVEN frames made under one key WHEN decoded under another THEN AuthError."""
    with pytest.raises(AuthError):
        decode_state(encode_state(_state(0, 1), KEY, EPOCH), OTHER_KEY)
    with pytest.raises(AuthError):
        decode_hello(encode_hello(Hello(0, 1, EPOCH, {}), KEY), OTHER_KEY)


def test_the_probe_frame_without_the_key_is_rejected():
    """GIVEN the frame found by probing (seq 2**32-1, p = (30, 30, 30)) tagged without the key
    (zero tag, or a tag under a guessed key) WHEN decoded THEN AuthError."""
    body = encode_state(_state(0, U32, p=(30.0, 30.0, 30.0)), OTHER_KEY, EPOCH)[:-TAG_SIZE]
    for tag in (bytes(TAG_SIZE), OTHER_KEY.tag(body)):
        with pytest.raises(AuthError):
            decode_state(body + tag, KEY)


@given(states, st.integers(0, 300).filter(lambda n: n != STATE_SIZE))
def test_wrong_length_is_rejected(msg, n):
    """GIVEN a valid frame WHEN truncated or padded to another length THEN CodecError."""
    buf = encode_state(msg, KEY, EPOCH)
    bad = buf[:n] if n < len(buf) else buf + b"\x00" * (n - len(buf))
    with pytest.raises(CodecError):
        decode_state(bad, KEY)


@pytest.mark.parametrize(
    ("offset", "value", "what"),
    [(0, b"XS", "magic"), (2, b"\x01", "version"), (3, b"\x02", "kind")],
)
def test_bad_header_is_rejected(offset, value, what):
    """GIVEN a valid frame WHEN the magic, version (e.g. a v1 frame) or kind is changed THEN
    CodecError naming it."""
    buf = bytearray(encode_state(_state(1, 1), KEY, EPOCH))
    buf[offset:offset + len(value)] = value
    with pytest.raises(CodecError, match=what):
        decode_state(bytes(buf), KEY)


@given(st.integers(0, 12), st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300]))
def test_non_finite_or_absurd_values_are_rejected_even_when_authentic(index, bad):
    """GIVEN a frame with a valid tag (a key holder) WHEN any of its 13 floats is NaN, inf or
    1e300 THEN RejectedError (never a state a law could read)."""
    floats = [0.002, 1.0, 2.0, 3.0] + [0.0] * 9
    floats[index] = bad
    with pytest.raises(RejectedError):
        decode_state(_forge(0, 1, floats), KEY)


@pytest.mark.parametrize(("index", "value", "ok"), [
    (1, P_MAX_M, True), (1, math.nextafter(P_MAX_M, math.inf), False),
    (5, -V_MAX_MS, True), (5, -math.nextafter(V_MAX_MS, math.inf), False),
    (8, A_MAX_MS2, True), (12, -2 * A_MAX_MS2, False), (0, -0.001, False),
])
def test_plausibility_bounds(index, value, ok):
    """GIVEN an authentic frame WHEN a field sits at / just beyond its bound THEN accepted /
    RejectedError (|p| <= 1e6 m, |v| <= 1e3 m/s, |r|, |a| <= 1e5 m/s^2, t >= 0)."""
    floats = [0.0] * 13
    floats[index] = value
    if ok:
        decode_state(_forge(0, 0, floats), KEY)
    else:
        with pytest.raises(RejectedError):
            decode_state(_forge(0, 0, floats), KEY)


@pytest.mark.parametrize(
    "msg",
    [
        NeighbourState(-1, 0, 0.0, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0x10000, 0, 0.0, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0, 2**32, 0.0, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0, 0, 0.0, Z3, Z3, Z3, Z3, 0x10000),
        NeighbourState(0, 0, math.nan, Z3, Z3, Z3, Z3, 0),
        NeighbourState(0, 0, 0.0, (0.0, math.inf, 0.0), Z3, Z3, Z3, 0),
        NeighbourState(0, 0, 0.0, (0.0, 0.0), Z3, Z3, Z3, 0),
    ],
)
def test_encode_rejects_what_decode_would_reject(msg):
    """GIVEN an out-of-range id/seq/flags, a NaN/inf or a 2-vector WHEN encoded THEN CodecError."""
    with pytest.raises(CodecError):
        encode_state(msg, KEY, EPOCH)
    with pytest.raises(CodecError):
        encode_state(_state(0, 0), KEY, 2**64)


@given(st.integers(0, 0xFFFF), st.integers(0, U32), epochs,
       st.dictionaries(st.integers(0, 0xFFFF), epochs, max_size=40))
def test_hello_round_trip(vid, seq, epoch, heard):
    """GIVEN any hello WHEN encoded and decoded THEN identical; a state decoder refuses it, and
    one byte more is refused."""
    buf = encode_hello(Hello(vid, seq, epoch, heard), KEY)
    assert decode_hello(buf, KEY) == Hello(vid, seq, epoch, heard)
    with pytest.raises(CodecError):
        decode_state(buf, KEY)
    with pytest.raises(CodecError):
        decode_hello(buf + b"\x00", KEY)


@settings(max_examples=300)
@given(st.binary(max_size=400))
def test_random_bytes_only_ever_raise_the_codec_error(data):
    """GIVEN arbitrary bytes WHEN decoded as a state or a hello THEN the only exception is
    CodecError (or a subclass): nothing else escapes into a Zenoh callback."""
    for decode in (decode_state, decode_hello):
        try:
            decode(data, KEY)
        except CodecError:
            pass


@settings(max_examples=300)
@given(states, st.lists(st.tuples(st.integers(0, STATE_SIZE - 1), st.integers(1, 255)),
                        min_size=1, max_size=8))
def test_random_corruptions_of_a_valid_frame_are_rejected(msg, edits):
    """GIVEN a valid frame WHEN 1-8 of its bytes are XORed with non-zero values THEN CodecError
    (and every edit that leaves the header's first 4 bytes alone fails authentication)."""
    buf = bytearray(encode_state(msg, KEY, EPOCH))
    for off, x in edits:
        buf[off] ^= x
    if bytes(buf) == encode_state(msg, KEY, EPOCH):   # edits that cancel out
        return
    with pytest.raises(CodecError):
        decode_state(bytes(buf), KEY)


def test_key_is_hidden_and_checked():
    """GIVEN keys WHEN shown or too short THEN repr shows a fingerprint only; < 16 bytes: error."""
    assert "00010203" not in repr(KEY) and KEY.fingerprint in repr(KEY)
    with pytest.raises(ValueError):
        BusKey(b"short")
    assert BusKey.generate().fingerprint != BusKey.generate().fingerprint


# ---------------------------------------------------------------------------------------------
# Sender guard
# ---------------------------------------------------------------------------------------------


def _guard(**kw) -> SenderGuard:
    g = SenderGuard(1, 0xAAAA, **kw)
    assert g.on_hello(Hello(0, 1, EPOCH, {}))
    return g


def _frame(seq: int, epoch: int = EPOCH, **kw) -> StateFrame:
    return StateFrame(_state(0, seq, **kw), epoch)


def test_guard_replayed_and_far_future_seq_are_dropped_not_adopted():
    """GIVEN sender 0 at seq 10 WHEN the probe's seq 2**32-1 arrives, then a replay of seq 10,
    then genuine 11 THEN the jump and the replay are dropped and 11 is accepted (the sequence
    was not poisoned); a jump within the window is accepted and counts its gap as lost."""
    g = _guard()
    for k in range(11):
        assert g.check_state(_frame(k)) == (Verdict.ACCEPT, 0)
    assert g.check_state(_frame(U32, p=(30.0, 30.0, 30.0))) == (Verdict.SEQ_JUMP, 0)
    assert g.check_state(_frame(10)) == (Verdict.STALE, 0)
    assert g.check_state(_frame(3)) == (Verdict.STALE, 0)
    assert g.check_state(_frame(11)) == (Verdict.ACCEPT, 0)
    assert g.check_state(_frame(11 + SEQ_WINDOW + 1)) == (Verdict.SEQ_JUMP, 0)
    assert g.check_state(_frame(11 + SEQ_WINDOW)) == (Verdict.ACCEPT, SEQ_WINDOW - 1)
    assert g.last_seq == {0: 11 + SEQ_WINDOW}


def test_guard_first_frame_is_bounded_too():
    """GIVEN no frame from sender 0 yet WHEN its first frame has seq 2**32-1 THEN it is dropped;
    the reference is the receiver's own published seq (lockstep peers are within a step)."""
    g = _guard()
    assert g.check_state(_frame(U32)) == (Verdict.SEQ_JUMP, 0)
    assert g.check_state(_frame(SEQ_WINDOW + 1)) == (Verdict.SEQ_JUMP, 0)
    g.published(500)
    assert g.check_state(_frame(500 + SEQ_WINDOW))[0] is Verdict.ACCEPT


def test_guard_epochs():
    """GIVEN sender 0 known with epoch E WHEN frames of another epoch arrive, or an old-session
    hello (not listing this receiver's current epoch) THEN dropped / ignored; a hello with a new
    epoch that lists this receiver's current epoch (fresh: the sender restarted) is adopted and
    restarts the sender's sequence; an unknown sender's frames are dropped until its hello."""
    g = _guard()
    assert g.check_state(_frame(5)) == (Verdict.ACCEPT, 0)
    assert g.check_state(_frame(6, epoch=EPOCH + 1)) == (Verdict.EPOCH, 0)
    assert not g.on_hello(Hello(0, 9, EPOCH + 1, {1: 0xBBBB}))   # lists an old epoch of ours
    assert not g.on_hello(Hello(0, 9, EPOCH + 1, {}))
    assert g.epoch[0] == EPOCH
    assert g.on_hello(Hello(0, 9, EPOCH + 1, {1: 0xAAAA}))
    assert g.check_state(_frame(0, epoch=EPOCH + 1)) == (Verdict.ACCEPT, 0)
    assert g.check_state(_frame(6)) == (Verdict.EPOCH, 0)
    stranger = StateFrame(_state(7, 0), EPOCH)
    assert g.check_state(stranger) == (Verdict.EPOCH, 0)


def test_guard_sim_time_against_the_step():
    """GIVEN a 2 ms bus period WHEN a frame of seq k is stamped k * 2 ms, 4 periods off, or
    5 periods off THEN accepted, accepted, dropped (Verdict.TIME)."""
    g = _guard(period_s=0.002)
    assert g.check_state(_frame(1))[0] is Verdict.ACCEPT
    assert g.check_state(_frame(2, t_s=0.004 + 0.008))[0] is Verdict.ACCEPT
    assert g.check_state(_frame(3, t_s=0.006 + 0.0101)) == (Verdict.TIME, 0)
    assert g.check_state(_frame(3, t_s=30.0)) == (Verdict.TIME, 0)
    assert g.last_seq[0] == 2


def test_codec_is_pure():
    """GIVEN a fresh interpreter WHEN comms.busframe is imported THEN neither zenoh nor any
    socket-level module of the transport is loaded (the codec stays testable without Zenoh)."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, comms.busframe; "
            "bad = [m for m in ('zenoh', 'comms.bus', 'socket') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
