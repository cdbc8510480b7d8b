"""The frames the companion sends to its vehicle, packed by pymavlink's codec: its HEARTBEAT, the
setpoints (SET_POSITION_TARGET_LOCAL_NED, stamped with the reading they answer), COMMAND_LONG
(arming, mode changes, take-off and landing as each vehicle profile wants them, message intervals)
and PARAM_SET. Every method returns the packed bytes (signed with a signing key); nothing is sent
here. :class:`companion.mavlink.link.CompanionLink` is one of these, with the decoding of the
vehicle's frames on top.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.mavlink.profiles import VehicleProfile
from protocols import frames
from protocols import mavlink_contract as mc

C = mavlink2


class _Sink:
    """File-like target of pymavlink's ``*_send``: collects the packed frames."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


class OutgoingFrames:
    """Packs the companion's frames as system ``sysid``, component ``compid``, addressed to
    ``target_system`` / ``target_component``. ``signing``: a
    :class:`companion.mavlink.signing.LinkSigning` that signs every frame, or None. ``counters``:
    where ``frames_out`` and ``bytes_out`` are counted. The take-off, landing and control-mode
    commands follow ``self.profile`` (None: ArduPilot Rover's), which the owner sets once the
    vehicle is known."""

    profile: VehicleProfile | None = None

    def __init__(
        self, sysid: int, compid: int, target_system: int, target_component: int, signing: Any, counters: Any
    ) -> None:
        self._target_system = target_system
        self._target_component = target_component
        self._out_counters = counters
        self._sink = _Sink()
        self._mav = mavlink2.MAVLink(self._sink, srcSystem=sysid, srcComponent=compid)
        if signing is not None:
            signing.setup_sender(self._mav)
        self._confirmation = 0

    def _take(self) -> bytes:
        out = b"".join(self._sink.frames)
        self._out_counters.frames_out += len(self._sink.frames)
        self._out_counters.bytes_out += len(out)
        self._sink.frames.clear()
        return out

    def heartbeat_frame(self) -> bytes:
        """Our HEARTBEAT: an onboard controller, not an autopilot (companion/DESIGN.md §6)."""
        self._mav.heartbeat_send(C.MAV_TYPE_ONBOARD_CONTROLLER, C.MAV_AUTOPILOT_INVALID, 0, 0, C.MAV_STATE_ACTIVE)
        return self._take()

    def setpoint(self, time_boot_ms: int, v: float, yaw_rate_map: float, vz: float = 0.0) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED: body-frame forward speed ``v`` m/s and yaw rate (map
        frame, CCW positive, sent as NED). Stamped with the reading it answers (contract).
        ``vz``: m/s, NED (down positive), a copter's altitude hold; 0 for rovers."""
        vz = float(vz) if math.isfinite(vz) else 0.0
        self._mav.set_position_target_local_ned_send(
            int(time_boot_ms) & 0xFFFFFFFF,
            self._target_system,
            self._target_component,
            mc.SETPOINT_FRAME,
            mc.TYPE_MASK_VELOCITY_YAW_RATE,
            0.0,
            0.0,
            0.0,
            float(v),
            0.0,
            vz,
            0.0,
            0.0,
            0.0,
            0.0,
            frames.yaw_rate_map_to_ned(float(yaw_rate_map)),
        )
        return self._take()

    def command_long(self, command: int, *params: float, retry: bool = False) -> bytes:
        if retry:
            self._confirmation = (self._confirmation + 1) % 256
        else:
            self._confirmation = 0
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._mav.command_long_send(self._target_system, self._target_component, command, self._confirmation, *p[:7])
        return self._take()

    def set_message_interval(self, msgid: int, interval_us: float) -> bytes:
        return self.command_long(C.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, interval_us)

    def set_mode(self, custom_mode: int = mc.MODE_GUIDED, retry: bool = False) -> bytes:
        return self.command_long(C.MAV_CMD_DO_SET_MODE, C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode, retry=retry)

    def arm(self, arm: bool = True, retry: bool = False) -> bytes:
        return self.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0, retry=retry)

    def set_control_mode(self, retry: bool = False) -> bytes:
        """DO_SET_MODE to the profile's companion-control mode (GUIDED 15 / GUIDED 4 / OFFBOARD)."""
        prof = self.profile
        if prof is None:
            return self.set_mode(mc.MODE_GUIDED, retry=retry)
        return self.command_long(C.MAV_CMD_DO_SET_MODE, *prof.set_mode_params(), retry=retry)

    def set_profile_mode(self, custom_mode: int, retry: bool = False) -> bytes:
        """DO_SET_MODE to ``custom_mode`` in the profile's form (PX4: main and sub mode in param2 and
        param3; ArduPilot: the mode number in param2)."""
        prof = self.profile
        if prof is None:
            return self.set_mode(custom_mode, retry=retry)
        return self.command_long(C.MAV_CMD_DO_SET_MODE, *prof.set_mode_params(custom_mode), retry=retry)

    def takeoff(self, altitude_m: float, retry: bool = False) -> bytes:
        """MAV_CMD_NAV_TAKEOFF. ArduPilot: param7 = altitude above home in m. PX4: param7 is an
        AMSL altitude there, so it is sent as NaN after ``PARAM_SET MIS_TAKEOFF_ALT`` (what
        MAVSDK's ``action.takeoff`` does): PX4 then climbs to MIS_TAKEOFF_ALT above home."""
        prof = self.profile
        if prof is not None and prof.px4:
            out = self.param_set("MIS_TAKEOFF_ALT", altitude_m)
            nan = math.nan
            return out + self.command_long(C.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan, retry=retry)
        return self.command_long(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float(altitude_m), retry=retry)

    def land(self) -> bytes:
        """Land where it is: ArduPilot LAND mode (9); PX4 MAV_CMD_NAV_LAND (AUTO.LAND)."""
        prof = self.profile
        if prof is not None and prof.px4:
            nan = math.nan
            return self.command_long(C.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan)
        return self.set_mode(mc.COPTER_MODE_LAND)

    def param_set(self, name: str, value: float) -> bytes:
        self._mav.param_set_send(
            self._target_system,
            self._target_component,
            name.encode(),
            float(value),
            C.MAV_PARAM_TYPE_REAL32,
        )
        return self._take()

    # --- the mission protocol (companion.mavlink.mission) ---------------------------------------

    def mission_request_list(self, mission_type: int) -> bytes:
        self._mav.mission_request_list_send(self._target_system, self._target_component, mission_type)
        return self._take()

    def mission_request_int(self, seq: int, mission_type: int) -> bytes:
        self._mav.mission_request_int_send(self._target_system, self._target_component, int(seq), mission_type)
        return self._take()

    def mission_ack(self, mission_type: int, result: int) -> bytes:
        self._mav.mission_ack_send(self._target_system, self._target_component, int(result), mission_type)
        return self._take()

    def mission_count(self, count: int, mission_type: int) -> bytes:
        self._mav.mission_count_send(self._target_system, self._target_component, int(count), mission_type)
        return self._take()

    def mission_item(self, item: Any) -> bytes:
        """MISSION_ITEM_INT of a ``protocols.mission.MissionItem``."""
        self._mav.send(item.encode(self._mav, self._target_system, self._target_component))
        return self._take()

    def set_mission_current(self, seq: int) -> bytes:
        """MAV_CMD_DO_SET_MISSION_CURRENT (param1 = seq, param2 0: no reset): the mission goes on
        at ``seq`` (ArduPilot's AP_Mission::set_current_cmd; acknowledged, unlike the
        MISSION_SET_CURRENT message)."""
        return self.command_long(C.MAV_CMD_DO_SET_MISSION_CURRENT, float(seq), 0.0)

    def request_message(self, msgid: int) -> bytes:
        """MAV_CMD_REQUEST_MESSAGE: send ``msgid`` once (e.g. GPS_GLOBAL_ORIGIN)."""
        return self.command_long(C.MAV_CMD_REQUEST_MESSAGE, float(msgid))

    def command_ack(self, command: int, result: int, target_system: int, target_component: int) -> bytes:
        """COMMAND_ACK for a command addressed to us, to its sender."""
        self._mav.command_ack_send(int(command), int(result), 0, 0, int(target_system), int(target_component))
        return self._take()

    def statustext(self, severity: int, text: str) -> bytes:
        """STATUSTEXT (MAV_SEVERITY_*) to every listener, cut to the field's 50 bytes (the autopilot
        routes it to its ground stations and logs it as "SRC=<sys>/<comp>:")."""
        raw = text.encode("utf-8", "replace")[:50]
        self._mav.statustext_send(int(severity), raw)
        return self._take()
