"""ArduPilot's own SITL (``ardurover`` / ``arducopter``) flown by the service, with the virtual rangefinder.

One lap is three processes on free loopback UDP ports: the autopilot (built with ``./waf configure
--board sitl``), ``companion run --engage`` on its SERIAL0 and ``companion sim --attach`` (the
virtual rangefinder: the world and sensor of ``sim/`` sending DISTANCE_SENSOR into the autopilot)
on its SERIAL1. The attach process's JSON summary is the truth: laps, lap time, min clearance and
readings below d0, all at the readings. ``tests/test_ardupilot_sitl.py`` and ``companion report``
(section ``ardupilot``) both fly their laps through :func:`run_lap`; the mission tests start their
processes with the same pieces (:func:`companion_command`, :func:`child_env`, :func:`parm_file`,
:func:`autopilot_command`).

Environment (read by :func:`setup_from_env`; a missing binary is a reason, never an error):

- ``ARDUPILOT_ROVER``: path of ``build/sitl/bin/ardurover``; ``ARDUPILOT_COPTER``: of ``arducopter``.
- ``ARDUPILOT_ROVER_DEFAULTS`` / ``ARDUPILOT_COPTER_DEFAULTS`` (optional): the parameter file(s),
  comma-separated; default: ``Tools/autotest/default_params/rover.parm`` / ``copter.parm`` of the
  ArduPilot tree the binary was built in (``<tree>/build/sitl/bin/<binary>``).
- ``ARDUPILOT_SPEEDUP`` (optional, default 5): ArduPilot's ``--speedup``.

A last defaults file sets AVOID_ENABLE 0 and FENCE_ENABLE 0 (ArduPilot's own avoidance off, so the
service has full control). The vehicle starts at :data:`HOME` (heading 353 degrees), which is the
local NED origin; the obstacle is placed relative to (0, 0) and that heading.
"""

from __future__ import annotations

import json
import math
import os
import random
import shlex
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent  # where companion/, sim/ and protocols/ are
HOME = "-35.363261,149.165230,584,353"
HOME_HEADING_DEG = 353.0  # compass, clockwise from north
CIRCLE_RADIUS_M = 1.0  # the obstacle circle of the standard lap
CIRCLE_CLEARANCE_M = 1.2  # start distance from it

# vehicle -> (environment variable of the binary, of the defaults, ArduPilot's parameter file, --model)
VEHICLES: dict[str, tuple[str, str, str, str]] = {
    "rover": ("ARDUPILOT_ROVER", "ARDUPILOT_ROVER_DEFAULTS", "rover.parm", "rover"),
    "copter": ("ARDUPILOT_COPTER", "ARDUPILOT_COPTER_DEFAULTS", "copter.parm", "quad"),
}


@dataclass(frozen=True)
class Setup:
    """What one autopilot needs to run: its binary, model, parameter files and speed-up."""

    vehicle: str  # "rover" | "copter"
    binary: Path
    model: str  # ArduPilot's --model
    defaults: tuple[str, ...]  # parameter files, in order (the avoidance-off file is added last)
    speedup: float


@dataclass
class LapResult:
    """The outcome of one lap: the rangefinder's truth (None if it printed none) and the logs."""

    truth: dict | None
    service_returncode: int | None
    service_log: str
    ardupilot_log: str
    attach_stdout: str
    attach_stderr: str
    commands: list[str] = field(default_factory=list)  # the three command lines, as run
    flight: dict | None = None  # flight_stats of the service's log (None without one)


def setup_from_env(vehicle: str, environ: dict[str, str] | None = None) -> Setup | str:
    """The :class:`Setup` of ``vehicle`` ("rover" or "copter") from the environment, or the reason
    why it cannot run (a line for a skip message)."""
    env = os.environ if environ is None else environ
    var, defaults_var, parm, model = VEHICLES[vehicle]
    path = env.get(var)
    if not path:
        return f"{var} is not set: point it at ArduPilot's SITL binary (build/sitl/bin/...) to run this lap"
    binary = Path(path)
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        return f"{var}={path} is not an executable file"
    listed = env.get(defaults_var)
    files = (
        listed.split(",")
        if listed
        else [str(binary.parent.parent.parent.parent / "Tools" / "autotest" / "default_params" / parm)]
    )
    for f in files:
        if not Path(f).is_file():
            return f"parameter file {f} not found: set {defaults_var} to ArduPilot's default_params/{parm}"
    try:
        speedup = float(env.get("ARDUPILOT_SPEEDUP", "5"))
    except ValueError:
        return f"ARDUPILOT_SPEEDUP={env.get('ARDUPILOT_SPEEDUP')!r} is not a number"
    if not (math.isfinite(speedup) and speedup > 0):
        return f"ARDUPILOT_SPEEDUP must be > 0, got {speedup}"
    return Setup(vehicle=vehicle, binary=binary, model=model, defaults=tuple(files), speedup=speedup)


#: the response comparison's vehicles: the built-in SITL's model name -> (the vehicle of
#: :data:`VEHICLES` whose binary and defaults it uses, parameter files added beside those defaults)
RESPONSE_MODELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "rover": ("rover", ()),
    "rover-skid": ("rover", ("rover-skid.parm",)),  # SERVO1/3 as ThrottleLeft/Right
    "quad": ("copter", ()),
}


def response_setup(model: str, environ: dict[str, str] | None = None) -> Setup | str:
    """The :class:`Setup` that flies ArduPilot's SITL model of the built-in ``model`` (a key of
    :data:`RESPONSE_MODELS`): its ``--model`` is the same name, ``rover-skid`` adds
    ``rover-skid.parm`` from the directory of the rover's defaults. Or the reason it cannot run."""
    if model not in RESPONSE_MODELS:
        return f"no ArduPilot SITL model for {model!r} (known: {', '.join(RESPONSE_MODELS)})"
    vehicle, added = RESPONSE_MODELS[model]
    setup = setup_from_env(vehicle, environ)
    if isinstance(setup, str):
        return setup
    files = list(setup.defaults)
    for name in added:
        f = Path(files[0]).parent / name
        if not f.is_file():
            return f"parameter file {f} not found (ArduPilot's default_params/{name}, beside {Path(files[0]).name})"
        files.append(str(f))
    return Setup(vehicle=vehicle, binary=setup.binary, model=model, defaults=tuple(files), speedup=setup.speedup)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_instance() -> int | None:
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
    return None


def companion_command(*args: str) -> list[str]:
    """``companion ARGS`` run by this interpreter (``python -m companion``)."""
    return [sys.executable, "-m", "companion", *args]


def child_env() -> dict[str, str]:
    """The environment of a ``companion`` child process: unbuffered output, this checkout importable."""
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def parm_file(directory: Path, extra: str = "") -> Path:
    """The last defaults file, ``companion.parm`` in ``directory``: ArduPilot's own avoidance and
    fence off (AVOID_ENABLE 0, FENCE_ENABLE 0), then the ``extra`` parameter lines."""
    path = Path(directory) / "companion.parm"
    path.write_text("AVOID_ENABLE 0\nFENCE_ENABLE 0\n" + extra)
    return path


def autopilot_command(setup: Setup, instance: int, parm: Path, serial_ports: list[int], home: str = HOME) -> list[str]:
    """The SITL command line of ``setup`` as instance ``instance``, its defaults followed by ``parm``,
    starting at ``home``; its ``--serialN`` sends to loopback UDP port ``serial_ports[N]``."""
    serials = [a for n, port in enumerate(serial_ports) for a in (f"--serial{n}", f"udpclient:127.0.0.1:{port}")]
    return [
        str(setup.binary),
        "--model",
        setup.model,
        "-I",
        str(instance),
        "-w",
        "--speedup",
        f"{setup.speedup:g}",
        "--defaults",
        ",".join([*setup.defaults, str(parm)]),
        "--home",
        home,
        *serials,
    ]


def circle_obstacle(directory: Path) -> Path:
    """An obstacle file: a 1 m circle 1.2 m to the left of the start (travel ccw: the obstacle on the left)."""
    theta = math.radians(90.0 - HOME_HEADING_DEG)  # map heading, CCW from east
    r = CIRCLE_RADIUS_M + CIRCLE_CLEARANCE_M
    cx, cy = r * math.cos(theta + math.pi / 2), r * math.sin(theta + math.pi / 2)
    path = Path(directory) / "obstacle.json"
    path.write_text(
        json.dumps(
            {
                "name": "ardupilot-circle",
                "direction": "ccw",
                "shape": {"type": "circle", "center": [round(cx, 3), round(cy, 3)], "radius": CIRCLE_RADIUS_M},
            }
        )
    )
    return path


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 15.0) -> None:
    """Ask ``proc`` to stop with ``sig``; kill it if it has not ended after ``timeout`` s."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _shown(argv: list[str]) -> str:
    """A command line as a user would type it (``companion`` for ``python -m companion``)."""
    if argv[:3] == [sys.executable, "-m", "companion"]:
        argv = ["companion", *argv[3:]]
    return shlex.join(argv)


def run_lap(
    setup: Setup,
    workdir: Path,
    service_args: list[str],
    budget_s: float,
    *,
    obstacle: Path | None = None,
    attach_args: list[str] | None = None,
    parms: str = "",
) -> LapResult:
    """Fly one lap (or ``budget_s`` s of vehicle time) with ArduPilot's SITL in ``workdir`` (it
    writes eeprom.bin and logs there). ``service_args`` are added to ``companion run``;
    ``obstacle`` defaults to :func:`circle_obstacle`; ``attach_args`` are added to the rangefinder;
    ``parms``: parameter lines for the autopilot (``NAME VALUE``, one per line)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    extra = parm_file(workdir, parms)
    p_service, p_attach = free_udp_port(), free_udp_port()
    while p_attach == p_service:
        p_attach = free_udp_port()
    instance = free_instance()
    if instance is None:
        raise OSError("no free ArduPilot instance ports on loopback")
    obstacle = circle_obstacle(workdir) if obstacle is None else Path(obstacle)
    env = child_env()
    service_cmd = companion_command(
        "run",
        "--connect",
        f"udpin:127.0.0.1:{p_service}",
        "--engage",
        "--no-zenoh",
        "--log-dir",
        str(workdir),
        *service_args,
    )
    attach_cmd = companion_command(
        "sim",
        "--attach",
        f"udpin:127.0.0.1:{p_attach}",
        "--obstacle",
        str(obstacle),
        "--laps",
        "1",
        "--duration",
        f"{budget_s:g}",
        "--json",
        *(attach_args or []),
    )
    ardupilot_cmd = autopilot_command(setup, instance, extra, [p_service, p_attach])
    logs = {k: open(workdir / f"{k}.log", "w") for k in ("ardupilot", "service")}
    procs: list[subprocess.Popen] = []
    out = err = ""
    service_rc = None
    try:
        # listeners first: the autopilot's udpclient serial ports send to them
        service = subprocess.Popen(service_cmd, stdout=logs["service"], stderr=subprocess.STDOUT, env=env, cwd=workdir)
        procs.append(service)
        attach = subprocess.Popen(
            attach_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=workdir
        )
        procs.append(attach)
        ardupilot = subprocess.Popen(ardupilot_cmd, stdout=logs["ardupilot"], stderr=subprocess.STDOUT, cwd=workdir)
        procs.append(ardupilot)
        # the attach process ends by itself after the lap or `budget_s` of vehicle time after its first
        # reading; the wall-clock guard allows a slow machine (speed-up not reached) a factor of 4
        wall = 60.0 + 4.0 * budget_s / setup.speedup
        try:
            out, err = attach.communicate(timeout=wall)
        except subprocess.TimeoutExpired:
            attach.send_signal(signal.SIGINT)
            out, err = attach.communicate(timeout=15)
        stop(service)
        service_rc = service.returncode
    finally:
        for p in reversed(procs):
            stop(p)
        for f in logs.values():
            f.close()
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    truth = json.loads(lines[-1]).get("truth") if lines else None
    return LapResult(
        truth=truth,
        service_returncode=service_rc,
        service_log=(workdir / "service.log").read_text(),
        ardupilot_log=(workdir / "ardupilot.log").read_text(),
        attach_stdout=out,
        attach_stderr=err,
        commands=[_shown(ardupilot_cmd), _shown(service_cmd), _shown(attach_cmd)],
        flight=flight_stats(workdir),
    )


MOVING_MPS = 0.05  # the flight's span: from the first to the last pose reported faster than this


def flight_stats(workdir: Path) -> dict | None:
    """From the service's newest log in ``workdir``, over the span in which the vehicle moved
    (the first to the last pose faster than :data:`MOVING_MPS`), in the vehicle's time: the path
    flown (m), its duration (s), the mean speed (path / duration, m/s) and the yaw-rate
    commands' total variation (the sum of |change| between consecutive setpoints per second of
    it, deg/s^2, as ``companion simulate``'s yaw_rate_tv_dps2). None without a log or a movement."""
    from companion.telemetry.logreader import iter_messages

    logs = sorted(Path(workdir).glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    if not logs:
        return None
    poses: list[dict] = []
    setpoints: list[dict] = []
    for m in iter_messages(logs[-1], ["pose", "setpoint"]):
        (poses if m.topic == "pose" else setpoints).append(m.decode())
    moving = [i for i, p in enumerate(poses) if abs(p["v"]) > MOVING_MPS]
    if len(moving) < 2:
        return None
    span = poses[moving[0] : moving[-1] + 1]
    path = sum(math.hypot(b["x"] - a["x"], b["y"] - a["y"]) for a, b in zip(span, span[1:]))
    duration = span[-1]["t"] - span[0]["t"]
    t0_ns, t1_ns = span[0]["t_ns"], span[-1]["t_ns"]
    flown = [sp["yaw_rate"] for sp in setpoints if t0_ns <= sp["t_ns"] <= t1_ns]
    tv = sum(abs(b - a) for a, b in zip(flown, flown[1:])) / duration if duration > 0 else math.nan
    return {
        "path_m": path,
        "moving_s": duration,
        "mean_speed_mps": path / duration if duration > 0 else math.nan,
        "yaw_rate_tv_dps2": math.degrees(tv),
    }


def placed_scenario(directory: Path, name: str) -> tuple[Path, list[str]]:
    """A library scenario (``sim.scenarios``) or an obstacle file (a path ending in ``.json``,
    relative to the repository) as an obstacle file in ``directory``, and the rangefinder's
    arguments that put its start pose at the vehicle's: :data:`HOME` is the local NED origin,
    heading :data:`HOME_HEADING_DEG`."""
    from sim.obstacles import load_obstacle
    from sim.scenarios import get_scenario

    spec = load_obstacle(ROOT / name) if name.endswith(".json") else get_scenario(name)
    path = Path(directory) / f"{Path(name).stem}.json"
    path.write_text(json.dumps(spec.to_dict()))
    return path, ["--place-start", f"0,0,{HOME_HEADING_DEG:g}"]


LAP_PARTICLES = 1000  # the service's particles in every ArduPilot lap (and in its simulate reference)
_COPTER_ARGS = ("--altitude", "3", "--land-on-exit")


def _lap_service_args(model: str, *extra: str) -> list[str]:
    return ["--particles", str(LAP_PARTICLES), "--vehicle-model", model, *extra]


# the standard laps: (vehicle, service arguments, vehicle-time budget in s)
CIRCLE_LAPS: dict[str, tuple[list[str], float]] = {
    "rover": (_lap_service_args("rover"), 240.0),
    "copter": (_lap_service_args("quad", *_COPTER_ARGS), 300.0),
}


@dataclass(frozen=True)
class ObstacleLap:
    """One lap of ``obstacle`` (a library scenario, or an obstacle file relative to the
    repository) against ArduPilot's SITL model of the built-in preset ``model``
    (:func:`response_setup`), the planner told the preset (``--vehicle-model``): the autopilot's
    extra ``parms``, the service's extra arguments and the vehicle-time budget (s)."""

    model: str
    parms: str = ""
    service_args: tuple[str, ...] = ()
    budget_s: float = 360.0
    wind: str | None = None  # the planner's --wind (and simulate's), if the autopilot has wind
    obstacle: str = "complex"

    def service_arguments(self) -> list[str]:
        return _lap_service_args(self.model, *self.service_args, *(["--wind", self.wind] if self.wind else []))


# obstacles with concave corners written for these laps and tuned on by nothing (tests/obstacles/)
HELD_OUT = ("t-block", "staircase", "sawtooth")


def _held_out(name: str) -> str:
    return f"tests/obstacles/{name}.json"


# the budget is about twice (three times in wind) the preset's lap in `companion simulate`
OBSTACLE_LAPS: dict[str, ObstacleLap] = {
    "rover": ObstacleLap("rover", budget_s=420.0),
    "rover-skid": ObstacleLap("rover-skid", budget_s=300.0),
    "copter": ObstacleLap("quad", service_args=_COPTER_ARGS),
    "copter-wind": ObstacleLap(
        "quad",
        parms="SIM_WIND_SPD 3\nSIM_WIND_DIR 180\nSIM_WIND_TURB 1\n",
        service_args=_COPTER_ARGS,
        budget_s=450.0,
        wind="3,180,1",
    ),
    **{f"rover-skid {o}": ObstacleLap("rover-skid", budget_s=300.0, obstacle=_held_out(o)) for o in HELD_OUT},
    **{f"copter {o}": ObstacleLap("quad", service_args=_COPTER_ARGS, obstacle=_held_out(o)) for o in HELD_OUT},
}


def run_obstacle_lap(name: str, workdir: Path) -> tuple[Setup | str, LapResult | None]:
    """Fly :data:`OBSTACLE_LAPS` ``name`` in ``workdir``: (setup, lap), or (the reason, None)
    when the autopilot is not available."""
    spec = OBSTACLE_LAPS[name]
    setup = response_setup(spec.model)
    if isinstance(setup, str):
        return setup, None
    obstacle, attach_args = placed_scenario(workdir, spec.obstacle)
    lap = run_lap(
        setup,
        workdir,
        spec.service_arguments(),
        spec.budget_s,
        obstacle=obstacle,
        attach_args=attach_args,
        parms=spec.parms,
    )
    return setup, lap
