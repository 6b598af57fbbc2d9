"""The sources of the vehicle's setpoint and the choice among them, in the manner of ROS's
twist_mux: each source is a small object with its role and timeout as data, and one
:meth:`Sources.select` takes the first usable source in priority order.

=========  ================================================  ==============================
source     setpoint of step k                                usable
=========  ================================================  ==============================
operator   its ``operator/setpoint`` for (episode, k)        it holds authority (alpha_{k+1} = H)
autonomy   internal: w = W_k x_hat; external: its setpoint   autonomy holds authority
hold       u = -(kp e + kd v) (:mod:`arbiter.flipteam.quadrotor`)  always: the last resort
=========  ================================================  ==============================

Who holds authority is the arbitration's (eqs. 3-4, with the failsafe): a source only answers
whether it has a setpoint for the step, none, or not yet (:data:`WAIT`: external autonomy still
fresh and within its timeout).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..wire import protocol as P
from .diagnostics import freshness
from .events import Note
from ..flipteam.arithmetic import matvec
from ..flipteam.model import TeamModel
from ..flipteam.policy import Choice
from ..flipteam.quadrotor import hold_acceleration

WAIT = object()  # a source that may still answer in time


class PendingStep:
    """Step k decided and published, waiting for its answers: the operator's intent and the
    setpoints, by source, each matched by (episode, k)."""

    __slots__ = ("k", "x", "choice", "t_decided", "intent", "setpoints", "time_boot_ms", "xs")

    def __init__(self, k: int, x: np.ndarray, choice: Choice, t_decided: float, time_boot_ms: int,
                 xs: list[float] | None = None):
        self.k, self.x, self.choice, self.t_decided = k, x, choice, t_decided
        self.time_boot_ms = time_boot_ms
        self.xs = x.tolist() if xs is None else xs  # x_hat in Python floats: the wire's, and eq. 5's
        self.intent: P.Intent | None = None
        self.setpoints: dict[str, P.Setpoint] = {}


class OperatorSource:
    """The human operator: present while its liveliness token is; heard at every answer."""

    name = "operator"

    def __init__(self, timeout: float):
        self.timeout = timeout  # s for its answer to a decision
        self.tokens: set[str] = set()
        self.t_heard: float | None = None

    @property
    def alive(self) -> bool:
        return bool(self.tokens)

    def token(self, key: str, alive: bool, holding: bool) -> list[Note]:
        """Its liveliness token came (``alive``) or went; the note for the log, if any."""
        if alive:
            notes = [] if self.tokens else [Note(text="operator alive")]
            self.tokens.add(key)
            return notes
        self.tokens.discard(key)
        return [Note(text="operator lost (liveliness token gone)" + (" while holding authority" if holding else ""))]

    def expired(self, step: PendingStep, now: float) -> bool:
        """Its answer to ``step`` can no longer come in time."""
        return now >= step.t_decided + self.timeout

    def offer(self, step: PendingStep, now: float, expired: bool):
        return list(step.setpoints["operator"].u) if "operator" in step.setpoints else None

    def status(self, now: float) -> str:
        if not self.alive:
            return "absent" if self.t_heard is None else "lost"
        return freshness(self.t_heard, max(self.timeout, 1.0), now)


class AutonomySource:
    """Autonomy: internal (the scenario's gain, w = W_k x_hat) or an external process."""

    name = "autonomy"

    def __init__(self, mode: str, timeout: float, model: TeamModel):
        self.external = mode == "external"
        self.timeout = timeout  # s for an external setpoint
        self.W = [W.tolist() for W in model.W]  # w = W_k x in floats (flipteam.arithmetic)
        self.t_heard: float | None = None

    def expired(self, step: PendingStep, now: float) -> bool:
        """An external setpoint for ``step`` can no longer come in time."""
        return now >= step.t_decided + self.timeout

    def offer(self, step: PendingStep, now: float, expired: bool):
        if not self.external:
            return matvec(self.W[step.k - 1], step.xs)  # not numpy's product: BLAS's bits vary by machine
        if "autonomy" in step.setpoints:
            return list(step.setpoints["autonomy"].u)
        if not expired and self.t_heard is not None and now - self.t_heard <= self.timeout:
            return WAIT
        return None

    def status(self, now: float) -> str:
        return freshness(self.t_heard, self.timeout, now) if self.external else "internal"


class HoldSource:
    """The hold setpoint when no controller is usable: toward zero altitude error, at rest."""

    name = "hold"

    def offer(self, step: PendingStep, now: float, expired: bool):
        return [hold_acceleration(float(step.x[0]), float(step.x[1]))]


class Selection(NamedTuple):
    u: list[float]
    source: str  # operator | autonomy | hold
    clipped: bool  # |u| was beyond u_limit


class Sources:
    """The three sources of one vehicle, the checks of a setpoint, and the selection. The owner
    of the operator's and autonomy's timeouts (``operator.timeout``, ``autonomy.timeout``)."""

    def __init__(self, operator_timeout: float, autonomy: str, autonomy_timeout: float, u_limit: float,
                 model: TeamModel):
        self.operator = OperatorSource(operator_timeout)
        self.autonomy = AutonomySource(autonomy, autonomy_timeout, model)
        self.hold = HoldSource()
        self.u_limit, self.m = u_limit, model.B.shape[2]

    def accept(self, sp: P.Setpoint, step: PendingStep, now: float) -> str | None:
        """File a setpoint for the pending step; the refusal reason if it is not acceptable."""
        if len(sp.u) != self.m:
            return "step/wrong-dimension"
        if max(map(abs, sp.u)) > self.u_limit:
            return "step/over-limit"
        if sp.source == "autonomy" and not self.autonomy.external:
            return "step/autonomy-is-internal"
        if sp.source in step.setpoints:
            return "step/second-setpoint"
        (self.operator if sp.source == "operator" else self.autonomy).t_heard = now
        step.setpoints[sp.source] = sp
        return None

    def select(self, step: PendingStep, human_holds: bool, now: float, force: bool = False) -> Selection | None:
        """The setpoint of step k from the first usable source: the operator's when the human holds
        authority, else autonomy's, else the hold; None while external autonomy may still answer
        (within its timeout, unless ``force``: the next step is due)."""
        expired = force or self.autonomy.expired(step, now)
        for source in (self.operator,) if human_holds else (self.autonomy, self.hold):
            u = source.offer(step, now, expired)
            if u is WAIT:
                return None
            if u is not None:
                clipped = max(map(abs, u)) > self.u_limit
                if clipped:  # only autonomy's can be: a source's setpoint beyond the limit is refused
                    u = [float(np.clip(v, -self.u_limit, self.u_limit)) for v in u]
                return Selection(u, source.name, clipped)
        raise AssertionError("the hold always answers")  # pragma: no cover

    def status(self, now: float) -> dict[str, str]:
        """The operator's and autonomy's freshness, for the diagnostics."""
        return {"operator": self.operator.status(now), "autonomy": self.autonomy.status(now)}

    def wait_limit(self) -> float:
        """How long after a decision its answers may come: the operator's, and external autonomy's."""
        if self.autonomy.external:
            return max(self.operator.timeout, self.autonomy.timeout)
        return self.operator.timeout
