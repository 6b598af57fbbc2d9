"""Recordings made by earlier code replay identically: one made before the core was reorganised
(tests/fixtures/recording-0.1.0, with the 0.1.0 configuration's retired field
``adapt_directions``: the refactoring changed no decision, setpoint or publication), and one of
the learner made before its per-episode discount (tests/fixtures/recording-learn-0.1.0)."""

from pathlib import Path

from arbiter.io.recording import read, replay

FIXTURE = Path(__file__).parents[1] / "fixtures" / "recording-0.1.0"


def test_the_0_1_0_recording_replays_identically():
    result = replay(FIXTURE)
    assert result.difference is None, result.difference
    assert result.cut is None and result.records > 100 and result.actions > 100


def test_the_retired_config_field_is_read_and_ignored():
    assert b'"adapt_directions"' in (FIXTURE / "events.jsonl").read_bytes().split(b"\n")[0]
    header, _, _ = read(FIXTURE)
    assert not hasattr(header.config, "adapt_directions") and header.config.policy == "optimal"


LEARN_FIXTURE = Path(__file__).parents[1] / "fixtures" / "recording-learn-0.1.0"


def test_a_learning_recording_made_before_the_per_episode_discount_replays_identically():
    """`flipteam demo --learn --operator-p 0.9 --episodes 12 --seed 4 --policy optimal --record`
    at 2955a47, before ``episode_forgetting`` existed: its configuration lacks the field, and it
    replays with gamma_e = 1 (arbiter.core.config.ADDED_FIELDS), not today's default, which
    would change the learner's estimate at episode 8."""
    header, _, _ = read(LEARN_FIXTURE)
    assert header.config.learn and header.config.episode_forgetting == 1.0
    assert b'"episode_forgetting"' not in (LEARN_FIXTURE / "events.jsonl").read_bytes().split(b"\n")[0]
    result = replay(LEARN_FIXTURE)
    assert result.difference is None, result.difference
    assert result.cut is None and result.records > 500


def test_a_new_recording_keeps_its_own_episode_forgetting(tmp_path):
    """The added field's old value applies only where the field is missing."""
    import msgspec
    lines = (LEARN_FIXTURE / "events.jsonl").read_bytes().split(b"\n", 1)
    doc = msgspec.json.decode(lines[0])
    doc["config"]["episode_forgetting"] = 0.5
    (tmp_path / "events.jsonl").write_bytes(msgspec.json.encode(doc) + b"\n" + lines[1])
    header, _, _ = read(tmp_path)
    assert header.config.episode_forgetting == 0.5
