"""Opt-in: the service against ArduPilot's own SITL binaries (Rover, Copter).

Runs the real autopilot (``ardurover`` / ``arducopter`` built with ``./waf configure --board sitl``),
the service (``companion run --engage``) on its SERIAL0 and the virtual rangefinder
(``companion sim --attach``) on its SERIAL1, all on free loopback UDP ports, and checks from the
rangefinder's truth that the vehicle goes one lap around a 1 m circle placed 1.2 m to its left and
never comes closer than d0 = 0.3 m to it.

Environment (skipped with the reason when unset, as in CI):

- ``ARDUPILOT_ROVER``: path of ``build/sitl/bin/ardurover``; ``ARDUPILOT_COPTER``: of ``arducopter``.
- ``ARDUPILOT_ROVER_DEFAULTS`` / ``ARDUPILOT_COPTER_DEFAULTS`` (optional): the parameter file(s),
  comma-separated; default: ``Tools/autotest/default_params/rover.parm`` / ``copter.parm`` of the
  ArduPilot tree the binary was built in (``<tree>/build/sitl/bin/<binary>``).
- ``ARDUPILOT_SPEEDUP`` (optional, default 5): ArduPilot's ``--speedup``.

The test adds AVOID_ENABLE 0 and FENCE_ENABLE 0 (ArduPilot's own avoidance off) as a last defaults
file. The vehicle starts at the ``--home`` below (heading 353 degrees), which is the local NED
origin; the obstacle is placed relative to (0, 0) and that heading.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HOME = "-35.363261,149.165230,584,353"
HOME_HEADING_DEG = 353.0  # compass, clockwise from north
RADIUS = 1.0  # m, the obstacle circle
CLEARANCE0 = 1.2  # m, start distance from it
D0 = 0.3


def _binary(var: str) -> Path:
    path = os.environ.get(var)
    if not path:
        pytest.skip(f"{var} is not set: point it at ArduPilot's SITL binary (build/sitl/bin/...) to run this test")
    p = Path(path)
    if not (p.is_file() and os.access(p, os.X_OK)):
        pytest.skip(f"{var}={path} is not an executable file")
    return p


def _defaults(binary: Path, var: str, parm: str) -> list[str]:
    env = os.environ.get(var)
    files = (
        env.split(",")
        if env
        else [str(binary.parent.parent.parent.parent / "Tools" / "autotest" / "default_params" / parm)]
    )
    for f in files:
        if not Path(f).is_file():
            pytest.skip(f"parameter file {f} not found: set {var} to ArduPilot's default_params/{parm}")
    return files


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _free_instance() -> int:
    """An ArduPilot instance whose TCP (5760 + 10 I ...) and RC-in UDP (5501 + 10 I) ports are free."""
    for _ in range(50):
        inst = random.randint(20, 200)
        try:
            for port in (5760 + 10 * inst, 5762 + 10 * inst, 5763 + 10 * inst):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", port))
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", 5501 + 10 * inst))
            return inst
        except OSError:
            continue
    pytest.skip("no free ArduPilot instance ports on loopback")


def _obstacle_file(tmp_path: Path) -> Path:
    """A 1 m circle 1.2 m to the left of the start (travel ccw: the obstacle on the left)."""
    theta = math.radians(90.0 - HOME_HEADING_DEG)  # map heading, CCW from east
    r = RADIUS + CLEARANCE0
    cx, cy = r * math.cos(theta + math.pi / 2), r * math.sin(theta + math.pi / 2)
    path = tmp_path / "obstacle.json"
    path.write_text(
        json.dumps(
            {
                "name": "ardupilot-circle",
                "direction": "ccw",
                "shape": {"type": "circle", "center": [round(cx, 3), round(cy, 3)], "radius": RADIUS},
            }
        )
    )
    return path


def _stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _lap(
    tmp_path: Path, binary: Path, model: str, defaults: list[str], service_args: list[str], budget_s: float
) -> tuple[dict, str, str]:
    speedup = float(os.environ.get("ARDUPILOT_SPEEDUP", "5"))
    extra = tmp_path / "companion.parm"
    extra.write_text("AVOID_ENABLE 0\nFENCE_ENABLE 0\n")
    p_service, p_attach = _free_udp_port(), _free_udp_port()
    while p_attach == p_service:
        p_attach = _free_udp_port()
    obstacle = _obstacle_file(tmp_path)
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    logs = {k: open(tmp_path / f"{k}.log", "w") for k in ("ardupilot", "service")}
    procs: list[subprocess.Popen] = []
    try:
        # listeners first: the autopilot's udpclient serial ports send to them
        service = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "companion",
                "run",
                "--connect",
                f"udpin:127.0.0.1:{p_service}",
                "--engage",
                "--no-zenoh",
                "--log-dir",
                str(tmp_path),
                *service_args,
            ],
            stdout=logs["service"],
            stderr=subprocess.STDOUT,
            env=env,
            cwd=tmp_path,
        )
        procs.append(service)
        attach = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "companion",
                "sim",
                "--attach",
                f"udpin:127.0.0.1:{p_attach}",
                "--obstacle",
                str(obstacle),
                "--laps",
                "1",
                "--duration",
                str(budget_s),
                "--json",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=tmp_path,
        )
        procs.append(attach)
        ardupilot = subprocess.Popen(
            [
                str(binary),
                "--model",
                model,
                "-I",
                str(_free_instance()),
                "-w",
                "--speedup",
                f"{speedup:g}",
                "--defaults",
                ",".join([*defaults, str(extra)]),
                "--home",
                HOME,
                "--serial0",
                f"udpclient:127.0.0.1:{p_service}",
                "--serial1",
                f"udpclient:127.0.0.1:{p_attach}",
            ],
            stdout=logs["ardupilot"],
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
        )
        procs.append(ardupilot)
        # the attach process ends by itself after the lap or `budget_s` of vehicle time after its first
        # reading; the wall-clock guard allows a slow machine (speed-up not reached) a factor of 4
        wall = 60.0 + 4.0 * budget_s / speedup
        try:
            out, err = attach.communicate(timeout=wall)
        except subprocess.TimeoutExpired:
            attach.send_signal(signal.SIGINT)
            out, err = attach.communicate(timeout=15)
        _stop(service)
        assert service.returncode == 0, (tmp_path / "service.log").read_text()[-3000:]
    finally:
        for p in reversed(procs):
            _stop(p)
        for f in logs.values():
            f.close()
    service_log = (tmp_path / "service.log").read_text()
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    assert lines, f"no JSON from the attach process: {out[-2000:]} {err[-2000:]}\n{service_log[-3000:]}"
    return json.loads(lines[-1])["truth"], service_log, (tmp_path / "ardupilot.log").read_text()


def _check(truth: dict, service_log: str) -> None:
    print("attach truth:", json.dumps(truth))  # the figures (pytest -s shows them)
    msg = f"truth {truth}\nservice: {service_log[-3000:]}"
    assert "commanding" in service_log, msg
    assert truth["readings"] > 100, msg
    assert truth["min_clearance"] is not None and truth["min_clearance"] >= D0, msg
    assert truth["collisions"] == 0, msg
    assert truth["laps"] >= 1.0 and truth["lap_time_s"] is not None, msg


def test_ardupilot_rover_laps_a_circle(tmp_path):
    binary = _binary("ARDUPILOT_ROVER")
    defaults = _defaults(binary, "ARDUPILOT_ROVER_DEFAULTS", "rover.parm")
    truth, service_log, _ = _lap(tmp_path, binary, "rover", defaults, ["--particles", "1000"], budget_s=240.0)
    _check(truth, service_log)
    assert "ardupilot-rover" in service_log


def test_ardupilot_copter_laps_a_circle(tmp_path):
    binary = _binary("ARDUPILOT_COPTER")
    defaults = _defaults(binary, "ARDUPILOT_COPTER_DEFAULTS", "copter.parm")
    truth, service_log, _ = _lap(
        tmp_path, binary, "quad", defaults, ["--particles", "1000", "--altitude", "3", "--land-on-exit"], budget_s=300.0
    )
    _check(truth, service_log)
    assert "ardupilot-copter" in service_log
