"""Engagement and failsafe states of the service: one explicit transition table (companion/DESIGN.md §6 and §9).

The service commands the vehicle only while it is armed and in GUIDED (here and below: the vehicle
profile's companion-control mode, ``companion.mavlink.profiles``: GUIDED on ArduPilot, OFFBOARD on PX4; a
copter must also have taken off before VEHICLE_READY is derived). The table below is the
whole policy; :class:`Engagement` only looks it up. Inputs are events the service derives from
the link (each may be fed repeatedly: a missing table entry means "stay")::

    VEHICLE_READY      a vehicle HEARTBEAT: armed and in GUIDED
    VEHICLE_NOT_READY  a vehicle HEARTBEAT: disarmed or another mode
    LINK_TIMEOUT       no vehicle HEARTBEAT for the link timeout (3 s)
    SENSOR_FRESH       a fresh valid rangefinder reading with a pose
    SENSOR_STALE       no fresh valid reading for the sensor timeout, or an invalid one
    SHUTDOWN           Ctrl-C / SIGTERM / end of a demo

States, and what the service does in each:

    waiting_for_vehicle  no vehicle heartbeat yet: send our heartbeat, wait
    waiting_for_pilot    vehicle seen, not armed in GUIDED, no --engage: wait for the pilot
    engaging             --engage: request GUIDED and arming (with retries) until a heartbeat confirms
    commanding           armed in GUIDED, sensor fresh: one setpoint per reading
    sensor_stale         armed in GUIDED, sensor stale or invalid: zero speed and yaw-rate setpoints
    override             the mode (or arming) changed away while engaged: stop commanding, report,
                         wait; the pilot handing back (GUIDED + armed) resumes with a fresh estimator.
                         Never re-engages by itself, even with --engage.
    link_lost            no heartbeat for 3 s: stop commanding (one zero setpoint), keep listening;
                         the vehicle back armed in GUIDED resumes with a fresh estimator; back in
                         another mode after we had been engaged counts as an override
    stopped              shut down (one last zero setpoint sent)

Targets written as ``"@..."`` are resolved by :func:`_resolve` from the machine's memory (the
``--engage`` flag, the state before a link loss); ``reset`` marks transitions after which the
controller starts over (fresh estimator).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum


class State(str, Enum):
    WAITING_FOR_VEHICLE = "waiting_for_vehicle"
    WAITING_FOR_PILOT = "waiting_for_pilot"
    ENGAGING = "engaging"
    COMMANDING = "commanding"
    SENSOR_STALE = "sensor_stale"
    OVERRIDE = "override"
    LINK_LOST = "link_lost"
    STOPPED = "stopped"

    def __str__(self) -> str:
        return self.value


class Event(str, Enum):
    VEHICLE_READY = "vehicle_ready"
    VEHICLE_NOT_READY = "vehicle_not_ready"
    LINK_TIMEOUT = "link_timeout"
    SENSOR_FRESH = "sensor_fresh"
    SENSOR_STALE = "sensor_stale"
    SHUTDOWN = "shutdown"

    def __str__(self) -> str:
        return self.value


S, E = State, Event
ENGAGE_OR_WAIT = "@engage_or_wait"  # ENGAGING with --engage, else WAITING_FOR_PILOT
RESUME = "@resume"  # the state before the link loss; an engaged one becomes OVERRIDE

# (state, event) -> (next state or "@token", reset the controller)
TABLE: dict[tuple[State, Event], tuple[State | str, bool]] = {
    (S.WAITING_FOR_VEHICLE, E.VEHICLE_READY): (S.COMMANDING, False),
    (S.WAITING_FOR_VEHICLE, E.VEHICLE_NOT_READY): (ENGAGE_OR_WAIT, False),
    (S.WAITING_FOR_PILOT, E.VEHICLE_READY): (S.COMMANDING, False),
    (S.WAITING_FOR_PILOT, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    (S.ENGAGING, E.VEHICLE_READY): (S.COMMANDING, False),
    (S.ENGAGING, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    (S.COMMANDING, E.VEHICLE_NOT_READY): (S.OVERRIDE, False),
    (S.COMMANDING, E.SENSOR_STALE): (S.SENSOR_STALE, False),
    (S.COMMANDING, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    (S.SENSOR_STALE, E.SENSOR_FRESH): (S.COMMANDING, False),
    (S.SENSOR_STALE, E.VEHICLE_NOT_READY): (S.OVERRIDE, False),
    (S.SENSOR_STALE, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    (S.OVERRIDE, E.VEHICLE_READY): (S.COMMANDING, True),
    (S.OVERRIDE, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    (S.LINK_LOST, E.VEHICLE_READY): (S.COMMANDING, True),
    (S.LINK_LOST, E.VEHICLE_NOT_READY): (RESUME, False),
}
for _s in State:
    if _s is not S.STOPPED:
        TABLE[(_s, E.SHUTDOWN)] = (S.STOPPED, False)

ENGAGED_STATES = frozenset({S.COMMANDING, S.SENSOR_STALE})
# what the status topic and console call the failsafe in force
FAILSAFE = {S.SENSOR_STALE: "sensor_stale", S.LINK_LOST: "link_lost", S.OVERRIDE: "override"}


HISTORY = 1024  # transitions kept in Engagement.history


@dataclass(frozen=True)
class Transition:
    old: State
    new: State
    event: Event
    reset: bool  # start the controller over (fresh estimator)


class Engagement:
    """The engagement state machine. ``engage``: request GUIDED and arming (``--engage``)."""

    def __init__(self, engage: bool = False):
        self.engage = bool(engage)
        self.state = S.WAITING_FOR_VEHICLE
        self.before_loss = S.WAITING_FOR_VEHICLE
        # the latest HISTORY transitions (a service that runs for a day through faults keeps the
        # same size); every one is counted in transitions and entered
        self.history: deque[Transition] = deque(maxlen=HISTORY)
        self.transitions = 0
        self.entered: dict[State, int] = {}  # state -> transitions into it

    def handle(self, event: Event) -> Transition | None:
        """Apply one event; returns the transition, or None when the state stays."""
        entry = TABLE.get((self.state, event))
        if entry is None:
            return None
        target, reset = entry
        new = _resolve(target, self)
        if new is self.state:
            return None
        tr = Transition(self.state, new, event, reset)
        if new is S.LINK_LOST:
            self.before_loss = self.state
        self.state = new
        self.history.append(tr)
        self.transitions += 1
        self.entered[new] = self.entered.get(new, 0) + 1
        return tr

    @property
    def commanding(self) -> bool:
        """Controller setpoints go out."""
        return self.state is S.COMMANDING

    @property
    def holding(self) -> bool:
        """Zero setpoints go out (sensor failsafe)."""
        return self.state is S.SENSOR_STALE

    @property
    def requesting(self) -> bool:
        """GUIDED and arming are being requested."""
        return self.state is S.ENGAGING

    @property
    def failsafe(self) -> str:
        return FAILSAFE.get(self.state, "none")


def _resolve(target: State | str, m: Engagement) -> State:
    if isinstance(target, State):
        return target
    if target == ENGAGE_OR_WAIT:
        return S.ENGAGING if m.engage else S.WAITING_FOR_PILOT
    if target == RESUME:
        before = m.before_loss
        if before in ENGAGED_STATES or before is S.OVERRIDE:
            return S.OVERRIDE
        if before is S.WAITING_FOR_VEHICLE:
            return S.ENGAGING if m.engage else S.WAITING_FOR_PILOT
        return before
    raise ValueError(f"unknown target {target!r}")
