"""``companion run``: the boundary follower as a MAVLink service against any vehicle.

Pipeline: transport (bytes) -> :class:`companion.mavlink.link.CompanionLink` (events, pose pairing) ->
:class:`companion.mavlink.engagement.Engagement` (may we command?) -> controller step -> setpoint frame
-> transport. Every raw frame both ways and every control step go to the session log (MCAP and
Zenoh, ``companion.telemetry.session_log``).

Per fresh DISTANCE_SENSOR reading: wait (at most ``pair_wait_s``) until the pose streams reach its
time_boot_ms, pair it with the pose of that time (or the latest not newer), and

- commanding: ``controller.step(Measurement, Pose)`` with ``t = time_boot_ms / 1000``, answer
  with SET_POSITION_TARGET_LOCAL_NED stamped with the reading's time_boot_ms;
- sensor_stale (reading invalid, no pose, or no fresh reading for ``sensor_timeout_s``): a zero
  speed and zero yaw-rate setpoint, per reading or per new vehicle time, until fresh readings
  return (the controller is not stepped, so a replay of the log sees exactly its inputs);
- any other state: nothing is commanded.

Clocks: timeouts are checked on both the caller's monotonic clock and the vehicle's own clock
(time_boot_ms of its streams), whichever runs out first, so the service behaves the same against a
real-time autopilot and a sped-up SITL. Against a lockstep simulator (``lockstep``: the demo, ``run
--lockstep``) the vehicle's clock waits for the service, so the link and sensor timeouts count on
the vehicle's clock alone and the run does not depend on how fast the machine is; the wall clock
only guards against a vehicle that is gone (``lockstep_guard_s``, said when it fires). The service
sends its own HEARTBEAT at 1 Hz, asks for the streams it needs with SET_MESSAGE_INTERVAL
(ArduPilot streams at low default rates until asked) and, with ``--engage``, asks for GUIDED and
arming, retrying while the vehicle refuses (ArduPilot refuses arming until its pre-arm checks
pass). SIGINT/SIGTERM: one last zero setpoint, exit 0.

Vehicle profiles (``companion.mavlink.profiles``, chosen by the link from the first HEARTBEAT, or
``--autopilot`` / ``--vehicle``): "GUIDED" above means the profile's companion-control mode
(ArduPilot Rover GUIDED 15, ArduCopter GUIDED 4, PX4 OFFBOARD). Copters are engaged only once
they have taken off (``--engage``: MAV_CMD_NAV_TAKEOFF to ``--altitude`` right after arming), and
every setpoint carries the altitude-hold vz; PX4 gets hold setpoints streaming while armed and
not commanded (its OFFBOARD proof of life), and OFFBOARD is requested after ``proof_of_life_s``.
Sector sensors (``--sensor proximity|obstacle-distance``, ``companion.mavlink.sectors``): a reading whose
nearest sector has no side is given the side of the filter's mean bearing.

Hot path: between a reading's arrival and its setpoint the cyclic garbage collector does not run;
the collection that is due runs when the loop is idle (``ServiceConfig.manage_gc``,
:class:`companion.mavlink.realtime.HotPathGC`), and the timing statistics are fixed-size histograms
(:class:`companion.telemetry.stats.LogHistogram`). ``companion run`` also asks for real-time
scheduling for this loop (companion.mavlink.realtime).

The state given to ``SessionLog.on_step`` carries ``extra.controller_resets``: the number of times
the controller was started over (after a link loss or an override); replay resets its controller
whenever that count grows.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.core.types import Measurement, Pose
from companion.mavlink import profiles
from companion.mavlink.engagement import ENGAGED_STATES, Engagement, Event, State
from companion.mavlink.follow import ON_COMPLETE, FenceStop, Follow, NotFollowing
from companion.mavlink.link import (
    MSG_ATTITUDE,
    MSG_DISTANCE_SENSOR,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    MSG_LOCAL_POSITION_NED,
    CommandAck,
    CommandRequest,
    CompanionLink,
    DistanceReading,
    LinkConfig,
    MissionMessage,
    ParamMessage,
    StatusText,
    VehicleHeartbeat,
    VehicleRebooted,
)
from companion.mavlink.mission import FenceChanged, MissionLoaded, MissionNote, MissionWatch
from companion.mavlink.params import VehicleParamWatch, mismatches
from companion.mavlink.realtime import HotPathGC
from companion.telemetry.stats import LogHistogram, rss_mb
from protocols import mavlink_contract as mc
from protocols import mission as pm


@dataclass(frozen=True)
class ServiceConfig:
    """Behaviour of the service loop; times in seconds."""

    link: LinkConfig = field(default_factory=LinkConfig)
    engage: bool = False  # request GUIDED and arming (never silently: a flag)
    rate_hz: float = 10.0  # sensor and pose stream rate requested, = 1 / control period
    sensor_timeout_s: float = 0.5  # no fresh valid reading for this long -> sensor_stale
    link_timeout_s: float = 3.0  # no vehicle heartbeat for this long -> link_lost
    pair_wait_s: float = 0.05  # longest wait for the pose of a reading's time_boot_ms
    heartbeat_s: float = 1.0  # our HEARTBEAT period
    engage_retry_s: float = 1.0  # between GUIDED / arming requests while engaging
    interval_retry_s: float = 2.0  # between SET_MESSAGE_INTERVAL retries until acknowledged
    status_s: float = 1.0  # between console status lines (inf: only state changes, as in the demo)
    vehicle: str = "v1"  # name in telemetry and logs
    # copters (companion.mavlink.profiles): take-off / hold altitude above home in m, the altitude-hold
    # gain of the setpoints' vz in 1/s (0: vz 0), land when the service stops
    altitude_m: float = 3.0
    altitude_hold_gain: float = profiles.ALTITUDE_HOLD_GAIN
    land_on_exit: bool = False
    proof_of_life_s: float = 1.5  # PX4: hold setpoints stream this long (vehicle clock) before OFFBOARD (> 1 s)
    lockstep: bool = False  # the vehicle is a lockstep simulator: timeouts count on its clock only
    lockstep_guard_s: float = 30.0  # lockstep: wall s without heartbeat or fresh reading -> the vehicle is gone
    # no automatic cyclic GC while the loop runs: the due collection runs in its idle time, after a
    # setpoint is written (companion.mavlink.realtime.HotPathGC)
    manage_gc: bool = True
    # the operation (companion.mavlink.follow): follow for ``laps`` laps or ``follow_duration_s`` s of
    # the vehicle's clock per engagement (None: no end), then ``on_complete``: hold (zero setpoints,
    # the vehicle holds in place), rtl, land (copters; a rover holds), or continue (the mission goes
    # on at the item after the hand-over; outside a mission: keep following)
    laps: float | None = None
    follow_duration_s: float | None = None
    on_complete: str = "continue"
    mission: bool = True  # watch MISSION_CURRENT and the mission: AUTO's NAV_GUIDED_ENABLE hands over
    handover_only: bool = False  # command only when a mission hands over, never in a GUIDED the pilot chose
    handover_at_loiter: bool = False  # take control (ask for the control mode) at a reached NAV_LOITER_UNLIM
    handback_retry_s: float = 2.0  # between hand-back commands until the vehicle leaves the hand-over
    # the geofence (companion.core.fence): read from the vehicle and held to by the planner
    fence: bool = True
    fence_margin_m: float = 1.0  # m the certified backups stay inside it
    fence_check_s: float = 5.0  # between fence downloads where MISSION_CURRENT has no fence_id (ArduPilot)
    fence_stop_s: float = 2.0  # at rest, held by the fence this long (vehicle clock) -> a fence stop
    statustext: bool = True  # tell the ground station (STATUSTEXT) of every engagement change and event
    # the planner's safe disks shrink by what the measured reading-to-setpoint delay (the running
    # p99 of service_latency_ms, once LATENCY_MIN_SAMPLES are in) lets the vehicle move
    # (Planner.latency_margin); never in lockstep, whose setpoints must not depend on timing
    latency_margin: bool = True
    # the vehicle's limits from its parameters (companion.mavlink.params): read, reported, and
    # checked against the planner's; ``vehicle_limits`` (the [vehicle] section's facts) wins over them
    read_params: bool = True
    # a vehicle much faster than commanded for a second is handed back to its hold mode
    # (companion.mavlink.follow.NotFollowing); the margin in m/s
    following_check: bool = True
    following_margin_mps: float = 0.5
    vehicle_limits: dict[str, float | bool] = field(default_factory=dict)


NOT_FOLLOWING_DISARM_S = 3.0  # vehicle s after a vehicle_not_following hand-back before a rover is disarmed
FORCE_DISARM = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even while moving (ArduPilot, PX4)
LATENCY_MIN_SAMPLES = 20  # setpoints before the measured delay enters the planner's margin
LATENCY_EVERY = 10  # setpoints between updates of it

# lockstep: the longest wait for the pose of a reading's time_boot_ms (a lockstep SITL sends both in one
# flush, so this is a guard: pairing a reading with an older pose would make the run depend on timing)
LOCKSTEP_PAIR_WAIT_S = 10.0


@dataclass
class ServiceStats:
    """Counters and fixed-size timing histograms (companion.telemetry.stats): the same size after
    a minute as after a day."""

    updates: int = 0
    zero_setpoints: int = 0
    setpoints: int = 0
    controller_resets: int = 0
    update_ms: LogHistogram = field(default_factory=LogHistogram)  # controller step wall time
    service_latency_ms: LogHistogram = field(default_factory=LogHistogram)  # reading arrival -> setpoint written
    odometer_m: float = 0.0
    first_setpoint_process_age_s: float | None = None  # process start -> first computed setpoint
    rss_mb_commanding_start: float | None = None  # resident memory at the first controller setpoint
    rss_mb_end: float | None = None  # ... when the service stopped
    pauses: int = 0
    fence_stops: int = 0
    not_following: int = 0
    laps_done: int = 0  # whole laps counted (companion.mavlink.follow.LapCounter), every engagement
    handbacks: int = 0
    statustexts: int = 0
    commands_answered: int = 0  # COMMAND_ACKs sent for commands addressed to us


def bound_omp_spinning() -> None:
    """Let numba's OpenMP workers spin only briefly after a parallel region, then sleep
    (``GOMP_SPINCOUNT=10000`` unless the environment sets ``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT``).

    libgomp's default spins for ~300k iterations after every kernel, keeping a core busy for
    milliseconds after the update, exactly when the service's own Python, the telemetry feeder and
    (in the demo) the SITL need it; sleeping at once (``OMP_WAIT_POLICY=PASSIVE``) frees the core
    but each of the update's six parallel kernels then waits for a sleeping vCPU to wake. A short
    spin covers the gaps between the kernels of one update and sleeps between updates. Measured on
    the 2-core machine (``companion bench``, 5000 particles): update p50 3.85 ms with it, 3.6 ms
    spinning, 3.9-5.1 ms (p99 up to 45 ms) passive; in the lockstep demo it is as fast as passive
    with the same or a shorter latency p99. Only takes effect before the OpenMP runtime starts (the
    first parallel kernel in this process); results do not depend on it."""
    if "OMP_WAIT_POLICY" not in os.environ:
        os.environ.setdefault("GOMP_SPINCOUNT", "10000")


def freeze_start_up_objects() -> None:
    """Move everything allocated so far (imported modules, numba's compiled kernels, Zenoh,
    matplotlib ...: ~130k objects) out of the cyclic garbage collector's sight (``gc.freeze``).
    Without it each full collection during the run scans them all, ~25-85 ms with the GIL held,
    a dozen times per demo lap; after it they take under 1 ms. Call once, when set up."""
    import gc

    gc.collect()
    gc.freeze()


def process_age_s() -> float:
    """Seconds since this process started (Linux /proc; NaN elsewhere). For the start-up figure."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


class CompanionService:
    """The service loop over one transport. Drive it with :meth:`run` (until ``stop`` is set).

    controller : object with ``step(Measurement, Pose) -> StepResult`` and ``reset()``.
    transport : :class:`companion.mavlink.transport.Transport` or anything with ``read(timeout) -> [bytes]``,
        ``write(bytes)``, ``datagram``.
    log : a ``SessionLog`` (or None). truth : callable returning the simulator's truth for the log
        (the demo), or None. on_step : ``f(meas, pose, result, state, truth)`` after every control
        step (truth: what ``truth()`` gave, or None).
    console : ``f(line)`` for status lines and state changes, or None (quiet).
    clock : monotonic seconds (injected).
    """

    def __init__(
        self,
        config: ServiceConfig,
        controller: Any,
        transport: Any,
        *,
        log: Any = None,
        truth: Callable[[], Any] | None = None,
        on_step: Callable[..., None] | None = None,
        console: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        notifier: Any = None,
    ):
        self.config = config
        self.controller = controller
        self.transport = transport
        self.log = log
        self.truth = truth
        self.on_step_cb = on_step
        self.console = console
        self.clock = clock
        self.notifier = notifier  # companion.mavlink.sdnotify.Notifier (systemd), or None
        self.link = CompanionLink(config.link)
        self.engagement = Engagement(config.engage)
        self.stats = ServiceStats()
        self.gc = HotPathGC(config.manage_gc)
        self.stop_event = threading.Event()
        self.sensor = "unknown"  # ok | stale | invalid | no_pose | unknown
        self._pending: DistanceReading | None = None
        self._pending_deadline = 0.0
        # lockstep: the vehicle waits for an answer to every reading it sends armed in the control
        # mode, even while the service is not yet commanding (the fence is still being read, say).
        # Whether such a reading came before or after the last condition was met is only a matter
        # of batching: it is stepped when commanding begins, if no newer reading came meanwhile.
        self._hb_engaged = False  # the last heartbeat: armed in the control mode
        self._pending_engaged = False  # ... when the pending reading arrived
        self._unanswered: tuple[DistanceReading, Any] | None = None
        self._last_fresh_tbm: int | None = None
        self._last_fresh_wall = -math.inf
        self._last_zero_tbm: int | None = None
        self._last_zero_wall = -math.inf
        self._next_heartbeat = -math.inf
        self._next_engage = -math.inf
        self._engage_tries = 0
        self._next_status = -math.inf if math.isfinite(config.status_s) else math.inf
        self._intervals_todo: list[tuple[int, float]] = []
        self._intervals_inflight: list[tuple[int, float]] = []
        self._next_interval = -math.inf
        self._interval_tries = 0
        self._last_statustext = ""
        self._last_setpoint = (0.0, 0.0)
        self._last_pose: Pose | None = None
        self._takeoff_acked = False  # copters: MAV_CMD_NAV_TAKEOFF accepted since the last arming
        self._believed_side: int | None = None  # sector forms: side of the filter's mean bearing
        self._stream_start_tbm: int | None = None  # PX4: vehicle time the proof-of-life stream began
        self._last_stream_tbm: int | None = None
        self._last_stream_wall = -math.inf
        self._t0 = clock()
        self.exit_reason = ""
        # missions, the follow, the fence, the ground station (companion.mavlink.mission, .follow)
        if config.on_complete not in ON_COMPLETE:
            raise ValueError(f"on_complete must be one of {ON_COMPLETE}, got {config.on_complete!r}")
        self.mission = MissionWatch(self.link, fence_check_s=config.fence_check_s)
        self.follow = Follow(config.laps, config.follow_duration_s)
        self.fence_stop = FenceStop(config.fence_stop_s)
        self.vehicle_params = VehicleParamWatch(self.link, config.vehicle_limits)
        v_lim = getattr(self._planner_vehicle(), "v_max", math.inf)
        self.following_watch = NotFollowing(float(v_lim), margin_mps=config.following_margin_mps)
        # vehicle_not_following: since when (vehicle s) it was handed back, its poses since, disarmed?
        self._nf_since: float | None = None
        self._nf_poses: deque[tuple[float, float, float]] = deque(maxlen=64)
        self._nf_disarm_sent = False
        self.fence_zones: Any = None  # companion.core.fence.FenceZones in the map frame, or None
        self.fence_version = 0
        self.fence_state = "reading" if config.fence else "off"
        self._fence_latlon: pm.LatLonZones | None = None  # read, waiting for the local origin
        self._hold_reason = ""  # "complete" | "fence": why HOLDING
        self._handover_seq: int | None = None  # the mission item at which control was handed over
        self._takeover_seq: int | None = None  # --handover-at-loiter: the loiter item taken over at
        self._taking_over = False  # the control mode was asked for at a hand-over item (TAKE_OVER)
        self._reached_seq: int | None = None  # MISSION_ITEM_REACHED's last seq
        self._handback: str = ""  # what the hand-back asked for ("mission #4", "RTL", "LAND", "HOLD")
        self._handback_next = math.inf
        self._handback_tries = 0
        self._hold_alt = config.altitude_m  # copters' altitude hold (the hand-over altitude in a mission)
        self._said: dict[str, float] = {}  # STATUSTEXT text -> when last sent (no repeats within 5 s)
        self._acks: dict[tuple[int, int, int], int] = {}  # (sys, comp, command) -> last result (retransmissions)

    # --- I/O helpers ------------------------------------------------------------------------------

    def _t_log(self) -> float:
        tbm = self.link.vehicle_time_ms
        return (tbm or 0) / 1000.0

    def _write(self, data: bytes) -> None:
        if not data:
            return
        self.transport.write(data)
        if self.log is not None:
            self.log.frame("out", self._t_log(), data)

    def _say(self, text: str) -> None:
        if self.console is not None:
            self.console(f"[{self.config.vehicle} {self.clock() - self._t0:7.1f} s] {text}")

    def request_stop(self, *_: Any) -> None:
        self.stop_event.set()

    # --- the loop ---------------------------------------------------------------------------------

    def run(self, max_wall_s: float | None = None) -> int:
        """Run until :meth:`request_stop` (or ``max_wall_s``); then one last zero setpoint."""
        end = None if max_wall_s is None else self.clock() + max_wall_s
        self.gc.start()
        if self.notifier is not None:
            self.notifier.ready(self.engagement.state.value)  # the loop runs: systemd's Type=notify
        try:
            while not self.stop_event.is_set():
                now = self.clock()
                if end is not None and now >= end:
                    self.exit_reason = "max time"
                    break
                self.poll(max(0.0, self._next_deadline(now) - now))
        finally:
            try:
                self.shutdown()
            finally:
                self.gc.stop()
        return 0

    def _next_deadline(self, now: float) -> float:
        d = min(self._next_heartbeat, self._next_status, now + 0.05)
        if self._pending is not None:
            d = min(d, self._pending_deadline)
        if self.engagement.requesting:
            d = min(d, self._next_engage)
        if self.engagement.holding:
            d = min(d, self._last_zero_wall + 1.0 / self.config.rate_hz)
        return d

    def poll(self, timeout: float) -> None:
        """Read what arrives within ``timeout`` s, handle it, then run the timers once."""
        recv = self.link.receive_datagram if getattr(self.transport, "datagram", True) else self.link.receive_stream
        chunks = self.transport.read(timeout)
        for _ in range(64):
            if not chunks:
                break
            for data in chunks:
                now = self.clock()  # fresh per chunk: a control step may have taken a while
                if self.log is not None:
                    self.log.frame("in", self._t_log(), data)
                for ev in recv(data, now):
                    self._on_event(ev, now)
            self._maybe_use_pending(self.clock())
            # drain what queued up meanwhile before judging timeouts: a slow step of our own must
            # not look like a silent vehicle
            chunks = self.transport.read(0.0)
        self._maybe_use_pending(self.clock())
        self._tick(self.clock())
        if self._pending is None:
            # idle until the next reading: the garbage collection that is due runs here, never
            # during a control step (companion.mavlink.realtime.HotPathGC)
            self.gc.idle()

    # --- events -----------------------------------------------------------------------------------

    def _transition(self, event: Event, now: float) -> None:
        tr = self.engagement.handle(event)
        if tr is None:
            return
        self._say(
            f"{tr.old} -> {tr.new} ({tr.event}); mode {self.link.mode_name}, "
            f"{'armed' if self.link.armed else 'disarmed'}, sensor {self.sensor}"
        )
        if (
            self.config.lockstep
            and self._pending is not None
            and not self._pending_engaged
            and tr.new in ENGAGED_STATES
            and tr.old not in ENGAGED_STATES
        ):
            # lockstep: a reading that came before the vehicle said it is ready is not stepped.
            # Whether it is still pending here depends only on how the frames were batched (a busy
            # machine reads more at once), and stepping it would start a different run.
            self._pending = None
        if tr.reset:
            self.controller.reset()
            self._believed_side = None
            self.stats.controller_resets += 1
            self._say("controller reset (fresh estimator)")
        if tr.new is State.LINK_LOST:
            self._send_zero(self.link.vehicle_time_ms, now)  # in case the link is only half dead
        if tr.old is State.LINK_LOST:
            self._request_streams(now)  # the vehicle may have rebooted: ask again
        if tr.new is State.ENGAGING:
            self._next_engage = now
        if tr.new in (State.SENSOR_STALE, State.PAUSED, State.HOLDING, State.HANDING_BACK):
            self._last_zero_wall = -math.inf
            self.follow.interrupt()
        if tr.new is State.COMMANDING and tr.old not in (State.SENSOR_STALE, State.PAUSED, State.HOLDING):
            self._start_follow()
        unanswered, self._unanswered = self._unanswered, None
        last = self.link.last_reading
        if (
            tr.new is State.COMMANDING
            and unanswered is not None
            and self._pending is None
            and last is not None
            and unanswered[0].time_boot_ms == last.time_boot_ms
        ):
            self._step(unanswered[0], unanswered[1], now)  # the reading the vehicle waits on
        if tr.new is not State.HOLDING:
            self._hold_reason = "" if tr.new is not State.PAUSED else self._hold_reason
        if tr.event is Event.TAKE_OVER:
            self._taking_over = True
        elif tr.new in (State.COMPLETED, State.OVERRIDE, State.WAITING_FOR_PILOT):
            self._taking_over = False
        self._announce_transition(tr)
        self._emit_status(now)

    def _on_event(self, ev: Any, now: float) -> None:
        if isinstance(ev, VehicleHeartbeat):
            if self.link.counters.heartbeats == 1:
                self._say(
                    f"vehicle {self.config.link.target_system}/{self.config.link.target_component}: "
                    f"mode {ev.mode_name}, {'armed' if ev.armed else 'disarmed'}"
                )
                prof = self.link.profile
                if prof is not None:
                    self._say(f"vehicle profile {prof.key} (companion control in {prof.control_mode_name})")
                self._request_streams(now)
                if self.config.mission or self.config.fence:
                    self._write(self.mission.start(now))
                if self.config.read_params and prof is not None:
                    self._write(self.vehicle_params.start("px4" if prof.px4 else "ardupilot", prof.multicopter, now))
            if not ev.armed:
                self._takeoff_acked = False
            self._hb_engaged = bool(ev.armed and ev.guided)
            self._transition(Event.VEHICLE_READY if self._vehicle_ready(ev) else Event.VEHICLE_NOT_READY, now)
        elif isinstance(ev, DistanceReading):
            if self._pending is not None:
                self._use_reading(self._pending, now)
            self._pending = ev
            self._pending_engaged = self._hb_engaged
            self._pending_deadline = now + self.config.pair_wait_s
        elif isinstance(ev, CommandAck):
            self._on_ack(ev, now)
        elif isinstance(ev, MissionMessage):
            self._on_mission_message(ev.msg, now)
        elif isinstance(ev, ParamMessage):
            self._write(self.vehicle_params.on_message(ev.msg, now))
        elif isinstance(ev, CommandRequest):
            self._on_command(ev, now)
        elif isinstance(ev, StatusText):
            self._last_statustext = ev.text
            if ev.severity <= mavlink2.MAV_SEVERITY_WARNING:
                self._say(f"vehicle says: {ev.text}")
        elif isinstance(ev, VehicleRebooted):
            self._say("vehicle clock went back: vehicle rebooted")
            self._pending = None
            self._last_fresh_tbm = None
            self.controller.reset()
            self._believed_side = None
            self.stats.controller_resets += 1
            self._request_streams(now)

    def _vehicle_ready(self, hb: VehicleHeartbeat) -> bool:
        """Armed in the profile's control mode; a copter not yet engaged must also have reached its
        altitude (taken off). Once engaged, only the mode and arming matter (an altitude dip is
        not an override)."""
        if not hb.armed:
            return False
        handover = self._at_handover(hb)
        # --handover-only: GUIDED / OFFBOARD counts only when the service took it at a hand-over item
        guided = hb.guided and (not self.config.handover_only or self._taking_over)
        if not (guided or handover):
            return False
        if self.config.fence and self.fence_state in ("reading", "error"):
            return False  # not before the fence is known (or known to be unavailable)
        prof = self.link.profile
        if prof is None or not prof.multicopter or self.engagement.state in ENGAGED_STATES:
            return True
        if handover:  # handed over in the air by the mission, at the mission's altitude
            alt = self.link.altitude_m
            return self.link.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR or (alt is not None and alt >= 0.5)
        if self.engagement.state in (State.OVERRIDE, State.LINK_LOST):  # handed back in the air
            alt = self.link.altitude_m
            return self.link.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR or (
                alt is not None and alt >= 0.5 * self.config.altitude_m
            )
        return prof.takeoff_done(hb.mode, self.link.altitude_m, self.link.climb_mps, self.config.altitude_m)

    def _vz(self) -> float:
        """vz of every setpoint: a copter's altitude hold (NED, down positive); 0 for rovers."""
        prof = self.link.profile
        if prof is None or not prof.multicopter:
            return 0.0
        return profiles.altitude_hold_vz(self.link.altitude_m, self._hold_alt, self.config.altitude_hold_gain)

    def _airborne(self) -> bool:
        """A copter at its take-off altitude (rovers: True); for the engagement sequence."""
        hb, prof = self.link.heartbeat, self.link.profile
        if prof is None or hb is None or not prof.multicopter:
            return True
        return prof.takeoff_done(hb.mode, self.link.altitude_m, self.link.climb_mps, self.config.altitude_m)

    def _on_ack(self, ack: CommandAck, now: float) -> None:
        name = mavlink2.enums["MAV_RESULT"].get(ack.result)
        result = name.name.replace("MAV_RESULT_", "") if name is not None else str(ack.result)
        if self.engagement.state is State.HANDING_BACK and ack.command in (
            mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT,
            mavlink2.MAV_CMD_DO_SET_MODE,
            mavlink2.MAV_CMD_NAV_LAND,
        ):
            if not ack.accepted and ack.result != mavlink2.MAV_RESULT_IN_PROGRESS:
                prof = self.link.profile
                why = f" ({self._last_statustext})" if self._last_statustext else ""
                self._say(f"hand-back ({self._handback}) refused: {result}{why}")
                if prof is not None and self._handback != "HOLD":
                    # the vehicle would not take the mission back (at its end?): hold instead
                    self._announce(mavlink2.MAV_SEVERITY_WARNING, f"{self._handback} refused: holding")
                    self._handback = "HOLD"
                    self._write(self.link.set_profile_mode(prof.hold_mode))
                    self._handback_next = now + self.config.handback_retry_s
            return
        if ack.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL and self._intervals_inflight:
            msgid, us = self._intervals_inflight.pop(0)
            if not ack.accepted:
                self._say(f"vehicle refused SET_MESSAGE_INTERVAL for message {msgid}: {result}")
            if not self._intervals_inflight and not self._intervals_todo:
                self._say("stream rates set")
        elif ack.command == mavlink2.MAV_CMD_DO_SET_MODE and self.engagement.requesting:
            prof = self.link.profile
            if ack.accepted:
                if not self.link.armed and not (prof is not None and prof.px4):
                    self._write(self.link.arm(True))
            else:
                name = prof.control_mode_name if prof is not None else "GUIDED"
                why = f" ({self._last_statustext})" if self._last_statustext else ""
                self._say(f"{name} refused: {result}{why}")
        elif ack.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and self.engagement.requesting:
            if not ack.accepted:
                why = f" ({self._last_statustext})" if self._last_statustext else ""
                self._say(f"arming refused: {result}{why}; retrying")
            elif self.link.profile is not None and self.link.profile.multicopter and not self._takeoff_acked:
                # take off right away: a copter left on the ground disarms after DISARM_DELAY
                self._write(self.link.takeoff(self.config.altitude_m))
        elif ack.command == mavlink2.MAV_CMD_NAV_TAKEOFF and self.engagement.requesting:
            if ack.accepted:
                if not self._takeoff_acked:
                    self._say(f"take-off to {self.config.altitude_m:g} m accepted")
                self._takeoff_acked = True
            else:
                why = f" ({self._last_statustext})" if self._last_statustext else ""
                self._say(f"take-off refused: {result}{why}; retrying")

    # --- the ground station: STATUSTEXT out, commands in ------------------------------------------

    def _announce(self, severity: int, text: str, now: float | None = None) -> None:
        """Tell the ground station (STATUSTEXT, "Companion: <text>", cut to 50 bytes), the console
        and the log (foxglove.Log). The same text is not repeated within 5 s (a flapping sensor)."""
        self._say(text)
        line = f"Companion: {text}"
        if self.log is not None:
            try:
                from companion.telemetry.messages import log_message

                level = 4 if severity <= mavlink2.MAV_SEVERITY_ERROR else (3 if severity <= 4 else 2)
                t_ns = int(round(self._t_log() * 1e9))
                self.log.hub.emit("log", t_ns, log_message(t_ns, level, line))
            except Exception:
                pass
        if not self.config.statustext or not self.link.vehicle_seen:
            return
        t = self.clock() if now is None else now
        if t - self._said.get(line, -math.inf) < 5.0:
            return
        self._said[line] = t
        if len(self._said) > 64:
            self._said = {k: v for k, v in self._said.items() if t - v < 5.0}
        self._write(self.link.statustext(severity, line))
        self.stats.statustexts += 1

    def _announce_transition(self, tr: Any) -> None:
        S, sev = State, mavlink2
        new, old = tr.new, tr.old
        where = f" (mission #{self._handover_seq})" if self._handover_seq is not None else ""
        if new is S.COMMANDING:
            if old is S.SENSOR_STALE:
                self._announce(sev.MAV_SEVERITY_INFO, "sensor back: following")
            elif old is S.PAUSED:
                self._announce(sev.MAV_SEVERITY_NOTICE, "continuing")
            elif old is S.HOLDING:
                self._announce(sev.MAV_SEVERITY_NOTICE, "resuming the follow")
            else:
                self._announce(sev.MAV_SEVERITY_NOTICE, f"following the boundary{where}")
        elif new is S.SENSOR_STALE:
            self._announce(sev.MAV_SEVERITY_WARNING, "sensor stale: holding")
        elif new is S.OVERRIDE:
            self._announce(sev.MAV_SEVERITY_WARNING, f"override: mode {self.link.mode_name}, stopped")
        elif new is S.LINK_LOST:
            self._announce(sev.MAV_SEVERITY_CRITICAL, "link lost: stopped commanding")
        elif new is S.PAUSED:
            self._announce(sev.MAV_SEVERITY_NOTICE, "paused: holding in place")
        elif new is S.HOLDING:
            if self._hold_reason == "fence":
                self._announce(sev.MAV_SEVERITY_WARNING, "holding at the fence")
            else:
                self._announce(sev.MAV_SEVERITY_NOTICE, "done: holding in place")
        elif new is S.HANDING_BACK:
            self._announce(sev.MAV_SEVERITY_NOTICE, f"handing back: {self._handback}")
        elif new is S.COMPLETED:
            self._announce(sev.MAV_SEVERITY_INFO, f"control handed back ({self.link.mode_name})")
        elif new is S.ENGAGING and tr.event is Event.TAKE_OVER:
            self._announce(sev.MAV_SEVERITY_NOTICE, f"taking control at mission #{self._takeover_seq}")

    def _on_command(self, ev: CommandRequest, now: float) -> None:
        """Every COMMAND_LONG / COMMAND_INT addressed to us gets a COMMAND_ACK (MAV_RESULT_UNSUPPORTED
        for those we do not handle); one broadcast to every component only when we handle it."""
        C = mavlink2
        key = (ev.src_system, ev.src_component, ev.command)
        if ev.confirmation > 0 and key in self._acks:
            result = self._acks[key]  # a retransmission of a command just handled: the same answer
        elif ev.command == C.MAV_CMD_DO_PAUSE_CONTINUE:
            result = self._pause_continue(ev.params[0], ev, now)
        elif ev.broadcast:
            return  # meant for the autopilot too: not ours to refuse
        else:
            result = C.MAV_RESULT_UNSUPPORTED
        self._acks[key] = result
        if len(self._acks) > 64:
            self._acks.pop(next(iter(self._acks)))
        self._write(self.link.command_ack(ev.command, result, ev.src_system, ev.src_component))
        self.stats.commands_answered += 1

    def _pause_continue(self, param1: float, ev: CommandRequest, now: float) -> int:
        """MAV_CMD_DO_PAUSE_CONTINUE: param1 0 pauses (zero setpoints: the vehicle stops and holds
        in place), 1 continues; as ArduPilot answers it (DENIED for another value, FAILED when
        there is nothing to pause or continue)."""
        C, S, st = mavlink2, State, self.engagement.state
        p = int(param1) if math.isfinite(param1) else -1
        who = f"{ev.src_system}/{ev.src_component}"
        if p == 0:
            if st is S.PAUSED:
                return C.MAV_RESULT_ACCEPTED
            if st in (S.COMMANDING, S.SENSOR_STALE, S.HOLDING):
                pose = self._last_pose
                at = f" at ({pose.x:.2f}, {pose.y:.2f}) m, {pose.v:.2f} m/s" if pose is not None else ""
                self._say(f"pause from {who}{at}")
                self.stats.pauses += 1
                self._transition(Event.PAUSE, now)
                return C.MAV_RESULT_ACCEPTED
            self._announce(C.MAV_SEVERITY_INFO, "not in control: nothing to pause", now)
            return C.MAV_RESULT_FAILED
        if p == 1:
            if st in (S.COMMANDING, S.SENSOR_STALE):
                return C.MAV_RESULT_ACCEPTED
            if st in (S.PAUSED, S.HOLDING):
                self._say(f"continue from {who}")
                self._transition(Event.CONTINUE, now)
                return C.MAV_RESULT_ACCEPTED
            self._announce(C.MAV_SEVERITY_INFO, "not in control: nothing to continue", now)
            return C.MAV_RESULT_FAILED
        return C.MAV_RESULT_DENIED

    # --- missions and the fence --------------------------------------------------------------------

    def _at_handover(self, hb: VehicleHeartbeat) -> bool:
        """Inside a mission at an item that hands control to the companion: ArduPilot's AUTO at a
        NAV_GUIDED_ENABLE (param1 > 0)."""
        prof = self.link.profile
        if not self.config.mission or prof is None or prof.px4 or not prof.in_mission_mode(hb.mode):
            return False
        item = self.mission.current_item
        return item is not None and item.hands_over

    def _on_mission_message(self, msg: Any, now: float) -> None:
        t = msg.get_type()
        if t == "MISSION_ITEM_REACHED":
            self._reached_seq = int(msg.seq)
        elif t == "MISSION_CURRENT" and self.mission.current is not None:
            old = self.mission.current.seq
            if int(msg.seq) != old:
                self._reached_seq = None if self._reached_seq != int(msg.seq) else self._reached_seq
        self._write(self.mission.on_message(msg, now))
        self._mission_notes(now)
        if t in ("MISSION_CURRENT", "MISSION_ITEM_REACHED"):
            self._readiness(now)

    def _readiness(self, now: float) -> None:
        """Re-derive VEHICLE_READY / NOT_READY between heartbeats (the mission moved on), and the
        take-over at a loiter item."""
        hb = self.link.heartbeat
        if hb is None or self.engagement.state in (State.LINK_LOST, State.WAITING_FOR_VEHICLE, State.STOPPED):
            return  # only a fresh heartbeat says the link is back
        self._transition(Event.VEHICLE_READY if self._vehicle_ready(hb) else Event.VEHICLE_NOT_READY, now)
        self._maybe_take_over(hb, now)

    def _maybe_take_over(self, hb: VehicleHeartbeat, now: float) -> None:
        """--handover-at-loiter: at a reached NAV_LOITER_UNLIM of the mission, ask for the control mode."""
        prof = self.link.profile
        if not (self.config.handover_at_loiter and self.config.mission) or prof is None or not hb.armed:
            return
        if self.engagement.state not in (State.WAITING_FOR_PILOT, State.COMPLETED):
            return
        cur, item = self.mission.current, self.mission.current_item
        if cur is None or item is None or item.command != pm.NAV_LOITER_UNLIM or not prof.in_mission_mode(hb.mode):
            return
        if self._reached_seq != cur.seq or self._takeover_seq == cur.seq:
            return  # not there yet, or taken over at this item already
        self._takeover_seq = cur.seq
        self._transition(Event.TAKE_OVER, now)

    def _mission_notes(self, now: float) -> None:
        for note in self.mission.take_notes():
            if isinstance(note, MissionLoaded):
                n = max(len(note.items) - 1, 0)
                self._say(f"mission read: {n} item{'s' if n != 1 else ''}")
                self._readiness(now)
            elif isinstance(note, FenceChanged):
                self._fence_latlon = note.zones
                if note.error:
                    self.fence_state = "error"
                    self._fence_latlon = None
                    self._announce(mavlink2.MAV_SEVERITY_ERROR, "fence unreadable: not engaging", now)
                    self._say(f"fence: {note.error}")
                self._apply_fence(now)
            elif isinstance(note, MissionNote):
                self._say(note.text)
                if note.text.startswith("fence") and self.fence_state == "reading":
                    self.fence_state = "unavailable"
                    self._announce(mavlink2.MAV_SEVERITY_WARNING, "fence not readable: none held", now)
                    self._readiness(now)

    def _apply_fence(self, now: float) -> None:
        """The fence read, in the map frame once the local origin is known, to the controller."""
        z = self._fence_latlon
        if z is None:
            return
        if not z.empty and self.mission.origin is None:
            return  # waiting for GPS_GLOBAL_ORIGIN (asked for by the mission watch)
        from companion.core.fence import FenceError, FenceZones

        try:
            zones = None
            if not z.empty:
                assert self.mission.origin is not None
                polys, circs = z.to_map(*self.mission.origin)
                zones = FenceZones.from_shapes(polys, circs)
        except FenceError as exc:
            self.fence_state = "error"
            self._fence_latlon = None
            self._announce(mavlink2.MAV_SEVERITY_ERROR, "fence unusable: not engaging", now)
            self._say(f"fence: {exc}")
            return
        self._fence_latlon = None
        set_fence = getattr(self.controller, "set_fence", None)
        if set_fence is None and zones is not None:
            self._announce(mavlink2.MAV_SEVERITY_WARNING, "this controller ignores the fence", now)
        elif set_fence is not None:
            set_fence(zones, self.config.fence_margin_m)  # between steps: the next plan holds to it
        self.fence_zones = zones
        self.fence_version += 1
        self.fence_state = "loaded" if zones is not None else "none"
        self.fence_stop.reset()
        if self.log is not None:
            try:
                from companion.telemetry.messages import fence_messages

                t_ns = int(round(self._t_log() * 1e9))
                for topic, msg in fence_messages(t_ns, zones, self.config.fence_margin_m, self.fence_version):
                    self.log.hub.emit(topic, t_ns, msg)
            except Exception:
                pass
        self._announce(mavlink2.MAV_SEVERITY_INFO, f"fence: {z.describe()}" if zones is not None else "no fence", now)
        self._transition(Event.FENCE_CHANGED, now)
        self._readiness(now)

    def _start_follow(self) -> None:
        """A new engagement: where it was handed over, the altitude to hold, the follow's count."""
        hb = self.link.heartbeat
        cur = self.mission.current
        if hb is not None and self._at_handover(hb) and cur is not None:
            self._handover_seq = cur.seq
        elif self._takeover_seq is not None and self.engagement.state is State.COMMANDING:
            self._handover_seq = self._takeover_seq
        else:
            self._handover_seq = None
        prof = self.link.profile
        if self._handover_seq is not None and prof is not None and prof.multicopter and self.link.altitude_m:
            self._hold_alt = float(self.link.altitude_m)  # the mission's altitude, not --altitude
        else:
            self._hold_alt = self.config.altitude_m
        self.follow.start()
        self.fence_stop.reset()
        self.following_watch.reset()
        self._nf_since = None

    def _after_step(self, meas: Measurement, pose: Any, result: Any, now: float) -> None:
        """A control step's bookkeeping: laps, completion, the stop at the fence."""
        if self.engagement.state is not State.COMMANDING:
            return
        if self.config.following_check and self.following_watch.step(
            meas.t, pose.x, pose.y, pose.theta, *self._last_setpoint
        ):
            self._not_following(now)
            return
        rep = self.follow.step(meas.t, pose.theta)
        if rep.lap_done:
            self.stats.laps_done += 1
            target = self.follow.laps_target
            of = f" of {target:g}" if target is not None else ""
            self._announce(mavlink2.MAV_SEVERITY_INFO, f"lap {rep.lap_done}{of} done", now)
        plan = getattr(result, "plan", None)
        limited = bool(getattr(plan, "fence_limited", False)) if plan is not None else False
        if self.fence_zones is not None and self.fence_stop.step(meas.t, pose.v, limited):
            self.stats.fence_stops += 1
            self._announce(mavlink2.MAV_SEVERITY_WARNING, "fence stop: the boundary leaves the fence", now)
            self._finish("fence", now)
        elif rep.complete:
            self._announce(mavlink2.MAV_SEVERITY_NOTICE, f"follow complete: {rep.complete}", now)
            self._finish("complete", now)

    def _not_following(self, now: float) -> None:
        """vehicle_not_following: the vehicle does not do what it is commanded. Stop commanding and
        hand it back to its hold mode (Rover HOLD, Copter LOITER, PX4 AUTO.LOITER), said at CRITICAL;
        a rover still moving 3 s later is disarmed (never a copter: not in the air)."""
        rw = self.following_watch
        if rw.what == "turn":
            got, cmd, unit = rw.turn_rate, rw.commanded_turn, "rad/s"
        else:
            got, cmd, unit = rw.speed, rw.commanded, "m/s"
        self._say(
            f"vehicle not following: {'turning' if rw.what == 'turn' else 'moving'} at {got:.2f} {unit} over "
            f"{rw.hold_s:g} s against at most {cmd:.2f} {unit} commanded (motor outputs, the autopilot's "
            "tuning?): handing back to the hold mode"
        )
        self._announce(mavlink2.MAV_SEVERITY_CRITICAL, f"vehicle_not_following {got:.1f} vs {cmd:.1f} {unit}", now)
        pose = self._last_pose
        self._nf_since = pose.t if pose is not None else 0.0
        self._nf_poses.clear()
        self._nf_disarm_sent = False
        self.stats.not_following += 1  # after the failsafe state it counts (a reader of both sees them agree)
        self._handback = "HOLD (vehicle not following)"
        self.stats.handbacks += 1
        self._handback_tries = 0
        self._transition(Event.HAND_BACK, now)
        self._send_handback(now)

    def _watch_not_following(self, pose: Pose, now: float) -> None:
        """After a vehicle_not_following hand-back: a rover still faster than the following margin over
        the last second, 3 s after it, is disarmed (forced, as it is moving); said at CRITICAL."""
        prof = self.link.profile
        self._nf_poses.append((pose.t, pose.x, pose.y))
        if self._nf_disarm_sent or prof is None or prof.multicopter or not self.link.armed:
            return
        assert self._nf_since is not None
        if pose.t - self._nf_since < NOT_FOLLOWING_DISARM_S:
            return
        old = next((p for p in reversed(self._nf_poses) if p[0] <= pose.t - 1.0), None)
        if old is None:
            return
        speed = math.hypot(pose.x - old[1], pose.y - old[2]) / max(pose.t - old[0], 1e-6)
        if speed > self.config.following_margin_mps:
            self._nf_disarm_sent = True
            self._announce(mavlink2.MAV_SEVERITY_CRITICAL, f"still moving {speed:.1f} m/s in hold: disarming", now)
            self._write(self.link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM))

    def _finish(self, why: str, now: float) -> None:
        """The follow is over (``why``: "complete" or "fence"): --on-complete decides what next."""
        what = self.config.on_complete
        prof = self.link.profile
        if what == "continue" and self._handover_seq is None:
            if why == "complete":
                return  # no mission to go on with: keep following (the laps are reported)
            what = "hold"  # stopped at the fence outside a mission: hold there
        if what == "hold" or prof is None:
            self._hold_reason = why
            self._transition(Event.HOLD, now)
            return
        if what == "continue":
            nxt = self._handover_seq + 1 if self._handover_seq is not None else None
            if nxt is None or self.mission.item(nxt) is None:
                self._handback = "HOLD (the mission ends here)"
            else:
                self._handback = f"mission #{nxt}"
        elif what == "rtl":
            self._handback = "RTL"
        else:
            self._handback = "LAND" if prof.multicopter else "HOLD (a rover does not land)"
        self.stats.handbacks += 1
        self._handback_tries = 0
        self._transition(Event.HAND_BACK, now)
        self._send_handback(now)

    def _send_handback(self, now: float, retry: bool = False) -> None:
        prof = self.link.profile
        if prof is None:
            return
        if retry:
            if self._handback_tries >= 5:
                self._announce(mavlink2.MAV_SEVERITY_WARNING, "hand-back not confirmed", now)
                self._handback_next = math.inf
                return
        self._handback_tries += 1
        hb = self.link.heartbeat
        what = self._handback
        if what.startswith("mission #"):
            nxt = int(what.split("#", 1)[1])
            out = self.link.set_mission_current(nxt)
            if hb is not None and not prof.in_mission_mode(hb.mode):
                out += self.link.set_profile_mode(prof.mission_mode)  # PX4: back from OFFBOARD to AUTO.MISSION
            self._write(out)
        elif what == "RTL":
            self._write(self.link.set_profile_mode(prof.rtl_mode))
        elif what == "LAND":
            self._write(self.link.land())
        else:
            self._write(self.link.set_profile_mode(prof.hold_mode))
        self._handback_next = now + self.config.handback_retry_s

    def mission_state(self) -> dict[str, Any]:
        cur = self.mission.current
        item = self.mission.current_item
        return {
            "seq": cur.seq if cur is not None else None,
            "total": cur.total if cur is not None else None,
            "item": item.command if item is not None else None,
            "handover": self._handover_seq is not None and self.engagement.in_control,
            "handover_seq": self._handover_seq,
            "on_complete": self.config.on_complete,
            **self.follow.as_dict(),
        }

    def fence_status(self) -> dict[str, Any]:
        pose = self._last_pose
        clr = None
        if self.fence_zones is not None and pose is not None:
            c = self.fence_zones.clearance(pose.x, pose.y)
            clr = float(c) if math.isfinite(c) else None
        z = self.fence_zones
        return {
            "state": self.fence_state,
            "zones": 0 if z is None else z.n_polygons + z.n_circles,
            "version": self.fence_version,
            "margin_m": self.config.fence_margin_m,
            "clearance_m": clr,
            "limited": self.fence_stop.limited,
            "stopped": self.engagement.state is State.HOLDING and self._hold_reason == "fence",
        }

    # --- streams and engagement ------------------------------------------------------------------

    def _request_streams(self, now: float) -> None:
        us = 1e6 / self.config.rate_hz
        rng_msg = (
            mavlink2.MAVLINK_MSG_ID_OBSTACLE_DISTANCE
            if self.config.link.sensor_form == "obstacle-distance"
            else MSG_DISTANCE_SENSOR
        )
        self._intervals_todo = [(rng_msg, us), (MSG_LOCAL_POSITION_NED, us), (MSG_ATTITUDE, us), (MSG_HEARTBEAT, 1e6)]
        if self.link.profile is not None and self.link.profile.multicopter:
            self._intervals_todo.append((MSG_EXTENDED_SYS_STATE, 1e6))  # landed state
        if self.config.mission or self.config.fence:
            # the current mission item (hand-overs), 2 Hz; ArduPilot also volunteers it on changes
            self._intervals_todo.append((mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT, 5e5))
        self._intervals_inflight = []
        self._interval_tries = 0
        self._next_interval = now

    def _tick_intervals(self, now: float) -> None:
        if now < self._next_interval:
            return
        if self._intervals_inflight:  # unanswered: send them again, a few times
            if self._interval_tries >= 5:
                self._say("no answer to SET_MESSAGE_INTERVAL; using the vehicle's stream rates")
                self._intervals_inflight = []
                return
            self._intervals_todo = self._intervals_inflight + self._intervals_todo
            self._intervals_inflight = []
        if not self._intervals_todo:
            return
        self._interval_tries += 1
        for msgid, us in self._intervals_todo:
            self._write(self.link.set_message_interval(msgid, us))
        self._intervals_inflight, self._intervals_todo = self._intervals_todo, []
        self._next_interval = now + self.config.interval_retry_s

    def _tick_engage(self, now: float) -> None:
        if now < self._next_engage:
            return
        hb = self.link.heartbeat
        if hb is None:
            return
        retry = self._engage_tries > 0
        self._engage_tries += 1
        prof = self.link.profile
        if prof is not None and prof.px4:
            # PX4: arm (in its hold mode), take off (copters), stream setpoints, then OFFBOARD
            if not hb.armed:
                self._write(self.link.arm(True, retry=retry))
            elif prof.multicopter and not self._airborne():
                if hb.mode != mc.PX4_MODE_TAKEOFF and not self._takeoff_acked:
                    self._write(self.link.takeoff(self.config.altitude_m, retry=retry))
            elif not hb.guided and self._proof_of_life_s() >= self.config.proof_of_life_s:
                self._write(self.link.set_control_mode(retry=retry))
        elif not hb.guided:
            self._write(self.link.set_control_mode(retry=retry))
        elif not hb.armed:
            self._write(self.link.arm(True, retry=retry))
        elif prof is not None and prof.multicopter and not self._takeoff_acked and not self._airborne():
            self._write(self.link.takeoff(self.config.altitude_m, retry=retry))
        self._next_engage = now + self.config.engage_retry_s

    # --- PX4 proof of life --------------------------------------------------------------------------

    def _proof_of_life_s(self) -> float:
        """How long (vehicle clock, s) the hold-setpoint stream has been running; 0 if not."""
        if self._stream_start_tbm is None or self.link.vehicle_time_ms is None:
            return 0.0
        return (self.link.vehicle_time_ms - self._stream_start_tbm) / 1000.0

    def _tick_stream(self, now: float) -> None:
        """PX4 takes OFFBOARD only with setpoints already streaming (> 2 Hz for > 1 s): while armed,
        airborne (copters) and not commanding, stream hold setpoints (zero speed and yaw rate,
        altitude hold), one per new vehicle time or control period. PX4 ignores them outside
        OFFBOARD; they let ``--engage`` (or the pilot) switch to it."""
        prof, hb = self.link.profile, self.link.heartbeat
        streaming = (
            prof is not None
            and prof.needs_proof_of_life
            and hb is not None
            and hb.armed
            and self.engagement.state in (State.WAITING_FOR_PILOT, State.ENGAGING, State.OVERRIDE, State.COMPLETED)
            and self._airborne()
        )
        if not streaming:
            self._stream_start_tbm = None
            return
        tbm = self.link.vehicle_time_ms
        if tbm is None or self._pending is not None:
            # a reading waits for its pose: it is answered by _use_reading (a hold or, if it brings
            # the engagement, the first controller setpoint), never by a hold sent first, so
            # lockstep runs stay deterministic
            return
        if self._stream_start_tbm is None:
            self._stream_start_tbm = tbm
        if self.engagement.requesting and self._proof_of_life_s() >= self.config.proof_of_life_s > (
            ((self._last_stream_tbm or tbm) - self._stream_start_tbm) / 1000.0
        ):
            self._next_engage = now  # the stream just became long enough: ask for OFFBOARD now
        new_time = self._last_stream_tbm is None or tbm > self._last_stream_tbm
        if new_time or now - self._last_stream_wall >= 1.0 / self.config.rate_hz:
            self._write(self.link.setpoint(tbm, 0.0, 0.0, vz=self._vz()))
            self._last_stream_tbm = tbm
            self._last_stream_wall = now

    # --- readings ---------------------------------------------------------------------------------

    def _maybe_use_pending(self, now: float) -> None:
        r = self._pending
        if r is None:
            return
        if self.link.pose_complete(r.time_boot_ms) or now >= self._pending_deadline:
            self._pending = None
            self._use_reading(r, now)

    def _use_reading(self, r: DistanceReading, now: float) -> None:
        if self.stop_event.is_set():
            # asked to stop (Ctrl-C, the demo's lap count): no further step, whatever else this poll
            # still reads, so where a run ends does not depend on how its frames were batched
            return
        engaged_when_sent = self._pending_engaged
        self._unanswered = None
        pose = self.link.pose_at(r.time_boot_ms)
        if not r.valid:
            self.sensor = "invalid"
        elif pose is None or (r.time_boot_ms - pose.t * 1000.0) > self.config.sensor_timeout_s * 1000.0:
            self.sensor = "no_pose"
        else:
            self.sensor = "ok"
        hb, prof = self.link.heartbeat, self.link.profile
        if (
            hb is not None
            and prof is not None
            and prof.multicopter
            and self.engagement.state in (State.WAITING_FOR_PILOT, State.ENGAGING)
            and self._vehicle_ready(hb)
        ):
            # a copter reaches its altitude between heartbeats: engage on the pose that shows it
            self._transition(Event.VEHICLE_READY, now)
        if self.sensor == "ok":
            self._last_fresh_tbm = r.time_boot_ms
            self._last_fresh_wall = now
            self._transition(Event.SENSOR_FRESH, now)
        elif self.engagement.state in ENGAGED_STATES:
            self._transition(Event.SENSOR_STALE, now)
        if self.engagement.commanding:
            self._step(r, pose, now)
        elif self.engagement.holding:
            self._send_zero(r.time_boot_ms, now)
        else:
            self._tick_stream(now)  # PX4's proof-of-life stream answers this reading
            if (
                self.config.lockstep
                and engaged_when_sent
                and self.sensor == "ok"
                and self._last_stream_tbm != r.time_boot_ms
            ):
                self._unanswered = (r, pose)
        if pose is not None:
            if self._last_pose is not None:
                self.stats.odometer_m += math.hypot(pose.x - self._last_pose.x, pose.y - self._last_pose.y)
            self._last_pose = pose
            if self._nf_since is not None:
                self._watch_not_following(pose, now)

    def _state(self) -> dict[str, Any]:
        e = self.engagement
        fence_stop = e.state is State.HOLDING and self._hold_reason == "fence"
        failsafe = "fence_stop" if fence_stop else e.failsafe
        if self._nf_since is not None:
            failsafe = "vehicle_not_following"
        return {
            "mode": self.link.mode_name,
            "armed": self.link.armed,
            "commanding": e.state in ENGAGED_STATES,
            "link": "lost" if e.state is State.LINK_LOST else ("ok" if self.link.vehicle_seen else "unknown"),
            "sensor": {"no_pose": "stale"}.get(self.sensor, self.sensor),
            "failsafe": failsafe,
            "mission": self.mission_state(),
            "fence": self.fence_status(),
            "paused": e.state is State.PAUSED,
            "extra": {
                "state": e.state.value,
                "controller_resets": self.stats.controller_resets,
                "logging": self.logging_status(),
                "log_dropped": self.log_dropped(),
            },
        }

    def logging_status(self) -> str:
        """ "off" (no log), "ok", "dropping: <n> items dropped" (a live run's telemetry queue was
        full) or "stopped: <reason>" (disk full, unwritable: companion/DESIGN.md §9)."""
        if self.log is None:
            return "off"
        failed = getattr(self.log, "failed", None)
        if failed:
            return f"stopped: {failed}"
        dropped = self.log_dropped()
        return f"dropping: {dropped} items dropped" if dropped else "ok"

    def log_dropped(self) -> int:
        """Items of telemetry that will not be in the recording (0 without a log)."""
        return int(getattr(self.log, "dropped", 0) or 0) if self.log is not None else 0

    def _step(self, r: DistanceReading, pose: Any, now: float) -> None:
        side = r.side
        if not r.side_known and self._believed_side is not None:
            # a sector straddling the heading or the tail says nothing about the side: give the
            # filter the side it already believes (sign of its mean bearing), so the reading
            # constrains the range only (companion.mavlink.sectors)
            side = self._believed_side
        meas = Measurement(r.time_boot_ms / 1000.0, r.d, side, True)
        truth = self.truth() if self.truth is not None else None
        self.gc.step_begin()
        try:
            self._compute_and_send(r, meas, pose, truth)
        finally:
            self.gc.step_end()

    def _compute_and_send(self, r: DistanceReading, meas: Measurement, pose: Any, truth: Any) -> None:
        """The hot path: the control step and its setpoint, then the log and the step callback."""
        result = self.controller.step(meas, pose)
        est = getattr(result, "estimate", None)
        alpha = getattr(est, "alpha_mean", math.nan) if est is not None else math.nan
        if math.isfinite(alpha) and abs(math.sin(alpha)) > 1e-3:
            self._believed_side = -1 if math.sin(alpha) > 0 else +1  # bearing CCW positive: left is -1
        sp = result.setpoint
        v, w = float(sp.v), float(sp.yaw_rate)
        if not (math.isfinite(v) and math.isfinite(w)):
            v, w = 0.0, 0.0
        self._write(self.link.setpoint(r.time_boot_ms, v, w, vz=self._vz()))
        done = self.clock()
        self._last_fresh_wall = max(self._last_fresh_wall, done)  # our own compute time is not staleness
        self._last_setpoint = (v, w)
        st = self.stats
        st.updates += 1
        st.setpoints += 1
        st.service_latency_ms.add((done - r.received_s) * 1e3)
        if self.config.latency_margin and not self.config.lockstep and st.updates % LATENCY_EVERY == 0:
            self._account_latency()
        upd = result.timings_ms.get("update") if result.timings_ms else None
        if upd is not None:
            st.update_ms.add(float(upd))
        self.gc.step_end()  # the setpoint is out: what follows is bookkeeping
        if st.first_setpoint_process_age_s is None:
            st.first_setpoint_process_age_s = process_age_s()
            st.rss_mb_commanding_start = rss_mb()
        state = self._state()
        if self.log is not None:
            self.log.on_step(meas, pose, result, truth, state)
        if self.on_step_cb is not None:
            self.on_step_cb(meas, pose, result, state, truth)
        self._after_step(meas, pose, result, self.clock())

    def _account_latency(self) -> None:
        """Give the planner the running p99 of reading arrival -> setpoint written (s), which its
        safe disks then account for (Planner.latency_margin); the plan messages record it, so
        ``replay --verify`` plans with the same."""
        planner = getattr(self.controller, "planner", None)
        hist = self.stats.service_latency_ms
        if planner is not None and len(hist) >= LATENCY_MIN_SAMPLES:
            p99 = hist.percentile(99.0)
            if math.isfinite(p99):
                planner.latency_s = max(p99, 0.0) * 1e-3

    def _send_zero(self, tbm: int | None, now: float) -> None:
        if tbm is None or not self.link.vehicle_seen:
            return
        self._write(self.link.setpoint(tbm, 0.0, 0.0, vz=self._vz()))
        self._last_zero_tbm = tbm
        self._last_zero_wall = now
        self._last_setpoint = (0.0, 0.0)
        self.stats.zero_setpoints += 1
        self.stats.setpoints += 1

    # --- timers -----------------------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        cfg = self.config
        if now >= self._next_heartbeat:
            self._write(self.link.heartbeat_frame())
            self._next_heartbeat = now + cfg.heartbeat_s
        if self.link.vehicle_seen:
            wall, veh = self.link.heartbeat_age(now)
            if cfg.lockstep:
                lost = veh > cfg.link_timeout_s or wall > cfg.lockstep_guard_s
                if lost and veh <= cfg.link_timeout_s and self.engagement.state is not State.LINK_LOST:
                    self._say(
                        f"no vehicle heartbeat for {wall:.0f} s of wall time while the vehicle's clock stood "
                        f"still (lockstep guard {cfg.lockstep_guard_s:g} s): the vehicle is gone"
                    )
            else:
                lost = max(wall, veh) > cfg.link_timeout_s
            if lost:
                self._transition(Event.LINK_TIMEOUT, now)
        if self.engagement.state in ENGAGED_STATES and self._pending is None:
            if self._last_fresh_tbm is None:
                age = math.inf
            else:
                age_veh = ((self.link.vehicle_time_ms or 0) - self._last_fresh_tbm) / 1000.0
                age_wall = now - self._last_fresh_wall
                if cfg.lockstep:  # the vehicle's clock alone; the wall clock only as the guard
                    age = age_veh if age_wall <= cfg.lockstep_guard_s else math.inf
                else:
                    age = max(age_veh, age_wall)
            if age > cfg.sensor_timeout_s:
                if self.sensor == "ok":
                    self.sensor = "stale"
                self._transition(Event.SENSOR_STALE, now)
        if self.engagement.holding:
            tbm = self.link.vehicle_time_ms
            new_time = tbm is not None and (self._last_zero_tbm is None or tbm > self._last_zero_tbm)
            if new_time or now - self._last_zero_wall >= 1.0 / cfg.rate_hz:
                self._send_zero(tbm, now)
        if self.engagement.requesting:
            self._tick_engage(now)
        if self.mission.started:
            self._write(self.mission.tick(now))
            self._mission_notes(now)
        if self.vehicle_params.read is not None and not self.vehicle_params.done:
            self._write(self.vehicle_params.tick(now, self._assumed_limits()))
            if self.vehicle_params.done:
                self._on_vehicle_facts(now)
        if self.engagement.state is State.HANDING_BACK and now >= self._handback_next:
            self._send_handback(now, retry=True)
        self._tick_stream(now)
        if self.link.vehicle_seen:
            self._tick_intervals(now)
        if self.notifier is not None:
            self.notifier.tick(now, f"{self.engagement.state.value}, mode {self.link.mode_name}")
        if now >= self._next_status and math.isfinite(cfg.status_s):
            self._next_status = now + cfg.status_s
            if self.console is not None:
                self._say(self.status_line())
            self._emit_status(now)

    def _planner_vehicle(self) -> Any:
        params = getattr(self.controller, "params", None)
        return getattr(params, "vehicle", None)

    def _assumed_limits(self) -> dict[str, float | bool]:
        """What the planner assumes where the autopilot does not say (its [vehicle] limits)."""
        v = self._planner_vehicle()
        if v is None:
            return {}
        return {
            "speed_max_mps": float(v.v_max),
            "yaw_rate_max_rps": float(v.yaw_rate_max),
            "accel_max_mps2": float(v.accel_max),
        }

    def _on_vehicle_facts(self, now: float) -> None:
        """The parameter read is over: say what was found and assumed, and where the planner asks
        more than the autopilot allows (a warning to the ground station each)."""
        facts = self.vehicle_params.facts
        assert facts is not None
        self._say(f"vehicle parameters: {facts.describe()}")
        v = self._planner_vehicle()
        if v is None:
            return
        u_sp = getattr(getattr(getattr(self.controller, "params", None), "planner", None), "u_sp", v.accel_max)
        for short, long in mismatches(facts, v, float(u_sp)):
            self._say(long)
            self._announce(mavlink2.MAV_SEVERITY_WARNING, short, now)

    # --- reporting --------------------------------------------------------------------------------

    def status_line(self) -> str:
        e, L = self.engagement, self.link
        r = L.last_reading
        if r is None:
            sens = f"sensor {self.sensor}"
        else:
            sens = f"sensor {self.sensor} {r.d:5.2f} m {'R' if r.side > 0 else 'L'}"
        v = self._last_pose.v if self._last_pose is not None else 0.0
        armed = "unknown" if L.armed is None else ("armed" if L.armed else "disarmed")
        link = "lost" if e.state is State.LINK_LOST else ("ok" if L.vehicle_seen else "none")
        c = L.counters
        ignored = c.bad_frames + c.truncated + c.other_system + c.other_component + c.other_target
        return (
            f"{e.state.value:<19} mode {L.mode_name:<7} {armed:<8} {sens}  link {link}  "
            f"v {v:4.2f} m/s  cmd {self._last_setpoint[0]:4.2f} m/s {self._last_setpoint[1]:+5.2f} rad/s  "
            f"odo {self.stats.odometer_m:6.1f} m  steps {self.stats.updates}  "
            f"depletions {getattr(self.controller, 'depletions', 0)}  ignored {ignored}"
            + (
                ""
                if self.logging_status() in ("ok", "off")
                else f"  LOG DROPPED {self.log_dropped()}"
                if self.logging_status().startswith("dropping")
                else "  LOGGING STOPPED"
            )
        )

    def _emit_status(self, now: float) -> None:
        """A status message for the log and Zenoh outside control steps (state changes, 1 Hz)."""
        if self.log is None or self.engagement.commanding:
            return  # while commanding, every step carries its status
        st = self._state()
        health = (
            "failed"
            if st["failsafe"] not in ("none",) or st["link"] == "lost"
            else ("degraded" if st["sensor"] != "ok" else "ok")
        )
        msg = {
            "t_ns": int(round(self._t_log() * 1e9)),
            "vehicle": self.config.vehicle,
            "mode": st["mode"],
            "armed": st["armed"],
            "commanding": False,
            "link": st["link"],
            "sensor": st["sensor"],
            "failsafe": st["failsafe"],
            "step_status": self.engagement.state.value,
            "health": health,
            "speed": float(self._last_pose.v) if self._last_pose is not None else 0.0,
            "depletions": int(getattr(self.controller, "depletions", 0)),
            "laps": None,
            "timings_ms": {},
            "extra": st["extra"],
            "mission": st["mission"],
            "fence": st["fence"],
            "paused": st["paused"],
        }
        try:
            self.log.hub.emit("status", msg["t_ns"], msg)
        except Exception:
            pass

    def shutdown(self) -> None:
        """One last zero setpoint (the vehicle stops rather than waiting for its GUIDED timeout)."""
        if self.engagement.state is State.STOPPED:
            return
        if self.notifier is not None:
            self.notifier.stopping()
        self.stats.rss_mb_end = rss_mb()
        was = self.engagement.state
        self.engagement.handle(Event.SHUTDOWN)
        if self.link.vehicle_seen:
            tbm = self.link.vehicle_time_ms
            self._write(self.link.setpoint(tbm or 0, 0.0, 0.0, vz=self._vz()))
            self.stats.zero_setpoints += 1
        self._say(f"{was} -> stopped: last zero setpoint sent" if self.link.vehicle_seen else f"{was} -> stopped")
        prof = self.link.profile
        if self.config.land_on_exit and prof is not None and prof.multicopter and self.link.armed:
            self._write(self.link.land())
            self._say("--land-on-exit: landing requested")

    def summary(self) -> dict[str, Any]:
        """Counts, timing percentiles (from the fixed-size histograms: within 0.5 % of the exact
        ones, companion.telemetry.stats), GC and resident memory."""
        st = self.stats
        rss_end = st.rss_mb_end if st.rss_mb_end is not None else rss_mb()  # (still running: now)
        return {
            "state": self.engagement.state.value,
            "profile": self.link.profile.key if self.link.profile is not None else None,
            "updates": self.stats.updates,
            "setpoints": self.stats.setpoints,
            "zero_setpoints": self.stats.zero_setpoints,
            "controller_resets": self.stats.controller_resets,
            "startup_s": self.stats.first_setpoint_process_age_s,
            **st.update_ms.summary("update_ms"),
            **st.service_latency_ms.summary("service_latency_ms"),
            "gc": self.gc.as_dict(),
            "rss_mb_commanding_start": st.rss_mb_commanding_start,
            "rss_mb_end": rss_end,
            "depletions": int(getattr(self.controller, "depletions", 0)),
            "odometer_m": self.stats.odometer_m,
            "transitions": [f"{t.old.value}->{t.new.value}" for t in self.engagement.history],  # the latest
            "transitions_total": self.engagement.transitions,
            "link_lost": self.engagement.entered.get(State.LINK_LOST, 0),
            "link_counters": self.link.counters.as_dict(),
            "logging": self.logging_status(),
            "log_dropped": self.log_dropped(),
            "pauses": st.pauses,
            "fence_stops": st.fence_stops,
            "not_following": st.not_following,
            "laps_done": st.laps_done,
            "handbacks": st.handbacks,
            "statustexts": st.statustexts,
            "commands_answered": st.commands_answered,
            "mission": self.mission_state(),
            "fence": self.fence_status(),
            "vehicle_params": self.vehicle_params.facts.as_dict() if self.vehicle_params.facts is not None else None,
        }


# --- command line ---------------------------------------------------------------------------------
