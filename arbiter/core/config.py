"""What shapes the core's behaviour: :class:`ArbiterConfig`, recorded in every recording's header,
and its check against the scenario it is to drive (:func:`check`)."""

from __future__ import annotations

import math
from typing import Literal

import msgspec

from ..flipteam.scenario import Scenario
from ..flipteam.names import EPISODE_FORGETTING, FORGETTING, LivePolicy

#: Fields that older versions wrote in a recording's header and this one no longer has: a reader
#: of recordings drops them (see :func:`arbiter.io.recording.read`) so that old recordings replay.
#: ``adapt_directions`` (0.1.0) was never read: the live adaptive re-solves use the optimum's
#: default direction set.
RETIRED_FIELDS = frozenset({"adapt_directions"})
#: Fields added since recordings were first made, with the value that gives the behaviour of the
#: code before them: a recording whose configuration lacks one replays with that value, not with
#: today's default. ``episode_forgetting`` (gamma_e): before it the counts were discounted per
#: opportunity only, i.e. gamma_e = 1.
#: ``autopilot`` and ``engage`` (issue 25): before them the arbiter flew only the generic vehicle.
#: ``role`` (issue 27): before it every arbiter was alone with its vehicle (``solo``: no lease).
#: ``person`` (issue 26): before it no arbiter knew of a person answering several vehicles.
#: ``board``, ``switch_time`` (issue 26, the lockstep board): before them no arbiter decided on a board.
#: ``silence`` (issue 27, a hung active): before it a standby took over on the lease's loss only;
#: ``summary_counts`` (issue 27, a standby started late): before it no summary carried the counts.
ADDED_FIELDS = {"episode_forgetting": 1.0, "autopilot": "generic", "engage": "auto", "role": "solo",
                "person": "none", "board": (), "switch_time": 0.0, "silence": None, "summary_counts": False}


class ConfigurationError(ValueError):
    """The configuration cannot drive this scenario; one line."""


class ArbiterConfig(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Everything that shapes the core's behaviour (recorded in the header of every recording)."""

    vehicle: str = "v1"
    policy: LivePolicy = LivePolicy.OPTIMAL
    adaptive: bool = False  # decide on the learnt profile (eq. 24) instead of the scenario's p
    adapt_every: int = 10  # episodes between re-solves of the adaptive policy
    # Learn the operator (docs/mathematics.md, "Learning the operator"): discounted counts, an
    # exploration rule, a grid of policies solved before the first event. Off: today's behaviour
    # (recordings made before these fields existed replay with it).
    learn: bool = False
    explore: Literal["thompson-first", "thompson", "optimistic", "ucb", "greedy"] = "thompson-first"
    forgetting: float = FORGETTING  # gamma of the discounted counts, per opportunity (learn)
    episode_forgetting: float = EPISODE_FORGETTING  # gamma_e of the discounted counts, per episode (learn)
    learn_directions: int = 512  # direction set of the grid's optima (learn, policy optimal)
    autonomy: Literal["internal", "external"] = "internal"
    operator_timeout: float = 0.25  # s for the operator's answer to a decision
    autonomy_timeout: float = 0.25  # s for an external autonomy setpoint
    telemetry_timeout: float = 1.5  # s without telemetry (when it is due) = telemetry lost
    reset_timeout: float = 1.0  # s before a reset command is sent again
    resend_after: float = 0.2  # s without the next sample after a forward: send it again (lost?)
    await_operator: float = 0.0  # s to wait for an operator before the first episode
    episodes: int | None = None  # stop after this many episodes (None: run for ever)
    reset_vehicle: bool = False  # reset the simulated vehicle to a drawn x_1 at each episode
    seed: int = 0  # x_1 of episode e is drawn from default_rng([seed, e])
    target_altitude: float | None = None  # None: the scenario's
    u_limit: float = 20.0  # |u| beyond this is refused from a source and clipped from autonomy
    smoothing: float = 0.9  # lambda of eq. 25
    prior: float = 0.5  # p_hat before any opportunity
    prior_weight: float = 1.0  # Beta pseudo-count of the prior in eq. 24
    clip: float = 0.01  # the adaptive profile is kept in [clip, 1 - clip]
    measurement_sigma: tuple[float, float] = (0.01, 0.01)  # Kalman R: altitude [m], velocity [m/s]
    # The Kalman filter takes every sample ("telemetry"), or only those of control steps
    # ("control": exact for the noise-free zero-order hold, a fifth of the cost at 50 Hz / 10 Hz).
    estimator_rate: Literal["telemetry", "control"] = "telemetry"
    process_noise: float = 1e-3  # Kalman Q spectral density [m^2/s^3]
    diagnostics_period: float = 1.0  # s
    # s after the first event, the first diagnostics: a fleet spreads its vehicles' over the period
    # (all at once, a fleet's diagnostics made one long wake-up of the service every second)
    diagnostics_phase: float = 0.0
    max_age: float = 2.0  # s: older Zenoh messages are stale
    # The vehicle's autopilot (issue 25): auto takes it from HEARTBEAT, and no step is made before the
    # first one says which vehicle this is (`flipteam arbiter`'s default); engage auto requests
    # OFFBOARD/GUIDED itself, manual waits for the pilot's switch (:mod:`.engagement`). The generic
    # vehicle is flown as before them; it is the default of the cores built in code.
    autopilot: Literal["auto", "generic", "px4", "ardupilot"] = "generic"
    engage: Literal["auto", "manual"] = "auto"
    future_tolerance: float = 0.5  # s
    # Standby and failover (issue 27, :mod:`.standby`): ``solo`` no lease (the cores built in code,
    # and every recording before it); ``primary`` takes the lease unless an active arbiter holds it;
    # ``standby`` follows the active arbiter's stream and takes over when its lease goes.
    role: Literal["solo", "primary", "standby"] = "solo"
    # s of the vehicle's time with no decision of the active arbiter: a standby takes over (a hung
    # active keeps its lease); None: on the lease's loss only (:mod:`.standby`, ``Silence``)
    silence: float | None = 0.5
    # with a lease, each episode's summary carries the counts of eq. 24 (a standby started late adopts them)
    summary_counts: bool = True
    # One person, many vehicles (issue 26, :mod:`.attention`): ``none`` no person's state is read;
    # ``blind`` the value of attention published and the one-vehicle-at-a-time invariant kept;
    # ``aware`` the choice conditioned on the person's availability too.
    person: Literal["none", "blind", "aware"] = "none"
    # The fleet's lockstep board (issue 26, :mod:`.board`): the person's fleet in its order (empty:
    # no board, the decisions of :mod:`.attention`); each step is decided on every vehicle's
    # request of the step, by :func:`arbiter.flipteam.person.decide` with ``person`` the rule, and
    # ``switch_time`` the person's attention switch S [s] (whole steps of dt).
    board: tuple[str, ...] = ()
    switch_time: float = 0.0


def check(config: ArbiterConfig, scenario: Scenario) -> None:
    """Raise :class:`ConfigurationError` if ``config`` cannot drive ``scenario`` live."""
    model = scenario.model
    if model.n != 2 or model.B.shape[2] != 1:
        raise ConfigurationError(f"scenario {scenario.name!r}: the live vehicle needs n = 2, m = 1 "
                                 f"(altitude error, vertical velocity; acceleration), got n = "
                                 f"{model.n}, m = {model.B.shape[2]}")
    if scenario.dt is None or abs(scenario.dt * 1000 - round(scenario.dt * 1000)) > 1e-9:
        raise ConfigurationError(f"scenario {scenario.name!r}: dt must be a whole number of ms")
    if config.reset_vehicle and scenario.x1_mean is None:
        raise ConfigurationError(f"scenario {scenario.name!r}: reset_vehicle needs [task] x1_mean")
    for name in ("operator_timeout", "autonomy_timeout", "telemetry_timeout", "reset_timeout", "resend_after",
                 "diagnostics_period", "u_limit"):
        v = getattr(config, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigurationError(f"{name.replace('_', '-')}: must be a positive number, got {v!r}")
    if not (0.0 <= config.diagnostics_phase < config.diagnostics_period):
        raise ConfigurationError(f"diagnostics-phase: must lie in [0, diagnostics-period), got {config.diagnostics_phase!r}")
    if config.silence is not None and config.role != "solo" and not (
            math.isfinite(config.silence) and config.silence * 1000 >= 3 * round(scenario.dt * 1000)):
        raise ConfigurationError(f"silence: must be at least three control steps ({3 * scenario.dt:g} s), "
                                 f"got {config.silence!r}")
    if config.episodes is not None and config.episodes < 1:
        raise ConfigurationError("episodes: must be >= 1")
    if config.adaptive and config.adapt_every < 1:
        raise ConfigurationError("adapt-every: must be >= 1")
    if config.adaptive and config.learn:
        raise ConfigurationError("adaptive and learn: give one (learn replaces the re-solving adaptive policy)")
    if config.learn and not (0.0 < config.episode_forgetting <= 1.0):
        raise ConfigurationError(f"episode-forgetting: must lie in (0, 1], got {config.episode_forgetting}")
    if config.learn and not (0.0 < config.forgetting <= 1.0):
        raise ConfigurationError(f"forgetting: must lie in (0, 1], got {config.forgetting!r}")
    if config.learn and config.learn_directions < 2:
        raise ConfigurationError("learn-directions: must be >= 2")
    if config.board:
        if config.person == "none":
            raise ConfigurationError("board: needs person blind or aware (the rule decided on the board)")
        if config.vehicle not in config.board or len(set(config.board)) != len(config.board):
            raise ConfigurationError(f"board: {config.vehicle} must be one of the board's vehicles, each once")
        if config.policy not in (LivePolicy.STATE, LivePolicy.OPTIMAL) or config.learn or config.adaptive:
            raise ConfigurationError("board: needs a table policy (state or optimal), without learn or adaptive")
    if not (math.isfinite(config.switch_time) and config.switch_time >= 0):
        raise ConfigurationError(f"switch-time: must be a number of seconds >= 0, got {config.switch_time!r}")
