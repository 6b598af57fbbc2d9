"""The Zenoh wire schema shared by the arbiter and operator_sim: key expressions, versioned
payloads, and a sans-I/O validator (:class:`Inbox`).

Key expressions (one subtree per vehicle, see :class:`VehicleKeys`)::

    flipteam/<vehicle>/state               State        arbiter  -> operator
    flipteam/<vehicle>/decision            Decision     arbiter  -> operator
    flipteam/<vehicle>/alert               Alert        arbiter  -> operator
    flipteam/<vehicle>/diagnostics         Diagnostics  anyone   -> anyone
    flipteam/<vehicle>/episode             Episode      arbiter  -> anyone
    flipteam/<vehicle>/operator/intent     Intent       operator -> arbiter
    flipteam/<vehicle>/operator/setpoint   Setpoint(source="operator")
    flipteam/<vehicle>/autonomy/setpoint   Setpoint(source="autonomy")
    flipteam/<vehicle>/operator/alive      liveliness token of the operator
    flipteam/<vehicle>/arbiter/alive       liveliness token of the arbiter (primary or standby)
    flipteam/<vehicle>/arbiter/active      liveliness token of the active arbiter: the lease
    flipteam/<vehicle>/arbiter/standby     liveliness token of a warm standby arbiter
    flipteam/<vehicle>/person              Person       person   -> arbiters (one copy per vehicle)
    flipteam/<vehicle>/request             StepRequest  arbiter  -> the fleet's arbiters (--board)

Payloads are JSON objects. Every message carries the header ``kind`` (the message type, the tag),
``schema`` (= :data:`SCHEMA_VERSION`), ``vehicle``, ``sender``, ``seq``, ``k``, ``episode`` and
``stamp``; unknown fields are refused, types are strict (no ``"1"`` for ``1``, no ``true`` for
``1``, no ``1.5`` for an int) and every float must be finite.

Sender / sequence rule: ``sender`` is an id its process draws afresh at every start
(:func:`new_sender_id`, e.g. ``operator-3f9c0a1b2d4e``) and never reuses; ``seq`` is one
counter per sender, strictly increasing over all that sender's messages (on all keys). The
receiver tracks seq per (sender, key channel): a restarted sender has a new id and so starts
fresh; a message whose seq was already seen is a duplicate, one below the highest seen (and not
seen) is out of order. Only accepted messages update the tracking.

Everything here is pure: no clock (``now`` is passed in), no I/O, no mutable globals (the
channel of a message type is memoised, :func:`_kind_channel`).
"""

from __future__ import annotations

import enum
import functools
import math
import re
import secrets
from collections import OrderedDict
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union

import msgspec

SCHEMA_VERSION = 1
PREFIX = "flipteam"
SOURCES = ("operator", "autonomy")  # who sends an arbiter setpoints; the operator also its intent

VEHICLE_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
SENDER_RE = r"^[A-Za-z0-9_.:-]{1,64}$"

_FMAX = 1.7976931348623157e308
Finite = Annotated[float, msgspec.Meta(ge=-_FMAX, le=_FMAX)]
"""A finite float: NaN and +-Inf are refused (msgspec also refuses 1e999 as out of range)."""
Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Vector = Annotated[list[Finite], msgspec.Meta(min_length=1, max_length=1024)]
VehicleId = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
SenderId = Annotated[str, msgspec.Meta(pattern=SENDER_RE)]
Text = Annotated[str, msgspec.Meta(max_length=256)]
Authority = Literal["H", "A"]
Bit = Literal[0, 1]


class ProtocolError(ValueError):
    """A message that cannot be built, encoded or decoded; ``reason`` is a :class:`Refusal`."""

    def __init__(self, reason: "Refusal", detail: str):
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


# ---------------------------------------------------------------------------------------------
# Vehicle ids and key expressions


def validate_vehicle(vehicle: str) -> str:
    """Return ``vehicle`` if it is a valid vehicle id (``[A-Za-z0-9_-]{1,64}``), else raise
    ValueError. Excludes the key-expression metacharacters ``/ * $ ? #`` and whitespace."""
    if not isinstance(vehicle, str) or VEHICLE_RE.fullmatch(vehicle) is None:
        raise ValueError(f"invalid vehicle id {vehicle!r}: expected 1-64 characters of A-Z a-z 0-9 _ -")
    return vehicle


CHANNELS = ("state", "decision", "alert", "diagnostics", "episode",
            "operator/intent", "operator/setpoint", "autonomy/setpoint", "person", "request")
LIVELINESS = ("operator/alive", "arbiter/alive", "arbiter/active", "arbiter/standby")


def key(vehicle: str, channel: str) -> str:
    """``flipteam/<vehicle>/<channel>`` for a channel of :data:`CHANNELS` or :data:`LIVELINESS`."""
    if channel not in CHANNELS and channel not in LIVELINESS:
        raise ValueError(f"unknown channel {channel!r} (known: {', '.join(CHANNELS + LIVELINESS)})")
    return f"{PREFIX}/{validate_vehicle(vehicle)}/{channel}"


def parse_key(key_expr: str) -> tuple[str, str] | None:
    """``(vehicle, channel)`` of a flipteam key expression, or None if it is not one."""
    parts = str(key_expr).split("/", 2)
    if len(parts) != 3 or parts[0] != PREFIX or VEHICLE_RE.fullmatch(parts[1]) is None:
        return None
    if parts[2] not in CHANNELS and parts[2] not in LIVELINESS:
        return None
    return parts[1], parts[2]


@dataclass(frozen=True)
class VehicleKeys:
    """All key expressions of one vehicle."""

    vehicle: str

    def __post_init__(self) -> None:
        validate_vehicle(self.vehicle)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.vehicle}"

    @property
    def all(self) -> str:
        """``flipteam/<vehicle>/**``: every key of the vehicle."""
        return f"{self.root}/**"

    # The keys, validated once: looked up at every message of every vehicle.
    state = functools.cached_property(lambda self: key(self.vehicle, "state"))
    decision = functools.cached_property(lambda self: key(self.vehicle, "decision"))
    alert = functools.cached_property(lambda self: key(self.vehicle, "alert"))
    diagnostics = functools.cached_property(lambda self: key(self.vehicle, "diagnostics"))
    episode = functools.cached_property(lambda self: key(self.vehicle, "episode"))
    operator_intent = functools.cached_property(lambda self: key(self.vehicle, "operator/intent"))
    operator_setpoint = functools.cached_property(lambda self: key(self.vehicle, "operator/setpoint"))
    autonomy_setpoint = functools.cached_property(lambda self: key(self.vehicle, "autonomy/setpoint"))
    operator_alive = functools.cached_property(lambda self: key(self.vehicle, "operator/alive"))
    arbiter_alive = functools.cached_property(lambda self: key(self.vehicle, "arbiter/alive"))
    # the lease: held by the one arbiter that sends the vehicle setpoints (docs/arbiter.md, "Standby and failover")
    arbiter_active = functools.cached_property(lambda self: key(self.vehicle, "arbiter/active"))
    arbiter_standby = functools.cached_property(lambda self: key(self.vehicle, "arbiter/standby"))
    person = functools.cached_property(lambda self: key(self.vehicle, "person"))
    request = functools.cached_property(lambda self: key(self.vehicle, "request"))

    @functools.cached_property
    def input_subscriptions(self) -> tuple[str, ...]:
        """What an arbiter subscribes to: every key under ``operator/`` and ``autonomy/`` (wildcards,
        so that a sample on a key that carries nothing is still seen, refused and counted)."""
        return tuple(f"{self.root}/{source}/*" for source in SOURCES)

    @functools.cached_property
    def inputs(self) -> tuple[str, ...]:
        """The data keys under :attr:`input_subscriptions` (the operator's intent and setpoint,
        autonomy's setpoint): the channels of :data:`CHANNEL_KIND` under a source."""
        return tuple(key(self.vehicle, c) for c in CHANNEL_KIND if c.split("/", 1)[0] in SOURCES)


# ---------------------------------------------------------------------------------------------
# Messages


def regime_of(authority: str, pi_H: int, pi_A: int) -> str:
    """The regime of a team decision: ``handoff`` for (1, 1); ``override`` for (1, 0) under A;
    ``retain`` otherwise ((0, 0), (0, 1), and (1, 0) under H, which all keep authority, eqs. 3-4)."""
    if pi_H and pi_A:
        return "handoff"
    if pi_H and authority == "A":
        return "override"
    return "retain"


class _Message(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True,
               tag_field="kind"):
    """The header every message carries."""

    schema: Literal[1] = SCHEMA_VERSION
    vehicle: VehicleId
    sender: SenderId
    seq: Annotated[int, msgspec.Meta(ge=0, le=2**53)]
    k: Annotated[int, msgspec.Meta(ge=0, le=2**31)]  # control step, 1-based; 0 = before step 1
    episode: Annotated[int, msgspec.Meta(ge=0, le=2**31)]
    stamp: Annotated[float, msgspec.Meta(ge=0.0, le=1e11)]  # sender's unix time [s]


class State(_Message, kw_only=True, frozen=True, tag="state"):
    """The arbiter's estimate at step k: authority alpha_k, state estimate x_hat, sim time t [s].
    ``source`` ``pilot``: the authority H is the safety pilot's (a PX4 or ArduPilot vehicle's mode
    changed by the RC, issue 25 section 3); absent otherwise (not encoded: today's payload)."""

    authority: Authority
    x_hat: Vector
    t: Finite
    source: Literal["pilot"] | msgspec.UnsetType = msgspec.UNSET


class Decision(_Message, kw_only=True, frozen=True, tag="decision"):
    """The team decision (pi_H, pi_A) for step k under authority alpha_k (``authority``).

    ``regime`` must equal :func:`regime_of` (authority, pi_H, pi_A). ``p_hat`` is the arbiter's
    current propensity estimate (optional); ``policy`` names the policy that decided."""

    pi_H: Bit
    pi_A: Bit
    regime: Literal["retain", "override", "handoff"]
    authority: Authority
    x_hat: Vector
    p_hat: Probability | None = None
    policy: Text = ""
    # The value of the person's attention at this vehicle's step k (issue 26 section 3: what a
    # takeover now saves against autonomy, larger = worth more), which a person answering a
    # fleet ranks the vehicles' calls by (:class:`Person`). Absent (UNSET, not encoded) when the
    # arbiter publishes none: today's payload, byte for byte.
    attention: Finite | msgspec.UnsetType = msgspec.UNSET

    def __post_init__(self) -> None:
        expected = regime_of(self.authority, self.pi_H, self.pi_A)
        if self.regime != expected:
            raise ValueError(f"regime {self.regime!r} contradicts (pi_H, pi_A) = ({self.pi_H}, "
                             f"{self.pi_A}) under {self.authority} (expected {expected!r})")


class Intent(_Message, kw_only=True, frozen=True, tag="intent"):
    """What the human does at step k: ``override`` (pi_H = 1 under A: exercising the override or
    accepting a handoff), ``request-handoff`` (pi_H = 1 under H: agreeing to a handoff, which
    passes authority only if autonomy agrees too, eq. 3), ``release`` (pi_H = 1 under H: the
    person lets go; authority passes to autonomy at the next step whatever the policy decided,
    as an override passes it to the human, and the step is priced like a handoff, (1, 1) of
    eq. 5) or ``idle`` (pi_H = 0). A release for a step under A is refused: there is nothing to
    let go. ``spontaneous``: an override the decision did not call for (only with ``override``)."""

    intent: Literal["override", "request-handoff", "release", "idle"]
    pi_H: Bit
    spontaneous: bool = False

    def __post_init__(self) -> None:
        if self.pi_H != (0 if self.intent == "idle" else 1):
            raise ValueError(f"intent {self.intent!r} needs pi_H = {0 if self.intent == 'idle' else 1}")
        if self.spontaneous and self.intent != "override":
            raise ValueError("spontaneous is only meaningful for an override")


class Setpoint(_Message, kw_only=True, frozen=True, tag="setpoint"):
    """A controller's input u_k (accelerations, m values) for step k."""

    u: Vector
    source: Literal["operator", "autonomy"]


class Alert(_Message, kw_only=True, frozen=True, tag="alert"):
    """An alert to the operator, e.g. p_hat below p_lower (Theorem 2 thresholds)."""

    reason: Text
    p_hat: Probability
    p_lower: Probability
    p_upper: Probability


class Diagnostics(_Message, kw_only=True, frozen=True, tag="diagnostics"):
    """Free-form diagnostics (counters, rates, selected input ...)."""

    fields: dict[str, Any] = msgspec.field(default_factory=dict)


Steps = Annotated[list[Annotated[int, msgspec.Meta(ge=1, le=2**31)]], msgspec.Meta(max_length=100000)]


Weights = Annotated[list[Annotated[float, msgspec.Meta(ge=0.0, le=_FMAX)]], msgspec.Meta(max_length=100000)]


class Counts(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The counts of eq. 24 per step k: N_k the opportunities, M_k those exercised (discounted
    with ``--learn``), and W2 the sum of the squared weights of the pooled opportunities."""

    N: Weights
    M: Weights
    W2: Annotated[float, msgspec.Meta(ge=0.0, le=_FMAX)] = 0.0


class Episode(_Message, kw_only=True, frozen=True, tag="episode"):
    """The summary of a finished episode: cost J (eq. 5, on the estimate), number of switches,
    share of steps under H; the steps k that were override opportunities and those where the
    override was exercised (what eq. 24 counts), spontaneous overrides, failsafes, the steps the
    person released authority (counted apart from failsafes), the policy and the smoothed p_hat
    (eq. 25) at the end of the episode."""

    J: Finite
    switches: Annotated[int, msgspec.Meta(ge=0)]
    human_fraction: Probability
    policy: Text = ""
    p_hat: Probability | None = None
    opportunity_steps: Steps = []
    override_steps: Steps = []
    spontaneous: Annotated[int, msgspec.Meta(ge=0)] = 0
    failsafes: Annotated[int, msgspec.Meta(ge=0)] = 0
    # The steps at which the person released authority (Intent ``release``). Absent (UNSET, not
    # encoded) in an episode without one, so that the summaries of every earlier recording keep
    # their bytes and replay identically.
    release_steps: Steps | msgspec.UnsetType = msgspec.UNSET
    # With the fleet's board (``--board``): the calls of this vehicle in the episode that the person
    # did not answer (busy, or answering another: :func:`arbiter.flipteam.person.resolve`'s
    # ``unanswered``). Absent otherwise: today's bytes.
    contention: Annotated[int, msgspec.Meta(ge=0)] | msgspec.UnsetType = msgspec.UNSET
    # With a lease (issue 27, ``--role primary|standby``): the counts of eq. 24 after the episode,
    # for a standby started late (the episodes before it are on no other message). Absent with
    # ``--role solo``: its bytes as before.
    counts: Counts | msgspec.UnsetType = msgspec.UNSET


class StepRequest(_Message, kw_only=True, frozen=True, tag="request"):
    """One vehicle's entry on the fleet's board at its step k (issue 26, the lockstep board,
    ``flipteam arbiter --board M``): :func:`arbiter.flipteam.person.request`'s fields, published by
    the vehicle's arbiter before it decides step k, which it does only once it holds the entry of
    every vehicle of the person's fleet for (``episode``, k): then every arbiter, in any process,
    computes :func:`arbiter.flipteam.person.decide` and the person's state from the same board.

    ``authority`` alpha_k; ``regime`` the vehicle's own single-vehicle choice (eqs. 11-14 at x_hat);
    ``value`` the value of the person's attention; ``saving`` the same against the single-vehicle
    values; ``arrival`` the saving at the person's arrival (null: none, -inf in the rule)."""

    authority: Authority
    regime: Literal["retain", "override", "handoff"]
    value: Finite
    saving: Finite
    arrival: Finite | None = None


class Request(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One vehicle's call for the person, pending in a :class:`Person`: its arbiter's decisions
    call for the human (regime ``override`` or ``handoff`` under A) and the person has not taken
    it. ``since``: the person's unix time of the first call of this unbroken run of calls (what
    "the oldest" means); ``value``: the latest ``attention`` of the vehicle's decisions, null when
    its arbiter publishes none."""

    vehicle: VehicleId
    since: Annotated[float, msgspec.Meta(ge=0.0, le=1e11)]
    value: Finite | None = None


Fleet = Annotated[list[VehicleId], msgspec.Meta(min_length=1, max_length=1024)]


class Person(_Message, kw_only=True, frozen=True, tag="person"):
    """The state of the one person who answers a fleet's vehicles (issue 26), published by that
    person on ``flipteam/<v>/person`` for every vehicle v of ``fleet`` (the header's ``vehicle``
    is v, ``k`` and ``episode`` are v's last decision the person heard), at every change and at
    least once a second, so that the fleet's arbiters, in one process or many, share it.

    - ``activity``: ``flying`` (the person holds authority H on ``holding``), ``switching`` (the
      person let go of ``attending`` and the attention is on its way to ``switch_to``, where it
      can take authority from ``switch_until`` on) or ``free``;
    - ``holding``: the one vehicle on which the person holds H, or null: never two (a person has
      one pair of hands), which the schema itself cannot express otherwise;
    - ``attending``: where the person's attention is: ``holding`` when flying, the vehicle left
      when switching, the last vehicle flown when free (null before the first);
    - ``switch_until``: while switching, and while free within ``switch_time`` of the last hold's
      end, the unix time before which the person cannot take a vehicle other than ``attending``;
    - ``switch_time``: S [s], the person's attention switch (``flipteam operator --switch-time``);
    - ``pending``: the calls waiting for the person, in the order the person answers them
      (``rule``): the first is the one the person goes to next (``switch_to`` when switching);
    - ``rule``: ``value-then-oldest``: the calls with a ``value`` first, the largest first, then
      those without, the oldest ``since`` first; ties by the vehicle's place in ``fleet``.

    A person flying v leaves it for another vehicle w only by a ``release`` Intent on v, then
    waits ``switch_time``. Busy elsewhere, for vehicle v: :meth:`busy_elsewhere`."""

    person: VehicleId
    fleet: Fleet
    activity: Literal["free", "flying", "switching"]
    holding: VehicleId | None = None
    attending: VehicleId | None = None
    switch_to: VehicleId | None = None
    switch_until: Annotated[float, msgspec.Meta(ge=0.0, le=1e11)] | None = None
    switch_time: Annotated[float, msgspec.Meta(ge=0.0, le=1e6)] = 0.0
    pending: Annotated[list[Request], msgspec.Meta(max_length=1024)] = []
    rule: Literal["value-then-oldest"] = "value-then-oldest"

    def __post_init__(self) -> None:
        fleet = set(self.fleet)
        if len(fleet) != len(self.fleet):
            raise ValueError("fleet lists a vehicle twice")
        named = [self.vehicle, self.holding, self.attending, self.switch_to] + [r.vehicle for r in self.pending]
        stranger = next((v for v in named if v is not None and v not in fleet), None)
        if stranger is not None:
            raise ValueError(f"vehicle {stranger!r} is not in the person's fleet")
        waiting = [r.vehicle for r in self.pending]
        if len(set(waiting)) != len(waiting):
            raise ValueError("pending lists a vehicle twice")
        flying, switching = self.activity == "flying", self.activity == "switching"
        if flying != (self.holding is not None) or switching != (self.switch_to is not None):
            raise ValueError(f"activity {self.activity!r} contradicts holding {self.holding!r} "
                             f"and switch_to {self.switch_to!r}")
        if flying and (self.attending != self.holding or self.switch_until is not None
                       or self.holding in waiting):
            raise ValueError("flying: attending is the vehicle held, no switch, and its call is not pending")
        if switching and (self.attending is None or self.attending == self.switch_to
                          or self.switch_until is None or waiting[:1] != [self.switch_to]):
            raise ValueError("switching: from the vehicle attended to the first pending call, until switch_until")
        if self.switch_until is not None and self.attending is None:
            raise ValueError("switch_until without a vehicle attended")

    def busy_elsewhere(self, vehicle: str) -> bool:
        """Whether the person cannot come to ``vehicle`` now: flying another one, or switching to
        another one (the context "busy elsewhere" of a person-aware policy; "free" otherwise)."""
        return ((self.holding is not None and self.holding != vehicle)
                or (self.switch_to is not None and self.switch_to != vehicle))


Message = Union[State, Decision, Intent, Setpoint, Alert, Diagnostics, Episode, Person, StepRequest]
CHANNEL_KIND: dict[str, type] = {
    "state": State, "decision": Decision, "alert": Alert, "diagnostics": Diagnostics,
    "episode": Episode, "operator/intent": Intent, "operator/setpoint": Setpoint,
    "autonomy/setpoint": Setpoint, "person": Person, "request": StepRequest}
"""The one message type each channel carries."""


def channel_of(msg: Message) -> str:
    """The channel a message is published on."""
    if isinstance(msg, Setpoint):
        return f"{msg.source}/setpoint"
    return _kind_channel(type(msg))


@functools.lru_cache(maxsize=None)
def _kind_channel(kind: type) -> str:
    """The channel of a message type: a pure function, memoised because msgspec builds a new
    StructConfig at every access (one entry per message type)."""
    return "operator/intent" if issubclass(kind, Intent) else kind.__struct_config__.tag


def _enc_hook(obj):
    """numpy scalars and arrays encode as JSON numbers and lists."""
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_encoder = msgspec.json.Encoder(enc_hook=_enc_hook)
_decoder = msgspec.json.Decoder(Message)
_generic = msgspec.json.Decoder()


def decode(raw: bytes) -> Message:
    """Decode and validate one payload; raise :class:`ProtocolError` (reason ``malformed`` or
    ``wrong-schema-version``) on any problem. Never raises anything else for bytes input."""
    try:
        return _decoder.decode(raw)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, TypeError,
            RecursionError) as exc:
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    try:
        doc = _generic.decode(raw)
    except Exception:  # noqa: BLE001 - not JSON at all
        raise ProtocolError(Refusal.MALFORMED, detail) from None
    if isinstance(doc, dict) and "schema" in doc and doc["schema"] != SCHEMA_VERSION:
        raise ProtocolError(Refusal.WRONG_SCHEMA_VERSION,
                            f"schema {doc['schema']!r}, this build speaks {SCHEMA_VERSION}")
    raise ProtocolError(Refusal.MALFORMED, detail)


def encode(msg: Message) -> bytes:
    """Encode a message to JSON bytes, refusing anything the decoder would refuse (a message
    built in code skips msgspec's constraint checks, so the bytes are re-validated)."""
    try:
        raw = _encoder.encode(msg)
    except (TypeError, NotImplementedError, OverflowError) as exc:
        raise ProtocolError(Refusal.MALFORMED, str(exc)) from None
    decode(raw)
    return raw


def new_sender_id(role: str) -> str:
    """A fresh sender id ``<role>-<12 hex>``; draw one per process start, never persist it."""
    sid = f"{role}-{secrets.token_hex(6)}"
    if re.fullmatch(SENDER_RE, sid) is None:
        raise ValueError(f"invalid sender role {role!r}")
    return sid


class Outbox:
    """Builds messages with the header filled in: one sender id, one seq counter (sans-I/O)."""

    def __init__(self, vehicle: str, sender: str):
        self.vehicle = validate_vehicle(vehicle)
        if re.fullmatch(SENDER_RE, sender) is None:
            raise ValueError(f"invalid sender id {sender!r}")
        self.sender = sender
        self.seq = 0
        self.keys = VehicleKeys(self.vehicle)
        self._keys: dict[str, str] = {}  # channel -> key expression

    def make(self, kind: type, *, k: int, episode: int, stamp: float, **fields) -> Message:
        """A new message of type ``kind`` with the next seq; ``stamp`` is the caller's unix time."""
        self.seq += 1
        return kind(vehicle=self.vehicle, sender=self.sender, seq=self.seq, k=k, episode=episode,
                    stamp=float(stamp), **fields)

    def encode(self, kind: type, **kwargs) -> tuple[str, bytes]:
        """``(key expression, payload)`` for a new message (see :meth:`make`), re-validated by :func:`encode`."""
        msg = self.make(kind, **kwargs)
        return self.key_of(msg), encode(msg)

    # The step's two messages, built by the arbiter's core from its own values at every control
    # step (x_hat from the filter of validated telemetry, the policy's choice, p_hat in [0, 1], the
    # shell's clock): encoded once, not re-decoded to check them as :meth:`encode` does, which cost
    # as much again as building and encoding them, and with explicit parameters, since forwarding
    # keyword arguments cost more than the message itself (docs/measurements.md, "The core's cost
    # per event"). The same bytes as :meth:`encode`, and accepted by :class:`Inbox`, for any values
    # of the core's domain: tests/unit/test_protocol.py holds them to both. Whatever comes *in*
    # is validated in full.

    def encode_decision(self, k: int, episode: int, stamp: float, pi_H: int, pi_A: int, regime: str,
                        authority: str, x_hat: list[float], p_hat: float | None, policy: str,
                        attention=msgspec.UNSET) -> tuple[str, bytes]:
        """``(key expression, payload)`` of the step's :class:`Decision` (see above); ``attention``
        absent unless given (today's bytes)."""
        self.seq += 1
        msg = Decision(vehicle=self.vehicle, sender=self.sender, seq=self.seq, k=k, episode=episode,
                       stamp=float(stamp), pi_H=pi_H, pi_A=pi_A, regime=regime, authority=authority, x_hat=x_hat,
                       p_hat=p_hat, policy=policy, attention=attention)
        return self.keys.decision, _encoder.encode(msg)

    def encode_state(self, k: int, episode: int, stamp: float, authority: str, x_hat: list[float],
                     t: float, source=msgspec.UNSET) -> tuple[str, bytes]:
        """``(key expression, payload)`` of the step's :class:`State` (see above)."""
        self.seq += 1
        msg = State(vehicle=self.vehicle, sender=self.sender, seq=self.seq, k=k, episode=episode,
                    stamp=float(stamp), authority=authority, x_hat=x_hat, t=t, source=source)
        return self.keys.state, _encoder.encode(msg)

    def key_of(self, msg: Message) -> str:
        """The key expression ``msg`` is published on (memoised per channel)."""
        channel = channel_of(msg)
        key_expr = self._keys.get(channel)
        if key_expr is None:
            key_expr = self._keys[channel] = key(self.vehicle, channel)
        return key_expr


# ---------------------------------------------------------------------------------------------
# Validation on receipt


class Refusal(str, enum.Enum):
    """Why :class:`Inbox` refused a message."""

    MALFORMED = "malformed"                        # not JSON / wrong types / non-finite / bad key
    WRONG_SCHEMA_VERSION = "wrong-schema-version"  # a "schema" other than SCHEMA_VERSION
    FOREIGN_VEHICLE = "foreign-vehicle"            # key or payload vehicle not ours, or they differ
    WRONG_KIND = "wrong-kind"                      # kind (or setpoint source) not the key's channel
    STALE = "stale"                                # stamp older than now - max_age
    FROM_THE_FUTURE = "from-the-future"            # stamp later than now + future_tolerance
    DUPLICATE = "duplicate"                        # (sender, channel, seq) already accepted
    OUT_OF_ORDER = "out-of-order"                  # seq below the highest accepted of that sender

    def __str__(self) -> str:
        return self.value


class _SenderTrack:
    __slots__ = ("highest", "seen")

    def __init__(self) -> None:
        self.highest = -1
        self.seen: set[int] = set()


class Inbox:
    """Validates received payloads for one vehicle and counts refusals by reason.

    ``receive(raw, key_expr, now)`` returns the decoded message, or a :class:`Refusal`. Checks,
    in order: key is a flipteam key of our vehicle (else foreign-vehicle, or malformed for a
    non-flipteam key), payload decodes (malformed / wrong-schema-version), payload vehicle equals
    ours (foreign-vehicle), kind matches the channel (wrong-kind), ``kinds`` filter (wrong-kind),
    stamp within [now - max_age, now + future_tolerance] (stale / from-the-future), then seq per
    (sender, channel): duplicate / out-of-order. ``window`` seqs per sender are remembered to tell
    a duplicate from an out-of-order message; at most ``max_senders`` senders are tracked (least
    recently heard forgotten first).
    """

    def __init__(self, vehicle: str, *, max_age: float = 2.0, future_tolerance: float = 0.5,
                 kinds: tuple[type, ...] | None = None, window: int = 256, max_senders: int = 256):
        if not (math.isfinite(max_age) and max_age > 0):
            raise ValueError("max_age must be a positive number of seconds")
        if not (math.isfinite(future_tolerance) and future_tolerance >= 0):
            raise ValueError("future_tolerance must be a non-negative number of seconds")
        self.vehicle = validate_vehicle(vehicle)
        self.max_age = float(max_age)
        self.future_tolerance = float(future_tolerance)
        self.kinds = tuple(kinds) if kinds is not None else None
        self.window = int(window)
        self.max_senders = int(max_senders)
        self.refusals: dict[str, int] = {r.value: 0 for r in Refusal}
        self.accepted = 0
        self.last_detail = ""
        self._senders: OrderedDict[tuple[str, str], _SenderTrack] = OrderedDict()

    def _refuse(self, reason: Refusal, detail: str) -> Refusal:
        self.refusals[reason.value] += 1
        self.last_detail = detail
        return reason

    @property
    def refused(self) -> int:
        return sum(self.refusals.values())

    def receive(self, raw: bytes, key_expr: str, now: float) -> Message | Refusal:
        """Validate one sample; see the class docstring."""
        parsed = parse_key(key_expr)
        if parsed is None:
            parts = str(key_expr).split("/")
            if len(parts) >= 3 and parts[0] == PREFIX and parts[1] != self.vehicle:
                return self._refuse(Refusal.FOREIGN_VEHICLE, f"key {key_expr!r}")
            return self._refuse(Refusal.MALFORMED, f"not a flipteam data key: {key_expr!r}")
        vehicle, channel = parsed
        if vehicle != self.vehicle:
            return self._refuse(Refusal.FOREIGN_VEHICLE, f"key vehicle {vehicle!r}, ours {self.vehicle!r}")
        if channel not in CHANNEL_KIND:
            return self._refuse(Refusal.WRONG_KIND, f"{channel!r} is a liveliness key, not data")
        try:
            msg = decode(bytes(raw))
        except ProtocolError as exc:
            return self._refuse(exc.reason, exc.detail)
        if msg.vehicle != self.vehicle:
            return self._refuse(Refusal.FOREIGN_VEHICLE,
                                f"payload vehicle {msg.vehicle!r} on key of {vehicle!r}")
        if channel_of(msg) != channel:
            return self._refuse(Refusal.WRONG_KIND, f"{type(msg).__name__} on {channel!r}")
        if self.kinds is not None and not isinstance(msg, self.kinds):
            return self._refuse(Refusal.WRONG_KIND, f"{type(msg).__name__} not expected here")
        if msg.stamp < now - self.max_age:
            return self._refuse(Refusal.STALE, f"stamp {now - msg.stamp:.3f} s old (max {self.max_age})")
        if msg.stamp > now + self.future_tolerance:
            return self._refuse(Refusal.FROM_THE_FUTURE, f"stamp {msg.stamp - now:.3f} s ahead")
        tk = (msg.sender, channel)
        track = self._senders.get(tk)
        if track is None:
            track = self._senders[tk] = _SenderTrack()
            while len(self._senders) > self.max_senders:
                self._senders.popitem(last=False)
        else:
            self._senders.move_to_end(tk)
        if msg.seq in track.seen:
            return self._refuse(Refusal.DUPLICATE, f"seq {msg.seq} from {msg.sender}")
        if msg.seq < track.highest:
            return self._refuse(Refusal.OUT_OF_ORDER,
                                f"seq {msg.seq} after {track.highest} from {msg.sender}")
        track.highest = msg.seq
        track.seen.add(msg.seq)
        if len(track.seen) > self.window:
            floor = track.highest - self.window
            track.seen = {s for s in track.seen if s > floor}
        self.accepted += 1
        return msg

