"""The wire: the Zenoh messages between the arbiter, the operator and the console (their schema,
keys and validation on receipt, :mod:`.protocol`). Shared by both sides, so it sits below the core
and the simulators alike, and imports nothing of the project."""
