"""The mission protocol's contract: mission and fence items, the commands this project reads in
them, the plan files ground stations exchange, and the fence items as zones.

Everything here is data and pure functions (no I/O). The protocol (MISSION_REQUEST_LIST /
MISSION_COUNT / MISSION_REQUEST_INT / MISSION_ITEM_INT / MISSION_ACK, one ``mission_type`` per
transfer) is spoken by ``companion.mavlink.mission`` on the companion's side and by
``sim.vehicle_mission`` on the built-in SITL's.

Items (MISSION_ITEM_INT): ``x``, ``y`` are latitude and longitude in degrees * 1e7 for the global
frames, ``z`` the altitude in m. As ArduPilot keeps them, mission item 0 is the home position and
the mission proper starts at 1; fence items start at 0.

Fence items (``MAV_MISSION_TYPE_FENCE``, ArduPilot's AC_PolyFence_loader and PX4's geofence):

- ``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION`` (5001) / ``..._EXCLUSION`` (5002): one vertex per
  item, ``param1`` = the polygon's vertex count, the vertices of one polygon consecutive;
- ``MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION`` (5003) / ``..._EXCLUSION`` (5004): centre in x, y,
  ``param1`` = radius in m;
- ``MAV_CMD_NAV_FENCE_RETURN_POINT`` (5000): where a breach returns to (kept, not a zone).

Plan files: the ``QGC WPL 110`` text format that MAVProxy's ``wp load`` / ``fence load`` and
Mission Planner read and write, one item per line::

    QGC WPL 110
    <seq> <current> <frame> <command> <p1> <p2> <p3> <p4> <x/lat> <y/lon> <z/alt> <autocontinue>

with latitude and longitude in degrees.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import common as mavlink2

from protocols import frames

C = mavlink2

MISSION_TYPE_MISSION = C.MAV_MISSION_TYPE_MISSION  # 0
MISSION_TYPE_FENCE = C.MAV_MISSION_TYPE_FENCE  # 1
MISSION_TYPE_RALLY = C.MAV_MISSION_TYPE_RALLY  # 2
MISSION_TYPE_NAMES = {MISSION_TYPE_MISSION: "mission", MISSION_TYPE_FENCE: "fence", MISSION_TYPE_RALLY: "rally"}

NAV_WAYPOINT = C.MAV_CMD_NAV_WAYPOINT  # 16
NAV_LOITER_UNLIM = C.MAV_CMD_NAV_LOITER_UNLIM  # 17
NAV_RETURN_TO_LAUNCH = C.MAV_CMD_NAV_RETURN_TO_LAUNCH  # 20
NAV_LAND = C.MAV_CMD_NAV_LAND  # 21
NAV_TAKEOFF = C.MAV_CMD_NAV_TAKEOFF  # 22
NAV_GUIDED_ENABLE = C.MAV_CMD_NAV_GUIDED_ENABLE  # 92: param1 > 0 hands control to the companion
NAV_LAST = C.MAV_CMD_NAV_LAST  # 95: commands up to here navigate (ArduPilot's is_nav_cmd)
DO_PAUSE_CONTINUE = C.MAV_CMD_DO_PAUSE_CONTINUE  # 193: param1 0 pause, 1 continue
DO_SET_MISSION_CURRENT = C.MAV_CMD_DO_SET_MISSION_CURRENT  # 224

FENCE_RETURN_POINT = C.MAV_CMD_NAV_FENCE_RETURN_POINT  # 5000
FENCE_POLYGON_INCLUSION = C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  # 5001
FENCE_POLYGON_EXCLUSION = C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION  # 5002
FENCE_CIRCLE_INCLUSION = C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION  # 5003
FENCE_CIRCLE_EXCLUSION = C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION  # 5004
FENCE_COMMANDS = frozenset(
    {
        FENCE_RETURN_POINT,
        FENCE_POLYGON_INCLUSION,
        FENCE_POLYGON_EXCLUSION,
        FENCE_CIRCLE_INCLUSION,
        FENCE_CIRCLE_EXCLUSION,
    }
)

GLOBAL_FRAMES = frozenset(
    {
        C.MAV_FRAME_GLOBAL,
        C.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        C.MAV_FRAME_GLOBAL_INT,
        C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        C.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        C.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)

# mission-state values of MISSION_CURRENT (MAVLink 2 extension; 0 when the sender leaves it out)
MISSION_STATE_ACTIVE = C.MISSION_STATE_ACTIVE
MISSION_STATE_PAUSED = C.MISSION_STATE_PAUSED
MISSION_STATE_COMPLETE = C.MISSION_STATE_COMPLETE


class PlanFileError(ValueError):
    """A plan file that is not QGC WPL 110, or a line of it that is not an item."""


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT. x, y: degrees * 1e7 in the global frames (else the frame's units);
    z: m."""

    seq: int
    command: int
    frame: int = C.MAV_FRAME_GLOBAL_RELATIVE_ALT
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1
    mission_type: int = MISSION_TYPE_MISSION

    @classmethod
    def from_message(cls, msg) -> MissionItem:
        """From a decoded MISSION_ITEM_INT."""
        return cls(
            int(msg.seq),
            int(msg.command),
            int(msg.frame),
            float(msg.param1),
            float(msg.param2),
            float(msg.param3),
            float(msg.param4),
            int(msg.x),
            int(msg.y),
            float(msg.z),
            int(msg.current),
            int(msg.autocontinue),
            int(getattr(msg, "mission_type", 0) or 0),
        )

    def encode(self, mav, target_system: int, target_component: int):
        """The MISSION_ITEM_INT message (pymavlink ``MAVLink`` ``mav``)."""
        return mav.mission_item_int_encode(
            target_system,
            target_component,
            self.seq,
            self.frame,
            self.command,
            self.current,
            self.autocontinue,
            self.param1,
            self.param2,
            self.param3,
            self.param4,
            self.x,
            self.y,
            self.z,
            self.mission_type,
        )

    @property
    def navigates(self) -> bool:
        """A navigation command (ArduPilot's is_nav_cmd: id <= MAV_CMD_NAV_LAST)."""
        return self.command <= NAV_LAST

    @property
    def global_position(self) -> bool:
        return self.frame in GLOBAL_FRAMES and not (self.x == 0 and self.y == 0)

    @property
    def hands_over(self) -> bool:
        """NAV_GUIDED_ENABLE with param1 > 0: the autopilot hands control to the companion."""
        return self.command == NAV_GUIDED_ENABLE and self.param1 > 0.0

    def with_seq(self, seq: int) -> MissionItem:
        return replace(self, seq=int(seq))


def waypoint(seq: int, lat_e7: int, lon_e7: int, alt_m: float = 0.0, hold_s: float = 0.0) -> MissionItem:
    return MissionItem(seq, NAV_WAYPOINT, param1=float(hold_s), x=int(lat_e7), y=int(lon_e7), z=float(alt_m))


def guided_enable(seq: int, enable: bool = True) -> MissionItem:
    """MAV_CMD_NAV_GUIDED_ENABLE (no position: ArduPilot then hands over where the vehicle is)."""
    return MissionItem(seq, NAV_GUIDED_ENABLE, param1=1.0 if enable else 0.0)


def return_to_launch(seq: int) -> MissionItem:
    return MissionItem(seq, NAV_RETURN_TO_LAUNCH)


def takeoff(seq: int, alt_m: float) -> MissionItem:
    return MissionItem(seq, NAV_TAKEOFF, z=float(alt_m))


# --- fence items and zones --------------------------------------------------------------------


@dataclass(frozen=True)
class LatLonZones:
    """Fence zones as the autopilot stores them: polygons [(inclusion, [(lat_e7, lon_e7), ...])],
    circles [(inclusion, lat_e7, lon_e7, radius m)], the return point (lat_e7, lon_e7) or None."""

    polygons: tuple[tuple[bool, tuple[tuple[int, int], ...]], ...] = ()
    circles: tuple[tuple[bool, int, int, float], ...] = ()
    return_point: tuple[int, int] | None = None

    @property
    def empty(self) -> bool:
        return not self.polygons and not self.circles

    def to_map(self, origin_lat_e7: float, origin_lon_e7: float):
        """(polygons, circles) in the map frame (x east, y north, m) around the local origin, in
        the form ``companion.core.fence.FenceZones.from_shapes`` takes."""
        polys = [
            (inc, [frames.latlon_to_map(la, lo, origin_lat_e7, origin_lon_e7) for la, lo in pts])
            for inc, pts in self.polygons
        ]
        circs = [
            (inc, *frames.latlon_to_map(la, lo, origin_lat_e7, origin_lon_e7), float(r))
            for inc, la, lo, r in self.circles
        ]
        return polys, circs

    def describe(self) -> str:
        parts = []
        for inc, pts in self.polygons:
            parts.append(f"{'inclusion' if inc else 'exclusion'} polygon of {len(pts)}")
        for inc, _, _, r in self.circles:
            parts.append(f"{'inclusion' if inc else 'exclusion'} circle r {r:g} m")
        return ", ".join(parts) if parts else "no zone"


def fence_zones(items: Sequence[MissionItem]) -> LatLonZones:
    """The zones of a fence download, by the rules of the module docstring. Raises ValueError
    naming the item when a polygon is cut short, has fewer than 3 vertices, a radius is not a
    positive number, or an item is not a fence command."""
    polygons: list[tuple[bool, tuple[tuple[int, int], ...]]] = []
    circles: list[tuple[bool, int, int, float]] = []
    ret = None
    i = 0
    items = list(items)
    while i < len(items):
        it = items[i]
        if it.command in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION):
            n = int(it.param1) if math.isfinite(it.param1) else 0
            if n < 3 or n != it.param1:
                raise ValueError(f"fence item {it.seq}: a polygon needs a vertex count >= 3 in param1, got {it.param1}")
            group = items[i : i + n]
            if len(group) < n or any(g.command != it.command or g.param1 != it.param1 for g in group):
                raise ValueError(f"fence item {it.seq}: polygon of {n} vertices cut short")
            polygons.append((it.command == FENCE_POLYGON_INCLUSION, tuple((g.x, g.y) for g in group)))
            i += n
            continue
        if it.command in (FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION):
            if not (math.isfinite(it.param1) and it.param1 > 0.0):
                raise ValueError(f"fence item {it.seq}: circle radius (param1) must be > 0 m, got {it.param1}")
            circles.append((it.command == FENCE_CIRCLE_INCLUSION, it.x, it.y, float(it.param1)))
        elif it.command == FENCE_RETURN_POINT:
            ret = (it.x, it.y)
        else:
            raise ValueError(f"fence item {it.seq}: command {it.command} is not a fence item")
        i += 1
    return LatLonZones(tuple(polygons), tuple(circles), ret)


def fence_items(zones: LatLonZones) -> list[MissionItem]:
    """The fence items of ``zones`` (seq from 0), for an upload."""
    out: list[MissionItem] = []
    f, T = C.MAV_FRAME_GLOBAL, MISSION_TYPE_FENCE
    if zones.return_point is not None:
        out.append(MissionItem(len(out), FENCE_RETURN_POINT, f, x=zones.return_point[0], y=zones.return_point[1]))
    for inc, pts in zones.polygons:
        cmd = FENCE_POLYGON_INCLUSION if inc else FENCE_POLYGON_EXCLUSION
        for la, lo in pts:
            out.append(MissionItem(len(out), cmd, f, param1=float(len(pts)), x=int(la), y=int(lo), mission_type=T))
    for inc, la, lo, r in zones.circles:
        cmd = FENCE_CIRCLE_INCLUSION if inc else FENCE_CIRCLE_EXCLUSION
        out.append(MissionItem(len(out), cmd, f, param1=float(r), x=int(la), y=int(lo), mission_type=T))
    return [replace(it, mission_type=T) for it in out]


def zones_from_map(
    polygons: Iterable[tuple[bool, Sequence[Sequence[float]]]],
    circles: Iterable[tuple[bool, float, float, float]],
    origin_lat_e7: float,
    origin_lon_e7: float,
) -> LatLonZones:
    """Zones given in the map frame (m around the local origin) as the autopilot stores them."""
    return LatLonZones(
        tuple(
            (bool(inc), tuple(frames.map_to_latlon(float(x), float(y), origin_lat_e7, origin_lon_e7) for x, y in pts))
            for inc, pts in polygons
        ),
        tuple(
            (bool(inc), *frames.map_to_latlon(float(x), float(y), origin_lat_e7, origin_lon_e7), float(r))
            for inc, x, y, r in circles
        ),
    )


# --- plan files (QGC WPL 110) ----------------------------------------------------------------

PLAN_HEADER = "QGC WPL 110"


def read_plan(text: str, mission_type: int = MISSION_TYPE_MISSION) -> list[MissionItem]:
    """The items of a QGC WPL 110 file (module docstring); blank lines and ``#`` comments are
    skipped. Raises :class:`PlanFileError` naming the line."""
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines or not lines[0].startswith("QGC WPL"):
        raise PlanFileError(f"line 1: expected the header {PLAN_HEADER!r}")
    out = []
    for n, ln in enumerate(lines[1:], start=2):
        f = ln.split()
        if len(f) != 12:
            raise PlanFileError(f"line {n}: expected 12 fields, got {len(f)}")
        try:
            seq, cur, frame, cmd = (int(v) for v in f[:4])
            p = [float(v) for v in f[4:11]]
            auto = int(float(f[11]))
        except ValueError:
            raise PlanFileError(f"line {n}: a field is not a number") from None
        if not all(math.isfinite(v) for v in p[4:6]):
            raise PlanFileError(f"line {n}: latitude/longitude not finite")
        glob = frame in GLOBAL_FRAMES
        x = int(round(p[4] * 1e7)) if glob else int(round(p[4]))
        y = int(round(p[5] * 1e7)) if glob else int(round(p[5]))
        out.append(MissionItem(seq, cmd, frame, p[0], p[1], p[2], p[3], x, y, p[6], cur, auto, mission_type))
    return out


def write_plan(items: Iterable[MissionItem]) -> str:
    """A QGC WPL 110 file of ``items``."""
    rows = [PLAN_HEADER]
    for it in items:
        glob = it.frame in GLOBAL_FRAMES
        x = f"{it.x / 1e7:.7f}" if glob else f"{it.x}"
        y = f"{it.y / 1e7:.7f}" if glob else f"{it.y}"
        rows.append(
            "\t".join(
                [
                    str(it.seq),
                    str(it.current),
                    str(it.frame),
                    str(it.command),
                    *(f"{v:.8g}" for v in (it.param1, it.param2, it.param3, it.param4)),
                    x,
                    y,
                    f"{it.z:.6g}",
                    str(it.autocontinue),
                ]
            )
        )
    return "\n".join(rows) + "\n"


def items_crc(items: Iterable[MissionItem]) -> int:
    """A checksum of the items' content (not their seq or current flag), to tell a changed
    mission or fence from the same one downloaded again (the autopilot's MISSION_COUNT has none)."""
    import zlib

    crc = 0
    for it in items:
        row = (it.command, it.frame, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type)
        crc = zlib.crc32(repr(row).encode(), crc)
    return crc
