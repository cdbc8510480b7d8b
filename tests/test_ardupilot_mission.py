"""Opt-in: part of a real flight against ArduPilot's own SITL (Rover, Copter): the mission
waypoint -> NAV_GUIDED_ENABLE -> waypoint -> RTL with the service following the obstacle's boundary
for one lap at the hand-over, a fence polygon across the boundary's path, and pause / continue from
the ground station.

Processes (as ``sim.ardupilot`` runs the standard lap, all on free loopback UDP ports): the autopilot
(``ardurover`` / ``arducopter``), the service (``companion run``) on its SERIAL0, the virtual
rangefinder (``companion sim --attach --track``) on SERIAL1 and a scripted ground station
(``sim.ground_station``, pymavlink's mission protocol) on SERIAL2, which uploads the mission and the
fence, arms, switches modes and pauses the companion (MAV_CMD_DO_PAUSE_CONTINUE to component 191,
which ArduPilot routes to it). The vehicle starts at home (the local NED origin); the obstacle (a
1 m circle 6 m east of home) and the mission are placed in that local frame. Everything is judged
from the rangefinder's truth (its track of every reading) and the service's summary and messages.

Environment (``sim.ardupilot.setup_from_env``): ``ARDUPILOT_ROVER`` / ``ARDUPILOT_COPTER`` (the
binaries; skipped with the reason when unset), ``ARDUPILOT_ROVER_DEFAULTS`` /
``ARDUPILOT_COPTER_DEFAULTS``, ``ARDUPILOT_SPEEDUP`` (default 5). The last defaults file adds
AVOID_ENABLE 0 and FENCE_ENABLE 0 (the companion keeps to the fence, ArduPilot's own fence and
avoidance stay out of it), a slow mission (Rover WP_SPEED 1, WP_RADIUS 1; Copter WPNAV_SPEED 100)
and, for the Copter, RTL_ALT 500 (cm).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mission_support import D0, FENCE_CUT, OBSTACLE, fence_zones, min_clearance_to, mission_items

from protocols import mavlink_contract as mc
from protocols import mission as pm
from sim import ardupilot
from sim.ground_station import GroundStation

ROOT = Path(__file__).resolve().parent.parent
HOME = "-35.363261,149.165230,584,90"  # facing east, toward the obstacle
ALT = 3.0
# the fence margin: ArduPilot Rover ran 0.52 m past its planned stop at the fence (its speed lags the
# command by about half a second, and at low speed its steering does not turn as the backup turns);
# the default 1 m covers it
MARGIN = 1.0
LAG_S = 0.5  # ArduPilot's speed response lag allowed in the pause's braking distance


def _setup(vehicle: str) -> ardupilot.Setup:
    setup = ardupilot.setup_from_env(vehicle)
    if isinstance(setup, str):
        pytest.skip(setup)
    return setup


class ArduPilotRig:
    """The autopilot, the service, the rangefinder and the ground station, started and stopped."""

    def __init__(self, tmp_path: Path, setup: ardupilot.Setup, extra: str, service_args):
        self.tmp = tmp_path
        self.speedup = setup.speedup
        instance = ardupilot.free_instance()
        if instance is None:
            pytest.skip("no free ArduPilot instance ports on loopback")
        parm = tmp_path / "companion.parm"
        parm.write_text("AVOID_ENABLE 0\nFENCE_ENABLE 0\n" + extra)
        ports = set()
        while len(ports) < 3:
            ports.add(ardupilot.free_udp_port())
        self.p_service, self.p_attach, self.p_gcs = sorted(ports)
        obstacle = tmp_path / "obstacle.json"
        obstacle.write_text(json.dumps({k: v for k, v in OBSTACLE.items() if k != "start"}))
        self.track_path = tmp_path / "track.jsonl"
        env = dict(
            os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
        )
        self.logs = {k: open(tmp_path / f"{k}.log", "w") for k in ("ardupilot", "service", "attach")}
        self.procs: list[subprocess.Popen] = []
        py = [sys.executable, "-m", "companion"]
        self.service = subprocess.Popen(
            [
                *py,
                "run",
                "--connect",
                f"udpin:127.0.0.1:{self.p_service}",
                "--no-zenoh",
                "--log-dir",
                str(tmp_path),
                "--json",
                *service_args,
            ],
            stdout=subprocess.PIPE,
            stderr=self.logs["service"],
            text=True,
            env=env,
            cwd=tmp_path,
        )
        self.procs.append(self.service)
        self.attach = subprocess.Popen(
            [
                *py,
                "sim",
                "--attach",
                f"udpin:127.0.0.1:{self.p_attach}",
                "--obstacle",
                str(obstacle),
                "--track",
                str(self.track_path),
                "--json",
            ],
            stdout=subprocess.PIPE,
            stderr=self.logs["attach"],
            text=True,
            env=env,
            cwd=tmp_path,
        )
        self.procs.append(self.attach)
        self.gs = GroundStation(f"udpin:127.0.0.1:{self.p_gcs}")
        self.ardupilot = subprocess.Popen(
            [
                str(setup.binary),
                "--model",
                setup.model,
                "-I",
                str(instance),
                "-w",
                "--speedup",
                f"{self.speedup:g}",
                "--defaults",
                ",".join([*setup.defaults, str(parm)]),
                "--home",
                HOME,
                "--serial0",
                f"udpclient:127.0.0.1:{self.p_service}",
                "--serial1",
                f"udpclient:127.0.0.1:{self.p_attach}",
                "--serial2",
                f"udpclient:127.0.0.1:{self.p_gcs}",
            ],
            stdout=self.logs["ardupilot"],
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
        )
        self.procs.append(self.ardupilot)

    def wall(self, vehicle_s: float) -> float:
        """Wall seconds to allow for ``vehicle_s`` of the autopilot's time (a slow machine: x4)."""
        return 30.0 + 4.0 * vehicle_s / self.speedup

    def wait(self, pred, vehicle_s: float, what: str) -> None:
        end = time.monotonic() + self.wall(vehicle_s)
        while time.monotonic() < end:
            self.gs.pump(0.05)
            if pred():
                return
            for p in self.procs:
                assert p.poll() is None, f"{p.args[0]} exited while waiting for {what}: {self.tail()}"
        raise AssertionError(f"timed out waiting for {what}: {self.tail()}")

    def said(self, fragment: str, compid: int = 191) -> bool:
        return bool(self.gs.said(fragment, compid=compid))

    def mode(self) -> str:
        hb = self.gs.heartbeat
        return "?" if hb is None else str(hb.custom_mode)

    def tail(self) -> str:
        txt = "\n".join(f"{h.compid}: {h.text}" for h in self.gs.statustexts[-25:])
        svc = (self.tmp / "service.log").read_text()[-2500:]
        return f"\nstatustext:\n{txt}\nservice:\n{svc}"

    def track(self) -> list[dict]:
        if not self.track_path.exists():
            return []
        out = []
        for ln in self.track_path.read_text().splitlines():
            try:
                out.append(json.loads(ln))
            except ValueError:  # the line being written
                pass
        return out

    def close(self) -> dict:
        """Stop everything; the service's JSON summary."""
        summary: dict = {}
        ardupilot.stop(self.service)
        out = self.service.stdout.read() if self.service.stdout else ""
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        if lines:
            summary = json.loads(lines[-1])
        for p in reversed(self.procs):
            ardupilot.stop(p)
        self.gs.close()
        for f in self.logs.values():
            f.close()
        return summary


def _origin_and_ready(rig: ArduPilotRig) -> tuple[int, int]:
    """The vehicle seen, its local position streaming to the ground station, its EKF origin."""
    gs = rig.gs
    gs.wait_vehicle(rig.wall(10))
    for msgid, hz in ((32, 10.0), (42, 2.0)):  # LOCAL_POSITION_NED, MISSION_CURRENT
        gs.stream(msgid, hz)
    return gs.request_origin(rig.wall(60))


def _arm(rig: ArduPilotRig, mode: int) -> None:
    """ArduPilot refuses to arm until its EKF has a position (about 40 s): keep asking."""
    end = time.monotonic() + rig.wall(90)
    while time.monotonic() < end:
        if rig.gs.set_mode(mode) == 0 and rig.gs.arm() == 0:
            return
        time.sleep(1.0)
    raise AssertionError("ArduPilot would not arm" + rig.tail())


def _fly_mission(rig: ArduPilotRig, copter: bool, fence=None) -> tuple[int, int]:
    gs = rig.gs
    origin = _origin_and_ready(rig)
    gs.upload(pm.MISSION_TYPE_MISSION, mission_items(origin, ALT if copter else 0.0, takeoff=copter))
    if fence is not None:
        gs.upload(pm.MISSION_TYPE_FENCE, pm.fence_items(fence_zones(origin, fence)))
    if copter:
        _arm(rig, mc.COPTER_MODE_GUIDED)
        assert gs.takeoff(ALT) == 0
        rig.wait(lambda: gs.position is not None and -gs.position.z > ALT - 0.3, 60, "the take-off")
        assert gs.set_mode(mc.COPTER_MODE_AUTO) == 0
    else:
        _arm(rig, mc.MODE_AUTO)
    return origin


def _judge_lap(rig: ArduPilotRig, summary: dict) -> list[dict]:
    track = rig.track()
    print("service:", json.dumps({k: summary.get(k) for k in ("laps_done", "handbacks", "mission", "fence")}))
    d = [p["distance"] for p in track]
    print(f"readings {len(track)}, min true distance {min(d):.3f} m")
    assert len(track) > 200, rig.tail()
    assert min(d) >= D0, rig.tail()
    return track


@pytest.mark.parametrize("model", ["rover", "copter"])
def test_ardupilot_mission_hands_over_for_one_lap_then_goes_on_to_rtl(tmp_path, model):
    copter = model == "copter"
    setup = _setup(model)
    extra = "WPNAV_SPEED 100\nRTL_ALT 500\n" if copter else "WP_SPEED 1\nWP_RADIUS 1\n"
    args = ["--particles", "1000", "--laps", "1", "--on-complete", "continue", "--handover-only"]
    rig = ArduPilotRig(tmp_path, setup, extra, args)
    summary: dict = {}
    try:
        _fly_mission(rig, copter)
        rig.wait(lambda: rig.said("following the boundary (mission #"), 120, "the hand-over")
        rig.wait(lambda: rig.said("handing back: mission #"), 300, "the lap and the hand-back")
        rig.wait(lambda: rig.said("control handed back"), 30, "the mission taking over again")
        if copter:
            rig.wait(
                lambda: rig.gs.heartbeat is not None and not rig.gs.heartbeat.base_mode & 128, 240, "RTL's landing"
            )
        else:
            rig.wait(lambda: rig.said("Mission Complete", compid=1), 240, "the end of the mission (RTL)")
    finally:
        summary = rig.close()
    track = _judge_lap(rig, summary)
    assert summary["laps_done"] == 1 and summary["handbacks"] == 1 and summary["mission"]["complete"] == "1 lap"
    end = track[-1]
    assert math.hypot(end["x"], end["y"]) < 3.0  # back home (RTL)
    seq = summary["mission"]["handover_seq"]
    assert seq == (3 if copter else 2)
    assert rig.said(f"Reached waypoint #{seq - 1}", compid=1) or rig.said(f"Reached command #{seq - 1}", compid=1)


@pytest.mark.parametrize("model", ["rover", "copter"])
def test_ardupilot_a_fence_across_the_path_stops_the_vehicle_inside_it(tmp_path, model):
    copter = model == "copter"
    setup = _setup(model)
    extra = "WPNAV_SPEED 100\nRTL_ALT 500\n" if copter else "WP_SPEED 1\nWP_RADIUS 1\n"
    args = ["--particles", "1000", "--laps", "1", "--on-complete", "hold", "--handover-only"]
    args += ["--fence-margin", str(MARGIN), "--fence-check", "2"]
    rig = ArduPilotRig(tmp_path, setup, extra, args)
    try:
        origin = _fly_mission(rig, copter, fence=FENCE_CUT)
        rig.wait(lambda: rig.said("fence: inclusion polygon of 4"), 60, "the service to read the fence")
        rig.wait(lambda: rig.said("following the boundary (mission #"), 120, "the hand-over")
        rig.wait(lambda: rig.said("fence stop"), 240, "the stop at the fence")
        rig.wait(lambda: rig.said("holding at the fence"), 30, "holding")
        t_stop = time.monotonic()
        stop = rig.track()[-1]
        rig.wait(lambda: time.monotonic() > t_stop + 10.0 / rig.speedup * 4, 20, "a while held")
        held = rig.track()[-1]
        # the fence moved clear: the service reads it again and the lap completes
        from mission_support import FENCE_CLEAR

        rig.gs.upload(pm.MISSION_TYPE_FENCE, pm.fence_items(fence_zones(origin, FENCE_CLEAR)))
        rig.wait(lambda: rig.said("resuming the follow"), 60, "the new fence read")
        rig.wait(lambda: rig.said("lap 1 of 1 done"), 300, "the lap")
    finally:
        summary = rig.close()
    track = _judge_lap(rig, summary)
    inside_cut = [p for p in track if p["t"] <= held["t"]]
    worst = min_clearance_to(FENCE_CUT, [(p["x"], p["y"]) for p in inside_cut])
    print(
        f"stopped at ({stop['x']:.2f}, {stop['y']:.2f}), held at ({held['x']:.2f}, {held['y']:.2f}); "
        f"smallest clearance to the cutting fence {worst:.3f} m (margin {MARGIN} m)"
    )
    assert worst >= 0.0, "a position outside the fence"
    assert math.hypot(held["x"] - stop["x"], held["y"] - stop["y"]) < 0.3
    assert summary["fence_stops"] == 1 and summary["laps_done"] == 1


def _speeds(track: list[dict]) -> list[tuple[float, float, float, float]]:
    """(t, x, y, speed) at every reading (speed from consecutive positions)."""
    out = []
    for a, b in zip(track, track[1:]):
        dt = b["t"] - a["t"]
        if dt > 0:
            out.append((b["t"], b["x"], b["y"], math.hypot(b["x"] - a["x"], b["y"] - a["y"]) / dt))
    return out


@pytest.mark.parametrize("model", ["rover", "copter"])
def test_ardupilot_pause_and_continue_from_the_ground_station(tmp_path, model):
    copter = model == "copter"
    setup = _setup(model)
    extra = "WPNAV_SPEED 100\nRTL_ALT 500\n" if copter else "WP_SPEED 1\nWP_RADIUS 1\n"
    args = ["--particles", "1000", "--laps", "1", "--on-complete", "hold", "--handover-only"]
    rig = ArduPilotRig(tmp_path, setup, extra, args)

    def speed() -> float:
        p = rig.gs.position
        return math.hypot(p.vx, p.vy) if p is not None else 0.0

    try:
        _fly_mission(rig, copter)
        rig.wait(lambda: rig.said("following the boundary (mission #"), 120, "the hand-over")
        rig.wait(lambda: speed() > 0.3, 60, "following at speed")
        assert rig.gs.pause() == 0
        rig.wait(lambda: speed() < 0.02, 60, "stopped")
        assert rig.said("paused: holding in place")
        t_stop = time.monotonic()
        rig.wait(lambda: time.monotonic() > t_stop + 2.0, 10, "held")
        assert rig.gs.resume() == 0
        rig.wait(lambda: rig.said("continuing"), 20, "continuing")
        rig.wait(lambda: speed() > 0.2, 60, "moving again")
        rig.wait(lambda: rig.said("lap 1 of 1 done"), 300, "the lap")
    finally:
        summary = rig.close()
    track = _judge_lap(rig, summary)
    assert summary["pauses"] == 1
    log = next(tmp_path.glob("*.mcap"))
    from companion.telemetry import logreader

    events = {}
    for m in logreader.iter_messages(log, ["log"]):
        d = m.decode()
        events.setdefault(d["message"], d["timestamp"]["sec"] + d["timestamp"]["nsec"] / 1e9)
    t_pause, t_continue = events["Companion: paused: holding in place"], events["Companion: continuing"]
    sp = _speeds(track)
    at = min(sp, key=lambda r: abs(r[0] - t_pause))
    v0 = max(r[3] for r in sp if t_pause - 0.3 <= r[0] <= t_pause)
    slow = next(r for r in sp if r[0] > t_pause and r[3] < 0.1)
    rest = next(r for r in sp if r[0] > t_pause and r[3] < 0.02)
    braking = math.hypot(slow[1] - at[1], slow[2] - at[2])
    total = math.hypot(rest[1] - at[1], rest[2] - at[2])
    bound = v0 * (0.1 + LAG_S) + v0**2 / (2 * 0.4)  # a period, the autopilot's lag, braking at u_sp
    print(
        f"{model}: pause at {v0:.2f} m/s (t {t_pause:.1f} s): {braking:.3f} m to below 0.1 m/s in "
        f"{slow[0] - t_pause:.1f} s, at rest (< 0.02 m/s) after {total:.3f} m in {rest[0] - t_pause:.1f} s "
        f"(bound {bound:.3f} m); continued at t {t_continue:.1f} s"
    )
    assert braking <= bound
    assert total <= bound + 0.25  # the creep of a rover's speed controller under a zero target
    held = [r for r in sp if rest[0] <= r[0] <= t_continue - 0.2]
    assert held and max(r[3] for r in held) < 0.1  # held in place until continued
    moving = [r for r in sp if r[0] > t_continue + 2.0]
    assert moving and max(r[3] for r in moving) > 0.2  # and resumed
