"""The built-in SITL vehicle: the simulated world behind a MAVLink 2 endpoint over UDP.

It behaves like an ArduPilot Rover SITL (identity, modes, commands: see ``sim.vehicle_protocol``,
which holds all the MAVLink handling, and ``sim.vehicle_mission`` for missions, fences, AUTO and
RTL; this module is only the clock and the sockets around it).

Connection conventions (pymavlink connection-string form; "which side listens")
------------------------------------------------------------------------------
- Default: the SITL **listens** on UDP ``127.0.0.1:14550 + 10 * instance`` (``udpin:`` in pymavlink
  terms, like a MAVProxy ``--out`` or an ArduPilot UDP server port) and sends to every peer that sent
  it something in the last ``peer_timeout_s`` wall seconds, so several clients (the service and a
  ground station) can be attached at once. Clients therefore **send first**:
  ``mavutil.mavlink_connection("udpout:127.0.0.1:14550")`` then send a HEARTBEAT (or anything);
  MAVSDK ``add_any_connection("udpout://127.0.0.1:14550")`` (MAVSDK sends its heartbeats first by
  itself); ``companion run --connect udpout:127.0.0.1:14550``; MAVProxy ``--master=udpout:...``.
- ``connect=["udpout:HOST:PORT"]`` (``--connect``) additionally **pushes** to a fixed client that
  listens, the way ArduPilot SITL talks to a GCS on 14550: pymavlink ``udpin:127.0.0.1:14551``,
  MAVSDK ``udpin://0.0.0.0:14540`` with ``--connect udpout:127.0.0.1:14540``. With ``--connect``
  and no ``--listen``, the SITL binds an ephemeral local port (as pymavlink's ``udpout`` does) so
  it never clashes with the listener it pushes to; replies come back to that port.
- ``listen`` accepts ``udpin:HOST:PORT``, ``udp:HOST:PORT`` (pymavlink's alias), ``HOST:PORT`` and
  MAVSDK's ``udpin://HOST:PORT``; port 0 binds a free port (read it from ``SitlVehicle.port``).

Clock
-----
Simulated time advances in steps of one sensor period (0.1 s at the default 10 Hz); time_boot_ms
of every message is the simulated time in ms. Per period: read the sensor once (so the noise
sequence depends only on the seed, not on stream rates), send the telemetry due (DISTANCE_SENSOR,
LOCAL_POSITION_NED and ATTITUDE of the current state, same time_boot_ms), wait, then
``world.step(v_cmd, yaw_rate_cmd, period)``.

- paced (default): the wait ends at the wall-clock time of the next period, ``period / speedup``.
- lockstep: the wait ends as soon as a setpoint arrives whose time_boot_ms equals the reading just
  sent (contract in ``protocols.mavlink_contract``), or after ``lockstep_timeout_s`` (0.5 s) wall
  time when the vehicle is armed in GUIDED, ``lockstep_idle_s`` (5 ms) otherwise (so a vehicle
  waiting for a client to arm it does not stall). Same seed + same commands -> identical truth.
  With ``lockstep_guard_s`` (``companion sim --lockstep`` and the demo, without faults) every
  reading of an engaged vehicle is waited for up to that long instead (its first one included), and
  a change of mode or arming sends a HEARTBEAT at once (so the client knows it may command without
  waiting for time to pass): how fast the machine is then changes nothing (a busy machine only
  slows the run). The guard is for a client that went away or never commands: when it fires the
  SITL says so, counts it (``lockstep_guard_fired``) and waits only ``lockstep_timeout_s`` per
  reading until the client answers again.

Python API (the service and the tests run the SITL in-process in a background thread)::

    with SitlVehicle(scenario="simple", seed=1, listen="udpin:127.0.0.1:0", lockstep=True) as sitl:
        url = f"udpout:127.0.0.1:{sitl.port}"
        ...
        sitl.truth(), sitl.counters, sitl.mode, sitl.armed, sitl.world
"""

from __future__ import annotations

import math
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from companion.core.config import VehicleParams
from protocols import mavlink_contract as mc
from sim.vehicle_protocol import VehicleLink, VehicleLinkConfig, peer_targets
from sim.vehicle_state import ArmedChanged, ModeChanged, SetpointAccepted
from sim.vehicle_telemetry import DEFAULT_INTERVALS_MS, MSG_HEARTBEAT, RangeReading, VehicleSnapshot

BASE_PORT = 14550
PORT_STRIDE = 10  # --instance N shifts ports by 10 N (ArduPilot's sim_vehicle.py -I N convention)


@dataclass(frozen=True)
class Endpoint:
    kind: str  # "udpin" (bind and serve), "udpout" (send to a fixed address), "tcp", "tcpin"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(url: str) -> Endpoint:
    """Parse a pymavlink-style connection string (also MAVSDK's ``scheme://host:port``)."""
    from protocols.errors import FieldError

    text = url.strip()
    kind = "udpin"
    if "://" in text:
        kind, text = text.split("://", 1)
    elif text.count(":") >= 2:
        kind, text = text.split(":", 1)
    kind = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}.get(
        kind.lower(), kind
    )
    if kind not in ("udpin", "udpout", "tcp", "tcpin"):
        raise FieldError("url", f"unsupported connection kind in {url!r} (udpin:, udp:, udpout:, tcp:, tcpin:)")
    host, _, port_s = text.rpartition(":")
    try:
        port = int(port_s)
    except ValueError:
        raise FieldError("url", f"no port in {url!r} (expected KIND:HOST:PORT)") from None
    if not 0 <= port <= 65535:
        raise FieldError("url", f"port out of range in {url!r}")
    return Endpoint(kind, host or "127.0.0.1", port)


class UdpTransport:
    """One UDP socket: serves every recent peer and pushes to fixed ``udpout`` targets."""

    def __init__(self, bind: tuple[str, int], fixed: Sequence[tuple[str, int]] = (), peer_timeout_s: float = 10.0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.fixed = [(socket.gethostbyname(h), p) for h, p in fixed]
        self.peer_timeout_s = peer_timeout_s
        self._seen: dict[tuple[str, int], float] = {}
        self.send_errors = 0

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def peers(self, now: float) -> list[tuple[str, int]]:
        live = [p for p, t in self._seen.items() if now - t <= self.peer_timeout_s]
        return list(dict.fromkeys([*self.fixed, *live]))

    def recv_ready(self, timeout: float, now: float) -> list[tuple[bytes, tuple[str, int]]]:
        out: list[tuple[bytes, tuple[str, int]]] = []
        try:
            r, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        except (OSError, ValueError):
            return out
        if not r:
            return out
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from a peer that went away
                break
            self._seen[addr] = now
            out.append((data, addr))
        return out

    def send(self, packet: bytes, peer: tuple[str, int]) -> None:
        try:
            self.sock.sendto(packet, peer)
        except OSError:
            self.send_errors += 1

    def close(self) -> None:
        self.sock.close()


def _make_world(
    spec: Any,
    scenario: str,
    obstacle: str | None,
    vehicle: VehicleParams,
    sensor: Any,
    seed: int,
    start: Any,
    wind: tuple[float, float, float] | None = None,
):
    from sim.sensor import SensorParams
    from sim.world import World

    if spec is None:
        if obstacle is not None:
            from sim.obstacles import load_obstacle

            spec = load_obstacle(obstacle)
        else:
            from sim.scenarios import get_scenario

            spec = get_scenario(scenario)
    disturbance = None
    if wind is not None:
        from sim.vehicle_models import Wind

        disturbance = Wind(*wind, seed=seed)
    return World(
        spec, vehicle, sensor if sensor is not None else SensorParams(), seed, start=start, disturbance=disturbance
    )


class SitlVehicle:
    """The SITL vehicle: world + sensor + ``VehicleLink`` + UDP + clock, in a background thread.

    Parameters (all keyword): ``spec`` (an ObstacleSpec) or ``scenario`` name (default "complex")
    or ``obstacle`` (path to a JSON file); ``seed``; ``sysid`` (default 1; the effective one is
    ``sysid + instance``); ``instance``; ``listen`` / ``connect`` (see the module docstring);
    ``speedup`` (paced at speedup x real time); ``lockstep``; ``vehicle`` (VehicleParams);
    ``sensor`` (SensorParams); ``setpoint_timeout`` (s, simulated); ``duration`` (s simulated, stop
    after); ``intervals_ms`` ({msgid: ms} overriding the default stream intervals, <= 0 disables);
    ``route`` (forward frames between peers); ``world`` (a ready World, replaces spec/scenario);
    ``wind`` ((speed m/s, direction deg, turbulence m/s) for a copter model, sim.vehicle_models.Wind);
    ``start`` (a StartPose for the World); ``lockstep_timeout_s`` / ``lockstep_idle_s`` /
    ``lockstep_guard_s`` (see the module docstring);
    ``faults`` (a ``sim.faults.FaultPlan`` or a spec string, see ``sim.faults``; or later
    :meth:`set_faults`); ``signing_key`` (32 bytes: sign everything, refuse unsigned input,
    ``companion.mavlink.signing``).
    """

    def __init__(
        self,
        spec: Any = None,
        *,
        scenario: str = "complex",
        obstacle: str | None = None,
        seed: int = 0,
        sysid: int = mc.DEFAULT_SYSTEM_ID,
        instance: int = 0,
        listen: str | None = None,
        connect: Iterable[str] = (),
        speedup: float = 1.0,
        lockstep: bool = False,
        vehicle: VehicleParams = VehicleParams(),
        sensor: Any = None,
        setpoint_timeout: float = 3.0,
        duration: float | None = None,
        intervals_ms: dict[int, int] | None = None,
        route: bool = True,
        world: Any = None,
        start: Any = None,
        lockstep_timeout_s: float = 0.5,
        lockstep_idle_s: float = 0.005,
        lockstep_guard_s: float | None = None,
        peer_timeout_s: float = 10.0,
        faults: Any = None,
        signing_key: bytes | None = None,
        autopilot: str = "ardupilot",
        vehicle_type: str = "rover",
        sensor_form: str = "distance",
        wind: tuple[float, float, float] | None = None,
    ):
        if not (isinstance(speedup, (int, float)) and math.isfinite(speedup) and speedup > 0):
            from protocols.errors import FieldError

            raise FieldError("speedup", f"must be a finite number > 0, got {speedup!r}")
        self.world = (
            world if world is not None else _make_world(spec, scenario, obstacle, vehicle, sensor, seed, start, wind)
        )
        # the sensor's parameters: given, or the world's, or SensorParams' defaults (10 Hz, 0.05-20 m)
        sp = sensor if sensor is not None else getattr(self.world, "sensor_params", None)
        self.period_s = 1.0 / float(getattr(sp, "rate_hz", 10.0))
        self.period_ms = int(round(self.period_s * 1000))
        intervals = dict(DEFAULT_INTERVALS_MS)
        for mid in (32, 30, 132):  # pose and rangefinder follow the sensor rate
            intervals[mid] = self.period_ms
        intervals.update(intervals_ms or {})
        self.sysid = int(sysid) + int(instance)
        self.link = VehicleLink(
            VehicleLinkConfig(
                sysid=self.sysid,
                setpoint_timeout_s=setpoint_timeout,
                min_distance_cm=int(round(getattr(sp, "min_distance", 0.05) * 100)),
                max_distance_cm=int(round(getattr(sp, "max_distance", 20.0) * 100)),
                route=route,
                intervals_ms=tuple(intervals.items()),
                signing_key=signing_key,
                autopilot=autopilot,
                vehicle_type=vehicle_type,
                sensor_form=sensor_form,
            ),
            vehicle,
        )
        self.vehicle = vehicle
        self.speedup = float(speedup)
        self.lockstep = bool(lockstep)
        self.lockstep_timeout_s = lockstep_timeout_s
        self._commanded = False  # a setpoint has been accepted (lockstep: readings are drawn from then on)
        self.lockstep_idle_s = lockstep_idle_s
        self.lockstep_guard_s = lockstep_guard_s
        self._stalled = False  # lockstep: a guarded wait ran out; short waits until the client answers again
        self.lockstep_guard_fired = 0
        self.duration = duration
        fixed = [parse_endpoint(u) for u in connect]
        for ep in fixed:
            if ep.kind != "udpout":
                from protocols.errors import FieldError

                raise FieldError("connect", f"only udpout:HOST:PORT is supported, got {ep}")
        if listen is None:
            bind = ("127.0.0.1", 0) if fixed else ("127.0.0.1", BASE_PORT + PORT_STRIDE * int(instance))
        else:
            ep = parse_endpoint(listen)
            if ep.kind != "udpin":
                from protocols.errors import FieldError

                raise FieldError("listen", f"only udpin:HOST:PORT is supported, got {ep}")
            bind = (ep.host, ep.port)
        self.transport: Any = UdpTransport(bind, [(e.host, e.port) for e in fixed], peer_timeout_s)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t_ms = 0
        self.steps = 0
        self.lockstep_matched = 0  # lockstep periods that ended on the matching setpoint
        self.lockstep_timeouts = 0  # lockstep periods that ended on the bounded wait
        self.lockstep_wait_s_max = 0.0  # the longest wall-clock wait for an engaged vehicle's answer
        self.last_reading: Any = None
        self.error: BaseException | None = None
        self.boot_ms = 0  # simulated ms at the last (simulated) autopilot boot: time_boot_ms = t_ms - boot_ms
        self.reboots = 0
        self.faults: Any = None  # sim.faults.FaultPlan in force (set_faults)
        self.fault_counters: Any = None  # sim.faults.FaultCounters
        self._sensor_faults: Any = None  # sim.faults.SensorFaults
        self._events_done: set = set()  # (window, "start" | "end") of the windows from _events_lo on
        self._event_windows: list = []  # the plan's reboot and mode_away windows, by start
        self._events_lo = 0  # the windows before this index are done
        self._sensor_params = sp
        if faults is not None:
            self.set_faults(faults, seed=seed)

    def set_faults(self, plan: Any, seed: int = 0) -> None:
        """Inject the faults of ``plan`` (``sim.faults.FaultPlan`` or spec string) from now on.
        Call before ``start()``; wraps the current transport when the plan has link faults."""
        from sim.faults import FaultCounters, FaultPlan, FaultyTransport, SensorFaults, parse_spec

        if not isinstance(plan, FaultPlan):
            plan = parse_spec(str(plan), seed=seed, period_s=self.period_s)
        self.faults = plan
        self._event_windows = plan.of_kind("reboot", "mode_away")
        self._events_lo = 0
        self._events_done = set()
        self.fault_counters = FaultCounters()
        sp = self._sensor_params
        self._sensor_faults = SensorFaults(
            plan,
            getattr(sp, "noise_bound", 0.1),
            getattr(sp, "min_distance", 0.05),
            getattr(sp, "max_distance", 20.0),
            self.fault_counters,
        )
        if plan.link_faults:
            self.transport = FaultyTransport(self.transport, plan, lambda: self.t_ms / 1000.0, self.fault_counters)

    @property
    def time_boot_ms(self) -> int:
        """What the vehicle's messages carry: ms since its last boot."""
        return self.t_ms - self.boot_ms

    def reboot(self) -> None:
        """Simulated autopilot reboot: time_boot_ms from 0, disarmed, HOLD, default streams and
        parameters; the world (where the vehicle is) carries on. The signing key and the
        timestamps stay (ArduPilot keeps them in storage), so signed peers keep talking."""
        with self._lock:
            old = self.link
            self.link = VehicleLink(old.config, self.vehicle, signing=old.signing)
            self.link._mav.signing.timestamp = max(self.link._mav.signing.timestamp, old._mav.signing.timestamp)
            self.link._mav.seq = 0
            self.boot_ms = self.t_ms
            self.reboots += 1
            if self.fault_counters is not None:
                self.fault_counters.reboots += 1

    def _fault_events(self, t_ms: int) -> None:
        """Vehicle events of the fault plan due at ``t_ms`` (reboot, mode switched away and back)."""

        t = t_ms / 1000.0
        fc = self.fault_counters
        ws, done = self._event_windows, self._events_done
        # the windows before _events_lo are done: skip them (a day-long run's plan has thousands),
        # and forget them, so the work and the memory per step do not grow with the run
        while self._events_lo < len(ws):
            w = ws[self._events_lo]
            if (w, "start") not in done or (w.kind == "mode_away" and (w, "end") not in done):
                break
            done.discard((w, "start"))
            done.discard((w, "end"))
            self._events_lo += 1
        for i in range(self._events_lo, len(ws)):
            w = ws[i]
            if w.start_s > t:
                break
            key = (w, "start")
            if key not in self._events_done:
                self._events_done.add(key)
                fc.windows_started[w.kind] = fc.windows_started.get(w.kind, 0) + 1
                if w.kind == "reboot":
                    self.reboot()
                else:
                    with self._lock:
                        self.link.set_mode(self.link.hold_mode)  # another client takes over
                    fc.mode_switches += 1
            if w.kind == "mode_away" and w.end_s <= t and (w, "end") not in self._events_done:
                self._events_done.add((w, "end"))
                with self._lock:
                    self.link.set_mode(self.link.profile.control_mode)  # ... and hands back
                fc.mode_switches += 1

    # --- public state ---------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.transport.address[1]

    @property
    def address(self) -> tuple[str, int]:
        return self.transport.address

    @property
    def url(self) -> str:
        """The connection string a client uses to reach this SITL (client sends first)."""
        host, port = self.transport.address
        return f"udpout:{host}:{port}"

    @property
    def mode(self) -> str:
        return self.link.mode_name

    @property
    def armed(self) -> bool:
        return self.link.armed

    @property
    def altitude_m(self) -> float:
        """Altitude above home (m): 0 for a ground vehicle."""
        return float(getattr(self.world, "altitude", 0.0))

    @property
    def time_s(self) -> float:
        return self.t_ms / 1000.0

    @property
    def counters(self) -> dict[str, int | float]:
        with self._lock:
            c: dict[str, int | float] = dict(self.link.counters.as_dict())
        c["steps"] = self.steps
        c["lockstep_matched"] = self.lockstep_matched
        c["lockstep_timeouts"] = self.lockstep_timeouts
        c["lockstep_wait_s_max"] = round(self.lockstep_wait_s_max, 6)
        c["lockstep_guard_fired"] = self.lockstep_guard_fired
        c["send_errors"] = self.transport.send_errors
        c["reboots"] = self.reboots
        return c

    def truth(self) -> Any:
        """Ground truth of the world (``sim.world.Truth``) at the current simulated time."""
        with self._lock:
            return self.world.truth()

    def describe(self) -> str:
        host, port = self.transport.address
        pushes = ", ".join(f"udpout:{h}:{p}" for h, p in self.transport.fixed)
        extra = f", pushing to {pushes}" if pushes else ""
        clock = "lockstep" if self.lockstep else f"paced x{self.speedup:g}"
        prof = self.link.profile
        ident = "" if prof.key == "ardupilot-rover" else f", {prof.key}"
        return (
            f"companion sim: listening on udpin:{host}:{port} (clients: udpout:{host}:{port}){extra}, "
            f"sysid {self.sysid}, {clock}{ident}"
        )

    # --- lifecycle --------------------------------------------------------------------------

    def start(self) -> SitlVehicle:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run_guarded, name=f"sitl-{self.sysid}", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._thread = None
        self.transport.close()

    def __enter__(self) -> SitlVehicle:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_until(self, predicate: Callable[[SitlVehicle], bool], timeout: float = 5.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate(self):
                return True
            time.sleep(0.005)
        return predicate(self)

    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # surfaced to the owner via .error
            self.error = exc
            raise

    # --- the loop ---------------------------------------------------------------------------

    def _snapshot(self) -> VehicleSnapshot:
        s = self.world.state
        w = self.world
        return VehicleSnapshot(
            s.x,
            s.y,
            s.theta,
            s.v,
            s.yaw_rate,
            getattr(w, "altitude", 0.0),
            getattr(w, "climb", 0.0),
            velocity=getattr(w, "velocity", None),
        )

    def _flush(self, now: float) -> None:
        peers = self.transport.peers(now)
        for dest, packet in self.link.packets_to_send():
            for p in peer_targets(dest, peers):
                self.transport.send(packet, p)

    def _pump(self, timeout: float) -> list[Any]:
        now = time.monotonic()
        got = self.transport.recv_ready(timeout, now)
        events: list[Any] = []
        if got:
            with self._lock:
                for data, addr in got:
                    events.extend(self.link.receive_datagram(data, addr, self.time_boot_ms))
                if not self._commanded and any(isinstance(ev, SetpointAccepted) and self._moves(ev) for ev in events):
                    self._commanded = True
                if self.lockstep_guard_s is not None and any(
                    isinstance(ev, (ArmedChanged, ModeChanged)) for ev in events
                ):
                    # the client learns at once that it may command (a guarded wait for its first
                    # answer must not wait for the next 1 Hz heartbeat, which only comes with time)
                    self.link._queue(
                        None, self.link.encode(MSG_HEARTBEAT, self._snapshot(), self._reading_msg(), self.time_boot_ms)
                    )
                if self.link._pending_requests:
                    self.link.flush_requests(self._snapshot(), self._reading_msg(), self.time_boot_ms)
            self._flush(time.monotonic())
        return events

    def _moves(self, ev: SetpointAccepted) -> bool:
        """Does this setpoint end the lockstep's pre-engagement (repeated readings)? Any setpoint
        does; on PX4 only one that moves: the hold setpoints PX4 needs streaming around the switch
        to OFFBOARD come for a wall-clock-dependent number of periods, and must not draw noise."""
        return not self.link.profile.px4 or ev.v != 0.0 or ev.yaw_rate != 0.0

    def _reading_msg(self) -> RangeReading | None:
        r = self.last_reading
        if r is None:
            return None
        return RangeReading(float(r.d_meas), int(r.side), bool(r.valid), getattr(r, "distances", None))

    def run(self) -> None:
        """Run the simulation in the calling thread until ``stop()`` or ``duration``."""
        wall0 = time.monotonic()
        k0 = self.steps
        while not self._stop.is_set():
            if self.faults is not None:
                self._fault_events(self.t_ms)
            t_ms = self.t_ms
            tbm = self.time_boot_ms
            with self._lock:
                if self.lockstep and not self._commanded and self.last_reading is not None:
                    # lockstep determinism: until the first setpoint is accepted the vehicle stands
                    # still and the same reading is repeated, so how long the (wall-clock)
                    # engagement handshake took changes neither the noise draws nor the run
                    reading = self.last_reading
                elif self.link.config.sensor_form != "distance":
                    reading = self.world.read_sectors(self.link.config.sensor_form)
                else:
                    reading = self.world.read_sensor()
                if self._sensor_faults is not None and self.link.config.sensor_form == "distance":
                    reading = self._sensor_faults.apply(reading, t_ms / 1000.0)
                self.last_reading = reading
                sent_range = self.link.queue_periodic(self._snapshot(), self._reading_msg(), tbm)
            self._flush(time.monotonic())
            if self.lockstep:
                engaged = self.link.expects_setpoints  # (a copter's take-off is not waited on)
                # the guard also covers the first answer: a late first setpoint would make the client
                # step twice on the reading repeated until then (a different run)
                guard = self.lockstep_guard_s
                guarded = engaged and sent_range and not self._stalled and guard is not None
                wait: float = (
                    guard
                    if guarded and guard is not None
                    else (self.lockstep_timeout_s if engaged else self.lockstep_idle_s)
                )
                deadline = time.monotonic() + wait
                matched = False
                while not self._stop.is_set():
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    for ev in self._pump(min(remaining, 0.1)):  # slices: stop() is prompt during a long wait
                        if isinstance(ev, SetpointAccepted) and ev.time_boot_ms == tbm:
                            matched = True
                    if matched:
                        break
                if sent_range and engaged:
                    if matched or not self._stop.is_set():  # (not the last wait, cut by stop())
                        self.lockstep_wait_s_max = max(self.lockstep_wait_s_max, time.monotonic() - (deadline - wait))
                    if matched:
                        self.lockstep_matched += 1
                    elif not self._stop.is_set():
                        self.lockstep_timeouts += 1
                        if guarded:
                            self.lockstep_guard_fired += 1
                            print(
                                f"companion sim: lockstep: no setpoint answered the reading of t = {tbm / 1000.0:.1f} s"
                                f" within {wait:g} s of wall time (the client stopped answering?); stepping on,"
                                f" {self.lockstep_timeout_s:g} s per reading until it answers again",
                                file=sys.stderr,
                            )
                    if matched:
                        self._stalled = False
                    elif guarded:
                        self._stalled = True
            else:
                target = wall0 + (self.steps - k0 + 1) * self.period_s / self.speedup
                now = time.monotonic()
                if now - target > 1.0:  # fell far behind (suspended?): re-anchor, no burst
                    wall0 += now - target
                    target = now
                while not self._stop.is_set():
                    remaining = target - time.monotonic()
                    if remaining <= 0:
                        break
                    self._pump(remaining)
                self._pump(0.0)
            with self._lock:
                st = self.world.state
                self.link.navigate(st.x, st.y, st.theta, st.v, tbm)  # AUTO and RTL (sim.vehicle_mission)
                if self.link.profile.multicopter or self.link.profile.px4:
                    self.link.update(tbm, getattr(self.world, "altitude", 0.0), getattr(self.world, "climb", 0.0))
                v_cmd, w_cmd = self.link.command(tbm)
                if self.link.profile.multicopter:
                    self.world.step_vertical(self.link.climb_command(tbm, self.period_s), self.period_s)
                self.world.step(v_cmd, w_cmd, self.period_s)
                self.steps += 1
                self.t_ms = t_ms + self.period_ms
            if self.duration is not None and self.t_ms >= self.duration * 1000.0 - 1e-6:
                break


def run_sitl(
    on_ready: Callable[[str], None] | None = None,
    before_run: Callable[[SitlVehicle], None] | None = None,
    **kwargs: Any,
) -> SitlVehicle:
    """Build a SitlVehicle from ``kwargs`` and run it in this thread until SIGINT/SIGTERM or ``duration``.

    ``on_ready`` receives the one-line description (where it listens, its sysid) before the loop;
    ``before_run`` the vehicle (e.g. to wrap its transport). Returns the stopped vehicle (its truth
    and counters stay readable).
    """
    import signal

    sitl = SitlVehicle(**kwargs)
    if before_run is not None:
        before_run(sitl)
    (on_ready or (lambda line: print(line, flush=True)))(sitl.describe())
    # SIGINT and SIGTERM end the loop cleanly (the caller then reports the truth), also where
    # SIGINT came in ignored (a background job of a non-interactive shell)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: sitl._stop.set())
    try:
        sitl.run()
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sitl.transport.close()
    return sitl
