"""The test suite: unit/ (pure, no process, fast), system/ (processes and sockets), support/."""
