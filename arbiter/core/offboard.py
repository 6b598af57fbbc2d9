"""The Arbiter's side of the offboard manager (:mod:`.engagement`, issue 25 sections 2-4): the vehicle's
HEARTBEAT, landed state, STATUSTEXT and COMMAND_ACK fed to it, its outputs turned into the core's
actions, every setpoint forwarded told to it, and the stream kept while the vehicle does not fly the
arbiter's setpoints.

Its outputs: a :class:`.engagement.ModeRequest` (ArmRequest, TakeoffRequest) becomes the action of
:mod:`.events` (the io link packs it in the autopilot's encoding); each :class:`.engagement.Notice` a
:class:`.events.Note`, and with an alert kind an alert publication too.

What the step reads (:attr:`Offboard.active` first: the generic vehicle, and a vehicle whose first
HEARTBEAT has not come with ``--autopilot auto``, is flown exactly as before issue 25):

- ``flying``: the vehicle flies the arbiter's setpoints (engaged) or the pilot holds; otherwise (an
  autopilot's failsafe, a vehicle held at start, before engagement) no arbitrated step is made, and
  :meth:`Offboard.stream` keeps a setpoint stream (autonomy's at x_hat, one per control period);
- ``pilot_holds``: authority H, source ``pilot`` (:mod:`.step`);
- ``operator_may_take()``: the console's pi_H = 1 is honoured only then.
"""

from __future__ import annotations

from ..flipteam.arithmetic import matvec
from .engagement import ARDUPILOT, PX4, ArmRequest as _Arm, Engagement, EngagementConfig, ModeRequest as _Mode, \
    Notice, TakeoffRequest as _Takeoff
from .events import (Action, ArmRequest, CommandAck, Forward, LandedState, ModeRequest, Note, StatusText,
                     TakeoffRequest, VehicleHeartbeat)


class Offboard:
    """One vehicle's offboard manager, wired: ``on_event`` / ``on_timer`` / ``sent`` return actions."""

    def __init__(self, autopilot: str, engage: str, alert, dt_ms: int, u_limit: float, W):
        self.engagement = Engagement(EngagementConfig(autopilot=autopilot, engage=engage))
        self.alert = alert  # (now, reason) -> the alert's Publish (the step cycle's)
        self.dt_ms, self.u_limit, self.W = dt_ms, u_limit, W
        self.stream_ms: int | None = None  # the last stream setpoint's sample
        self.vehicle_mode: int | None = None  # HEARTBEAT's custom_mode (the diagnostics')
        # A PX4 or ArduPilot vehicle: an attribute, not a property, because the Arbiter asks it at every
        # event (16-24 bytecodes a sample as a property, bench/opcodes.py); the engagement's kind is set
        # at its start or by the first HEARTBEAT (on_event), and never changes after.
        self.active = self._kind_active()

    def _kind_active(self) -> bool:
        return self.engagement.kind in (PX4, ARDUPILOT)

    @property
    def flying(self) -> bool:
        e = self.engagement
        return e.engaged or e.pilot_holds

    @property
    def pilot_holds(self) -> bool:
        return self.active and self.engagement.pilot_holds

    def operator_may_take(self) -> bool:
        return not self.active or self.engagement.operator_may_take()

    def next_deadline(self) -> float | None:
        return self.engagement.next_deadline() if self.active else None

    def on_event(self, ev) -> list[Action]:
        e, now = self.engagement, ev.now
        if isinstance(ev, VehicleHeartbeat):
            self.vehicle_mode = ev.mode
            out = e.on_heartbeat(now, ev.autopilot, ev.armed, ev.mode_name)
            self.active = self._kind_active()
        elif isinstance(ev, LandedState):
            out = e.on_landed_state(now, ev.state)
        elif isinstance(ev, StatusText):
            out = e.on_statustext(now, ev.text)
        elif isinstance(ev, CommandAck):
            out = e.on_ack(now, ev.command, ev.result)
        else:
            return []
        return self._actions(now, out)

    def on_timer(self, now: float) -> list[Action]:
        return self._actions(now, self.engagement.on_timer(now)) if self.active else []

    def sent(self, now: float, actions: list[Action]) -> list[Action]:
        """Every setpoint forwarded (resends too) is the stream's (R1, R8)."""
        out: list[Action] = []
        for a in actions:
            if type(a) is Forward:
                out += self._actions(now, self.engagement.on_setpoint_sent(now))
        return out

    def stream(self, cycle, estimator, ev) -> list[Forward]:
        """Not flying: the sample ``ev`` estimated (the vehicle does not fly our u: u = 0 in the
        filter), and autonomy's setpoint at x_hat (the stream PX4 needs before OFFBOARD), one per
        control period of the vehicle's clock; none between them."""
        ms = ev.time_boot_ms
        xs = estimator.take(ms, 0.0, ev.altitude, ev.velocity).tolist()
        if self.stream_ms is not None and 0 <= ms - self.stream_ms < self.dt_ms:
            return []
        self.stream_ms, W = ms, self.W[min(max(cycle.k, 1), len(self.W)) - 1]
        u = [max(-self.u_limit, min(self.u_limit, v)) for v in matvec(W, xs)]
        return [Forward(episode=cycle.episode, k=cycle.k, time_boot_ms=ms, u=u, source="autonomy")]

    def _actions(self, now: float, outputs) -> list[Action]:
        actions: list[Action] = []
        for o in outputs:
            if isinstance(o, _Mode):
                actions.append(ModeRequest(autopilot=self.engagement.kind, name=o.name))
            elif isinstance(o, _Arm):
                actions.append(ArmRequest())
            elif isinstance(o, _Takeoff):
                actions.append(TakeoffRequest(altitude=o.altitude))
            elif isinstance(o, Notice):
                actions.append(Note(text=o.text))
                if o.alert is not None:
                    actions.append(self.alert(now, o.alert))
        return actions
