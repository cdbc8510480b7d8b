"""Shared pieces of the mission tests (no tests here): a circle obstacle away from home, the
mission around it (waypoint -> NAV_GUIDED_ENABLE -> waypoint -> RTL), fences that cut or clear the
boundary's path, and a rig of the built-in SITL, the service and a ground station."""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import replace
from pathlib import Path

from companion.commands.closed_loop import make_controller
from companion.core.config import Params, with_overrides
from companion.mavlink.link import LinkConfig
from companion.mavlink.service import CompanionService, ServiceConfig
from companion.mavlink.transport import Transport
from protocols import frames
from protocols import mission as pm
from sim.ground_station import GroundStation
from sim.obstacles import parse_obstacle
from sim.sensor import SensorParams
from sim.sitl import SitlVehicle

# the obstacle: a 1 m circle 6 m east of home; the vehicle starts at home facing east
CENTRE = (6.0, 0.0)
RADIUS = 1.0
OBSTACLE = {
    "name": "mission-circle",
    "direction": "ccw",
    "shape": {"type": "circle", "center": list(CENTRE), "radius": RADIUS},
    "start": {"x": 0.0, "y": 0.0, "heading_deg": 90.0},
}
WP1 = (6.0, -2.3)  # 1.3 m below the circle: the hand-over point (obstacle on the left, travel ccw)
WP3 = (12.0, -5.0)  # after the lap; the RTL leg home passes the circle 0.9 m out
# a fence whose east edge cuts the boundary's path: with the tests' margins (0.5 m, 1 m) it leaves
# less than d0 between the circle (x <= 7 m) and the margin, so no lap can squeeze through (at x = 8 m
# and a 0.5 m margin a lap 0.46 m from the circle did); one moved clear of the path by more than
# the margin on every side: ArduPilot's Ackermann Rover flies the circle up to 2.2 m out
# (y = 3.2 m), which a north edge at y = 4 m held back by the 1 m margin
FENCE_CUT = [(-3.0, -7.0), (7.6, -7.0), (7.6, 4.0), (-3.0, 4.0)]
FENCE_CLEAR = [(-3.0, -7.0), (14.0, -7.0), (14.0, 6.0), (-3.0, 6.0)]
D0 = 0.3


def spec():
    return parse_obstacle(json.loads(json.dumps(OBSTACLE)), source="mission-circle")


def write_obstacle(path: Path) -> Path:
    path.write_text(json.dumps(OBSTACLE))
    return path


def mission_items(origin: tuple[int, int], altitude: float = 0.0, takeoff: bool = False) -> list[pm.MissionItem]:
    """home, [take-off,] WP1, NAV_GUIDED_ENABLE, WP3, RTL (seq renumbered by the upload)."""

    def ll(p):
        return frames.map_to_latlon(p[0], p[1], *origin)

    items = [pm.waypoint(0, *ll((0.0, 0.0)))]
    if takeoff:
        items.append(pm.takeoff(0, altitude))
    items += [
        pm.waypoint(0, *ll(WP1), alt_m=altitude),
        pm.guided_enable(0),
        pm.waypoint(0, *ll(WP3), alt_m=altitude),
        pm.return_to_launch(0),
    ]
    return items


def loiter_mission_items(origin: tuple[int, int], altitude: float) -> list[pm.MissionItem]:
    """PX4's form: take-off, WP1's NAV_LOITER_UNLIM (the service takes OFFBOARD there), WP3, RTL."""

    def ll(p):
        return frames.map_to_latlon(p[0], p[1], *origin)

    return [
        pm.waypoint(0, *ll((0.0, 0.0))),
        pm.takeoff(0, altitude),
        pm.MissionItem(0, pm.NAV_LOITER_UNLIM, x=ll(WP1)[0], y=ll(WP1)[1], z=altitude),
        pm.waypoint(0, *ll(WP3), alt_m=altitude),
        pm.return_to_launch(0),
    ]


def fence_zones(origin: tuple[int, int], polygon) -> pm.LatLonZones:
    return pm.zones_from_map([(True, polygon)], [], *origin)


def min_clearance_to(polygon, points) -> float:
    """Smallest signed clearance of ``points`` to the inclusion polygon (companion.core.fence)."""
    from companion.core.fence import FenceZones

    fz = FenceZones.from_shapes([(True, polygon)])
    return float(min(fz.clearance(x, y) for x, y in points))


class MissionRig:
    """The built-in SITL (lockstep) on the mission-circle, the service in a thread, a ground station.
    ``track`` collects the SITL's truth every 2 ms of wall time (what the tests judge)."""

    def __init__(
        self,
        *,
        particles: int = 300,
        seed: int = 1,
        autopilot: str = "ardupilot",
        vehicle_type: str = "rover",
        log_dir: Path | None = None,
        sitl_params: dict | None = None,
        **service_kw,
    ):
        self.sitl = SitlVehicle(
            spec(),
            seed=seed,
            listen="udpin:127.0.0.1:0",
            lockstep=True,
            lockstep_timeout_s=0.25,
            sensor=SensorParams(noise_bound=0.1),
            autopilot=autopilot,
            vehicle_type=vehicle_type,
        )
        for k, v in (sitl_params or {}).items():
            self.sitl.link.params[k] = float(v)
        params = with_overrides(Params(), {"estimator.n_particles": particles})
        params = replace(params, direction="ccw")
        self.controller = make_controller("pf", params, seed)
        cfg = ServiceConfig(
            link=LinkConfig(sysid=self.sitl.sysid, target_system=self.sitl.sysid),
            status_s=math.inf,
            fence_check_s=1.0,
            **service_kw,
        )
        self.log = None
        if log_dir is not None:
            from companion.telemetry.session_log import SessionLog

            self.log = SessionLog.open(
                str(log_dir),
                kind="run",
                params=params,
                spec=spec(),
                seed=seed,
                vehicle="v1",
                controller="pf",
                zenoh=False,
                lockstep=True,
            )
        self.transport = Transport(self.sitl.url, source_system=cfg.link.sysid, source_component=cfg.link.compid)
        self.lines: list[str] = []
        self.service = CompanionService(cfg, self.controller, self.transport, log=self.log, console=self.lines.append)
        self.thread = threading.Thread(target=self.service.run, daemon=True)
        self.gs: GroundStation | None = None
        self.track: list[tuple[float, float, float, float, str, float]] = []  # t, x, y, distance, state, alt
        self._watch = threading.Thread(target=self._record, daemon=True)
        self._done = threading.Event()

    def _record(self) -> None:
        last = None
        while not self._done.is_set():
            tr = self.sitl.truth()
            if tr.t != last:
                last = tr.t
                self.track.append((tr.t, tr.x, tr.y, tr.distance, self.service.engagement.state.value, tr.altitude))
            time.sleep(0.002)

    def __enter__(self) -> MissionRig:
        self.sitl.start()
        self.thread.start()
        self._watch.start()
        self.gs = GroundStation(self.sitl.url)
        self.gs.wait_vehicle()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        self.service.request_stop()
        self.thread.join(15.0)
        self._watch.join(2.0)
        if self.gs is not None:
            self.gs.close()
        self.sitl.stop()
        self.transport.close()
        if self.log is not None:
            self.log.close()

    @property
    def state(self) -> str:
        return self.service.engagement.state.value

    def wait(self, pred, timeout: float = 60.0, what: str = "") -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            assert self.gs is not None
            self.gs.pump(0.02)
            if pred():
                return
            if self.sitl.error is not None:
                raise self.sitl.error
        raise AssertionError(
            f"timed out waiting for {what or pred}; state {self.state}, mode {self.sitl.mode}, "
            f"item {self.sitl.link.runner.current}, sim t {self.sitl.time_s:.1f} s, truth {self.sitl.truth()}, "
            f"lines {self.lines[-8:]}"
        )

    def companion_said(self, fragment: str):
        assert self.gs is not None
        return self.gs.said(fragment, compid=191)
