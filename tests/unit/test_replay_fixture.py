"""Recordings made by earlier code replay identically, on this machine as on the one that made
them: a recording carries the tables its decisions were taken with (arbiter.core.computed), and
the core's own arithmetic gives the same bits everywhere (arbiter.flipteam.arithmetic).

- tests/fixtures/recording-0.2.0: `flipteam demo --policy optimal --episodes 2 --seed 3 --record`
  (the vehicle reset to each episode's x_1);
- tests/fixtures/recording-learn-0.2.0: `flipteam demo --learn --operator-p 0.9 --episodes 12
  --seed 4 --policy state --record` (the learner's grid in the header, its Thompson draws in the
  records);
- tests/fixtures/version-1-headers: the header lines of two version-1 recordings (made before the
  tables were recorded, at 2955a47; their records are not kept: they replay only on the machine
  kind that made them): a header is still read (a retired and an added configuration field), and
  a version-1 recording is refused for replay with one line saying why.
"""

from pathlib import Path

import msgspec
import pytest

from arbiter.io.recording import RecordingError, read
from arbiter.service.replay import replay

FIXTURES = Path(__file__).parents[1] / "fixtures"
FIXTURE = FIXTURES / "recording-0.2.0"
LEARN_FIXTURE = FIXTURES / "recording-learn-0.2.0"
HEADERS_V1 = FIXTURES / "version-1-headers"


@pytest.fixture
def V1(tmp_path):
    """A version-1 recording: its header (tests/fixtures/version-1-headers/optimal.json) alone."""
    (tmp_path / "events.jsonl").write_bytes((HEADERS_V1 / "optimal.json").read_bytes())
    return tmp_path


@pytest.fixture
def LEARN_V1(tmp_path_factory):
    """A version-1 learning recording: its header alone."""
    d = tmp_path_factory.mktemp("learn-v1")
    (d / "events.jsonl").write_bytes((HEADERS_V1 / "learn.json").read_bytes())
    return d


def test_the_0_2_0_recording_replays_identically():
    result = replay(FIXTURE)
    assert result.difference is None, result.difference
    assert result.cut is None and result.records > 100 and result.actions > 100


def test_the_0_2_0_recording_carries_its_tables_and_resets():
    header, records, _ = read(FIXTURE)
    assert [c.kind for c in header.computed] == ["model", "thresholds", "policy"]
    assert header.computed[2].result["kind"] == "flipteam-optimal"
    assert [c.kind for r in records for c in r.computed] == ["x1", "x1"]  # one reset per episode


def test_a_learning_recording_replays_identically_with_its_grid_and_draws():
    header, records, _ = read(LEARN_FIXTURE)
    assert header.config.learn and [c.kind for c in header.computed] == ["model", "thresholds", "grid"]
    draws = [c for r in records for c in r.computed if c.kind == "draw"]
    assert len(draws) == 12 and draws[0].request["rule"] == "thompson-first"
    result = replay(LEARN_FIXTURE)
    assert result.difference is None, result.difference
    assert result.cut is None and result.records > 500


def test_a_fresh_solve_here_is_reported_apart_from_the_replay():
    """The fresh solve's report names each kind of table; on the machine that recorded it every
    one is identical (this fixture was made on this project's machine kind, as CI's)."""
    result = replay(FIXTURE, fresh=True)
    assert result.difference is None
    assert set(result.fresh) == {"model", "thresholds", "policy", "x1"}
    assert all(text.startswith("identical") or "ulps" in text for text in result.fresh.values()), result.fresh


def test_a_table_that_differs_from_a_fresh_solve_is_reported_by_how_much(tmp_path):
    """One number of the recorded policy moved by a relative 1e-6: replay still uses the recorded
    tables (identical), and the fresh solve's note reports that relative error. On the machine kind
    that made the fixture the untouched note is "identical" and the touched one counts exactly that
    number; under another BLAS kernel the untouched one has differences of its own (a few ulps), so
    there the count may include the touched number already."""
    import re
    lines = (FIXTURE / "events.jsonl").read_bytes().split(b"\n", 1)
    doc = msgspec.json.decode(lines[0])
    forms = doc["computed"][2]["result"]["forms"]
    forms[0][0][0] *= 1 + 1e-6
    (tmp_path / "events.jsonl").write_bytes(msgspec.json.encode(doc) + b"\n" + lines[1])
    untouched = replay(FIXTURE, fresh=True).fresh["policy"]
    result = replay(tmp_path, fresh=True)
    assert result.difference is None, result.difference

    def count(text):
        return 0 if text.startswith("identical") else int(re.match(r"(\d+) of 8432 numbers differ", text).group(1))

    assert count(result.fresh["policy"]) - count(untouched) in (0, 1), (result.fresh["policy"], untouched)
    assert "(relative 1.0e-06)" in result.fresh["policy"], result.fresh["policy"]
    if untouched.startswith("identical"):  # this machine's kind: the note counts exactly that number
        assert result.fresh["policy"].startswith("1 of 8432 numbers differ"), result.fresh


def test_differences_counts_ulps_and_relative_error():
    """The fresh-solve note's arithmetic: ulps between two floats, counted per number."""
    import math
    from arbiter.flipteam.tables import differences
    a = [1.0, 2.0, [3.0, -0.5]]
    b = [1.0, math.nextafter(math.nextafter(2.0, 3.0), 3.0), [3.0, -0.5]]
    assert differences(a, a).text().startswith("identical")
    text = differences(a, b).text()
    assert text.startswith("1 of 4 numbers differ, by at most 2 ulps"), text


def test_a_record_whose_computation_was_tampered_with_is_a_difference(tmp_path):
    """The core checks that it asks for what the recording holds next: a reset's x_1 asked for
    another episode than recorded is reported at that record, not replayed on a wrong draw."""
    header_line, *body = (FIXTURE / "events.jsonl").read_bytes().split(b"\n")
    out = []
    for line in body:
        if b'"computed"' in line:
            rec = msgspec.json.decode(line)
            rec["computed"][0]["request"]["episode"] += 100
            line = msgspec.json.encode(rec)
        out.append(line)
    (tmp_path / "events.jsonl").write_bytes(b"\n".join([header_line, *out]))
    result = replay(tmp_path)
    assert result.difference is not None and "the core asked for x1" in result.difference, result.difference


def test_a_version_1_recording_is_refused_for_replay_with_the_reason(V1):
    with pytest.raises(RecordingError, match="version 1 recording: it holds no solved tables"):
        replay(V1)


def test_the_retired_config_field_is_read_and_ignored(V1):
    assert b'"adapt_directions"' in (V1 / "events.jsonl").read_bytes().split(b"\n")[0]
    header, _, _ = read(V1)
    assert not hasattr(header.config, "adapt_directions") and header.config.policy == "optimal"


def test_a_recording_made_before_the_per_episode_discount_reads_it_as_one(LEARN_V1):
    """Made at 2955a47, before ``episode_forgetting`` existed: its configuration lacks the
    field, and it is read with gamma_e = 1 (arbiter.core.config.ADDED_FIELDS), not today's default."""
    header, _, _ = read(LEARN_V1)
    assert header.config.learn and header.config.episode_forgetting == 1.0
    assert b'"episode_forgetting"' not in (LEARN_V1 / "events.jsonl").read_bytes().split(b"\n")[0]


def test_a_new_recording_keeps_its_own_episode_forgetting(tmp_path, LEARN_V1):
    """The added field's old value applies only where the field is missing."""
    doc = msgspec.json.decode((LEARN_V1 / "events.jsonl").read_bytes().split(b"\n", 1)[0])
    doc["config"]["episode_forgetting"] = 0.5
    (tmp_path / "events.jsonl").write_bytes(msgspec.json.encode(doc) + b"\n")
    header, _, _ = read(tmp_path)
    assert header.config.episode_forgetting == 0.5


def test_a_recording_from_before_the_cores_episode_line_replays_identically(tmp_path):
    """A recording made before the core said each episode's line (issue 24: the Note after the
    episode's summary) holds none: its replay leaves those Notes out, and compares all the rest."""
    import json
    import re

    lines = (FIXTURE / "events.jsonl").read_text().splitlines()
    said = re.compile(r"episode \d+(/\d+)?: J = ")
    old, dropped = [lines[0]], 0
    for line in lines[1:]:
        rec = json.loads(line)
        keep = [a for a in rec["actions"] if not (a["type"] == "note" and said.match(a["text"]))]
        dropped += len(rec["actions"]) - len(keep)
        old.append(json.dumps(dict(rec, actions=keep), separators=(",", ":")))
    assert dropped >= 2
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "events.jsonl").write_text("\n".join(old) + "\n")
    result = replay(tmp_path / "old")
    assert result.difference is None, result.difference
    # the rest is compared: the episode's summary taken out too is a difference
    gone = [json.loads(x) for x in old]
    for rec in gone[1:]:
        rec["actions"] = [a for a in rec.get("actions", []) if not (a["type"] == "publish" and a["key"].endswith("/episode"))]
    (tmp_path / "worse").mkdir()
    (tmp_path / "worse" / "events.jsonl").write_text(
        "\n".join([old[0]] + [json.dumps(r, separators=(",", ":")) for r in gone[1:]]) + "\n")
    assert replay(tmp_path / "worse").difference is not None
