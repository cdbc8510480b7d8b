"""The built-in SITL's missions: the mission protocol's vehicle side (missions, fences and rally
points stored, uploaded and downloaded) and the mission it flies in AUTO, as ArduPilot does.

No sockets and no clock: the vehicle link (:class:`sim.vehicle_protocol.VehicleLink`) hands the
decoded messages and the simulated time in and queues what comes out. Positions are in the map
frame (x east, y north, m) around home, which is also the local NED origin (GPS_GLOBAL_ORIGIN),
converted to and from the items' latitude and longitude by ``protocols.frames``.

Protocol (GCS_MAVLink/MissionItemProtocol, one transfer per ``mission_type``):

- MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT / MISSION_REQUEST (seq) ->
  MISSION_ITEM_INT (seq); mission item 0 is home, as ArduPilot keeps it.
- upload: MISSION_COUNT -> MISSION_REQUEST_INT (0) ... each item -> the next request; after the
  last one MISSION_ACK ACCEPTED and the new plan replaces the old one (an uploaded item 0 of a
  mission is replaced by home). A request not answered is sent again after 1 s; 8 s without an
  item cancel the upload (MISSION_ACK OPERATION_CANCELLED). A fence whose items are not a fence
  (``protocols.mission.fence_zones``) is refused with MISSION_ACK INVALID and not stored.
- MISSION_CLEAR_ALL clears a plan (ACCEPTED). MISSION_SET_CURRENT and
  MAV_CMD_DO_SET_MISSION_CURRENT (param1 = seq) move the mission to that item.

Flying a mission (:class:`MissionRunner`, ArduPilot Rover's and Copter's ModeAuto, simplified):
AUTO needs a mission (else the mode change fails); it starts at item 1 (or resumes at the current
item; a completed mission restarts). Navigation items: NAV_WAYPOINT (drive there; reached within
WP_RADIUS / WPNAV_RADIUS, then "Reached waypoint #n" and MISSION_ITEM_REACHED; the vehicle slows to
a stop there unless the next navigation item is a waypoint too), NAV_TAKEOFF (copters: climb),
NAV_LOITER_UNLIM (drive there, then hold for ever), NAV_RETURN_TO_LAUNCH (drive home; copters land
there and disarm), NAV_LAND (copters), and NAV_GUIDED_ENABLE: with param1 > 0 the vehicle follows
the companion's setpoints inside AUTO (ArduPilot's guided submode: ``in_guided_mode()``, so
SET_POSITION_TARGET_LOCAL_NED is acted on, with GUIDED's timeout) until the mission is moved on
(DO_SET_MISSION_CURRENT); with param1 0 it completes at once. Other (DO_) items complete at once.
At the end: "Mission Complete", a rover stops (MIS_DONE_BEHAVE 0), a copter hovers.
RTL mode drives home (a copter lands and disarms there). The navigator steers the unicycle toward
its target (yaw rate 2 x heading error, clipped) at WP_SPEED, slowing as it nears a stop.

DO_PAUSE_CONTINUE, as ArduPilot answers it: ArduCopter pauses AUTO on its way to a waypoint
(ACCEPTED; not in the guided submode or at a waypoint: FAILED, "Failed to pause") and pauses GUIDED
(setpoints then ignored, the vehicle holds); continue: ACCEPTED in AUTO and GUIDED, FAILED
elsewhere. ArduPilot Rover has no handler: UNSUPPORTED. (PX4: UNSUPPORTED.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from protocols import frames
from protocols import mission as pm
from sim.autopilot import HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG

C = mavlink2
HOME_LAT_E7 = int(round(HOME_LAT_DEG * 1e7))
HOME_LON_E7 = int(round(HOME_LON_DEG * 1e7))
MISSION_PROTOCOL_MESSAGES = frozenset(
    {
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "MISSION_CLEAR_ALL",
    }
)
RESEND_MS = 1000  # an unanswered upload request is sent again after this (MissionItemProtocol)
UPLOAD_TIMEOUT_MS = 8000  # ... and the upload is cancelled after this without an item


def home_item() -> pm.MissionItem:
    return pm.MissionItem(0, pm.NAV_WAYPOINT, C.MAV_FRAME_GLOBAL, x=HOME_LAT_E7, y=HOME_LON_E7, z=HOME_ALT_M)


def item_xy(item: pm.MissionItem) -> tuple[float, float] | None:
    """The item's position in the map frame, or None when it has none (x = y = 0)."""
    if not item.global_position:
        return None
    return frames.latlon_to_map(item.x, item.y, HOME_LAT_E7, HOME_LON_E7)


@dataclass(frozen=True)
class PlanChanged:
    mission_type: int


@dataclass(frozen=True)
class MissionItemReached:
    seq: int


@dataclass
class _Receiving:
    peer: Any
    sysid: int
    compid: int
    count: int
    items: list = field(default_factory=list)
    last_request_ms: int = 0
    last_receive_ms: int = 0


class MissionServer:
    """The stored plans and the protocol's vehicle side. ``mav``: the vehicle's pymavlink
    ``MAVLink`` (encoders). :meth:`handle` and :meth:`tick` return ``(answers, events)``, answers
    as [(peer, message)]."""

    def __init__(self, mav: Any):
        self.mav = mav
        self.plans: dict[int, list[pm.MissionItem]] = {
            pm.MISSION_TYPE_MISSION: [home_item()],
            pm.MISSION_TYPE_FENCE: [],
            pm.MISSION_TYPE_RALLY: [],
        }
        self._rx: dict[int, _Receiving] = {}
        self.uploads = 0
        self.downloads = 0
        self.refused = 0

    @property
    def mission(self) -> list[pm.MissionItem]:
        return self.plans[pm.MISSION_TYPE_MISSION]

    @property
    def fence(self) -> pm.LatLonZones:
        return pm.fence_zones(self.plans[pm.MISSION_TYPE_FENCE])

    def set_plan(self, mission_type: int, items: list[pm.MissionItem]) -> None:
        """Store ``items`` as if uploaded (tests, scenarios)."""
        items = [replace(it, seq=i, mission_type=mission_type) for i, it in enumerate(items)]
        if mission_type == pm.MISSION_TYPE_MISSION:
            items = [home_item()] + items[1:] if items else [home_item()]
        self.plans[mission_type] = items

    def handle(self, msg: Any, peer: Any, now_ms: int) -> tuple[list[tuple[Any, Any]], list[Any]]:
        t = msg.get_type()
        kind = int(getattr(msg, "mission_type", 0) or 0)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        out: list[tuple[Any, Any]] = []
        events: list[Any] = []
        if kind not in self.plans:
            if t in ("MISSION_REQUEST_LIST", "MISSION_COUNT"):
                out.append((peer, self.mav.mission_ack_encode(*src, C.MAV_MISSION_UNSUPPORTED, kind)))
            return out, events
        plan = self.plans[kind]
        if t == "MISSION_REQUEST_LIST":
            self.downloads += 1
            out.append((peer, self.mav.mission_count_encode(*src, len(plan), kind)))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and kind not in self._rx:
            seq = int(msg.seq)
            if 0 <= seq < len(plan):
                if t == "MISSION_REQUEST_INT":
                    out.append((peer, plan[seq].encode(self.mav, *src)))
                else:
                    out.append((peer, _item_float(self.mav, plan[seq], src)))
            else:
                out.append((peer, self.mav.mission_ack_encode(*src, C.MAV_MISSION_INVALID_SEQUENCE, kind)))
        elif t == "MISSION_COUNT":
            n = int(msg.count)
            if n == 0:
                self.set_plan(kind, [])
                self.uploads += 1
                out.append((peer, self.mav.mission_ack_encode(*src, C.MAV_MISSION_ACCEPTED, kind)))
                events.append(PlanChanged(kind))
            else:
                self._rx[kind] = _Receiving(peer, *src, n, [], now_ms, now_ms)
                out.append((peer, self.mav.mission_request_int_encode(*src, 0, kind)))
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM") and kind in self._rx:
            rx = self._rx[kind]
            seq = int(msg.seq)
            if seq == len(rx.items):
                if t == "MISSION_ITEM":
                    glob = int(msg.frame) in pm.GLOBAL_FRAMES
                    item = pm.MissionItem(
                        seq,
                        int(msg.command),
                        int(msg.frame),
                        float(msg.param1),
                        float(msg.param2),
                        float(msg.param3),
                        float(msg.param4),
                        int(round(msg.x * 1e7)) if glob else int(msg.x),
                        int(round(msg.y * 1e7)) if glob else int(msg.y),
                        float(msg.z),
                        int(msg.current),
                        int(msg.autocontinue),
                        kind,
                    )
                else:
                    item = pm.MissionItem.from_message(msg)
                rx.items.append(item)
                rx.last_receive_ms = rx.last_request_ms = now_ms
            if len(rx.items) < rx.count:
                out.append((peer, self.mav.mission_request_int_encode(rx.sysid, rx.compid, len(rx.items), kind)))
            else:
                del self._rx[kind]
                result = C.MAV_MISSION_ACCEPTED
                if kind == pm.MISSION_TYPE_FENCE:
                    try:
                        pm.fence_zones(rx.items)
                    except ValueError:
                        result = C.MAV_MISSION_INVALID
                if result == C.MAV_MISSION_ACCEPTED:
                    self.set_plan(kind, rx.items)
                    self.uploads += 1
                    events.append(PlanChanged(kind))
                else:
                    self.refused += 1
                out.append((peer, self.mav.mission_ack_encode(rx.sysid, rx.compid, result, kind)))
        elif t == "MISSION_CLEAR_ALL":
            self.set_plan(kind, [])
            out.append((peer, self.mav.mission_ack_encode(*src, C.MAV_MISSION_ACCEPTED, kind)))
            events.append(PlanChanged(kind))
        return out, events

    def tick(self, now_ms: int) -> list[tuple[Any, Any]]:
        out: list[tuple[Any, Any]] = []
        for kind, rx in list(self._rx.items()):
            if now_ms - rx.last_receive_ms > UPLOAD_TIMEOUT_MS:
                del self._rx[kind]
                out.append(
                    (rx.peer, self.mav.mission_ack_encode(rx.sysid, rx.compid, C.MAV_MISSION_OPERATION_CANCELLED, kind))
                )
            elif now_ms - rx.last_request_ms > RESEND_MS:
                rx.last_request_ms = now_ms
                out.append((rx.peer, self.mav.mission_request_int_encode(rx.sysid, rx.compid, len(rx.items), kind)))
        return out


def _item_float(mav: Any, it: pm.MissionItem, src: tuple[int, int]) -> Any:
    glob = it.frame in pm.GLOBAL_FRAMES
    return mav.mission_item_encode(
        *src,
        it.seq,
        it.frame,
        it.command,
        it.current,
        it.autocontinue,
        it.param1,
        it.param2,
        it.param3,
        it.param4,
        it.x / 1e7 if glob else float(it.x),
        it.y / 1e7 if glob else float(it.y),
        it.z,
        it.mission_type,
    )


# --- flying it -------------------------------------------------------------------------------

# submodes of the runner (what the current item makes the vehicle do)
WP, GUIDED, LOITER, RTL, LAND, TAKEOFF, STOP = "wp", "guided", "loiter", "rtl", "land", "takeoff", "stop"


@dataclass(frozen=True)
class NavCommand:
    v: float  # m/s forward speed command
    yaw_rate: float  # rad/s, map frame
    climb: float | None = None  # m/s up (copters), None: hold the altitude


class MissionRunner:
    """The mission as AUTO flies it (module docstring). ``copter``: the vehicle flies (take-off,
    landing, altitude); ``params``: the live parameter set (WP_SPEED, WP_RADIUS...), read at each
    use; ``say(severity, text)``: a STATUSTEXT."""

    def __init__(
        self, server: MissionServer, copter: bool, params: dict[str, float], say: Any, guided_items: bool = True
    ):
        self.server = server
        self.copter = copter
        self.guided_items = guided_items  # NAV_GUIDED_ENABLE hands over (ArduPilot; PX4 skips the item)
        self.params = params
        self.say = say
        self.current = 0  # the current item's seq (0: not started)
        self.state = C.MISSION_STATE_NOT_STARTED
        self.submode: str | None = None
        self.target: tuple[float, float] | None = None
        self.target_alt: float | None = None
        self.paused = False
        self.reached_sent = -1

    # --- parameters ------------------------------------------------------------------------

    def _speed(self, v_max: float) -> float:
        p = self.params
        s = p["WP_SPEED"] if "WP_SPEED" in p else p.get("MPC_XY_VEL_MAX", p.get("WPNAV_SPEED", v_max * 100.0) / 100.0)
        return min(max(float(s), 0.05), v_max)

    def _radius(self) -> float:
        p = self.params
        r = p["WP_RADIUS"] if "WP_RADIUS" in p else p.get("NAV_ACC_RAD", p.get("WPNAV_RADIUS", 200.0) / 100.0)
        return max(float(r), 0.1)

    # --- the plan --------------------------------------------------------------------------

    @property
    def items(self) -> list[pm.MissionItem]:
        return self.server.mission

    @property
    def present(self) -> bool:
        return len(self.items) > 1

    @property
    def total(self) -> int:
        return max(len(self.items) - 1, 0)

    @property
    def guided(self) -> bool:
        """In NAV_GUIDED_ENABLE's guided submode: the companion's setpoints are followed."""
        return self.submode == GUIDED

    def plan_changed(self) -> None:
        """A new mission was uploaded: start it over from item 1 next time."""
        self.current = 0
        self.state = C.MISSION_STATE_NOT_STARTED
        self.submode = None
        self.target = None

    def enter(self, pos: tuple[float, float]) -> bool:
        """AUTO was selected: start or resume the mission; False without a mission."""
        if not self.present:
            return False
        self.paused = False
        if self.current < 1 or self.state == C.MISSION_STATE_COMPLETE or self.current >= len(self.items):
            self.current = 1
        self.state = C.MISSION_STATE_ACTIVE
        self.start_item(self.current, pos)
        return True

    def leave(self) -> None:
        """Another mode was selected: the mission stops where it is (resumed by AUTO)."""
        if self.state == C.MISSION_STATE_ACTIVE:
            self.state = C.MISSION_STATE_PAUSED
        self.submode = None
        self.paused = False

    def set_current(self, seq: int, pos: tuple[float, float], in_auto: bool) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: go on at ``seq`` (False if out of range)."""
        if not 0 <= seq < len(self.items) or not self.present:
            return False
        self.current = max(int(seq), 1)
        if in_auto:
            self.state = C.MISSION_STATE_ACTIVE
            self.start_item(self.current, pos)
        elif self.state == C.MISSION_STATE_COMPLETE:
            self.state = C.MISSION_STATE_PAUSED
        return True

    def _next_nav(self, seq: int) -> pm.MissionItem | None:
        for it in self.items[seq + 1 :]:
            if it.navigates:
                return it
        return None

    def start_item(self, seq: int, pos: tuple[float, float]) -> None:
        """Make item ``seq`` current; DO_ items complete at once (the next one starts)."""
        self.paused = False
        while seq < len(self.items):
            it = self.items[seq]
            self.current = seq
            if it.command == pm.NAV_WAYPOINT:
                self.submode, self.target = WP, item_xy(it) or pos
                self.target_alt = it.z if self.copter and it.z > 0 else None
                return
            if it.command == pm.NAV_LOITER_UNLIM:
                self.submode, self.target = LOITER, item_xy(it) or pos
                self.target_alt = it.z if self.copter and it.z > 0 else None
                return
            if it.command == pm.NAV_GUIDED_ENABLE and it.hands_over and self.guided_items:
                self.submode, self.target, self.target_alt = GUIDED, None, None
                return
            if it.command == pm.NAV_RETURN_TO_LAUNCH:
                self.submode, self.target, self.target_alt = RTL, (0.0, 0.0), None
                return
            if it.command == pm.NAV_TAKEOFF and self.copter:
                self.submode, self.target, self.target_alt = TAKEOFF, None, max(float(it.z), 0.5)
                return
            if it.command == pm.NAV_LAND and self.copter:
                self.submode, self.target, self.target_alt = LAND, item_xy(it), None
                return
            seq += 1  # a DO_ item, guided-disable, or one this vehicle cannot fly: done at once
        self._complete()

    def _complete(self) -> None:
        self.state = C.MISSION_STATE_COMPLETE
        self.submode, self.target, self.target_alt = STOP, None, None
        self.say(C.MAV_SEVERITY_NOTICE, "Mission Complete")

    def _advance(self, pos: tuple[float, float]) -> None:
        if self.current + 1 < len(self.items):
            self.start_item(self.current + 1, pos)
        else:
            self._complete()

    # --- pause (DO_PAUSE_CONTINUE) ---------------------------------------------------------

    def pause(self, pos: tuple[float, float]) -> bool:
        """ArduCopter's ModeAuto::pause: only on the way to a waypoint."""
        if self.submode != WP or self.target is None or math.dist(pos, self.target) <= self._radius():
            return False
        self.paused = True
        return True

    def resume(self) -> bool:
        self.paused = False
        return True

    # --- one period ------------------------------------------------------------------------

    def step(
        self, x: float, y: float, theta: float, v: float, v_max: float, yaw_max: float, accel: float
    ) -> tuple[NavCommand, list[Any]]:
        """What the vehicle does over the next period in AUTO (the guided submode excepted: the
        companion's setpoints), and the events (items reached)."""
        events: list[Any] = []
        pos = (x, y)
        sub = self.submode
        if sub in (None, STOP, GUIDED) or self.paused:
            return NavCommand(0.0, 0.0), events
        if sub == TAKEOFF:
            return NavCommand(0.0, 0.0, None), events  # the climb is the vehicle's (climb_command)
        if sub == LAND:
            return NavCommand(0.0, 0.0, None), events
        assert self.target is not None
        dist = math.dist(pos, self.target)
        stop_here = sub in (LOITER, RTL) or (sub == WP and not self._passes(self.current))
        r = self._radius()
        if sub == WP and (dist <= r if not stop_here else (dist <= min(r, 0.5) or (dist <= r and v < 0.05))):
            if self.reached_sent != self.current:
                self.reached_sent = self.current
                self.say(C.MAV_SEVERITY_INFO, f"Reached waypoint #{self.current}")
                events.append(MissionItemReached(self.current))
            self._advance(pos)
            return (
                self.step(x, y, theta, v, v_max, yaw_max, accel)
                if self.submode == WP
                else (
                    NavCommand(0.0, 0.0),
                    events,
                )
            )
        if sub in (LOITER, RTL) and dist <= min(r, 0.5):
            if sub == LOITER and self.reached_sent != self.current:
                self.reached_sent = self.current
                events.append(MissionItemReached(self.current))
            if sub == RTL:
                if self.reached_sent != self.current:
                    self.reached_sent = self.current
                    events.append(MissionItemReached(self.current))
                if self.copter:
                    self.submode = LAND
                else:
                    self._advance(pos)
            return NavCommand(0.0, 0.0), events
        return steer(x, y, theta, self.target, self._speed(v_max), yaw_max, accel, stop_here), events

    def _passes(self, seq: int) -> bool:
        """The vehicle passes waypoint ``seq`` without stopping: the next navigation item is a
        waypoint too."""
        nxt = self._next_nav(seq)
        return nxt is not None and nxt.command == pm.NAV_WAYPOINT

    def climb_target(self) -> float | None:
        """Copters: the altitude the current item wants (m above home), or None to hold."""
        return self.target_alt

    @property
    def landing(self) -> bool:
        return self.submode == LAND


def steer(
    x: float,
    y: float,
    theta: float,
    target: tuple[float, float],
    speed: float,
    yaw_max: float,
    accel: float,
    stop: bool,
) -> NavCommand:
    """Toward ``target``: yaw rate 2 x the heading error (clipped to +-yaw_max), speed ``speed``
    scaled by the cosine of the error (0 facing away), and, with ``stop``, no faster than what
    brakes to rest at the target at 0.8 x ``accel``."""
    dx, dy = target[0] - x, target[1] - y
    dist = math.hypot(dx, dy)
    err = frames.wrap_pi(math.atan2(dy, dx) - theta)
    w = min(max(2.0 * err, -yaw_max), yaw_max)
    v = speed * max(math.cos(err), 0.0)
    if stop:
        v = min(v, math.sqrt(2.0 * 0.8 * accel * dist))
    return NavCommand(v, w)
