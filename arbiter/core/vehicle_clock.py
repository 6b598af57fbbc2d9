"""The vehicle's telemetry clock: is a sample new, a repeat, stale, or from a restarted vehicle?

The vehicle stamps each sample with its boot time (``time_boot_ms``). In lockstep it repeats its
last sample while it waits for the setpoint of that step; a reordering link can deliver a late
copy of an earlier sample; a restarted vehicle's clock starts again near 0. One sample on an
earlier clock cannot tell the last two apart: the next one does (a second sample at or after the
first earlier one means the vehicle restarted). After a reset the vehicle's clock restarts at 0:
until a sample of the new clock is taken, one stamped at or after the last sample before the
reset is a copy from before it (a duplicated or reordered datagram still in flight), not x_1 of
the new episode. Pure: boot times in, a verdict out.
"""

from __future__ import annotations

from enum import Enum


class Verdict(Enum):
    """The clock's verdict on one sample (not :class:`arbiter.core.events.Sample`, a Zenoh sample)."""

    NEW = "new"  # later than every sample so far: act on it
    REPEAT = "repeat"  # the last sample again (lockstep: the vehicle waits for our answer)
    STALE = "stale"  # earlier than the last: a late copy, or the first of a restarted vehicle
    RESTARTED = "restarted"  # a second sample on an earlier clock: the vehicle restarted


class VehicleClock:
    """``last_ms``: the boot time of the last new sample (None: none since :meth:`restart`)."""

    def __init__(self) -> None:
        self.last_ms: int | None = None
        self.went_back: int | None = None  # an earlier time_boot_ms than last_ms, not yet confirmed
        self.t_heard: float | None = None  # unix time of the last sample, whatever its verdict
        self.before_reset: int | None = None  # the last sample before an acknowledged reset, until one after it

    def observe(self, ms: int) -> Verdict:
        """The verdict on a sample stamped ``ms``. NEW makes it the last sample; after RESTARTED
        the clock is restarted: observe the sample again to take it."""
        if self.before_reset is not None:
            if ms >= self.before_reset:
                return Verdict.STALE  # from before the reset: the new clock started at 0
            self.before_reset = None
        last = self.last_ms
        if last is not None and ms == last:
            return Verdict.REPEAT
        if last is not None and ms < last:
            if self.went_back is None or ms < self.went_back:
                self.went_back = ms  # not acted on until the next sample tells
                return Verdict.STALE
            self.restart()
            return Verdict.RESTARTED
        self.last_ms, self.went_back = ms, None
        return Verdict.NEW

    def restart(self, reset: bool = False) -> None:
        """Forget the vehicle's clock (it restarts at 0: a reset, lost telemetry, a restart);
        ``reset``: the vehicle acknowledged a reset, so samples stamped at or after the last one
        (if it was after 0) are from before it."""
        self.before_reset = self.last_ms if reset and self.last_ms else None
        self.last_ms = self.went_back = None
