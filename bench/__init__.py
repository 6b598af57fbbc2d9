"""Benchmarks: run each from the repository root as ``python -m bench.NAME [options]`` (``--help``
for its options). They are not part of the tests; docs/measurements.md keeps their results.

``-m`` (not ``python bench/NAME.py``) is the one way to run them: the scripts import ``bench.common``
and their own children (``-m bench.NAME``), which only works with the repository root on sys.path,
as ``-m`` from the root puts it there.
"""
