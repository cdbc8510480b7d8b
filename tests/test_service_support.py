"""Shared rig for the end-to-end service tests (no tests here): the built-in SITL in lockstep on a
free UDP port, wrapped by the demo's WireTap (fault injection at the SITL's socket), and the
service in a thread talking to it over real UDP sockets."""

from __future__ import annotations

import math
import threading
import time
from dataclasses import replace

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m2

from companion.commands.closed_loop import make_controller
from companion.core.config import Params, with_overrides
from companion.mavlink.link import LinkConfig
from companion.mavlink.service import CompanionService, ServiceConfig
from companion.mavlink.transport import Transport
from sim.sensor import SensorParams
from sim.sitl import SitlVehicle
from sim.wiretap import WireTap


class Rig:
    def __init__(
        self,
        scenario: str = "simple",
        particles: int = 300,
        seed: int = 1,
        lockstep_timeout_s: float = 0.25,
        engage: bool = True,
        lockstep_guard_s: float | None = None,
        sitl_kw: dict | None = None,
        link_kw: dict | None = None,
        **service_kw,
    ):
        self.sitl = SitlVehicle(
            scenario=scenario,
            seed=seed,
            listen="udpin:127.0.0.1:0",
            lockstep=True,
            lockstep_timeout_s=lockstep_timeout_s,
            lockstep_guard_s=lockstep_guard_s,
            sensor=SensorParams(noise_bound=0.1),
            **(sitl_kw or {}),
        )
        self.tap = WireTap(self.sitl.transport)
        self.sitl.transport = self.tap
        self.url = self.sitl.url
        params = with_overrides(Params(), {"estimator.n_particles": particles})
        params = replace(params, direction=self.sitl.world.spec.direction)
        self.controller = make_controller("pf", params, seed)
        cfg = ServiceConfig(
            link=LinkConfig(sysid=self.sitl.sysid, target_system=self.sitl.sysid, **(link_kw or {})),
            engage=engage,
            status_s=math.inf,
            **service_kw,
        )
        self.transport = Transport(self.url, source_system=cfg.link.sysid, source_component=cfg.link.compid)
        self.lines: list[str] = []
        self.service = CompanionService(cfg, self.controller, self.transport, console=self.lines.append)
        self.thread = threading.Thread(target=self.service.run, daemon=True)

    def __enter__(self) -> Rig:
        self.sitl.start()
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.service.request_stop()
        self.thread.join(10.0)
        self.sitl.stop()
        self.transport.close()

    @property
    def state(self) -> str:
        return self.service.engagement.state.value

    def wait(self, pred, timeout: float = 30.0, what: str = "") -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return
            if self.sitl.error is not None:
                raise self.sitl.error
            time.sleep(0.01)
        raise AssertionError(
            f"timed out waiting for {what or pred}; state {self.state}, sim t {self.sitl.time_s:.1f} s, "
            f"truth {self.sitl.truth()}, lines {self.lines[-6:]}"
        )

    def wait_sim(self, t_s: float, timeout: float = 60.0) -> None:
        self.wait(lambda: self.sitl.time_s >= t_s, timeout, f"sim time {t_s}")

    def engaged_and_moving(self, timeout: float = 60.0, v: float = 0.15) -> None:
        self.wait(lambda: self.state == "commanding", timeout, "commanding")
        self.wait(lambda: self.sitl.truth().v > v, timeout, f"speed > {v}")


def gcs(port: int, sysid: int = 255, compid: int = 190):
    """An independent pymavlink client (a ground station) on the SITL's port."""
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=compid)
    c.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return c


def command(c, target: int, cmd: int, p1: float = 0.0, p2: float = 0.0, tries: int = 5) -> int:
    for _ in range(tries):
        c.mav.command_long_send(target, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if m is not None and m.command == cmd:
                return m.result
    raise AssertionError(f"no COMMAND_ACK for {cmd}")
