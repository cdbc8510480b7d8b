"""The mission protocol on the companion's side, sans-IO: downloads and uploads of missions and
fences, and the service's view of the mission the vehicle flies and the fence it holds.

Transfers (MAVLink's mission protocol, one ``mission_type`` each, ``protocols.mission``):

- download (:class:`Download`): MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT (seq)
  -> MISSION_ITEM_INT (seq) ... -> MISSION_ACK (accepted). Each request is repeated after
  ``timeout_s`` without its answer, up to ``retries`` times, then the transfer fails with the reason.
- upload (:class:`Upload`, what a ground station does): MISSION_COUNT -> MISSION_REQUEST_INT (or
  MISSION_REQUEST) (seq) -> MISSION_ITEM_INT (seq) ... -> MISSION_ACK (the autopilot's result).

A transfer takes the decoded messages meant for it (:meth:`Download.on_message`) and the time, and
returns the frames to send; it packs them with a :class:`companion.mavlink.outgoing.OutgoingFrames`.
Nothing here reads a clock or a socket.

:class:`MissionWatch` is what the service knows of the mission and the fence (companion/DESIGN.md
§6): MISSION_CURRENT (seq, total, mission state; ``mission_id`` and ``fence_id`` where the
autopilot fills them, read from the frame's bytes since pymavlink's dialect predates them), the
mission's items (downloaded when the vehicle enters its mission mode, when MISSION_CURRENT's total
or mission_id changes, and again after an upload), the fence (downloaded at start, then again when
``fence_id`` changes or, where the autopilot leaves it 0 as ArduPilot does, every
``fence_check_s``, and taken as changed when its items' checksum changes in two downloads in a row,
so that a change made during a download is not taken half old, half new) and the local origin
(GPS_GLOBAL_ORIGIN, asked for with MAV_CMD_REQUEST_MESSAGE) that turns the fence's latitudes and
longitudes into the map frame.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from protocols import mission as pm
from protocols.mavlink_frames import read_header

C = mavlink2


@dataclass(frozen=True)
class MissionCurrent:
    """MISSION_CURRENT: the item being executed (``seq``) of ``total`` (home excluded, as
    ArduPilot counts), the mission state (MISSION_STATE_*, 0 when not sent), whether the mode
    runs the mission, and the opaque ids of the mission and the fence (0 when not filled)."""

    seq: int
    total: int = 0
    mission_state: int = 0
    mission_mode: int = 0
    mission_id: int = 0
    fence_id: int = 0

    @classmethod
    def from_message(cls, msg: Any) -> MissionCurrent:
        seq = int(msg.seq)
        # the MAVLink 2 extensions in wire order: total u16, mission_state u8, mission_mode u8,
        # mission_id u32, fence_id u32, rally_points_id u32 (trailing zeros truncated on the wire)
        h = read_header(bytes(msg.get_msgbuf()))
        payload = (h.payload if h is not None else b"") + bytes(18)
        total, state, mode, mid, fid = struct.unpack_from("<HBBII", payload, 2)
        return cls(seq, int(total), int(state), int(mode), int(mid), int(fid))


@dataclass(frozen=True)
class TransferDone:
    mission_type: int
    items: tuple[pm.MissionItem, ...]
    crc: int


@dataclass(frozen=True)
class TransferFailed:
    mission_type: int
    reason: str


class _Transfer:
    def __init__(self, packer: Any, mission_type: int, timeout_s: float, retries: int):
        self.packer = packer
        self.mission_type = int(mission_type)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.deadline = math.inf
        self.tries = 0
        self.result: TransferDone | TransferFailed | None = None

    @property
    def done(self) -> bool:
        return self.result is not None

    def _arm(self, now: float) -> None:
        self.deadline = now + self.timeout_s

    def _fail(self, reason: str) -> None:
        self.result = TransferFailed(self.mission_type, reason)
        self.deadline = math.inf

    def _ours(self, msg: Any) -> bool:
        return int(getattr(msg, "mission_type", 0) or 0) == self.mission_type


class Download(_Transfer):
    """Download every item of ``mission_type``; ``result`` is a :class:`TransferDone` or
    :class:`TransferFailed` when finished."""

    def __init__(self, packer: Any, mission_type: int, timeout_s: float = 1.5, retries: int = 5):
        super().__init__(packer, mission_type, timeout_s, retries)
        self.count: int | None = None
        self.items: list[pm.MissionItem] = []

    def start(self, now: float) -> bytes:
        self._arm(now)
        self.tries = 1
        return self.packer.mission_request_list(self.mission_type)

    def _request(self) -> bytes:
        return self.packer.mission_request_int(len(self.items), self.mission_type)

    def on_message(self, msg: Any, now: float) -> bytes:
        if self.done or not self._ours(msg):
            return b""
        t = msg.get_type()
        if t == "MISSION_COUNT" and self.count is None:
            self.count = int(msg.count)
            self.tries = 1
            if self.count == 0:
                self._finish()
                return b""
            self._arm(now)
            return self._request()
        if t in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.count is not None and int(msg.seq) == len(self.items):
            if t == "MISSION_ITEM":  # the float form: degrees in x, y
                item = pm.MissionItem(
                    int(msg.seq),
                    int(msg.command),
                    int(msg.frame),
                    float(msg.param1),
                    float(msg.param2),
                    float(msg.param3),
                    float(msg.param4),
                    int(round(float(msg.x) * 1e7)) if int(msg.frame) in pm.GLOBAL_FRAMES else int(msg.x),
                    int(round(float(msg.y) * 1e7)) if int(msg.frame) in pm.GLOBAL_FRAMES else int(msg.y),
                    float(msg.z),
                    int(msg.current),
                    int(msg.autocontinue),
                    self.mission_type,
                )
            else:
                item = pm.MissionItem.from_message(msg)
            self.items.append(item)
            self.tries = 1
            if len(self.items) == self.count:
                self._finish()
                return self.packer.mission_ack(self.mission_type, C.MAV_MISSION_ACCEPTED)
            self._arm(now)
            return self._request()
        if t == "MISSION_ACK" and int(msg.type) != C.MAV_MISSION_ACCEPTED:
            self._fail(f"the vehicle refused the download: {_mission_result(int(msg.type))}")
        return b""

    def _finish(self) -> None:
        items = tuple(self.items)
        self.result = TransferDone(self.mission_type, items, pm.items_crc(items))
        self.deadline = math.inf

    def tick(self, now: float) -> bytes:
        if self.done or now < self.deadline:
            return b""
        if self.tries >= self.retries:
            what = "MISSION_COUNT" if self.count is None else f"item {len(self.items)} of {self.count}"
            self._fail(f"no answer ({what}) after {self.tries} requests")
            return b""
        self.tries += 1
        self._arm(now)
        return self.packer.mission_request_list(self.mission_type) if self.count is None else self._request()


class Upload(_Transfer):
    """Upload ``items`` as ``mission_type`` (seq renumbered from 0); ``result`` is a
    :class:`TransferDone` (the vehicle accepted) or :class:`TransferFailed`."""

    def __init__(
        self, packer: Any, mission_type: int, items: list[pm.MissionItem], timeout_s: float = 1.5, retries: int = 5
    ):
        super().__init__(packer, mission_type, timeout_s, retries)
        # renumbered from 0, every item of the transfer's type
        self.items = [replace(it, seq=i, mission_type=self.mission_type) for i, it in enumerate(items)]
        self.requested = -1

    def start(self, now: float) -> bytes:
        self._arm(now)
        self.tries = 1
        return self.packer.mission_count(len(self.items), self.mission_type)

    def on_message(self, msg: Any, now: float) -> bytes:
        if self.done or not self._ours(msg):
            return b""
        t = msg.get_type()
        if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(msg.seq)
            if not 0 <= seq < len(self.items):
                return b""
            if seq != self.requested:
                self.tries = 1
            self.requested = seq
            self._arm(now)
            return self.packer.mission_item(self.items[seq])
        if t == "MISSION_ACK":
            if int(msg.type) == C.MAV_MISSION_ACCEPTED:
                items = tuple(self.items)
                self.result = TransferDone(self.mission_type, items, pm.items_crc(items))
                self.deadline = math.inf
            else:
                self._fail(f"the vehicle refused the upload: {_mission_result(int(msg.type))}")
        return b""

    def tick(self, now: float) -> bytes:
        if self.done or now < self.deadline:
            return b""
        if self.tries >= self.retries:
            self._fail(f"no answer after {self.tries} tries (last request: item {self.requested})")
            return b""
        self.tries += 1
        self._arm(now)
        if self.requested < 0:
            return self.packer.mission_count(len(self.items), self.mission_type)
        return self.packer.mission_item(self.items[self.requested])


def _mission_result(code: int) -> str:
    e = C.enums["MAV_MISSION_RESULT"].get(code)
    return e.name.replace("MAV_MISSION_", "") if e is not None else str(code)


MISSION_MESSAGES = frozenset(
    {"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK", "MISSION_REQUEST_INT", "MISSION_REQUEST"}
)


# --- the service's view --------------------------------------------------------------------------


@dataclass(frozen=True)
class MissionLoaded:
    """The mission was (re)downloaded."""

    items: tuple[pm.MissionItem, ...]


@dataclass(frozen=True)
class FenceChanged:
    """The fence was downloaded and differs from the one held (or is the first): ``zones`` in
    latitude and longitude, ``error`` set when its items are not a valid fence."""

    zones: pm.LatLonZones
    crc: int
    error: str = ""


@dataclass(frozen=True)
class MissionNote:
    """Something the operator should hear about (a failed transfer...)."""

    text: str


class MissionWatch:
    """The mission and the fence of one vehicle, kept up to date (module docstring).

    ``packer``: the link's frame packer (:class:`companion.mavlink.outgoing.OutgoingFrames`).
    Feed it every decoded mission-protocol message, MISSION_CURRENT and GPS_GLOBAL_ORIGIN
    (:meth:`on_message`) and call :meth:`tick` often; both return the frames to send. What it
    learned comes out of :meth:`take_notes` (:class:`MissionLoaded`, :class:`FenceChanged`,
    :class:`MissionNote`)."""

    def __init__(self, packer: Any, *, fence_check_s: float = 5.0, timeout_s: float = 1.5, retries: int = 5):
        self.packer = packer
        self.fence_check_s = float(fence_check_s)
        self.timeout_s = timeout_s
        self.retries = retries
        self.current: MissionCurrent | None = None
        self.items: tuple[pm.MissionItem, ...] | None = None
        self.fence: pm.LatLonZones | None = None
        self.fence_crc: int | None = None
        self.fence_error = ""
        self.fence_downloads = 0
        self.origin: tuple[int, int] | None = None  # (lat_e7, lon_e7) of the local NED origin
        self._transfer: Download | None = None
        self._want: list[int] = []  # mission types to download, in order
        self._next_fence_check = -math.inf
        self._next_origin = -math.inf
        self._notes: list[Any] = []
        self._mission_id: int | None = None
        self._fence_id: int | None = None
        self._mission_crc: int | None = None
        self._candidate: dict[int, int] = {}  # mission type -> checksum seen once, to be confirmed
        self.started = False

    # --- what is known ---------------------------------------------------------------------

    def item(self, seq: int) -> pm.MissionItem | None:
        if self.items is None:
            return None
        for it in self.items:
            if it.seq == seq:
                return it
        return None

    @property
    def current_item(self) -> pm.MissionItem | None:
        return None if self.current is None else self.item(self.current.seq)

    def next_seq(self) -> int | None:
        """The item after the current one, or None at the end of the mission."""
        if self.current is None or self.items is None:
            return None
        nxt = self.current.seq + 1
        return nxt if any(it.seq == nxt for it in self.items) else None

    @property
    def busy(self) -> bool:
        return self._transfer is not None

    def take_notes(self) -> list[Any]:
        out, self._notes = self._notes, []
        return out

    # --- requests ----------------------------------------------------------------------------

    def start(self, now: float) -> bytes:
        """The vehicle was seen: read its fence and its local origin."""
        self.started = True
        self.want_mission()
        self._next_fence_check = now  # the first fence download at once
        return self.tick(now)

    def want_mission(self) -> None:
        """Download the mission (again after the one under way: it may have started before a change)."""
        if pm.MISSION_TYPE_MISSION not in self._want:
            self._want.append(pm.MISSION_TYPE_MISSION)

    def want_fence(self) -> None:
        if pm.MISSION_TYPE_FENCE not in self._want:
            self._want.append(pm.MISSION_TYPE_FENCE)

    # --- messages ----------------------------------------------------------------------------

    def on_message(self, msg: Any, now: float) -> bytes:
        t = msg.get_type()
        if t == "MISSION_CURRENT":
            cur = MissionCurrent.from_message(msg)
            old = self.current
            self.current = cur
            if old is None or cur.total != old.total or (cur.mission_id and cur.mission_id != self._mission_id):
                self._mission_id = cur.mission_id
                self.want_mission()
            if cur.fence_id and cur.fence_id != self._fence_id:
                self._fence_id = cur.fence_id
                self.want_fence()
            return self.tick(now)
        if t == "GPS_GLOBAL_ORIGIN":
            self.origin = (int(msg.latitude), int(msg.longitude))
            self._next_origin = math.inf
            return b""
        if t in MISSION_MESSAGES and self._transfer is not None:
            out = self._transfer.on_message(msg, now)
            return out + self._after_transfer(now)
        return b""

    def tick(self, now: float) -> bytes:
        if not self.started:
            return b""
        out = b""
        if self.origin is None and now >= self._next_origin:
            self._next_origin = now + 2.0
            out += self.packer.request_message(C.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        if not self._fence_id and now >= self._next_fence_check:
            self._next_fence_check = now + self.fence_check_s
            self.want_fence()
        if self._transfer is not None:
            out += self._transfer.tick(now) + self._after_transfer(now)
        elif self._want:
            kind = self._want.pop(0)
            self._transfer = Download(self.packer, kind, self.timeout_s, self.retries)
            out += self._transfer.start(now)
        return out

    def _after_transfer(self, now: float) -> bytes:
        tr = self._transfer
        if tr is None or tr.result is None:
            return b""
        self._transfer = None
        res = tr.result
        kind = pm.MISSION_TYPE_NAMES.get(tr.mission_type, str(tr.mission_type))
        if isinstance(res, TransferFailed):
            self._notes.append(MissionNote(f"{kind} download failed: {res.reason}"))
            return self.tick(now) if self._want else b""
        if tr.mission_type == pm.MISSION_TYPE_FENCE:
            self.fence_downloads += 1
        known = self.fence_crc if tr.mission_type == pm.MISSION_TYPE_FENCE else self._mission_crc
        if res.crc != known and self._candidate.get(tr.mission_type) != res.crc:
            # a new content: taken only once a second download gives the same (a change made
            # while one was under way would mix the old items with the new ones)
            self._candidate[tr.mission_type] = res.crc
            self._want.insert(0, tr.mission_type)
            return self.tick(now)
        self._candidate.pop(tr.mission_type, None)
        if tr.mission_type == pm.MISSION_TYPE_MISSION:
            if res.crc != self._mission_crc or self.items is None:
                self._mission_crc = res.crc
                self.items = res.items
                self._notes.append(MissionLoaded(res.items))
        elif tr.mission_type == pm.MISSION_TYPE_FENCE:
            if res.crc != self.fence_crc:
                self.fence_crc = res.crc
                try:
                    zones = pm.fence_zones(res.items)
                    self.fence_error = ""
                except ValueError as exc:
                    zones = pm.LatLonZones()
                    self.fence_error = str(exc)
                self.fence = zones
                self._notes.append(FenceChanged(zones, res.crc, self.fence_error))
        return self.tick(now) if self._want else b""
