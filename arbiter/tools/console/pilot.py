"""The person at the console, sans-I/O: their inputs as the page reports them, the answer to a
decision those inputs make, and the validation of what the page sends.

Hold-to-fly (docs/console.md). While the person holds the take-over key (Space, or the on-screen
button) they want authority; letting go of it hands authority back:

=====================  ==============================  ===========================================
alpha_k (decision)     key held                        key not held
=====================  ==============================  ===========================================
A                      ``override`` (pi_H = 1): an     ``idle`` (pi_H = 0)
                       override, or the acceptance of
                       a handoff; ``spontaneous`` when
                       the policy did not call for it
H                      ``idle`` (pi_H = 0): keep it,   ``release`` (pi_H = 1): authority to
                       declining a handoff (eq. 3)     autonomy at the next step
=====================  ==============================  ===========================================

When the answer leaves the person with authority for step k (alpha_{k+1} = H, eqs. 3-4), it
carries their setpoint u_k: the vertical acceleration the page's arrows or slider set, which the
page keeps within the configured limit and this module refuses beyond it.

The answer has the shape of :class:`operator_sim.human.Response`, so that
:class:`operator_sim.operator.OperatorNode`, the simulated operator's Zenoh shell, answers for
the person as it answers for the simulated human.
"""

from __future__ import annotations

import math
from typing import Union

import msgspec

from arbiter.flipteam.authority import next_authority
from operator_sim.human import Response

# What the console counts as refused from a page (and never acts on): docs/console.md "Bad input".
# ``oversize``: a frame over 16 * MAX_MESSAGE, and the WebSocket closed (1009); ``superseded``: a
# select replaced by a later one while the page's turn to another vehicle was being answered.
REFUSALS = ("malformed", "unknown-vehicle", "out-of-range", "foreign-origin", "read-only", "oversize",
            "superseded")
MAX_MESSAGE = 4096  # bytes of one page message: refused (malformed) beyond it


class Input(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True, tag_field="type",
            tag="input"):
    """The person's inputs now: the take-over key held, and the acceleration set [m/s^2]. The page
    sends it at every change and every 50 ms (the heartbeat that tells a live page from a frozen one)."""

    hold: bool
    u: float


class Select(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True, tag_field="type",
             tag="select"):
    """The page asks to view ``vehicle``."""

    vehicle: str


PageMessage = Union[Input, Select]
_decoder = msgspec.json.Decoder(PageMessage)


def parse(raw: str | bytes, u_limit: float) -> PageMessage | str:
    """A page message, or the refusal reason (one of :data:`REFUSALS`): ``malformed`` for anything
    that is not exactly one known message with the right types, ``out-of-range`` for an input
    whose acceleration is not finite or beyond ``u_limit``."""
    if len(raw) > MAX_MESSAGE:
        return "malformed"
    try:
        msg = _decoder.decode(raw)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, TypeError, RecursionError):
        return "malformed"
    if isinstance(msg, Input) and not (math.isfinite(msg.u) and abs(msg.u) <= u_limit):
        return "out-of-range"
    return msg


class Person:
    """The person's current inputs and when the page last reported them (``now`` is the caller's
    monotonic clock: nothing here reads a clock)."""

    def __init__(self, u_limit: float):
        self.u_limit = float(u_limit)
        self.hold = False
        self.u = 0.0
        self.t_heard: float | None = None

    def update(self, msg: Input, now: float) -> None:
        self.hold, self.u, self.t_heard = bool(msg.hold), float(msg.u), now

    def let_go(self) -> None:
        """The page is gone: nothing is held any more."""
        self.hold, self.u, self.t_heard = False, 0.0, None

    def fresh(self, now: float, timeout: float) -> bool:
        return self.t_heard is not None and now - self.t_heard <= timeout

    def respond_to(self, decision) -> Response:
        """The answer of the person's current inputs to a :class:`arbiter.wire.protocol.Decision`
        (see the module docstring's table)."""
        under_H = decision.authority == "H"
        if under_H:
            intent, pi_H = ("idle", 0) if self.hold else ("release", 1)
        else:
            intent, pi_H = ("override", 1) if self.hold else ("idle", 0)
        spontaneous = intent == "override" and decision.pi_H == 0
        holds = self.hold and bool(next_authority(under_H, pi_H, decision.pi_A, bool(pi_H)))
        u = (max(-self.u_limit, min(self.u_limit, self.u)),) if holds else None
        return Response(intent=intent, pi_H=pi_H, spontaneous=spontaneous, holds_authority=holds, u=u)
