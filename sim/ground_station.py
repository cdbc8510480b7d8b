"""A scripted ground station, for tests and for operators without one: uploads and downloads
missions and fences with the mission protocol (``companion.mavlink.mission``), sets modes, arms,
takes off, pauses and continues the companion (MAV_CMD_DO_PAUSE_CONTINUE), and keeps every
STATUSTEXT and COMMAND_ACK it hears.

It speaks as a GCS (system 255, component 190 by default, HEARTBEAT MAV_TYPE_GCS) over a
pymavlink connection string (``companion.mavlink.transport.Transport``: ``udpout:`` to the
built-in SITL or a MAVProxy output, ``tcp:`` to an ArduPilot SITL serial port, ``udpin:`` where
the autopilot sends to it). Blocking calls with wall-clock timeouts: this is a client for scripts,
not a part of the service.

::

    with GroundStation("udpout:127.0.0.1:14550") as gs:
        gs.wait_vehicle()
        gs.upload(pm.MISSION_TYPE_MISSION, items)
        gs.upload(pm.MISSION_TYPE_FENCE, pm.fence_items(zones))
        gs.set_mode(profile.mission_mode); gs.arm()
        gs.pause()                       # the companion (component 191) stops and holds
        gs.statustexts                   # [(sysid, compid, severity, text), ...]
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.mavlink.link import LinkCounters
from companion.mavlink.mission import Download, TransferDone, Upload
from companion.mavlink.outgoing import OutgoingFrames
from companion.mavlink.transport import Transport
from protocols import mavlink_contract as mc
from protocols import mission as pm

C = mavlink2


class GroundStationError(RuntimeError):
    """A transfer or command that did not succeed (the reason in the message)."""


@dataclass(frozen=True)
class Heard:
    """A STATUSTEXT heard: who sent it and what it said."""

    t: float  # wall clock (time.monotonic) when heard
    sysid: int
    compid: int
    severity: int
    text: str


class GroundStation:
    def __init__(
        self,
        url: str,
        *,
        sysid: int = 255,
        compid: int = 190,
        target_system: int = mc.DEFAULT_SYSTEM_ID,
        target_component: int = mc.AUTOPILOT_COMPONENT_ID,
        companion_component: int = mc.COMPANION_COMPONENT_ID,
    ):
        self.transport = Transport(url, source_system=sysid, source_component=compid)
        self.sysid, self.compid = sysid, compid
        self.target_system, self.target_component = target_system, target_component
        self.companion_component = companion_component
        self.counters = LinkCounters()
        self.out = OutgoingFrames(sysid, compid, target_system, target_component, None, self.counters)
        self.companion = OutgoingFrames(sysid, compid, target_system, companion_component, None, self.counters)
        self._parser = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._parser.robust_parsing = True
        self.statustexts: list[Heard] = []
        self.acks: list[tuple[float, int, int, int, int]] = []  # (t, sysid, compid, command, result)
        self.heartbeat: Any = None  # the autopilot's last HEARTBEAT
        self.companion_heartbeat: Any = None
        self.mission_current: Any = None
        self.position: Any = None  # the last LOCAL_POSITION_NED
        self.origin: tuple[int, int] | None = None  # GPS_GLOBAL_ORIGIN (lat_e7, lon_e7)
        self._next_hb = -math.inf

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.transport.close()

    # --- the link ------------------------------------------------------------------------------

    def send(self, data: bytes) -> None:
        self.transport.write(data)

    def _beat(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            hb = self._parser.heartbeat_encode(C.MAV_TYPE_GCS, C.MAV_AUTOPILOT_INVALID, 0, 0, C.MAV_STATE_ACTIVE)
            self.send(bytes(hb.pack(self._parser)))

    def pump(self, timeout: float = 0.05) -> list[Any]:
        """Read what arrives within ``timeout`` s; keep STATUSTEXT, COMMAND_ACK, HEARTBEAT, ...;
        return the decoded messages."""
        self._beat()
        out: list[Any] = []
        for data in self.transport.read(timeout):
            for m in self._parser.parse_buffer(data) or []:
                t = m.get_type()
                if t in ("BAD_DATA", "UNKNOWN"):
                    continue
                out.append(m)
                src = (m.get_srcSystem(), m.get_srcComponent())
                if t == "STATUSTEXT":
                    text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
                    self.statustexts.append(Heard(time.monotonic(), *src, int(m.severity), text.rstrip("\x00")))
                elif t == "COMMAND_ACK":
                    self.acks.append((time.monotonic(), *src, int(m.command), int(m.result)))
                elif t == "HEARTBEAT" and src[0] == self.target_system:
                    if src[1] == self.target_component:
                        self.heartbeat = m
                    elif src[1] == self.companion_component:
                        self.companion_heartbeat = m
                elif t == "MISSION_CURRENT" and src == (self.target_system, self.target_component):
                    self.mission_current = m
                elif t == "LOCAL_POSITION_NED" and src == (self.target_system, self.target_component):
                    self.position = m
                elif t == "GPS_GLOBAL_ORIGIN":
                    self.origin = (int(m.latitude), int(m.longitude))
        return out

    def wait(self, pred, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.05)
            if pred():
                return
        raise GroundStationError(f"timed out after {timeout:g} s waiting for {what}")

    def wait_vehicle(self, timeout: float = 30.0) -> None:
        self.wait(lambda: self.heartbeat is not None, timeout, "the vehicle's HEARTBEAT")

    # --- the mission protocol ----------------------------------------------------------------

    def _transfer(self, tr: Any, timeout: float) -> Any:
        self.send(tr.start(time.monotonic()))
        end = time.monotonic() + timeout
        while not tr.done and time.monotonic() < end:
            for m in self.pump(0.05):
                if m.get_srcSystem() == self.target_system and m.get_srcComponent() == self.target_component:
                    if getattr(m, "target_system", self.sysid) in (0, self.sysid):
                        self.send(tr.on_message(m, time.monotonic()))
            self.send(tr.tick(time.monotonic()))
        if not tr.done:
            raise GroundStationError(f"mission transfer (type {tr.mission_type}) timed out after {timeout:g} s")
        if not isinstance(tr.result, TransferDone):
            raise GroundStationError(tr.result.reason)
        return tr.result

    def upload(self, mission_type: int, items: list[pm.MissionItem], timeout: float = 20.0) -> None:
        """Upload ``items`` (a mission: item 0 is home, any position; the vehicle replaces it)."""
        self._transfer(Upload(self.out, mission_type, list(items)), timeout)

    def download(self, mission_type: int, timeout: float = 20.0) -> tuple[pm.MissionItem, ...]:
        return self._transfer(Download(self.out, mission_type), timeout).items

    def request_origin(self, timeout: float = 10.0) -> tuple[int, int]:
        """GPS_GLOBAL_ORIGIN (lat_e7, lon_e7): the local NED origin the positions are relative to
        (asked for every second: an autopilot has none until its first position fix)."""
        end = time.monotonic() + timeout
        while self.origin is None and time.monotonic() < end:
            self.send(self.out.request_message(C.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))
            t = time.monotonic() + 1.0
            while self.origin is None and time.monotonic() < t:
                self.pump(0.05)
        if self.origin is None:
            raise GroundStationError("no GPS_GLOBAL_ORIGIN")
        return self.origin

    # --- commands ------------------------------------------------------------------------------

    def command(self, command: int, *params: float, component: int | None = None, timeout: float = 5.0) -> int:
        """COMMAND_LONG to the autopilot (or ``component``); its COMMAND_ACK's result, retrying
        every second."""
        out = self.out if component in (None, self.target_component) else None
        if out is None:
            out = OutgoingFrames(self.sysid, self.compid, self.target_system, int(component or 0), None, self.counters)
        src_comp = self.target_component if component is None else component
        end = time.monotonic() + timeout
        tries = 0
        while time.monotonic() < end:
            seen = len(self.acks)
            self.send(out.command_long(command, *params, retry=tries > 0))
            tries += 1
            t = min(end, time.monotonic() + 1.0)
            while time.monotonic() < t:
                self.pump(0.05)
                for _, sys_, comp, cmd, res in self.acks[seen:]:
                    if cmd == command and sys_ == self.target_system and comp == src_comp:
                        return res
        raise GroundStationError(f"no COMMAND_ACK for command {command} from component {src_comp}")

    def stream(self, msgid: int, rate_hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ``msgid`` at ``rate_hz`` (ArduPilot streams little to a
        new link until asked)."""
        return self.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, float(msgid), 1e6 / rate_hz)

    def set_mode(self, custom_mode: int, px4: bool = False) -> int:
        if px4:
            main, sub = mc.px4_mode_parts(custom_mode)
            return self.command(C.MAV_CMD_DO_SET_MODE, C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        return self.command(C.MAV_CMD_DO_SET_MODE, C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)

    def arm(self, timeout: float = 5.0) -> int:
        return self.command(C.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, timeout=timeout)

    def takeoff(self, altitude_m: float) -> int:
        return self.command(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float(altitude_m))

    def pause(self, component: int | None = None) -> int:
        """MAV_CMD_DO_PAUSE_CONTINUE param1 0 to the companion (default component 191)."""
        return self.command(C.MAV_CMD_DO_PAUSE_CONTINUE, 0.0, component=component or self.companion_component)

    def resume(self, component: int | None = None) -> int:
        """MAV_CMD_DO_PAUSE_CONTINUE param1 1 to the companion."""
        return self.command(C.MAV_CMD_DO_PAUSE_CONTINUE, 1.0, component=component or self.companion_component)

    def said(self, fragment: str, compid: int | None = None) -> list[Heard]:
        """The STATUSTEXTs heard that contain ``fragment`` (from ``compid`` if given)."""
        return [h for h in self.statustexts if fragment in h.text and (compid is None or h.compid == compid)]
