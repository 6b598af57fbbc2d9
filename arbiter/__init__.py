"""flipteam: human-on-the-loop authority arbitration for MAVLink vehicles.

The package is in layers, each importing only those below it (docs/architecture.md; the rules are
import-linter contracts in pyproject.toml, checked by tests/unit/test_layers.py):

- :mod:`arbiter.flipteam`: the paper's mathematics, pure;
- :mod:`arbiter.evaluation`: the offline evaluation (Monte Carlo, exact evaluator, tables, figures);
- :mod:`arbiter.core`: the sans-I/O arbiter: events in, actions out; no socket, no clock;
- :mod:`arbiter.io`: the wire: MAVLink, Zenoh, recordings, the command-line toolkit, signals;
- :mod:`arbiter.service`: the long-running service (the loop around the core) and replay;
- :mod:`arbiter.tools`: the router, the health probe and the demo;
- :mod:`arbiter.cli`: the ``flipteam`` command.
"""
