"""Bad input to every ``flipteam`` subcommand: one line naming the problem, ending in a newline,
exit status 2, no traceback (arbiter.io.cli.run_command). Each command's own tests go further."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.support.processes import ROOT, one_line_error

BAD = [
    (["arbiter", "--fleet", "0"], "--fleet"),
    (["arbiter", "--lease-ms", "soon"], "--lease-ms"),
    (["arbiter", "--learn", "--episode-forgetting", "2"], "episode-forgetting: must lie in (0, 1]"),
    # the learner's flags without --learn would tune nothing: refused, not silently ignored
    (["arbiter", "--forgetting", "0.9"], "--forgetting: only with --learn"),
    (["arbiter", "--explore", "greedy"], "--explore: only with --learn"),
    (["arbiter", "--episode-forgetting", "0.99"], "--episode-forgetting: only with --learn"),
    (["arbiter", "--explore=ucb", "--forgetting", "0.9"], "--explore, --forgetting: only with --learn"),
    (["demo", "--policy", "flipteam-optimal"], "--policy"),
    (["demo", "--episodes", "1"], "--episodes"),
    (["demo", "--seed", "-1"], "--seed"),
    (["replay"], "DIR"),
    (["replay", "/nonexistent/recording"], "no recording"),
    (["plant", "--rate", "0"], "--rate"),
    (["operator", "--max-age", "0"], "--max-age"),
    (["router", "--duration", "nan"], "--duration"),
    (["health"], "--connect"),
    (["health", "--connect", "tcp/127.0.0.1:1", "--within", "0"], "--within"),
    (["health", "--connect", "nonsense"], "endpoint"),
    (["solve", "--model", "/nonexistent.toml"], "no such file"),
    (["evaluate", "--seed", "-1"], "--seed"),
    (["frobnicate"], "invalid choice"),
]


@pytest.mark.parametrize("argv, fragment", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_and_exit_2(argv, fragment):
    r = subprocess.run([sys.executable, "-m", "arbiter", *argv], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    # an error found after parsing (a bad model file, an unknown command) is the dispatcher's
    prog = "flipteam" if argv[0] in ("solve", "frobnicate") else f"flipteam {argv[0]}"
    line = one_line_error(r.returncode, r.stderr, prog)
    assert fragment in line, line
    assert r.stderr.endswith("\n"), repr(r.stderr)  # a line, not a prompt glued to the message


def test_help_of_every_subcommand_exits_0():
    for name in ("arbiter", "demo", "replay", "plant", "operator", "router", "health", "solve"):
        r = subprocess.run([sys.executable, "-m", "arbiter", name, "--help"], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.startswith(f"usage: flipteam {name}"), (name, r.stderr)
