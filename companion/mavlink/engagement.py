"""Engagement and failsafe states of the service: one explicit transition table (companion/DESIGN.md §6 and §9).

The service commands the vehicle only while it is armed and in GUIDED (here and below: the vehicle
profile's companion-control mode, ``companion.mavlink.profiles``: GUIDED on ArduPilot, OFFBOARD on PX4;
or, inside a mission, in AUTO at an ArduPilot NAV_GUIDED_ENABLE item, which hands control to the
companion; a copter must also have taken off before VEHICLE_READY is derived). The table below is
the whole policy; :class:`Engagement` only looks it up. Inputs are events the service derives from
the link and from its ground station (each may be fed repeatedly: a missing table entry means
"stay")::

    VEHICLE_READY      a vehicle HEARTBEAT (or MISSION_CURRENT): armed and in GUIDED or at a hand-over
    VEHICLE_NOT_READY  a vehicle HEARTBEAT (or MISSION_CURRENT): disarmed or another mode or item
    LINK_TIMEOUT       no vehicle HEARTBEAT for the link timeout (3 s)
    SENSOR_FRESH       a fresh valid rangefinder reading with a pose
    SENSOR_STALE       no fresh valid reading for the sensor timeout, or an invalid one
    PAUSE              MAV_CMD_DO_PAUSE_CONTINUE param1 0 from the ground station
    CONTINUE           MAV_CMD_DO_PAUSE_CONTINUE param1 1
    HOLD               the follow is complete (laps, duration) or stopped at the fence, --on-complete hold
    HAND_BACK          the same with --on-complete continue, rtl or land: the hand-back command went out
    TAKE_OVER          --handover-at-loiter: the mission reached its NAV_LOITER_UNLIM hand-over item
    FENCE_CHANGED      a new fence was read (a fence stop may be lifted)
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
    paused               the ground station paused: zero setpoints (hold in place) until CONTINUE
    holding              the follow ended with --on-complete hold (or stopped at the fence): zero
                         setpoints; a new fence or CONTINUE resumes, a mode change ends it
    handing_back         the hand-back (next mission item, RTL, LAND) was sent: zero setpoints until
                         the vehicle leaves the control mode or the hand-over item
    completed            control handed back (or taken back after a hold): not an override; the next
                         hand-over (or GUIDED + armed) starts again with a fresh estimator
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
    PAUSED = "paused"
    HOLDING = "holding"
    HANDING_BACK = "handing_back"
    COMPLETED = "completed"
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
    PAUSE = "pause"
    CONTINUE = "continue"
    HOLD = "hold"
    HAND_BACK = "hand_back"
    TAKE_OVER = "take_over"
    FENCE_CHANGED = "fence_changed"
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
    # the ground station's pause and continue
    (S.COMMANDING, E.PAUSE): (S.PAUSED, False),
    (S.SENSOR_STALE, E.PAUSE): (S.PAUSED, False),
    (S.HOLDING, E.PAUSE): (S.PAUSED, False),
    (S.PAUSED, E.CONTINUE): (S.COMMANDING, False),
    (S.PAUSED, E.VEHICLE_NOT_READY): (S.OVERRIDE, False),
    (S.PAUSED, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    # the end of a follow (companion.mavlink.follow): hold, or hand back
    (S.COMMANDING, E.HOLD): (S.HOLDING, False),
    (S.SENSOR_STALE, E.HOLD): (S.HOLDING, False),
    (S.HOLDING, E.CONTINUE): (S.COMMANDING, False),
    (S.HOLDING, E.FENCE_CHANGED): (S.COMMANDING, False),
    (S.HOLDING, E.VEHICLE_NOT_READY): (S.COMPLETED, False),
    (S.HOLDING, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    (S.COMMANDING, E.HAND_BACK): (S.HANDING_BACK, False),
    (S.SENSOR_STALE, E.HAND_BACK): (S.HANDING_BACK, False),
    (S.HOLDING, E.HAND_BACK): (S.HANDING_BACK, False),
    (S.PAUSED, E.HAND_BACK): (S.HANDING_BACK, False),
    (S.HANDING_BACK, E.VEHICLE_NOT_READY): (S.COMPLETED, False),
    (S.HANDING_BACK, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    (S.COMPLETED, E.VEHICLE_READY): (S.COMMANDING, True),
    (S.COMPLETED, E.LINK_TIMEOUT): (S.LINK_LOST, False),
    # --handover-at-loiter: the service asks for the control mode itself
    (S.WAITING_FOR_PILOT, E.TAKE_OVER): (S.ENGAGING, False),
    (S.COMPLETED, E.TAKE_OVER): (S.ENGAGING, False),
}
for _s in State:
    if _s is not S.STOPPED:
        TABLE[(_s, E.SHUTDOWN)] = (S.STOPPED, False)

ENGAGED_STATES = frozenset({S.COMMANDING, S.SENSOR_STALE})
# the service has the vehicle: setpoints go out (the controller's, or zeros)
CONTROL_STATES = frozenset({S.COMMANDING, S.SENSOR_STALE, S.PAUSED, S.HOLDING, S.HANDING_BACK})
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
        """Zero setpoints go out (sensor failsafe, paused, holding, handing back)."""
        return self.state in (S.SENSOR_STALE, S.PAUSED, S.HOLDING, S.HANDING_BACK)

    @property
    def in_control(self) -> bool:
        """The service has the vehicle (controller or zero setpoints go out)."""
        return self.state in CONTROL_STATES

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
        if before in CONTROL_STATES or before is S.OVERRIDE:
            return S.OVERRIDE
        if before is S.WAITING_FOR_VEHICLE:
            return S.ENGAGING if m.engage else S.WAITING_FOR_PILOT
        return before
    raise ValueError(f"unknown target {target!r}")
