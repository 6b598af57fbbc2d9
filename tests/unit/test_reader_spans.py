"""FrameReader.spans, the frame walk of every datagram with the last datagram's layout kept (issue 27):
over any sequence of datagrams through one reader, each one's spans are frame_spans' of it, whether
the layout is the last one's (new payloads, seq and sources), one header byte differs (a length, a
flag, an id), the length differs, a MAVLink 1 frame is among them, or the bytes are no frames."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st
from tests.unit.test_frame_codec import datagrams

from arbiter.io.mavlink import LOCAL_POSITION_NED, frame_spans, mavlink
from arbiter.io.mavlink_reader import FrameReader


def _reader() -> FrameReader:
    return FrameReader(mavlink.MAVLink(None), None, {}, signed=False, refuse=lambda *a: None)


def _v1() -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return LOCAL_POSITION_NED.msg_class(1, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0).pack(enc, force_mavlink1=True)


@st.composite
def sequences(draw):
    """Datagrams one after another: new ones, the last one's layout with another frame's bytes where
    the walk does not look (payload, seq, system, component), one byte changed anywhere, a MAVLink 1
    frame put first, cut short."""
    out = [draw(datagrams())[0]]
    for _ in range(draw(st.integers(1, 12))):
        last = bytearray(out[-1])
        how = draw(st.sampled_from(["new", "payload", "flip", "v1", "cut"]))
        if how == "new" or not last:
            out.append(draw(datagrams())[0])
            continue
        if how == "payload":
            for _, start, end in frame_spans(bytes(last)) or ():
                for at in [start + 4, start + 5, start + 6, *range(start + 10, end)]:
                    last[at] = draw(st.integers(0, 255))
        elif how == "flip":
            last[draw(st.integers(0, len(last) - 1))] ^= draw(st.integers(1, 255))
        elif how == "v1":
            last = bytearray(_v1()) + last
        else:
            last = last[:draw(st.integers(0, len(last) - 1))]
        out.append(bytes(last))
    return out


@given(seq=sequences())
def test_the_spans_of_every_datagram_are_frame_spans(seq):
    reader = _reader()
    for data in seq:
        assert reader.spans(data) == frame_spans(data)


def test_the_same_layout_is_given_again_and_a_changed_header_is_walked():
    """The layout kept is given for a datagram of the same frames (no walk), not after a length byte
    changed (the walk gives its spans, here none: the frames no longer fit)."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    one = LOCAL_POSITION_NED.msg_class(1, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0).pack(enc)
    two = LOCAL_POSITION_NED.msg_class(2, 9.0, 3.0, 4.0, 5.0, 6.0, 8.0).pack(enc)
    reader = _reader()
    first = reader.spans(one + one)
    assert reader.spans(two + two) is first  # kept
    changed = bytearray(two + two)
    changed[1] -= 1
    assert reader.spans(bytes(changed)) == frame_spans(bytes(changed)) != first


@given(seq=sequences())
def test_the_unused_frames_counted_at_once_change_no_verdict_event_or_count(seq):
    """With the layout kept and no tlog, the frames this end does not use are counted at once, not
    visited: the arbiter's reader (its vehicle's table) gives the same verdicts, events and counts
    as one that walks and visits every datagram (no layout kept)."""
    from arbiter.io.mavlink import Peer
    from arbiter.io.vehicle_events import VehicleEvents

    def reader():
        refuse = lambda reason, now, out: out.append(("refused", reason))  # noqa: E731
        return FrameReader(mavlink.MAVLink(None), Peer(1.5, ("127.0.0.1", 9)), VehicleEvents().handlers(),
                           signed=False, refuse=refuse)

    kept, walked = reader(), reader()
    walked.spans = frame_spans  # walks every datagram, keeps no layout: every frame visited
    for n, data in enumerate(seq):
        got = [(r.read(data, ("127.0.0.1", 9), float(n), out), out) for r, out in ((kept, []), (walked, []))]
        assert got[0][0] == got[1][0] and repr(got[0][1]) == repr(got[1][1])
        assert (kept.frames, kept.passed) == (walked.frames, walked.passed)
