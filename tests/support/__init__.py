"""What the tests (and bench/) share: process helpers, the three-process stack, the plant harness,
the fault-injecting UDP proxy, the in-process loop and model generators. Nothing outside tests/ and
bench/ imports it (an import-linter contract)."""
