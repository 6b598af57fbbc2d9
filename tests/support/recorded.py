"""A core's run recorded event by event, then replayed: what the tests of a recorded behaviour share."""

from __future__ import annotations

from arbiter.io import recording
from arbiter.io.scenario_file import read_text
from arbiter.service.replay import replay


def assert_replays_identically(tmp_path, core, events, scenario: str = "quadrotor-altitude", t0: float = 1.0e9):
    """Feed ``events`` to ``core`` with a recording in ``tmp_path``; its replay must give the same actions."""
    label, text = read_text(scenario)
    recorder = recording.EventLog(tmp_path, recording.header(core, label, text, t0))
    for ev in events:
        recorder.write(ev, core.handle(ev), core.compute.take())
    recorder.close()
    result = replay(tmp_path)
    assert result.difference is None, result.difference
    assert result.records == len(events)
