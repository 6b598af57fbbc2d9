"""The sans-I/O arbiter: :class:`~arbiter.core.arbitration.Arbiter` consumes events (telemetry,
Zenoh samples, liveliness, ticks) and returns actions (setpoints to forward, publications); it reads
no clock and opens no socket, so the live service, replay and the tests drive the same code.
Imports only :mod:`arbiter.flipteam`."""
