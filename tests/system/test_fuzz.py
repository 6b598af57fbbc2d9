"""Bad input, fuzzed with hypothesis, through the arbiter's real input paths into its core.

MAVLink: datagrams (random bytes; pymavlink-encoded frames with wrong system ids, NaN/Inf and
absurd fields; truncated frames; bad CRCs; several in one datagram) are sent over a real loopback
UDP socket to a real :class:`MavlinkLink`; its events go into an :class:`Arbiter`. Zenoh: payloads
(random bytes, wrong schema, wrong vehicle, replayed and out-of-order sequence numbers, stale and
future stamps, non-data keys) as ``Sample`` events into a core that is waiting for the operator's
answer; and the same over a real Zenoh session into a running ``flipteam arbiter`` process beside
the genuine operator, on every key it subscribes and on other vehicles' keys, with replays of the
operator's own intents.

Properties: no exception; nothing forwarded from invalid input; every refusal counted in the
diagnostics by reason, the counts adding up to what was sent.
"""

from __future__ import annotations

import itertools
import json
import math
import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from arbiter.wire import protocol as P
from arbiter.core.arbitration import Arbiter, ArbiterConfig, Forward, Liveliness, MavlinkRefused, Sample, Telemetry
from arbiter.tools.demo import free_port
from arbiter.io.scenario_file import load
from arbiter.io.mavlink import (ALTITUDE, GLOBAL_POSITION_INT, HEARTBEAT, LOCAL_POSITION_NED, MAX_ABS_ALTITUDE,
                                MAX_ABS_VELOCITY, POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_LOCAL_NED, mavlink,
                                parse_datagram)
from arbiter.io.mavlink_link import MavlinkLink
from tests.support.stack import report

SCENARIO = load("quadrotor-altitude")
NOW = 1.0e9
#: What the fuzzing sent and what was refused, over all examples (a row of docs/faults.md).
TALLY = {"mavlink": {"datagrams": 0, "forwarded": 0, "refused": {}}, "zenoh": {"samples": 0, "forwarded": 0, "refused": {}},
         "zenoh-live": {"samples": 0, "forwarded": 0, "refused": {}}}


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    what = {"mavlink": "mavlink input fuzzed (hypothesis): random bytes, truncated frames, bad CRC, wrong system id, "
                       "NaN/Inf and absurd fields",
            "zenoh": "zenoh input fuzzed (hypothesis) into the core: random bytes, wrong schema, wrong vehicle, "
                     "replayed and out-of-order seq, stale and future stamps, non-data keys",
            "zenoh-live": "the same zenoh input over a real Zenoh session into a running `flipteam arbiter` beside the "
                          "genuine operator, on every key it subscribes and other vehicles' keys, plus replays of the "
                          "operator's own intents"}
    lost = {"zenoh-live": "nothing: the episodes are the offline evaluation's on the same draws; no sample of another "
                          "vehicle's keys reached it"}
    for link, t in TALLY.items():
        n = t["datagrams" if link == "mavlink" else "samples"]
        if n:
            report(f"fuzz-{link}", what[link],
                   f"all refused and counted by reason: {dict(sorted(t['refused'].items()))}",
                   "none needed (no state changed)" if link != "zenoh-live" else "none needed: it flew on",
                   lost.get(link, f"nothing; forwarded from invalid input: {t['forwarded']}"),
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


CODECS = (LOCAL_POSITION_NED, ALTITUDE, GLOBAL_POSITION_INT, SET_POSITION_TARGET_LOCAL_NED, POSITION_TARGET_LOCAL_NED,
          HEARTBEAT)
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
#: Every data key the arbiter of v1 subscribes (``operator/*``, ``autonomy/*``), with the message each carries.
DATA_KEYS = {KEY: P.Intent, "flipteam/v1/operator/setpoint": P.Setpoint, "flipteam/v1/autonomy/setpoint": P.Setpoint}
_SENDERS = itertools.count()


def _awaiting_core():
    """A core at step 1, waiting for the operator's answer (alive, within its timeout)."""
    core = _core()
    core.handle(Liveliness(now=NOW, key="flipteam/v1/operator/alive", alive=True))
    core.handle(Telemetry(now=NOW, time_boot_ms=0, altitude=10.5, velocity=0.0))
    assert core.pending is not None and core.pending.k == 1
    return core


def _message(outbox, key, stamp, **over):
    """The message of ``key``'s kind (an intent, or a setpoint of the key's source), encoded."""
    fields = dict(k=1, episode=1, stamp=stamp)
    if DATA_KEYS[key] is P.Intent:
        fields.update(intent="override", pi_H=1)
    else:
        fields.update(u=[0.0], source=key.split("/")[2])
    fields.update(over)
    return P.encode(outbox.make(DATA_KEYS[key], **fields))


def _mutate(raw: bytes, **over) -> bytes:
    doc = json.loads(raw)
    doc.update(over)
    return json.dumps(doc).encode()


#: The core below is at episode 1; a live arbiter's episodes go on, so there the "valid message of
#: no pending step" uses episodes it will never reach.
CORE_EPISODES, LIVE_EPISODES = st.integers(2, 1000), st.integers(10**6, 2**31)


@st.composite
def bad_samples(draw, now=lambda: NOW, episodes=CORE_EPISODES, margin=0.01, live=False):
    """``[(key, payload, reason), ...]``: samples of one kind of bad input; reason is the refusal
    each must get (zenoh/<reason> or step/<reason>), None for one that must never arrive.

    ``now``: the receiver's clock when the sample is made (stamps are relative to it); ``margin``
    [s] beyond the stale / future bounds (2 s, 0.5 s), for a sample's time in flight; ``live``:
    for an arbiter process of v1, whose subscriptions (``flipteam/v1/operator/*`` and
    ``autonomy/*``) never deliver another vehicle's keys, but do deliver v1's non-data keys."""
    kind = draw(st.sampled_from(["random", "schema", "vehicle-key", "vehicle-payload", "future", "stale",
                                 "replay", "out-of-order", "unawaited", "not-data"]))
    key = draw(st.sampled_from(sorted(DATA_KEYS)))
    out = P.Outbox("v1", f"operator-{next(_SENDERS)}")  # one sender per batch: batches do not interfere
    out.seq = draw(st.integers(0, 2**31))
    t = now()
    good = _message(out, key, t)
    if kind == "random":
        return [(key, draw(st.binary(max_size=200)), "zenoh/malformed")]
    if kind == "schema":
        return [(key, _mutate(good, schema=draw(st.integers(2, 99))), "zenoh/wrong-schema-version")]
    if kind == "vehicle-key":
        return [(key.replace("/v1/", f"/v{draw(st.integers(2, 99))}/"), good,
                 None if live else "zenoh/foreign-vehicle")]
    if kind == "vehicle-payload":
        return [(key, _mutate(good, vehicle="v2"), "zenoh/foreign-vehicle")]
    if kind == "future":
        return [(key, _message(out, key, t + 0.5 + margin + draw(st.floats(0.01, 1e9))), "zenoh/from-the-future")]
    if kind == "stale":
        return [(key, _message(out, key, t - 2.0 - margin - draw(st.floats(0.01, 1e8))), "zenoh/stale")]
    if kind == "not-data":  # the liveliness key as data, or a channel that does not exist
        if draw(st.booleans()):
            return [("flipteam/v1/operator/alive", draw(st.binary(max_size=50)), "zenoh/wrong-kind")]
        name = draw(st.text("abcdefghijklmnopqrstuvwxyz-", min_size=1, max_size=12).filter(
            lambda n: n not in ("intent", "setpoint")))
        return [(f"flipteam/v1/{draw(st.sampled_from(['operator', 'autonomy']))}/{name}", good, "zenoh/malformed")]
    # an accepted message of no pending step (another episode): refused by the core, not the inbox ...
    first = _message(out, key, t, episode=draw(episodes))
    if kind == "unawaited":
        return [(key, first, "step/not-awaited")]
    if kind == "replay":  # ... then the same bytes again
        return [(key, first, "step/not-awaited"), (key, first, "zenoh/duplicate")]
    later = _message(out, key, t, episode=draw(episodes))  # a higher seq, then the lower one
    return [(key, later, "step/not-awaited"), (key, first, "zenoh/out-of-order")]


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



# ---------------------------------------------------------------------------------------------
# Zenoh, live: a real ``flipteam arbiter`` process and a real Zenoh session publishing to it


def test_bad_zenoh_input_to_a_live_arbiter_is_refused_counted_and_never_acted_on(tmp_path):
    """The same bad samples, on every data key the arbiter subscribes (and other vehicles' keys,
    and v1's liveliness key as data, and channels that do not exist), published by a Zenoh client
    session beside the genuine operator, plus replays of the operator's own captured intents.

    The arbiter survives (still stepping afterwards, exit 0 on SIGTERM, no traceback), counts
    every inbox refusal exactly by reason, records no sample of another vehicle's keys, and forwards
    nothing it should not: its episodes are the offline evaluation's on the same draws."""
    from arbiter.tools.demo import Run, compare
    from tests.support.stack import Refusals, Stack, client, published, wait_until

    # No --episodes: the run (and its 1 Hz diagnostics) goes on until the refusals are counted.
    stack = Stack(tmp_path, "--policy", "state", "--seed", "2")
    expected: dict[str, int] = {}
    n = {"samples": 0, "other-vehicle": 0}

    def put(s, key, payload, reason):
        s.put(key, payload)
        n["samples"] += 1
        if reason is None:
            n["other-vehicle"] += 1
        else:
            expected[reason] = expected.get(reason, 0) + 1

    try:
        with client(stack.endpoint) as s, Refusals(stack.endpoint) as refused:
            genuine: list[bytes] = []
            sub = s.declare_subscriber(KEY, lambda smp: genuine.append(smp.payload.to_bytes()))
            wait_until(lambda: len(genuine) >= 5, 120, "5 genuine intents")
            sub.undeclare()
            for raw in genuine[:5]:  # replays of the operator's own intents (first, while its seqs are tracked)
                put(s, KEY, raw, "zenoh/duplicate")

            # At most 8 senders per example, 25 examples: below the Inbox's 256 tracked senders.
            @settings(max_examples=25, deadline=None, database=None, phases=[Phase.generate],
                      suppress_health_check=list(HealthCheck))
            @given(batches=st.lists(bad_samples(now=time.time, episodes=LIVE_EPISODES, margin=5.0, live=True),
                                    min_size=1, max_size=8))
            def fuzz(batches):
                for batch in batches:
                    for key, payload, reason in batch:
                        put(s, key, payload, reason)
                assert stack.arbiter.proc.poll() is None, stack.arbiter.tail()

            fuzz()
            mark = len(stack.arbiter.lines)
            refused.wait(lambda r: all(r.get(k, 0) >= v for k, v in expected.items()), "every bad sample refused",
                         arbiter=stack.arbiter)
        stack.wait_line(stack.arbiter, "episode ", 120, after=mark)  # ... and it goes on flying
    finally:
        stack.stop()
    assert stack.arbiter.proc.returncode == 0 and not any("Traceback" in ln for ln in stack.arbiter.lines), stack.arbiter.tail()
    stats = stack.stats()
    got = stats["refused"]
    zenoh = {k: v for k, v in expected.items() if k.startswith("zenoh/")}
    assert {k: v for k, v in got.items() if k.startswith("zenoh/")} == zenoh, (got, expected)
    # step/not-awaited: ours, plus any genuine answer that came after its step's timeout.
    assert got.get("step/not-awaited", 0) >= expected.get("step/not-awaited", 0), (got, expected)
    records = stack.records()
    assert not [r for r in records if isinstance(r.event, Sample) and not r.event.key.startswith("flipteam/v1/")]
    eps = [e for _, e in published(records, "episode")]
    row = compare(Run("state", eps, 1.0, 1, stack.record), SCENARIO, 2)
    assert row["episodes"] == stats["episodes"] >= 1 and row["max_abs_dJ"] < 1e-3, row
    _tally("zenoh-live", n["samples"], got, 0)
