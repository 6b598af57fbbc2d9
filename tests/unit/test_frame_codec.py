"""The MAVLink frame codec read in place, inside a datagram (arbiter/io/mavlink.py: ``frame_spans``,
``FrameCodec.read_at``), against pymavlink, and its pure-Python CRC fallback against fastcrc's.

The arbiter reads its vehicle's telemetry sample straight from the datagram (no copy of each
frame): the frame's span must be where pymavlink finds the frame, and what is read there must be
what pymavlink decodes -- or nothing, whenever pymavlink refuses it. Pure: bytes in, values out.
(tests/system/test_fuzz.py holds the same codec to pymavlink frame by frame, over a real socket.)
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from arbiter.io import mavlink as M
from arbiter.io.mavlink import (ALTITUDE, GLOBAL_POSITION_INT, HEARTBEAT, LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED,
                                frame_spans, mavlink, parse_datagram, split_frames)

CODECS = (LOCAL_POSITION_NED, ALTITUDE, GLOBAL_POSITION_INT, SET_POSITION_TARGET_LOCAL_NED, HEARTBEAT)
_INTS = {"B": (0, 2**8 - 1), "H": (0, 2**16 - 1), "h": (-2**15, 2**15 - 1), "I": (0, 2**32 - 1),
         "i": (-2**31, 2**31 - 1), "Q": (0, 2**64 - 1)}


def _fields(codec):
    """Any value of each field's wire type, in pymavlink's argument order (zeros included, so
    that MAVLink 2 cuts trailing zero bytes of the payload)."""
    cls = codec.msg_class
    wire = cls.native_format.decode()[1:]
    kinds = [wire[cls.ordered_fieldnames.index(f)] for f in cls.fieldnames]
    return st.tuples(*[st.one_of(st.just(0.0), st.floats(width=32)) if k == "f" else
                       st.one_of(st.just(0), st.integers(*_INTS[k])) for k in kinds])


def _same(a, b) -> bool:
    """Field values equal bit for bit (NaN equals NaN)."""
    return [struct.pack("<d", v) if isinstance(v, float) else v for v in a] == \
        [struct.pack("<d", v) if isinstance(v, float) else v for v in b]


@st.composite
def datagrams(draw):
    """``(datagram, frames)``: 1-4 valid MAVLink 2 frames of the codecs' messages, packed by
    pymavlink, in one datagram, each with its message's codec and fields."""
    frames = []
    for _ in range(draw(st.integers(1, 4))):
        codec = draw(st.sampled_from(CODECS))
        fields = draw(_fields(codec))
        enc = mavlink.MAVLink(None, srcSystem=draw(st.integers(0, 255)), srcComponent=draw(st.integers(0, 255)))
        frames.append((codec, fields, codec.msg_class(*fields).pack(enc)))
    return b"".join(f for _, _, f in frames), frames


@given(sample=datagrams())
def test_the_spans_are_the_frames_and_each_reads_as_pymavlink_decodes_it(sample):
    """Each span is one frame where pymavlink packed it; read in place it gives pymavlink's
    system, component and fields; read as another message it gives nothing."""
    data, frames = sample
    spans = frame_spans(data)
    assert [(msgid, data[s:e]) for msgid, s, e in spans] == [(c.id, f) for c, _, f in frames] == split_frames(data)
    for (codec, fields, frame), (_, start, end) in zip(frames, spans):
        got = codec.read_at(data, start, end)
        m = mavlink.MAVLink(None).decode(bytearray(frame))
        assert got is not None
        assert got[:2] == (m.get_srcSystem(), m.get_srcComponent())
        wire = [got[2][codec.wire_index(f)] for f in codec.msg_class.fieldnames]
        assert _same(wire, [getattr(m, f) for f in codec.msg_class.fieldnames])
        assert _same(wire, codec.read(frame)[2])
        for other in CODECS:
            if other.id != codec.id:
                assert other.read_at(data, start, end) is None


@given(sample=datagrams(), where=st.integers(0, 10**6), flip=st.integers(1, 255))
def test_a_frame_with_a_flipped_byte_is_read_only_if_pymavlink_reads_it_the_same(sample, where, flip):
    """One byte of the datagram changed: a frame read in place is one pymavlink decodes to the
    same fields (the CRC and the header are checked where the frame is, not elsewhere)."""
    data, frames = sample
    spans = frame_spans(data)
    bad = bytearray(data)
    bad[where % len(bad)] ^= flip
    bad = bytes(bad)
    for (codec, _, _), (_, start, end) in zip(frames, spans):
        got = codec.read_at(bad, start, end)
        if got is None:
            continue
        rx = mavlink.MAVLink(None)
        rx.robust_parsing = True
        messages, _, _ = parse_datagram(rx, bad[start:end])
        assert [m.get_type() for m in messages] == [codec.name]
        m = messages[0]
        assert got[:2] == (m.get_srcSystem(), m.get_srcComponent())
        assert _same([got[2][codec.wire_index(f)] for f in codec.msg_class.fieldnames],
                     [getattr(m, f) for f in codec.msg_class.fieldnames])


@given(sample=datagrams(), where=st.integers(0, 10**6), flip=st.integers(0, 255), v1=st.booleans())
def test_a_span_read_by_its_message_s_codec_is_what_read_at_gives(sample, where, flip, v1):
    """FrameReader reads each span with the codec of the span's message id (``read_span``, which does
    not check again what the span holds): the same verdict and values as ``read_at``'s full checks,
    on every span of the datagram as received, one byte changed or not, a MAVLink 1 frame among them."""
    data, _ = sample
    if v1:
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        enc.WIRE_PROTOCOL_VERSION = "1.0"
        data = LOCAL_POSITION_NED.msg_class(1, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0).pack(enc, force_mavlink1=True) + data
    bad = bytearray(data)
    bad[where % len(bad)] ^= flip
    bad = bytes(bad)
    by_id = {c.id: c for c in CODECS}
    for msgid, start, end in frame_spans(bad) or ():
        if msgid in by_id:
            span, full = by_id[msgid].read_span(bad, start, end), by_id[msgid].read_at(bad, start, end)
            assert (span is None) == (full is None)
            assert span is None or span[:2] == full[:2] and _same(span[2], full[2])


def test_the_spans_of_signed_and_mavlink_1_frames_are_the_frames():
    """A signed frame's span holds its 13 signature bytes, a MAVLink 1 frame's its 8-byte framing (a
    wrong span is no refusal: the datagram goes to pymavlink whole, so only the spans show it)."""
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signed.signing.secret_key, signed.signing.sign_outgoing, signed.signing.link_id = bytes(32), True, 0
    signed.signing.timestamp = 1
    v1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = LOCAL_POSITION_NED.msg_class(1, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
    frames = [msg.pack(signed), msg.pack(v1, force_mavlink1=True), msg.pack(signed)]
    assert frames[0][2] & 0x01 and frames[1][0] == 0xFE
    assert split_frames(b"".join(frames)) == [(LOCAL_POSITION_NED.id, f) for f in frames]


def test_a_frame_with_an_incompatibility_flag_and_its_crc_right_is_not_read():
    """An unknown incompat_flags bit (not the signature's) with the CRC computed over it: pymavlink's
    business (it refuses the frame), not read in place by either read."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytearray(LOCAL_POSITION_NED.msg_class(1, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0).pack(enc))
    frame[2] = 0x02
    frame[-2:] = struct.pack("<H", M.checksum(bytes(frame[1:-2]) + bytes((LOCAL_POSITION_NED.msg_class.crc_extra,))))
    frame = bytes(frame)
    (msgid, start, end), = frame_spans(frame)
    assert msgid == LOCAL_POSITION_NED.id
    assert LOCAL_POSITION_NED.read_at(frame, start, end) is None
    assert LOCAL_POSITION_NED.read_span(frame, start, end) is None


@given(data=st.binary(max_size=300))
def test_the_python_crc_is_fastcrc_s(data):
    """The fallback where fastcrc is missing computes the same CRC-16/MCRF4XX."""
    fast = getattr(mavlink, "mcrf4xx", None)
    if fast is None:
        pytest.skip("fastcrc is not installed: only the fallback runs")
    assert M.x25crc(data) == fast(data) == fast(data, 0xFFFF)


@given(sample=datagrams())
def test_the_codec_on_the_python_crc_packs_and_reads_as_pymavlink(sample, monkeypatch_module):
    """Without fastcrc (the module's checksum set to its Python fallback), frames packed are
    pymavlink's and frames read are read."""
    data, frames = sample
    for (codec, fields, frame), (_, start, end) in zip(frames, frame_spans(data)):
        assert codec.read_at(data, start, end) is not None
        m = mavlink.MAVLink(None).decode(bytearray(frame))
        assert codec.frame(m.get_seq(), m.get_srcSystem(), m.get_srcComponent(), *fields) == frame


@pytest.fixture(scope="module")
def monkeypatch_module():
    """The codec's CRC is the pure-Python fallback for the test (restored after)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(M, "checksum", M.x25crc)
    yield mp
    mp.undo()


@given(codec=st.sampled_from(CODECS), msgid=st.integers(0, 2**24 - 1), data=st.data())
def test_a_frame_of_another_message_id_is_not_read_even_with_this_message_s_crc(codec, msgid, data):
    """The header's message id is checked, not only the CRC: a frame whose id is another's but
    whose CRC is made with this message's CRC_EXTRA (a forgery the CRC alone would pass)."""
    if msgid == codec.id:
        return
    frame = bytearray(codec.frame(0, 1, 1, *data.draw(_fields(codec))))
    frame[7:10] = msgid.to_bytes(3, "little")
    n = frame[1]
    frame[10 + n:12 + n] = M.checksum(bytes(frame[1:10 + n]) + bytes((codec.msg_class.crc_extra,))).to_bytes(2, "little")
    assert codec.read_at(bytes(frame), 0, len(frame)) is None
