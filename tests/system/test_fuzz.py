"""Bad input, fuzzed with hypothesis, through the arbiter's real input paths into its core.

MAVLink: datagrams (random bytes; pymavlink-encoded frames with wrong system ids, NaN/Inf and
absurd fields; truncated frames; bad CRCs; several in one datagram) are sent over a real loopback
UDP socket to a real :class:`MavlinkLink`; its events go into an :class:`Arbiter`. Zenoh: payloads
(random bytes, wrong schema, wrong vehicle, replayed and out-of-order sequence numbers, stale and
future stamps) as ``Sample`` events into a core that is waiting for the operator's answer.

Properties: no exception; nothing forwarded from invalid input; every refusal counted in the
diagnostics by reason, the counts adding up to what was sent.
"""

from __future__ import annotations

import itertools
import json
import math
import socket
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from arbiter.core import protocol as P
from arbiter.core.arbitration import Arbiter, ArbiterConfig, Forward, Liveliness, MavlinkRefused, Sample, Telemetry
from arbiter.tools.demo import free_port
from arbiter.flipteam.scenario import load
from arbiter.io.mavlink import (ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, MAX_ABS_ALTITUDE, MAX_ABS_VELOCITY,
                                POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_LOCAL_NED, mavlink, parse_datagram)
from arbiter.io.mavlink_link import MavlinkLink
from tests.support.stack import report

SCENARIO = load("quadrotor-altitude")
NOW = 1.0e9
#: What the fuzzing sent and what was refused, over all examples (a row of docs/faults.md).
TALLY = {"mavlink": {"datagrams": 0, "forwarded": 0, "refused": {}}, "zenoh": {"samples": 0, "forwarded": 0, "refused": {}}}


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    for link, t in TALLY.items():
        n = t["datagrams" if link == "mavlink" else "samples"]
        if n:
            what = ("random bytes, truncated frames, bad CRC, wrong system id, NaN/Inf and absurd fields"
                    if link == "mavlink" else
                    "random bytes, wrong schema, wrong vehicle, replayed and out-of-order seq, stale and future stamps")
            report(f"fuzz-{link}", f"{link} input fuzzed (hypothesis): {what}",
                   f"all refused and counted by reason: {dict(sorted(t['refused'].items()))}",
                   "none needed (no state changed)", f"nothing; forwarded from invalid input: {t['forwarded']}",
                   **{("datagrams" if link == "mavlink" else "samples"): n})


def _tally(link, n, refused, forwarded):
    t = TALLY[link]
    t["datagrams" if link == "mavlink" else "samples"] += n
    t["forwarded"] += forwarded
    for k, v in refused.items():
        t["refused"][k] = t["refused"].get(k, 0) + v


def _core(**cfg) -> Arbiter:
    return Arbiter(SCENARIO, ArbiterConfig(policy="theorem", **cfg), "arbiter-fuzz")


def _mavlink_refusals(core) -> dict[str, int]:
    return {k: v for k, v in core.diagnostics(NOW)["refused"].items() if k.startswith("mavlink/")}


# ---------------------------------------------------------------------------------------------
# MAVLink


@pytest.fixture(scope="module")
def wire():
    """A MavlinkLink listening on loopback and a socket that sends it datagrams."""
    port = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield link, tx, ("127.0.0.1", port)
    tx.close()
    link.close()


def _encoder(system: int, component: int):
    return mavlink.MAVLink(None, srcSystem=system, srcComponent=component)


def _lpn(system, component, z, vz, ms=0) -> bytes:
    return _encoder(system, component).local_position_ned_encode(ms, 0.0, 0.0, z, 0.0, 0.0, vz).pack(
        _encoder(system, component))


FLOATS = st.one_of(st.floats(width=32, allow_nan=True, allow_infinity=True),
                   st.sampled_from([math.nan, math.inf, -math.inf, 3.0e38, -1.0e6, 2.0e3, MAX_ABS_ALTITUDE + 1]))


@st.composite
def bad_frames(draw):
    """``(datagram, reason)``: one invalid input and the refusal it must cause (None: at least one,
    of any reason, e.g. for random bytes)."""
    kind = draw(st.sampled_from(["random", "foreign", "non-finite-or-absurd", "truncated", "bad-crc", "two"]))
    if kind == "random":
        return draw(st.binary(min_size=1, max_size=300)), None
    if kind == "foreign":
        sysid = draw(st.integers(0, 255).filter(lambda s: s != 1))
        return _lpn(sysid, 1, -10.0, 0.0), "foreign-system"
    if kind == "non-finite-or-absurd":
        z, vz = draw(FLOATS), draw(FLOATS)
        finite = math.isfinite(z) and math.isfinite(vz)
        if finite and abs(z) <= MAX_ABS_ALTITUDE and abs(vz) <= MAX_ABS_VELOCITY:
            z = draw(st.sampled_from([math.nan, math.inf, 2.0e5]))
            finite = math.isfinite(z)
        return _lpn(1, 1, z, vz), "non-finite" if not finite else "absurd"
    frame = _lpn(1, 1, -10.0, 0.0)
    if kind == "truncated":
        return frame[:draw(st.integers(1, len(frame) - 1))], "truncated"
    if kind == "bad-crc":
        i = draw(st.integers(10, len(frame) - 1))  # payload or CRC, past the header
        return frame[:i] + bytes([frame[i] ^ draw(st.integers(1, 255))]) + frame[i + 1:], None
    # two invalid frames in one datagram: both refused
    return _lpn(7, 1, -10.0, 0.0) + _lpn(1, 1, math.nan, 0.0), None


def _send(wire, datagrams):
    link, tx, addr = wire
    for d in datagrams:
        tx.sendto(d, addr)  # loopback: in the receiver's buffer when sendto returns
    events = []
    while batch := link.receive():
        events += batch
    return events


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(inputs=st.lists(bad_frames(), min_size=1, max_size=8))
def test_bad_mavlink_input_is_refused_counted_and_never_forwarded(wire, inputs):
    core = _core()
    events = []
    for datagram, reason in inputs:
        got = _send(wire, [datagram])
        refused = [e for e in got if isinstance(e, MavlinkRefused)]
        assert not any(isinstance(e, Telemetry) for e in got), (datagram, got)
        if reason is not None:
            assert [e.reason for e in refused] == [reason], (datagram, got)
        else:
            assert refused, (datagram, got)
        events += got
    actions = [a for e in events for a in core.handle(e)]
    assert not any(isinstance(a, Forward) for a in actions)
    counted = _mavlink_refusals(core)
    sent = [e.reason for e in events if isinstance(e, MavlinkRefused)]
    assert counted == {f"mavlink/{r}": sent.count(r) for r in set(sent)}
    assert core.counters["telemetry"] == 0
    _tally("mavlink", len(inputs), counted, sum(isinstance(a, Forward) for a in actions))


CODECS = (LOCAL_POSITION_NED, ALTITUDE, GLOBAL_POSITION_INT, SET_POSITION_TARGET_LOCAL_NED, POSITION_TARGET_LOCAL_NED)
_INTS = {"B": (0, 2**8 - 1), "b": (-2**7, 2**7 - 1), "H": (0, 2**16 - 1), "h": (-2**15, 2**15 - 1),
         "I": (0, 2**32 - 1), "i": (-2**31, 2**31 - 1), "Q": (0, 2**64 - 1), "q": (-2**63, 2**63 - 1)}


def _fields(codec):
    """A strategy for the fields of ``codec``'s message, in pymavlink's argument order: any value
    of each field's wire type (floats: NaN, infinities and zeros included)."""
    cls = codec.msg_class
    wire = cls.native_format.decode()[1:]
    kinds = [wire[cls.ordered_fieldnames.index(f)] for f in cls.fieldnames]
    return st.tuples(*[st.floats(width=32) if k == "f" else st.floats() if k == "d" else st.integers(*_INTS[k])
                       for k in kinds])


def _same(a, b) -> bool:
    """Field values equal bit for bit (NaN equals NaN)."""
    return [struct.pack("<d", v) if isinstance(v, float) else v for v in a] == \
        [struct.pack("<d", v) if isinstance(v, float) else v for v in b]


@given(data=st.data(), codec=st.sampled_from(CODECS), seq=st.integers(0, 255), system=st.integers(0, 255),
       component=st.integers(0, 255))
def test_the_frame_codec_packs_what_pymavlink_packs(data, codec, seq, system, component):
    """FrameCodec.send writes pymavlink's bytes for the same fields (MAVLink 2's trailing zeros
    cut the same way) and advances the seq and the counters as pymavlink's send does."""
    fields = data.draw(_fields(codec))

    class Out:
        def __init__(self):
            self.frames = []

        def write(self, buf):
            self.frames.append(bytes(buf))

    ours, theirs = (mavlink.MAVLink(Out(), srcSystem=system, srcComponent=component) for _ in range(2))
    for mav in (ours, theirs):
        mav.seq = seq
    codec.send(ours, *fields)
    getattr(theirs, f"{codec.name.lower()}_send")(*fields)
    assert ours.file.frames == theirs.file.frames
    assert (ours.seq, ours.total_packets_sent, ours.total_bytes_sent) == \
        (theirs.seq, theirs.total_packets_sent, theirs.total_bytes_sent)


@given(data=st.data(), codec=st.sampled_from(CODECS), system=st.integers(0, 255),
       flips=st.lists(st.tuples(st.integers(0, 60), st.integers(1, 255)), max_size=2), cut=st.integers(0, 3))
def test_the_frame_codec_reads_only_what_pymavlink_reads_the_same(data, codec, system, flips, cut):
    """FrameCodec.read takes a frame only if pymavlink decodes it to the same fields, and never
    one pymavlink refuses: valid frames (trailing zeros cut by MAVLink 2 included), frames with
    flipped bytes, cut frames."""
    fields = data.draw(_fields(codec))
    original = codec.msg_class(*fields).pack(_encoder(system, 1))
    frame = bytearray(original)
    for i, x in flips:
        if i < len(frame):
            frame[i] ^= x
    frame = bytes(frame[:len(frame) - cut])
    fast = codec.read(frame)
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    messages, _, _ = parse_datagram(rx, frame)
    good = [m for m in messages if m.get_type() == codec.name]
    if fast is None:
        assert frame != original, "a valid frame was not taken"
        return
    assert len(good) == 1 and len(messages) == 1
    m = good[0]
    assert fast[:2] == (m.get_srcSystem(), m.get_srcComponent())
    assert _same(fast[2], [getattr(m, f) for f in codec.msg_class.fieldnames])


def test_valid_telemetry_after_bad_input_is_still_taken(wire):
    """The same link and core go on: a good sample after garbage is a step, and is forwarded."""
    core = _core()
    events = _send(wire, [b"\xfd\x09garbage", _lpn(1, 1, -10.2, 0.1)[:20], _lpn(1, 1, -10.2, 0.1)])
    actions = [a for e in events for a in core.handle(e)]
    assert [type(e) for e in events] == [MavlinkRefused, MavlinkRefused, Telemetry]
    assert [a.k for a in actions if isinstance(a, Forward)] == [1]


# ---------------------------------------------------------------------------------------------
# Zenoh


KEY = "flipteam/v1/operator/intent"
_SENDERS = itertools.count()


def _awaiting_core():
    """A core at step 1, waiting for the operator's answer (alive, within its timeout)."""
    core = _core()
    core.handle(Liveliness(now=NOW, key="flipteam/v1/operator/alive", alive=True))
    core.handle(Telemetry(now=NOW, time_boot_ms=0, altitude=10.5, velocity=0.0))
    assert core.pending is not None and core.pending.k == 1
    return core


def _intent(outbox, **over):
    fields = dict(k=1, episode=1, stamp=NOW, intent="override", pi_H=1)
    fields.update(over)
    return P.encode(outbox.make(P.Intent, **fields))


def _mutate(raw: bytes, **over) -> bytes:
    doc = json.loads(raw)
    doc.update(over)
    return json.dumps(doc).encode()


@st.composite
def bad_samples(draw):
    """``[(key, payload, reason), ...]``: samples of one kind of bad input; reason is the refusal
    each must get (zenoh/<reason> or step/<reason>)."""
    kind = draw(st.sampled_from(["random", "schema", "vehicle-key", "vehicle-payload", "future", "stale",
                                 "replay", "out-of-order", "unawaited"]))
    out = P.Outbox("v1", f"operator-{next(_SENDERS)}")  # one sender per batch: batches do not interfere
    out.seq = draw(st.integers(0, 2**31))
    good = _intent(out)
    if kind == "random":
        return [(KEY, draw(st.binary(max_size=200)), "zenoh/malformed")]
    if kind == "schema":
        return [(KEY, _mutate(good, schema=draw(st.integers(2, 99))), "zenoh/wrong-schema-version")]
    if kind == "vehicle-key":
        return [("flipteam/v2/operator/intent", good, "zenoh/foreign-vehicle")]
    if kind == "vehicle-payload":
        return [(KEY, _mutate(good, vehicle="v2"), "zenoh/foreign-vehicle")]
    if kind == "future":
        return [(KEY, _intent(out, stamp=NOW + draw(st.floats(0.51, 1e9))), "zenoh/from-the-future")]
    if kind == "stale":
        return [(KEY, _intent(out, stamp=NOW - draw(st.floats(2.01, 1e9))), "zenoh/stale")]
    # an accepted message of no pending step (another episode): refused by the core, not the inbox ...
    first = _intent(out, episode=draw(st.integers(2, 1000)))
    if kind == "unawaited":
        return [(KEY, first, "step/not-awaited")]
    if kind == "replay":  # ... then the same bytes again
        return [(KEY, first, "step/not-awaited"), (KEY, first, "zenoh/duplicate")]
    later = _intent(out, episode=2)  # a higher seq, then the lower one
    return [(KEY, later, "step/not-awaited"), (KEY, first, "zenoh/out-of-order")]


@given(batches=st.lists(bad_samples(), min_size=1, max_size=10))
def test_bad_zenoh_input_is_refused_counted_and_never_forwarded(batches):
    core = _awaiting_core()
    expected: dict[str, int] = {}
    t, forwarded = NOW, 0
    for batch in batches:
        for key, payload, reason in batch:
            t += 1e-4  # all within the operator's timeout: only input could resolve the step
            actions = core.handle(Sample(now=t, key=key, payload=payload))
            forwarded += sum(isinstance(a, Forward) for a in actions)
            assert not forwarded, (reason, payload)
            expected[reason] = expected.get(reason, 0) + 1
    refused = core.diagnostics(t)["refused"]
    assert refused == expected
    assert sum(refused.values()) == sum(len(b) for b in batches)
    assert core.pending is not None and core.pending.intent is None  # still waiting
    _tally("zenoh", sum(len(b) for b in batches), refused, forwarded)

