"""The response test: one fixed command sequence flown over MAVLink, commands and odometry recorded.

Any MAVLink vehicle the service can fly (ArduPilot Rover or Copter SITL, a real vehicle, the
built-in ``companion sim``): the driver takes it into companion control the way the service does
(``companion.mavlink.profiles``: GUIDED and arm; a copter also takes off to ``altitude_m``; PX4
gets its proof-of-life stream before OFFBOARD), then sends the :func:`default_sequence` as
SET_POSITION_TARGET_LOCAL_NED (body-frame vx and yaw rate, type_mask 0x05C7, what the service
sends) at ``rate_hz`` on the vehicle's clock, one setpoint per new time_boot_ms at least
1 / rate_hz after the last, stamped with it. Before engaging it reads the autopilot parameters
that bound the response (PARAM_REQUEST_READ, :func:`param_names`).

The recording is the one ``companion run`` writes (``companion.telemetry.recorder``, topics of
``protocols.topics``): ``setpoint`` (v, yaw_rate; ``status`` names the segment), ``pose`` (one
per LOCAL_POSITION_NED with the ATTITUDE yaw of the same time or the latest before it; ``v`` is
the horizontal velocity along the heading, signed, so that reversing shows), every raw frame on
``mavlink/in`` and ``mavlink/out`` (ATTITUDE carries the yaw rate, ``companion identify`` reads
it), and ``log`` events for the segments. Times are the vehicle's time_boot_ms. The Metadata
record ``run`` holds ``kind = "response-test"``, the sequence, the profile and the parameters.

Sans-IO core, thin loop (h11's shape): :class:`ResponseTest` takes bytes in (:meth:`receive`)
with the caller's monotonic time and gives frames out (:meth:`tick`); :func:`run_response_test`
is the loop over a ``companion.mavlink.transport.Transport``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.mavlink import profiles
from companion.mavlink.link import (
    MSG_ATTITUDE,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    MSG_LOCAL_POSITION_NED,
    CommandAck,
    CompanionLink,
    LinkConfig,
    StatusText,
    VehicleHeartbeat,
)
from protocols import frames
from protocols import mavlink_contract as mc

C = mavlink2


@dataclass(frozen=True)
class Segment:
    """Hold ``v`` (m/s, body forward) and ``yaw_rate`` (rad/s, map frame, CCW) for ``duration_s``."""

    name: str
    duration_s: float
    v: float
    yaw_rate: float


def default_sequence(
    *,
    speed_hold_s: float = 6.0,
    yaw_hold_s: float = 5.0,
    lead_s: float = 4.0,
    speeds: Iterable[float] = (0.3, 0.6, 0.8, 0.2),
    yaw_rates: Iterable[float] = (0.4, -0.4, 0.8),
    turn_speeds: Iterable[float] = (0.3, 0.6, 0.8),
    reverse: float | None = None,
) -> tuple[Segment, ...]:
    """The response test's commands, about 150 s: rest; speed steps 0 -> 0.3 -> 0.6 -> 0.8 ->
    0.2 -> 0 m/s going straight; at each of ``turn_speeds`` and then at standstill, yaw-rate steps
    0 -> +0.4 -> -0.4 -> +0.8 -> 0 rad/s (``lead_s`` at the speed first, each held
    ``yaw_hold_s``); with ``reverse`` (m/s, < 0) a last reverse step and rest. Holds are long
    enough for ArduPilot's Rover (ATC_ACCEL_MAX 1 m/s^2 and its speed loop) and Copter to settle."""
    seq = [Segment("rest", lead_s, 0.0, 0.0)]
    seq += [Segment(f"speed {v:g}", speed_hold_s, float(v), 0.0) for v in speeds]
    seq.append(Segment("speed 0", speed_hold_s, 0.0, 0.0))
    rates = [float(w) for w in yaw_rates]
    for v in [*turn_speeds, 0.0]:
        tag = f"at {v:g} m/s" if v else "at standstill"
        seq.append(Segment(f"straight {tag}", lead_s, float(v), 0.0))
        seq += [Segment(f"yaw rate {w:+g} {tag}", yaw_hold_s, float(v), w) for w in rates]
        seq.append(Segment(f"yaw rate 0 {tag}", yaw_hold_s, float(v), 0.0))
    if reverse is not None:
        if not (math.isfinite(reverse) and reverse < 0):
            raise ValueError(f"reverse must be a negative speed, got {reverse}")
        seq.append(Segment(f"reverse {reverse:g}", speed_hold_s, float(reverse), 0.0))
        seq.append(Segment("rest after reverse", speed_hold_s, 0.0, 0.0))
    return tuple(seq)


def sequence_duration(sequence: Iterable[Segment]) -> float:
    return float(sum(s.duration_s for s in sequence))


def command_at(sequence: tuple[Segment, ...], t: float) -> Segment | None:
    """The segment in force ``t`` s after the start; None once the sequence is over."""
    if t < 0:
        return sequence[0] if sequence else None
    end = 0.0
    for seg in sequence:
        end += seg.duration_s
        if t < end:
            return seg
    return None


#: autopilot parameters that bound the response, per profile (read before engaging)
PARAMS: dict[str, tuple[str, ...]] = {
    "ardupilot-rover": (
        "TURN_RADIUS",
        "ATC_TURN_MAX_G",
        "ATC_ACCEL_MAX",
        "ATC_DECEL_MAX",
        "ATC_STR_RAT_MAX",
        "ATC_STR_ACC_MAX",
        "ATC_STR_RAT_FF",
        "ATC_STR_RAT_P",
        "ATC_STR_RAT_I",
        "ATC_STR_RAT_D",
        "ATC_STR_RAT_FLTT",
        "ATC_SPEED_P",
        "ATC_SPEED_I",
        "ATC_SPEED_D",
        "ATC_SPEED_FF",
        "ATC_SPEED_FLTT",
        "ATC_STOP_SPEED",
        "ATC_BRAKE",
        "CRUISE_SPEED",
        "CRUISE_THROTTLE",
        "WP_SPEED",
        "MOT_SLEWRATE",
        "MOT_SPD_SCA_BASE",
        "SERVO1_FUNCTION",
        "SERVO2_FUNCTION",
        "SERVO3_FUNCTION",
        "SERVO4_FUNCTION",
    ),
    "ardupilot-copter": (
        "WPNAV_SPEED",
        "WPNAV_ACCEL",
        "PSC_JERK_XY",
        "PSC_POSXY_P",
        "PSC_VELXY_P",
        "PSC_VELXY_I",
        "PSC_VELXY_D",
        "PSC_VELXY_FLTE",
        "ATC_RATE_Y_MAX",
        "ATC_ACCEL_Y_MAX",
        "ATC_SLEW_YAW",
        "ATC_INPUT_TC",
        "ATC_RATE_FF_ENAB",
        "ATC_ANG_YAW_P",
        "ATC_RAT_YAW_P",
        "ATC_RAT_YAW_I",
        "ATC_RAT_YAW_D",
        "ATC_RAT_YAW_FF",
        "PILOT_Y_RATE_TC",
        "GUID_TIMEOUT",
        "GUID_OPTIONS",
        "ANGLE_MAX",
        "SIM_WIND_SPD",
        "SIM_WIND_DIR",
        "SIM_WIND_TURB",
    ),
}


def param_names(profile_key: str, extra: Iterable[str] = ()) -> tuple[str, ...]:
    """The parameters read for a profile (none known for PX4 here) plus ``extra``, in order."""
    names = list(PARAMS.get(profile_key, ()))
    names += [n for n in extra if n not in names]
    return tuple(names)


@dataclass(frozen=True)
class ResponseTestConfig:
    link: LinkConfig = field(default_factory=LinkConfig)
    sequence: tuple[Segment, ...] = field(default_factory=default_sequence)
    rate_hz: float = 10.0  # setpoints per second of vehicle time (the service's rate)
    odometry_hz: float = 50.0  # LOCAL_POSITION_NED and ATTITUDE requested at this rate
    altitude_m: float = 3.0  # copters: take-off altitude, held by the setpoints' vz
    extra_params: tuple[str, ...] = ()
    settle_s: float = 2.0  # vehicle s of zero setpoints between engagement and the sequence
    connect_timeout_s: float = 30.0  # wall s to wait for the first HEARTBEAT
    engage_timeout_s: float = 240.0  # wall s to get armed in control (ArduPilot's EKF takes ~45 s)
    param_timeout_s: float = 1.0  # wall s per round of parameter requests (3 rounds)
    land_timeout_s: float = 60.0  # wall s for a copter to land and disarm at the end
    vehicle: str = "v1"  # the recording's vehicle name


class _FrameSink:
    """File-like target of pymavlink's ``*_send``: collects the packed frames."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


class ResponseTest:
    """The response test's protocol state. Feed :meth:`receive` with every datagram and call
    :meth:`tick` often; :attr:`done` tells when it is over, :attr:`outcome` how."""

    PHASES = ("connect", "params", "engage", "settle", "sequence", "stop", "land", "done")

    def __init__(
        self,
        config: ResponseTestConfig,
        open_recorder: Callable[[dict[str, Any]], Any] | None = None,
        console: Callable[[str], None] | None = None,
    ) -> None:
        """open_recorder : called once the parameters are read, with the metadata of the
        recording (``metadata()``); returns a ``companion.telemetry.recorder.Recorder`` (or None).
        Everything from then on is recorded."""
        self.config = config
        self._open_recorder = open_recorder
        self.recorder: Any = None
        self.console = console
        self._engage_out: list[bytes] = []
        self._intervals: list[tuple[int, float]] = []  # SET_MESSAGE_INTERVAL requests awaiting their ack
        self._pending_intervals: list[tuple[int, float]] = []  # to ask again (refused rates)
        self.stream_hz: dict[int, float] = {}  # accepted odometry stream rates
        self.link = CompanionLink(config.link)
        self._parser = mavlink2.MAVLink(None, srcSystem=config.link.sysid, srcComponent=config.link.compid)
        self._parser.robust_parsing = True
        self._sink = _FrameSink()  # PARAM_REQUEST_READ frames (the link has no call for them)
        self._mav = mavlink2.MAVLink(self._sink, srcSystem=config.link.sysid, srcComponent=config.link.compid)
        self.phase = "connect"
        self.outcome = ""
        self.params: dict[str, float] = {}
        self.params_missing: list[str] = []
        self._params_todo: list[str] = []
        self._param_round = 0
        self._next_param = 0.0
        self._phase_started = 0.0
        self._next_hb = 0.0
        self._next_engage = 0.0
        self._takeoff_acked = False
        self._att: tuple[int, float, float] | None = None  # (tbm, heading, yaw rate map)
        self._t0_ms: int | None = None  # vehicle time the current timed phase began
        self._next_sp_ms: float | None = None  # vehicle ms the next setpoint is due
        self._segment: Segment | None = None
        self.setpoints = 0
        self.poses = 0
        self.statustext: list[str] = []
        self._started = False

    def metadata(self) -> dict[str, Any]:
        """The recording's Metadata record ``run``."""
        prof = self.link.profile
        return {
            "kind": "response-test",
            "vehicle": self.config.vehicle,
            "profile": prof.key if prof is not None else None,
            "rate_hz": self.config.rate_hz,
            "odometry_hz": {str(k): v for k, v in self.stream_hz.items()} or self.config.odometry_hz,
            "altitude_m": self.config.altitude_m if prof is not None and prof.multicopter else None,
            "sequence": [
                {"name": s.name, "duration_s": s.duration_s, "v": s.v, "yaw_rate": s.yaw_rate}
                for s in self.config.sequence
            ],
            "params": dict(self.params),
            "params_missing": list(self.params_missing),
        }

    # --- I/O helpers ----------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self.phase == "done"

    @property
    def profile(self) -> profiles.VehicleProfile | None:
        return self.link.profile

    def _t_ns(self) -> int:
        return int(self.link.vehicle_time_ms or 0) * 1_000_000

    def _say(self, text: str) -> None:
        if self.console is not None:
            self.console(f"[response-test {self.phase}] {text}")
        if self.recorder is not None:
            from companion.telemetry.messages import LOG_INFO, log_message

            self.recorder.write("log", self._t_ns(), log_message(self._t_ns(), LOG_INFO, text, "response-test"))

    def _out(self, data: bytes, out: list[bytes]) -> None:
        if data:
            out.append(data)
            if self.recorder is not None:
                self.recorder.write("mavlink/out", self._t_ns(), data)

    def _enter(self, phase: str, now: float) -> None:
        self.phase = phase
        self._phase_started = now
        self._t0_ms = self.link.vehicle_time_ms
        self._say(f"phase {phase}")

    def _finish(self, outcome: str, now: float) -> None:
        self.outcome = outcome
        self._enter("done", now)

    # --- bytes in -------------------------------------------------------------------------------

    def receive(self, data: bytes, now: float, datagram: bool = True) -> None:
        """One datagram (or stream chunk) from the vehicle, read at ``now`` (monotonic s)."""
        if self.recorder is not None:
            self.recorder.write("mavlink/in", self._t_ns(), data)
        events = self.link.receive_datagram(data, now) if datagram else self.link.receive_stream(data, now)
        for ev in events:
            if isinstance(ev, CommandAck):
                self._on_ack(ev, now)
            elif isinstance(ev, StatusText):
                self.statustext.append(ev.text)
                if ev.severity <= C.MAV_SEVERITY_WARNING:
                    self._say(f"vehicle says: {ev.text}")
            elif isinstance(ev, VehicleHeartbeat) and self.phase == "connect":
                prof = self.link.profile
                self._say(f"vehicle: {prof.key if prof else '?'}, mode {ev.mode_name}")
        try:
            msgs = self._parser.parse_buffer(bytes(data)) or []
        except Exception:  # counted by the link already; never fatal
            msgs = []
        cfg = self.config.link
        for m in msgs:
            if m.get_type() in ("BAD_DATA", "UNKNOWN"):
                continue
            if m.get_srcSystem() != cfg.target_system or m.get_srcComponent() != cfg.target_component:
                continue
            mtype = m.get_type()
            if mtype == "ATTITUDE":
                self._att = (
                    int(m.time_boot_ms),
                    frames.yaw_ned_to_heading(float(m.yaw)),
                    frames.yawspeed_ned_to_map(float(m.yawspeed)),
                )
            elif mtype == "LOCAL_POSITION_NED":
                self._on_lpn(m)
            elif mtype == "PARAM_VALUE":
                name = m.param_id if isinstance(m.param_id, str) else bytes(m.param_id).decode("ascii", "replace")
                name = name.rstrip("\x00")
                if name in self._params_todo:  # only the parameters asked for (ArduPilot also
                    self._params_todo.remove(name)  # announces the ones it changes itself)
                    self.params[name] = float(m.param_value)

    def _on_lpn(self, m: Any) -> None:
        tbm = int(m.time_boot_ms)
        if self._att is None or self._att[0] > tbm + 1000:
            return
        x, y = frames.ned_to_map_xy(float(m.x), float(m.y))
        vx, vy = frames.ned_to_map_xy(float(m.vx), float(m.vy))
        theta = self._att[1]
        v = vx * math.cos(theta) + vy * math.sin(theta)
        self.poses += 1
        if self.recorder is not None:
            t_ns = tbm * 1_000_000
            msg = {"t_ns": t_ns, "t": tbm / 1000.0, "x": x, "y": y, "theta": theta, "v": v}
            if all(math.isfinite(float(val)) for val in msg.values()):
                self.recorder.write("pose", t_ns, msg)

    def _on_ack(self, ack: CommandAck, now: float) -> None:
        if ack.command == C.MAV_CMD_SET_MESSAGE_INTERVAL and self._intervals:
            # acks come in request order; a rate the autopilot refuses (ArduPilot: faster than its
            # loop allows, e.g. Rover's 50 Hz loop takes at most 40 Hz) is asked again at half
            msgid, us = self._intervals.pop(0)
            if not ack.accepted and us < 1e6 and msgid in (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE):
                self._say(f"stream {msgid} refused at {1e6 / us:g} Hz; asking for {0.5e6 / us:g} Hz")
                self._pending_intervals.append((msgid, 2 * us))
            elif ack.accepted and msgid in (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE):
                self.stream_hz[msgid] = 1e6 / us
            return
        if ack.command == C.MAV_CMD_NAV_TAKEOFF and ack.accepted and not self._takeoff_acked:
            self._takeoff_acked = True
            self._say(f"take-off to {self.config.altitude_m:g} m accepted")
        elif ack.command == C.MAV_CMD_COMPONENT_ARM_DISARM and not ack.accepted and self.phase == "engage":
            why = f" ({self.statustext[-1]})" if self.statustext else ""
            self._say(f"arming refused{why}; retrying")
        elif (
            ack.command == C.MAV_CMD_COMPONENT_ARM_DISARM
            and ack.accepted
            and self.phase == "engage"
            and self.profile is not None
            and self.profile.multicopter
            and not self.profile.px4
            and not self._takeoff_acked
        ):
            self._engage_out.append(self.link.takeoff(self.config.altitude_m))

    # --- the timers -----------------------------------------------------------------------------

    def tick(self, now: float) -> list[bytes]:
        """Frames to send now (monotonic ``now``, s)."""
        out: list[bytes] = []
        if not self._started:
            self._started = True
            self._phase_started = now
        if now >= self._next_hb:
            self._out(self.link.heartbeat_frame(), out)
            self._next_hb = now + 1.0
        for data in self._engage_out:
            self._out(data, out)
        self._engage_out = []
        for msgid, us in self._pending_intervals:
            self._request_interval(msgid, us, out)
        self._pending_intervals = []
        hb = self.link.heartbeat
        prof = self.link.profile
        elapsed = now - self._phase_started
        if self.phase == "connect":
            if hb is not None and prof is not None:
                self._request_streams(out)
                self._params_todo = list(param_names(prof.key, self.config.extra_params))
                self._enter("params", now)
                self._next_param = now
            elif elapsed > self.config.connect_timeout_s:
                self._finish("no vehicle heartbeat", now)
        elif self.phase == "params":
            self._tick_params(now, out)
        elif self.phase == "engage":
            self._tick_engage(now, out)
        elif self.phase in ("settle", "sequence", "stop"):
            self._tick_fly(now, out)
        elif self.phase == "land":
            if hb is not None and not hb.armed:
                self._finish(self.outcome or "completed", now)
            elif elapsed > self.config.land_timeout_s:
                self._finish((self.outcome or "completed") + "; still armed after the land timeout", now)
        return out

    def _request_streams(self, out: list[bytes]) -> None:
        us = 1e6 / self.config.odometry_hz
        todo = [(MSG_LOCAL_POSITION_NED, us), (MSG_ATTITUDE, us), (MSG_HEARTBEAT, 1e6)]
        if self.profile is not None and self.profile.multicopter:
            todo.append((MSG_EXTENDED_SYS_STATE, 1e6))
        for msgid, interval in todo:
            self._request_interval(msgid, interval, out)

    def _request_interval(self, msgid: int, interval_us: float, out: list[bytes]) -> None:
        self._intervals.append((msgid, interval_us))
        self._out(self.link.set_message_interval(msgid, interval_us), out)

    def _tick_params(self, now: float, out: list[bytes]) -> None:
        if now < self._next_param:
            return
        if not self._params_todo or self._param_round >= 3:
            self.params_missing = list(self._params_todo)
            found = ", ".join(f"{k}={v:g}" for k, v in self.params.items())
            self._say(
                f"parameters: {found or 'none'}"
                + (f"; no answer for {self.params_missing}" if self.params_missing else "")
            )
            self._request_streams(out)  # again: the first request may have been lost
            if self._open_recorder is not None:
                self.recorder = self._open_recorder(self.metadata())
            self._enter("engage", now)
            return
        self._param_round += 1
        for name in self._params_todo:
            self._mav.param_request_read_send(
                self.config.link.target_system, self.config.link.target_component, name.encode("ascii"), -1
            )
        for frame in self._sink.frames:
            self._out(frame, out)
        self._sink.frames.clear()
        self._next_param = now + self.config.param_timeout_s

    def _ready(self) -> bool:
        hb, prof = self.link.heartbeat, self.link.profile
        if hb is None or prof is None or not (hb.armed and hb.guided):
            return False
        return prof.takeoff_done(hb.mode, self.link.altitude_m, self.link.climb_mps, self.config.altitude_m)

    def _tick_engage(self, now: float, out: list[bytes]) -> None:
        hb, prof = self.link.heartbeat, self.link.profile
        if self._ready():
            self._say(
                f"engaged: {self.link.mode_name}, armed"
                + (f", {self.link.altitude_m:.2f} m" if prof and prof.multicopter else "")
            )
            self._enter("settle", now)
            return
        if now - self._phase_started > self.config.engage_timeout_s:
            self._finish("could not engage (arm in the control mode, take off) in time", now)
            return
        assert hb is not None and prof is not None
        if prof.px4 and hb.armed:  # PX4's proof of life: hold setpoints streaming before OFFBOARD
            self._send_setpoint(0.0, 0.0, out, record=False)
        if now < self._next_engage:
            return
        self._next_engage = now + 1.0
        if prof.px4:
            if not hb.armed:
                self._out(self.link.arm(True), out)
            elif prof.multicopter and not prof.takeoff_done(
                hb.mode, self.link.altitude_m, self.link.climb_mps, self.config.altitude_m
            ):
                if hb.mode != mc.PX4_MODE_TAKEOFF and not self._takeoff_acked:
                    self._out(self.link.takeoff(self.config.altitude_m), out)
            elif not hb.guided:
                self._out(self.link.set_control_mode(), out)
        elif not hb.guided:
            self._out(self.link.set_control_mode(), out)
        elif not hb.armed:
            self._out(self.link.arm(True), out)
        elif prof.multicopter and not self._takeoff_acked:
            self._out(self.link.takeoff(self.config.altitude_m), out)

    def _send_setpoint(self, v: float, w: float, out: list[bytes], record: bool = True, status: str = "") -> None:
        tbm = self.link.vehicle_time_ms
        if tbm is None:
            return
        # on a schedule of the vehicle's clock: one setpoint per period on average, sent on the first
        # vehicle time at or after it is due (a 25 Hz pose stream gives 100 ms +- 20 ms)
        period_ms = 1000.0 / self.config.rate_hz
        due = self._next_sp_ms
        if due is not None and due - 1000.0 <= tbm < due:
            return
        on_time = due is not None and due <= tbm < due + period_ms
        self._next_sp_ms = due + period_ms if on_time and due is not None else tbm + period_ms
        vz = 0.0
        prof = self.link.profile
        if prof is not None and prof.multicopter:
            vz = profiles.altitude_hold_vz(self.link.altitude_m, self.config.altitude_m)
        self._out(self.link.setpoint(tbm, v, w, vz=vz), out)
        if record:
            self.setpoints += 1
            if self.recorder is not None:
                t_ns = tbm * 1_000_000
                self.recorder.write(
                    "setpoint",
                    t_ns,
                    {"t_ns": t_ns, "v": float(v), "yaw_rate": float(w), "status": status, "step": self.setpoints},
                )

    def _tick_fly(self, now: float, out: list[bytes]) -> None:
        hb = self.link.heartbeat
        tbm = self.link.vehicle_time_ms
        if self.phase != "stop" and not (hb is not None and hb.armed and hb.guided):
            armed = "armed" if self.link.armed else "disarmed"
            self._say(f"vehicle left companion control (mode {self.link.mode_name}, {armed})")
            self.outcome = "override"
            self._enter("stop", now)
            return
        if tbm is None or self._t0_ms is None:
            return
        t = (tbm - self._t0_ms) / 1000.0
        if self.phase == "settle":
            self._send_setpoint(0.0, 0.0, out, status="settle")
            if t >= self.config.settle_s:
                self._enter("sequence", now)
                self._segment = None
            return
        if self.phase == "sequence":
            seg = command_at(self.config.sequence, t)
            if seg is None:
                self.outcome = "completed"
                self._enter("stop", now)
                return
            if seg is not self._segment:
                self._segment = seg
                self._say(
                    f"segment {seg.name}: v {seg.v:g} m/s, yaw rate {seg.yaw_rate:+g} rad/s for {seg.duration_s:g} s"
                )
            self._send_setpoint(seg.v, seg.yaw_rate, out, status=seg.name)
            return
        # stop: zero setpoints for 1 s, then disarm (rovers) or land (copters)
        if hb is not None and hb.armed and hb.guided:
            self._send_setpoint(0.0, 0.0, out, status="stop")
        if t >= 1.0:
            prof = self.link.profile
            if prof is not None and prof.multicopter:
                self._out(self.link.land(), out)
            else:
                self._out(self.link.arm(False), out)
            self._enter("land", now)


def run_response_test(
    transport: Any,
    config: ResponseTestConfig,
    open_recorder: Callable[[dict[str, Any]], Any] | None = None,
    console: Callable[[str], None] | None = print,
    clock: Callable[[], float] = time.monotonic,
    max_wall_s: float | None = None,
) -> ResponseTest:
    """Fly the response test over ``transport`` (``companion.mavlink.transport.Transport`` or anything
    with ``read(timeout) -> [bytes]``, ``write(bytes)`` and ``datagram``) until it is over or
    ``max_wall_s`` has passed; returns the driver (``outcome``, ``params``, counts). The recorder
    that ``open_recorder`` returns is left open: the caller closes it."""
    rt = ResponseTest(config, open_recorder, console)
    datagram = bool(getattr(transport, "datagram", True))
    start = clock()
    land_sent = False
    try:
        while not rt.done:
            for data in transport.read(0.005):
                rt.receive(data, clock(), datagram)
            for frame in rt.tick(clock()):
                transport.write(frame)
            if max_wall_s is not None and clock() - start > max_wall_s and not land_sent:
                rt.outcome = "wall-clock limit"
                rt._enter("stop", clock())
                land_sent = True
    except KeyboardInterrupt:
        rt.outcome = "interrupted"
        prof = rt.profile
        # leave the vehicle safe: zero setpoint, then land (copter) or disarm (rover)
        transport.write(rt.link.setpoint(rt.link.vehicle_time_ms or 0, 0.0, 0.0))
        transport.write(rt.link.land() if prof is not None and prof.multicopter else rt.link.arm(False))
        raise
    return rt
