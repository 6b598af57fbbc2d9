"""A recording made before the core was reorganised (tests/fixtures/recording-0.1.0, with the
0.1.0 configuration's retired field ``adapt_directions``) replays identically: the refactoring
changed no decision, setpoint or publication."""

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
