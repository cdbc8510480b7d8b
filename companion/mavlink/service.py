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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.core.types import Measurement, Pose
from companion.mavlink import profiles
from companion.mavlink.engagement import ENGAGED_STATES, Engagement, Event, State
from companion.mavlink.link import (
    MSG_ATTITUDE,
    MSG_DISTANCE_SENSOR,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    MSG_LOCAL_POSITION_NED,
    CommandAck,
    CompanionLink,
    DistanceReading,
    LinkConfig,
    StatusText,
    VehicleHeartbeat,
    VehicleRebooted,
)
from companion.mavlink.realtime import HotPathGC
from companion.telemetry.stats import LogHistogram, rss_mb
from protocols import mavlink_contract as mc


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
    # the planner's safe disks shrink by what the measured reading-to-setpoint delay (the running
    # p99 of service_latency_ms, once LATENCY_MIN_SAMPLES are in) lets the vehicle move
    # (Planner.latency_margin); never in lockstep, whose setpoints must not depend on timing
    latency_margin: bool = True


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
    ):
        self.config = config
        self.controller = controller
        self.transport = transport
        self.log = log
        self.truth = truth
        self.on_step_cb = on_step
        self.console = console
        self.clock = clock
        self.link = CompanionLink(config.link)
        self.engagement = Engagement(config.engage)
        self.stats = ServiceStats()
        self.gc = HotPathGC(config.manage_gc)
        self.stop_event = threading.Event()
        self.sensor = "unknown"  # ok | stale | invalid | no_pose | unknown
        self._pending: DistanceReading | None = None
        self._pending_deadline = 0.0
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
        if tr.new is State.SENSOR_STALE:
            self._last_zero_wall = -math.inf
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
            if not ev.armed:
                self._takeoff_acked = False
            self._transition(Event.VEHICLE_READY if self._vehicle_ready(ev) else Event.VEHICLE_NOT_READY, now)
        elif isinstance(ev, DistanceReading):
            if self._pending is not None:
                self._use_reading(self._pending, now)
            self._pending = ev
            self._pending_deadline = now + self.config.pair_wait_s
        elif isinstance(ev, CommandAck):
            self._on_ack(ev, now)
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
        if not (hb.armed and hb.guided):
            return False
        prof = self.link.profile
        if prof is None or not prof.multicopter or self.engagement.state in ENGAGED_STATES:
            return True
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
        return profiles.altitude_hold_vz(self.link.altitude_m, self.config.altitude_m, self.config.altitude_hold_gain)

    def _airborne(self) -> bool:
        """A copter at its take-off altitude (rovers: True); for the engagement sequence."""
        hb, prof = self.link.heartbeat, self.link.profile
        if prof is None or hb is None or not prof.multicopter:
            return True
        return prof.takeoff_done(hb.mode, self.link.altitude_m, self.link.climb_mps, self.config.altitude_m)

    def _on_ack(self, ack: CommandAck, now: float) -> None:
        name = mavlink2.enums["MAV_RESULT"].get(ack.result)
        result = name.name.replace("MAV_RESULT_", "") if name is not None else str(ack.result)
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
            and self.engagement.state in (State.WAITING_FOR_PILOT, State.ENGAGING, State.OVERRIDE)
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
        if pose is not None:
            if self._last_pose is not None:
                self.stats.odometer_m += math.hypot(pose.x - self._last_pose.x, pose.y - self._last_pose.y)
            self._last_pose = pose

    def _state(self) -> dict[str, Any]:
        e = self.engagement
        return {
            "mode": self.link.mode_name,
            "armed": self.link.armed,
            "commanding": e.state in ENGAGED_STATES,
            "link": "lost" if e.state is State.LINK_LOST else ("ok" if self.link.vehicle_seen else "unknown"),
            "sensor": {"no_pose": "stale"}.get(self.sensor, self.sensor),
            "failsafe": e.failsafe,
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
        self._tick_stream(now)
        if self.link.vehicle_seen:
            self._tick_intervals(now)
        if now >= self._next_status and math.isfinite(cfg.status_s):
            self._next_status = now + cfg.status_s
            if self.console is not None:
                self._say(self.status_line())
            self._emit_status(now)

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
        }
        try:
            self.log.hub.emit("status", msg["t_ns"], msg)
        except Exception:
            pass

    def shutdown(self) -> None:
        """One last zero setpoint (the vehicle stops rather than waiting for its GUIDED timeout)."""
        if self.engagement.state is State.STOPPED:
            return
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
        }


# --- command line ---------------------------------------------------------------------------------
