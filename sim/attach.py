"""Virtual rangefinder for an external SITL (``companion sim --attach URL --obstacle FILE``).

No simulated vehicle of its own: it follows an external vehicle's LOCAL_POSITION_NED and ATTITUDE
on a MAVLink link, computes the minimum distance and side to the obstacle with ``sim.sensor``'s
RangeSensor (same noise model as the built-in SITL), and sends DISTANCE_SENSOR into that link
under its own component id (``protocols.mavlink_contract.VIRTUAL_RANGEFINDER_COMPONENT_ID``, 158)
and the vehicle's system id. The autopilot routes these broadcast messages to its other links, so
the service connected elsewhere receives them as it would from a real sensor.

Timing follows the vehicle's clock: a reading is produced when a LOCAL_POSITION_NED arrives whose
time_boot_ms is at least one sensor period after the previous reading, and is stamped with that
time_boot_ms (so a sped-up SITL still gets 10 readings per simulated second). The pose streams
are requested at the sensor rate with MAV_CMD_SET_MESSAGE_INTERVAL, repeated every 2 s until they
flow. Ground truth (true distance from the external pose, nearest point, minimum clearance, the
readings below d0, and lap progress as ``sim.world`` counts it: the unwrapped arc advance of the
nearest point in the obstacle's travel direction) is kept in ``truth()``, all sampled at the
readings (10 per vehicle second); ``laps=N`` stops once N laps are done, ``summary()`` adds the
lap time (vehicle time from the first movement to the lap target).

URL forms (pymavlink connection strings): ``tcp:HOST:PORT`` (connect to a TCP server, e.g.
ArduPilot SITL's extra serial port ``tcp:127.0.0.1:5762`` = SERIAL2), ``udpout:HOST:PORT`` (send
first to a UDP server such as this project's SITL or a MAVProxy ``--out``), ``udpin:HOST:PORT``
(listen; answer whoever sends).

ArduPilot SITL set-up (Rover)::

    sim_vehicle.py -v Rover --map --console          # SERIAL0 tcp:5760 (MAVProxy), SERIAL1 5762...
    # in MAVProxy:  param set AVOID_ENABLE 0 ; param set FENCE_ENABLE 0
    #               param set PRX1_TYPE 2   (optional: also feed the readings to AP's proximity)
    companion sim --attach tcp:127.0.0.1:5762 --obstacle my_obstacle.json
    companion run --connect udpin:127.0.0.1:14550   # the service on MAVProxy's output

``sim_vehicle.py`` maps SERIAL1/SERIAL2 to tcp:5762/5763 depending on version (``--serial1``
options); any free SERIALn with SERIALn_PROTOCOL=2 (MAVLink2) works. Stream rates are requested
by this module; ArduPilot's GUIDED timeout counts simulated time, so at a speed-up the wall-clock
timeout shrinks.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from protocols import frames
from protocols import mavlink_contract as mc
from protocols.mavlink_frames import discard_partial_frame
from sim.sitl import Endpoint, UdpTransport, parse_endpoint
from sim.vehicle_telemetry import RangeReading, encode_distance_sensor


@dataclass
class AttachTruth:
    """Ground truth of the attached vehicle, map frame (x east, y north), SI units."""

    time_boot_ms: int = -1  # vehicle time of the last reading
    x: float = math.nan
    y: float = math.nan
    theta: float = math.nan
    distance: float = math.nan  # m, true minimum distance to the obstacle
    nearest_x: float = math.nan
    nearest_y: float = math.nan
    arc: float = math.nan  # m, arc position of the nearest point along the boundary
    d_meas: float = math.nan  # m, what was sent
    side: int = 0
    valid: bool = False
    readings: int = 0
    min_clearance: float = math.inf  # m, minimum true distance seen (at the readings, 10 per vehicle second)
    collisions: int = 0  # readings whose true distance was below d0
    progress_m: float = 0.0  # m, unwrapped arc advance of the nearest point, positive in the travel direction
    laps: float = 0.0  # progress_m / perimeter
    first_ms: int = -1  # vehicle time of the first reading
    moving_ms: int = -1  # vehicle time of the first reading >= 0.05 m from the first pose
    lap_done_ms: int = -1  # vehicle time at which ``laps`` first reached the target (``laps`` argument)
    # vehicle s, the longest time over which progress_m grew by less than STALL_EPS_M, from the
    # first movement to the lap target (as companion simulate's max_stall_s)
    max_stall_s: float = 0.0


STALL_EPS_M = 0.05  # progress that ends a stall (companion.commands.closed_loop.longest_stall)


@dataclass
class AttachCounters:
    bytes_in: int = 0
    frames_in: int = 0
    bad_frames: int = 0
    poses: int = 0
    readings_sent: int = 0
    interval_requests: int = 0
    reconnects: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class _Link:
    """Thin byte transport for one URL: udpout / udpin (datagrams) or tcp (stream)."""

    def __init__(self, ep: Endpoint):
        self.ep = ep
        self.stream = ep.kind == "tcp"
        self.sock: socket.socket | None = None
        self.udp: UdpTransport | None = None
        self.errors = 0
        self.open()

    def open(self) -> None:
        if self.ep.kind == "udpin":
            self.udp = UdpTransport((self.ep.host, self.ep.port))
        elif self.ep.kind == "udpout":
            self.udp = UdpTransport(("0.0.0.0", 0), fixed=[(self.ep.host, self.ep.port)])
        elif self.ep.kind == "tcp":
            try:
                self.sock = socket.create_connection((self.ep.host, self.ep.port), timeout=2.0)
                self.sock.setblocking(False)
            except OSError:
                self.sock = None
        else:
            raise ValueError(f"--attach does not support {self.ep.kind}:")

    def send(self, packet: bytes) -> None:
        if self.udp is not None:
            now = time.monotonic()
            for p in self.udp.peers(now):
                self.udp.send(packet, p)
            return
        if self.sock is None:
            return
        try:
            self.sock.sendall(packet)
        except OSError:
            self.errors += 1
            self.sock.close()
            self.sock = None

    def recv(self, timeout: float) -> list[bytes]:
        if self.udp is not None:
            return [d for d, _ in self.udp.recv_ready(timeout, time.monotonic())]
        if self.sock is None:
            time.sleep(min(timeout, 0.2))
            self.open()
            return []
        import select

        r, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        if not r:
            return []
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:  # closed by the other side: reconnect on the next call
            self.sock.close()
            self.sock = None
            return []
        return [data]

    def close(self) -> None:
        if self.udp is not None:
            self.udp.close()
        if self.sock is not None:
            self.sock.close()


class VirtualRangefinder:
    """DISTANCE_SENSOR source for an external vehicle; runs in a background thread.

    ``url``: the vehicle link (see module docstring). ``spec``: an ObstacleSpec, or ``obstacle``
    (path of a JSON obstacle file) or ``scenario`` (name). ``sensor``: SensorParams (noise bound,
    range, rate). ``seed``: noise generator seed. ``target_system``: the vehicle's sysid (default:
    the first autopilot HEARTBEAT seen). ``component_id``: 158 by default.
    """

    def __init__(
        self,
        url: str,
        spec: Any = None,
        *,
        obstacle: str | None = None,
        scenario: str | None = None,
        sensor: Any = None,
        seed: int = 0,
        target_system: int | None = None,
        target_component: int = mc.AUTOPILOT_COMPONENT_ID,
        component_id: int = mc.VIRTUAL_RANGEFINDER_COMPONENT_ID,
        duration: float | None = None,
        laps: float | None = None,
        d0: float | None = None,
        place_start: tuple[float, float, float] | None = None,
        track: str | None = None,
    ):
        from sim.sensor import RangeSensor, SensorParams

        if spec is None:
            if obstacle is not None:
                from sim.obstacles import load_obstacle

                spec = load_obstacle(obstacle)
            else:
                from sim.scenarios import get_scenario

                spec = get_scenario(scenario or "complex")
        self.spec = spec
        self.obstacle = spec.obstacle
        self.params = sensor if sensor is not None else SensorParams()
        self.sensor = RangeSensor(self.params, np.random.default_rng(seed))
        self.period_ms = int(round(1000.0 / self.params.rate_hz))
        self.endpoint = parse_endpoint(url)
        self.target_system = target_system
        self.target_component = target_component
        self.component_id = component_id
        self.duration = duration
        self.laps_target = laps
        if d0 is None:
            from companion.core.config import VehicleParams

            d0 = VehicleParams().d0
        self.d0 = float(d0)
        self.direction = 1 if getattr(spec, "direction", "ccw") == "ccw" else -1
        # place_start = (north m, east m, yaw deg clockwise from north) of the vehicle in its local NED
        # frame that is the obstacle's start pose: vehicle poses are moved rigidly into the obstacle's
        # frame (distances, sides and arcs unchanged)
        self._place: tuple[float, float, float, float, float] | None = None
        if place_start is not None:
            from sim.obstacles import default_start

            n0, e0, yaw0 = (float(v) for v in place_start)
            if not all(math.isfinite(v) for v in (n0, e0, yaw0)):
                raise ValueError(f"place_start must be finite, got {place_start}")
            st = spec.start or default_start(spec)
            x0, y0 = frames.ned_to_map_xy(n0, e0)
            rot = float(st.theta) - frames.yaw_ned_to_heading(math.radians(yaw0))
            self._place = (x0, y0, float(st.x), float(st.y), rot)
        self._prev_arc: float | None = None
        self._first_xy: tuple[float, float] | None = None
        self._stall: deque[tuple[float, float]] = deque()  # (t s, progress m) of the window
        self.counters = AttachCounters()
        self._truth = AttachTruth()
        self._parser = mavlink2.MAVLink(None, srcSystem=target_system or 0, srcComponent=component_id)
        self._parser.robust_parsing = True
        self._mav = mavlink2.MAVLink(None, srcSystem=target_system or 0, srcComponent=component_id)
        self._yaw: float | None = None
        self._last_reading_ms: int | None = None
        self._first_ms: int | None = None
        self._poses_since_request = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._link: _Link | None = None
        # track: the truth at every reading as JSON lines (t s, x, y, theta, distance, d_meas, side)
        self._track = open(track, "w", encoding="utf-8") if track else None  # closed when run() ends

    def truth(self) -> AttachTruth:
        with self._lock:
            return AttachTruth(**self._truth.__dict__)

    def describe(self) -> str:
        return (
            f"companion sim --attach: virtual rangefinder on {self.endpoint}, component {self.component_id}, "
            f"obstacle {self.spec.name!r}, {self.params.rate_hz:g} Hz"
        )

    # --- lifecycle --------------------------------------------------------------------------

    def start(self) -> VirtualRangefinder:
        if self._thread is None:
            self._thread = threading.Thread(target=self.run, name="virtual-rangefinder", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> VirtualRangefinder:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # --- loop -------------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        self._mav.srcSystem = self.target_system or 0
        packet = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        assert self._link is not None
        self._link.send(packet)

    def _request_streams(self) -> None:
        interval_us = float(self.period_ms * 1000)
        for mid in (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE):
            self._send(
                self._mav.command_long_encode(
                    self.target_system or 0,
                    self.target_component,
                    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                    0,
                    float(mid),
                    interval_us,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )
        self.counters.interval_requests += 1

    def run(self) -> None:
        self._link = _Link(self.endpoint)
        next_hb = next_req = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_hb:
                    self._send(
                        self._mav.heartbeat_encode(
                            mavlink2.MAV_TYPE_GENERIC,
                            mavlink2.MAV_AUTOPILOT_INVALID,
                            0,
                            0,
                            mavlink2.MAV_STATE_ACTIVE,
                            3,
                        )
                    )
                    next_hb = now + 1.0
                if self.target_system is not None and now >= next_req and self._poses_since_request < 5:
                    self._poses_since_request = 0
                    self._request_streams()
                    next_req = now + 2.0
                for data in self._link.recv(0.05):
                    self._feed(data)
                if (
                    self.duration is not None
                    and self._first_ms is not None
                    and self._last_reading_ms is not None
                    and self._last_reading_ms - self._first_ms >= self.duration * 1000
                ):
                    break
                if self.laps_target is not None and self._truth.lap_done_ms >= 0:
                    break
        finally:
            self._link.close()
            if self._track is not None:
                self._track.close()

    def _feed(self, data: bytes) -> None:
        c = self.counters
        c.bytes_in += len(data)
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:
            c.bad_frames += 1
            self._parser = mavlink2.MAVLink(None)
            self._parser.robust_parsing = True
            return
        if self._link is not None and not self._link.stream and self._parser.buf_len() > 0:  # datagram ended mid-frame
            discard_partial_frame(self._parser)
        for m in msgs:
            t = m.get_type()
            if t in ("BAD_DATA", "UNKNOWN"):
                c.bad_frames += 1
                continue
            c.frames_in += 1
            src, comp = m.get_srcSystem(), m.get_srcComponent()
            if (
                t == "HEARTBEAT"
                and self.target_system is None
                and comp == self.target_component
                and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
            ):
                self.target_system = src
            if src != self.target_system or comp != self.target_component:
                continue
            if t == "ATTITUDE":
                self._yaw = float(m.yaw)
            elif t == "LOCAL_POSITION_NED" and self._yaw is not None:
                c.poses += 1
                self._poses_since_request += 1
                self._on_pose(int(m.time_boot_ms), float(m.x), float(m.y))

    def _on_pose(self, t_ms: int, x_ned: float, y_ned: float) -> None:
        if self._yaw is None:
            return
        if self._last_reading_ms is not None and 0 <= t_ms - self._last_reading_ms < self.period_ms:
            return
        x, y = frames.ned_to_map_xy(x_ned, y_ned)
        theta = frames.yaw_ned_to_heading(self._yaw)
        if self._place is not None:  # into the obstacle's frame: the placed start pose -> spec.start
            x0, y0, sx, sy, rot = self._place
            c, sn = math.cos(rot), math.sin(rot)
            dx, dy = x - x0, y - y0
            x, y, theta = sx + c * dx - sn * dy, sy + sn * dx + c * dy, frames.wrap_pi(theta + rot)
        r = self.sensor.read(x, y, theta, self.obstacle)
        qx, qy, dist, arc = self.obstacle.nearest(x, y)
        p = self.params
        msg = encode_distance_sensor(
            self._mav,
            RangeReading(float(r.d_meas), int(r.side), bool(r.valid)),
            t_ms,
            int(round(p.min_distance * 100)),
            int(round(p.max_distance * 100)),
        )
        self._send(msg)
        self.counters.readings_sent += 1
        if self._first_ms is None:
            self._first_ms = t_ms
        self._last_reading_ms = t_ms
        with self._lock:
            tr = self._truth
            tr.time_boot_ms, tr.x, tr.y, tr.theta = t_ms, x, y, theta
            tr.distance = float(r.true_distance)
            tr.nearest_x, tr.nearest_y, tr.arc = float(qx), float(qy), float(arc)
            tr.d_meas, tr.side, tr.valid = float(r.d_meas), int(r.side), bool(r.valid)
            tr.readings += 1
            tr.min_clearance = min(tr.min_clearance, float(r.true_distance))
            if float(r.true_distance) < self.d0:
                tr.collisions += 1
            # lap progress as sim.world does it: each arc advance wrapped into [-perimeter/2, perimeter/2)
            per = self.obstacle.perimeter
            if self._prev_arc is not None:
                da = (float(arc) - self._prev_arc + 0.5 * per) % per - 0.5 * per
                tr.progress_m += self.direction * da
            self._prev_arc = float(arc)
            tr.laps = tr.progress_m / per
            if self._first_xy is None:
                self._first_xy = (x, y)
                tr.first_ms = t_ms
            elif tr.moving_ms < 0 and math.hypot(x - self._first_xy[0], y - self._first_xy[1]) >= 0.05:
                tr.moving_ms = t_ms
            if tr.moving_ms >= 0 and tr.lap_done_ms < 0:
                w = self._stall
                w.append((t_ms / 1000.0, tr.progress_m))
                while tr.progress_m - w[0][1] >= STALL_EPS_M:
                    w.popleft()
                tr.max_stall_s = max(tr.max_stall_s, t_ms / 1000.0 - w[0][0])
            if self.laps_target is not None and tr.lap_done_ms < 0 and tr.laps >= self.laps_target:
                tr.lap_done_ms = t_ms
        if self._track is not None:
            self._track.write(
                f'{{"t": {t_ms / 1000.0}, "x": {x!r}, "y": {y!r}, "theta": {theta!r}, '
                f'"distance": {float(r.true_distance)!r}, "d_meas": {float(r.d_meas)!r}, "side": {int(r.side)}}}\n'
            )

    def summary(self) -> dict[str, Any]:
        """The truth as a JSON-ready dict, with the lap time (vehicle time from the first movement to
        the lap target) when both are known."""
        tr = self.truth()
        out: dict[str, Any] = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in tr.__dict__.items()
        }
        out["perimeter_m"] = float(self.obstacle.perimeter)
        out["lap_time_s"] = (
            (tr.lap_done_ms - tr.moving_ms) / 1000.0 if tr.lap_done_ms >= 0 and tr.moving_ms >= 0 else None
        )
        return out


def run_attach(url: str, on_ready=None, **kwargs: Any) -> VirtualRangefinder:
    """Run the virtual rangefinder in this thread until SIGINT/SIGTERM, ``duration`` (vehicle
    seconds) or ``laps``; a signal ends the loop cleanly so the caller can report the truth."""
    import signal

    vr = VirtualRangefinder(url, **kwargs)
    (on_ready or (lambda line: print(line, flush=True)))(vr.describe())
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: vr._stop.set())
    try:
        vr.run()
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return vr
