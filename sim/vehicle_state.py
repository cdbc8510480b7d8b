"""The SITL vehicle's arming and flight-mode machine: armed or not, the mode it is in, a copter's
vertical phase (landed, taking off, flying, landing), the setpoint it is following and when that
times out, and PX4's proof of life and offboard-loss failsafe. No bytes and no clock: the link
(:class:`sim.vehicle_protocol.VehicleLink`, which is one of these) decodes the requests, calls the
transitions with the simulated time, answers with their MAV_RESULT and sends the STATUSTEXT each
one asks for (:meth:`VehicleState._statustext`).

Transitions, as the autopilots make them (``sim.vehicle_protocol``'s docstring has the whole
behaviour):

- arming (:meth:`~VehicleState.arm_disarm`) needs one rangefinder reading (ArduPilot's pre-arm
  check); any mode this SITL flies may be entered (:meth:`~VehicleState.request_mode`), PX4's
  OFFBOARD only after more than 1 s of setpoints above 2 Hz;
- a setpoint (:meth:`~VehicleState.accept_setpoint`) is acted on only when armed in the control
  mode, clipped to the vehicle's limits, and dropped after ``setpoint_timeout_s`` without another;
- copters: MAV_CMD_NAV_TAKEOFF (:meth:`~VehicleState.takeoff`) climbs to its altitude, LAND
  descends and disarms at touchdown, and a copter armed on the ground disarms after DISARM_DELAY;
  PX4 in OFFBOARD falls back to AUTO.LOITER after COM_OF_LOSS_T without setpoints
  (:meth:`~VehicleState.update`, once per simulation period);
- AUTO flies the mission (``sim.vehicle_mission.MissionRunner``, :meth:`~VehicleState.navigate`
  once per period) and needs one (a copter armed on the ground also needs a take-off first, as
  ArduCopter's "Auto: Missing Takeoff Cmd"); inside AUTO, ArduPilot's NAV_GUIDED_ENABLE makes the
  companion's setpoints count as in GUIDED (:attr:`~VehicleState.engaged`); RTL drives home (a
  copter lands there); DO_PAUSE_CONTINUE (:meth:`~VehicleState.pause_continue`) as ArduPilot
  answers it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.core.config import VehicleParams
from companion.core.vehicle import yaw_command_max
from protocols import frames
from protocols import mavlink_contract as mc
from sim.autopilot import HOME_ALT_M, Personality
from sim.vehicle_mission import MissionRunner, MissionServer, NavCommand, steer

# copters' vertical flight phases -> EXTENDED_SYS_STATE.landed_state
LANDED, TAKING_OFF, FLYING, LANDING = "landed", "taking_off", "flying", "landing"
LANDED_STATE = {
    LANDED: mavlink2.MAV_LANDED_STATE_ON_GROUND,
    TAKING_OFF: mavlink2.MAV_LANDED_STATE_TAKEOFF,
    FLYING: mavlink2.MAV_LANDED_STATE_IN_AIR,
    LANDING: mavlink2.MAV_LANDED_STATE_LANDING,
}
GROUND_M = 0.05  # below this altitude a copter is on the ground


# --- events (state changes) ------------------------------------------------------------------


@dataclass(frozen=True)
class SetpointAccepted:
    time_boot_ms: int  # the setpoint's own stamp: the DISTANCE_SENSOR it answers (contract)
    v: float  # m/s forward speed command after clipping
    yaw_rate: float  # rad/s, map frame (counter-clockwise positive), after clipping
    peer: Any = None


@dataclass(frozen=True)
class ModeChanged:
    mode: int
    name: str


@dataclass(frozen=True)
class ArmedChanged:
    armed: bool


class VehicleState:
    """Arming, mode, a copter's phase and the setpoint being followed. ``counters`` is the link's
    :class:`sim.vehicle_protocol.LinkCounters` (the transitions count takeoffs, auto_disarms,
    offboard_refused, offboard_lost, setpoint_timeouts and the setpoints_* of accepted setpoints);
    ``params`` the live parameter set (COM_OF_LOSS_T, DISARM_DELAY, MIS_TAKEOFF_ALT are read from
    it at each use, so PARAM_SET changes them)."""

    def __init__(
        self,
        personality: Personality,
        vehicle: VehicleParams,
        params: dict[str, float],
        counters: Any,
        *,
        setpoint_timeout_s: float,
        climb_max: float,
        land_speed: float,
        missions: MissionServer | None = None,
    ) -> None:
        self.personality = personality
        self.profile = personality.profile
        self.vehicle = vehicle
        self.params = params
        self.counters = counters
        self._setpoint_timeout_s = setpoint_timeout_s
        self._climb_max = climb_max
        self._land_speed = land_speed
        self.mode = personality.boot_mode
        self.armed = False
        self.has_reading = False  # arming needs one rangefinder reading (pre-arm check)
        self._v_cmd = 0.0
        self._w_cmd = 0.0
        self._last_setpoint_ms: int | None = None
        self._timed_out = False
        self._now_ms = 0
        # copters: vertical flight phase, take-off target, climb command (m/s up), the altitude
        # last reported by the world (update())
        self.phase = LANDED
        self.takeoff_target_m: float | None = None
        self._climb_cmd = 0.0
        self.altitude = 0.0
        self._ground_since_ms: int | None = None  # armed on the ground since (DISARM_DELAY)
        # PX4 proof of life: the current unbroken (> 2 Hz) setpoint stream, in sim ms
        self._stream_start_ms: int | None = None
        self._stream_last_ms: int | None = None
        # missions (sim.vehicle_mission): the plans, the mission AUTO flies, the navigator's command
        # of this period, where the vehicle is (navigate()), RTL's state, GUIDED's pause
        self.missions = missions if missions is not None else MissionServer(None)
        self.runner = MissionRunner(
            self.missions, self.profile.multicopter, self.params, self._statustext, guided_items=not self.profile.px4
        )
        self._nav = NavCommand(0.0, 0.0)
        self._pos = (0.0, 0.0)
        self._theta = 0.0
        self._v = 0.0
        self._rtl_home = False
        self.guided_paused = False
        self._mission_seq_sent: tuple[int, int] | None = None

    def _statustext(self, severity: int, text: str) -> None:
        """Tell the operator (the link sends it as a STATUSTEXT)."""
        raise NotImplementedError

    # --- state ----------------------------------------------------------------------------

    @property
    def engaged(self) -> bool:
        """Armed and in the identity's control mode (GUIDED, OFFBOARD), or in AUTO at an ArduPilot
        NAV_GUIDED_ENABLE (its guided submode): setpoints are acted on."""
        if not self.armed:
            return False
        return self.profile.in_control_mode(self.mode) or (self.in_auto and self.runner.guided)

    @property
    def in_auto(self) -> bool:
        """In the mode that flies the mission (AUTO, AUTO.MISSION)."""
        return self.mode == self.personality.auto_mode

    @property
    def in_rtl(self) -> bool:
        return self.mode == self.personality.rtl_mode

    @property
    def navigating(self) -> bool:
        """The navigator drives (AUTO outside the guided submode, RTL)."""
        return (self.in_auto and not self.runner.guided) or self.in_rtl

    @property
    def expects_setpoints(self) -> bool:
        """Engaged and not in a take-off or landing (lockstep waits for setpoints only then)."""
        return self.engaged and (not self.profile.multicopter or self.phase == FLYING)

    @property
    def mode_name(self) -> str:
        return self.profile.mode_name(self.mode)

    @property
    def landed_state(self) -> int:
        return LANDED_STATE[self.phase] if self.profile.multicopter else mavlink2.MAV_LANDED_STATE_UNDEFINED

    @property
    def hold_mode(self) -> int:
        """The mode another client (or a failsafe) takes over in: HOLD, LOITER, AUTO.LOITER."""
        return self.personality.hold_mode

    def proof_of_life(self, now_ms: int) -> bool:
        """PX4's check before OFFBOARD (commander's OffboardChecks): a usable setpoint received
        within COM_OF_LOSS_T of ``now_ms`` (the built-in vehicle always has the local position and
        velocity a velocity setpoint needs). One setpoint is enough, as MAVSDK's usual sequence
        sends (``set_velocity_body`` then ``offboard.start()``); the docs' "more than a second" of
        streaming is what a careful client does (the service streams ``proof_of_life_s``)."""
        if self._stream_last_ms is None:
            return False
        loss_ms = self.params.get("COM_OF_LOSS_T", mc.PX4_COM_OF_LOSS_T_S) * 1000.0
        return now_ms - self._stream_last_ms <= loss_ms

    def flyable(self, mode: int) -> bool:
        return self.personality.flyable(mode)

    # --- the world's side: once per simulation period --------------------------------------

    def update(self, now_ms: int, altitude: float, climb: float) -> list[Any]:
        """Once per simulation period, before :meth:`command`: the world's altitude (m, up) and
        climb (m/s) drive the copters' flight phase (take-off done, touchdown, DISARM_DELAY) and
        PX4's offboard-loss failsafe. Returns the events it caused (mode / arming changes)."""
        events: list[Any] = []
        self._now_ms = now_ms
        prof = self.profile
        if prof.px4 and self.engaged and prof.in_control_mode(self.mode):
            loss_ms = self.params.get("COM_OF_LOSS_T", mc.PX4_COM_OF_LOSS_T_S) * 1000.0
            last = self._stream_last_ms
            if last is None or now_ms - last > loss_ms:
                self.counters.offboard_lost += 1
                self._set_mode_internal(mc.PX4_MODE_LOITER, events)
                self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Failsafe: no offboard, activating Hold")
        if not prof.multicopter:
            return events
        self.altitude = float(altitude)
        on_ground = altitude <= GROUND_M
        if self.phase == TAKING_OFF:
            if self.takeoff_target_m is not None and altitude >= self.takeoff_target_m - 1e-6:
                self.phase = FLYING
                self.takeoff_target_m = None
                if prof.px4 and self.mode == mc.PX4_MODE_TAKEOFF:
                    self._set_mode_internal(mc.PX4_MODE_LOITER, events)
        elif self.phase in (FLYING, LANDING) and on_ground and climb <= 0.0:
            self.phase = LANDED
            if self.armed and self._landing_mode():
                self.armed = False
                self.counters.auto_disarms += 1
                self._clear_setpoint()
                events.append(ArmedChanged(False))
                self._statustext(mavlink2.MAV_SEVERITY_INFO, "Landed: disarmed")
                if self.in_auto and self.runner.landing:
                    self.runner._complete()  # the mission's landing (NAV_LAND, RTL) was its end
        elif self.phase == FLYING and self._landing_mode():
            self.phase = LANDING
        if self.phase == LANDED and self.armed:
            if self._ground_since_ms is None:
                self._ground_since_ms = now_ms
            delay = self.params.get("DISARM_DELAY", self.params.get("COM_DISARM_PRFLT", mc.DISARM_DELAY_S))
            if delay > 0 and now_ms - self._ground_since_ms >= delay * 1000.0:
                self.armed = False
                self.counters.auto_disarms += 1
                self._clear_setpoint()
                events.append(ArmedChanged(False))
                self._statustext(mavlink2.MAV_SEVERITY_INFO, "Disarming: on the ground (DISARM_DELAY)")
        else:
            self._ground_since_ms = None
        return events

    def _landing_mode(self) -> bool:
        """LAND, AUTO at a landing (NAV_LAND, RTL item at home), RTL at home (copters)."""
        if self.mode == self.personality.land_mode:
            return True
        if self.in_auto and self.runner.landing:
            return True
        return self.profile.multicopter and self.in_rtl and self._rtl_home

    # --- missions (sim.vehicle_mission) ---------------------------------------------------------

    def navigate(self, x: float, y: float, theta: float, v: float, now_ms: int) -> list[Any]:
        """Once per simulation period, before :meth:`command`: where the vehicle is; in AUTO and
        RTL the navigator's command for the period. Returns the events (items reached)."""
        self._pos, self._theta, self._v = (x, y), theta, v
        self._now_ms = now_ms
        events: list[Any] = []
        veh = self.vehicle
        if self.in_auto and self.armed:
            r = self.runner
            if r.submode == "takeoff" and self.profile.multicopter:
                if self.phase == LANDED and r.target_alt is not None:
                    self.phase = TAKING_OFF
                    self.takeoff_target_m = r.target_alt
                    self.counters.takeoffs += 1
                elif self.phase == FLYING and r.target_alt is not None and self.altitude >= r.target_alt - 0.1:
                    r._advance(self._pos)
            self._nav, events = r.step(x, y, theta, v, veh.v_max, veh.yaw_rate_max, veh.accel_max)
        elif self.in_rtl and self.armed:
            if math.hypot(x, y) <= 0.5:
                self._rtl_home = True
            self._nav = (
                NavCommand(0.0, 0.0)
                if self._rtl_home
                else steer(
                    x, y, theta, (0.0, 0.0), self.runner._speed(veh.v_max), veh.yaw_rate_max, veh.accel_max, True
                )
            )
        else:
            self._nav = NavCommand(0.0, 0.0)
        return events

    def mission_current_due(self) -> bool:
        """The current item changed since the last MISSION_CURRENT sent (the link sends one)."""
        return self.runner.present and self._mission_seq_sent != (self.runner.current, self.runner.state)

    def mission_current_sent(self) -> None:
        self._mission_seq_sent = (self.runner.current, self.runner.state)

    def set_mission_current(self, seq: float) -> int:
        """MAV_CMD_DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT. Returns the MAV_RESULT."""
        if not math.isfinite(seq) or not self.runner.set_current(int(seq), self._pos, self.in_auto):
            return mavlink2.MAV_RESULT_FAILED
        self._clear_setpoint()  # out of the guided submode (a new item)
        return mavlink2.MAV_RESULT_ACCEPTED

    def pause_continue(self, param1: float) -> int:
        """MAV_CMD_DO_PAUSE_CONTINUE as ArduPilot answers it (``sim.vehicle_mission``'s docstring).
        Returns the MAV_RESULT."""
        C = mavlink2
        if not self.profile.multicopter or self.profile.px4:
            self.counters.commands_unsupported += 1
            return C.MAV_RESULT_UNSUPPORTED  # ArduPilot Rover (and PX4) have no handler
        p = int(param1) if math.isfinite(param1) else -1
        guided = self.profile.in_control_mode(self.mode)
        if p == 0:
            if self.in_auto and self.runner.pause(self._pos):
                return C.MAV_RESULT_ACCEPTED
            if guided:
                self.guided_paused = True
                return C.MAV_RESULT_ACCEPTED
            self._statustext(C.MAV_SEVERITY_INFO, "Failed to pause")
            return C.MAV_RESULT_FAILED
        if p == 1:
            if self.in_auto:
                self.runner.resume()
                return C.MAV_RESULT_ACCEPTED
            if guided:
                self.guided_paused = False
                return C.MAV_RESULT_ACCEPTED
            self._statustext(C.MAV_SEVERITY_INFO, "Failed to resume")
            return C.MAV_RESULT_FAILED
        return C.MAV_RESULT_DENIED

    def climb_command(self, now_ms: int, dt_s: float) -> float:
        """Copters: climb rate (m/s, up positive) to hold over the next ``dt_s``; 0 for rovers.
        A take-off climbs at ``climb_max`` and stops exactly at its target altitude."""
        if not self.profile.multicopter or not self.armed:
            return 0.0
        cmax = self._climb_max
        if self.phase == TAKING_OFF and self.takeoff_target_m is not None:
            return min(cmax, max(0.0, (self.takeoff_target_m - self.altitude) / dt_s))
        if self._landing_mode():
            return -self._land_speed
        if self.phase != FLYING:
            return 0.0
        if self.navigating:
            target = self.runner.climb_target() if self.in_auto else None
            if target is None:
                return 0.0
            return min(max((target - self.altitude) / dt_s, -cmax), cmax)
        v, _ = self.command(now_ms)  # applies the setpoint timeout and the engagement
        if not self.engaged or self._last_setpoint_ms is None or self._timed_out:
            return 0.0
        return min(max(self._climb_cmd, -cmax), cmax)

    def command(self, now_ms: int) -> tuple[float, float]:
        """(forward speed m/s, map yaw rate rad/s) to hold over the next period."""
        if self.armed and self.navigating:
            if self.profile.multicopter and self.phase != FLYING:
                return 0.0, 0.0
            return self._nav.v, self._nav.yaw_rate
        if not self.engaged or self._last_setpoint_ms is None:
            return 0.0, 0.0
        if self.guided_paused and self.profile.in_control_mode(self.mode):
            return 0.0, 0.0  # ArduCopter's paused GUIDED holds, whatever the targets say
        if self.profile.multicopter and self.phase != FLYING:
            return 0.0, 0.0  # on the ground, climbing out or landing: no horizontal motion
        if now_ms - self._last_setpoint_ms > self._setpoint_timeout_s * 1000.0:
            if not self._timed_out:
                self._timed_out = True
                self.counters.setpoint_timeouts += 1
            return 0.0, 0.0
        return self._v_cmd, self._w_cmd

    # --- transitions --------------------------------------------------------------------------

    def set_mode(self, mode: int) -> bool:
        if not self.flyable(mode):
            return False
        if mode != self.mode:
            if mode == self.personality.auto_mode:
                if not self.runner.enter(self._pos):
                    return False
            elif self.in_auto:
                self.runner.leave()
            if mode == self.personality.rtl_mode:
                self._rtl_home = False
            if self.profile.in_control_mode(mode):
                self.guided_paused = False  # ArduCopter's ModeGuided::init
            self.mode = mode
            self._clear_setpoint()
            if (
                self.profile.multicopter
                and self.phase == TAKING_OFF
                and not (mode == mc.COPTER_MODE_GUIDED or mode == mc.PX4_MODE_TAKEOFF)
            ):
                self.phase = FLYING if self.altitude > GROUND_M else LANDED  # take-off abandoned
                self.takeoff_target_m = None
        return True

    def _set_mode_internal(self, mode: int, events: list[Any]) -> None:
        if mode != self.mode and self.set_mode(mode):
            events.append(ModeChanged(self.mode, self.mode_name))

    def set_armed(self, armed: bool) -> bool:
        if armed and not self.has_reading:
            return False
        if armed != self.armed:
            self.armed = armed
            self._clear_setpoint()
        return True

    def _clear_setpoint(self) -> None:
        self._v_cmd = self._w_cmd = 0.0
        self._climb_cmd = 0.0
        self._last_setpoint_ms = None
        self._timed_out = False

    def arm_disarm(self, param1: float, events: list[Any]) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM: param1 1 arms (refused without a reading, as a failed
        pre-arm check), 0 disarms, anything else is unsupported. Returns the MAV_RESULT."""
        C = mavlink2
        if param1 == 1.0:
            was = self.armed
            if self.set_armed(True):
                if not was:
                    events.append(ArmedChanged(True))
                return C.MAV_RESULT_ACCEPTED
            self._statustext(C.MAV_SEVERITY_CRITICAL, "PreArm: Rangefinder: no reading yet")
            return C.MAV_RESULT_FAILED
        if param1 == 0.0:
            was = self.armed
            self.set_armed(False)
            if was:
                events.append(ArmedChanged(False))
            return C.MAV_RESULT_ACCEPTED
        return C.MAV_RESULT_UNSUPPORTED

    def request_mode(self, base_mode: int, custom_mode: int, events: list[Any]) -> int:
        """DO_SET_MODE / SET_MODE to ``custom_mode``. Returns the MAV_RESULT."""
        C = mavlink2
        if not base_mode & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return C.MAV_RESULT_UNSUPPORTED
        old = self.mode
        if (
            self.profile.px4
            and self.profile.in_control_mode(custom_mode)
            and not self.profile.in_control_mode(old)
            and not self.proof_of_life(self._now_ms)
        ):
            self.counters.offboard_refused += 1
            self._statustext(C.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return C.MAV_RESULT_TEMPORARILY_REJECTED
        if custom_mode == self.personality.auto_mode and custom_mode != old:
            if not self.runner.present:
                self._statustext(C.MAV_SEVERITY_NOTICE, "No Mission. Can't set AUTO.")
                return C.MAV_RESULT_FAILED
            items = self.runner.items
            if (
                self.profile.multicopter
                and self.armed
                and self.phase == LANDED
                and not (len(items) > 1 and items[1].command == mavlink2.MAV_CMD_NAV_TAKEOFF)
            ):
                self._statustext(C.MAV_SEVERITY_CRITICAL, "Auto: Missing Takeoff Cmd")
                return C.MAV_RESULT_FAILED
        if not self.set_mode(custom_mode):
            return C.MAV_RESULT_FAILED
        if self.mode != old:
            events.append(ModeChanged(self.mode, self.mode_name))
        return C.MAV_RESULT_ACCEPTED

    def takeoff(self, param7: float, events: list[Any]) -> int:
        """MAV_CMD_NAV_TAKEOFF: ArduCopter param7 = altitude above home; PX4 param7 = AMSL
        altitude, NaN = MIS_TAKEOFF_ALT. Returns the MAV_RESULT."""
        C, prof = mavlink2, self.profile
        if not prof.multicopter:
            self.counters.commands_unsupported += 1
            return C.MAV_RESULT_UNSUPPORTED
        if not self.armed:
            self._statustext(C.MAV_SEVERITY_WARNING, "Takeoff: not armed")
            return C.MAV_RESULT_DENIED if prof.px4 else C.MAV_RESULT_FAILED
        if self.phase != LANDED:
            return C.MAV_RESULT_FAILED  # already flying
        if prof.px4:
            target = (float(param7) - HOME_ALT_M) if math.isfinite(param7) else self.params["MIS_TAKEOFF_ALT"]
        else:
            if self.mode != mc.COPTER_MODE_GUIDED:
                return C.MAV_RESULT_FAILED
            target = float(param7)
        if not (math.isfinite(target) and 0.5 <= target <= 100.0):
            return C.MAV_RESULT_FAILED
        self.phase = TAKING_OFF
        self.takeoff_target_m = target
        self.counters.takeoffs += 1
        if prof.px4:
            old = self.mode
            self.mode = mc.PX4_MODE_TAKEOFF
            self._clear_setpoint()
            if old != self.mode:
                events.append(ModeChanged(self.mode, self.mode_name))
        return C.MAV_RESULT_ACCEPTED

    def land(self, events: list[Any]) -> int:
        """MAV_CMD_NAV_LAND (copters): the landing mode. Returns the MAV_RESULT."""
        old = self.mode
        ok = self.set_mode(self.personality.land_mode)
        if ok and self.mode != old:
            events.append(ModeChanged(self.mode, self.mode_name))
        return mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_FAILED

    def accept_setpoint(
        self, time_boot_ms: int, vx: float, vz: float, yaw_rate_ned: float, peer: Any, now_ms: int, events: list[Any]
    ) -> None:
        """A well-formed SET_POSITION_TARGET_LOCAL_NED for this vehicle (frame, mask and finite
        values already checked): counts for PX4's proof of life, and when engaged becomes the
        command, ``vx`` clipped to [-reverse_speed_max, v_max] (0 for a vehicle that does not
        reverse) and the yaw rate (NED, clockwise) turned into the
        map frame and clipped to the model's command bound (companion.core.vehicle.yaw_command_max:
        yaw_rate_max, or a car's steering lock); a copter's ``vz`` (NED, down) is its climb."""
        c = self.counters
        if self.profile.px4:  # PX4's proof of life: an unbroken stream, engaged or not
            gap_ms = 1000.0 / mc.PX4_OFFBOARD_MIN_RATE_HZ
            if self._stream_last_ms is None or now_ms - self._stream_last_ms > gap_ms:
                self._stream_start_ms = now_ms
            self._stream_last_ms = now_ms
        if not self.engaged:
            c.setpoints_not_engaged += 1
            return
        if self.profile.multicopter:
            self._climb_cmd = -float(vz) if math.isfinite(vz) else 0.0  # NED down -> up
            if self.phase == TAKING_OFF and not self.profile.px4:
                # ArduCopter: a velocity target during the take-off ends it (velocity control)
                self.phase = FLYING
                self.takeoff_target_m = None
        v = min(max(float(vx), -self.vehicle.reverse_speed_max), self.vehicle.v_max)  # negative: backing up
        w_max = yaw_command_max(self.vehicle)  # the model's: a car's yaw gain is made up by a larger command
        w = min(max(frames.yawspeed_ned_to_map(float(yaw_rate_ned)), -w_max), w_max)
        if v != vx or w != frames.yawspeed_ned_to_map(yaw_rate_ned):
            c.setpoints_clipped += 1
        c.setpoints_accepted += 1
        self._v_cmd, self._w_cmd = v, w
        self._last_setpoint_ms = now_ms
        self._timed_out = False
        events.append(SetpointAccepted(int(time_boot_ms), v, w, peer))
