"""Starts on boot: the systemd unit ``companion service-unit`` writes (``systemd-analyze verify``
where systemd is installed), the ``[service]`` section of the configuration file, systemd's
notification protocol, and the service started exactly as the unit starts it (its ExecStart, its
configuration file, NOTIFY_SOCKET and WATCHDOG_USEC) against the built-in SITL."""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion import cli
from companion.mavlink.sdnotify import Notifier
from sim.ground_station import GroundStation
from sim.sensor import SensorParams
from sim.sitl import SitlVehicle

ROOT = Path(__file__).resolve().parent.parent


def _config(tmp_path: Path, service: str, extra: str = "") -> Path:
    p = tmp_path / "companion.toml"
    p.write_text(f"[service]\n{service}\n{extra}")
    return p


def _unit(tmp_path: Path, cfg: Path, *args: str) -> str:
    out = tmp_path / "boundary-companion.service"
    assert cli.main(["service-unit", "--config", str(cfg), "--output", str(out), *args]) == 0
    return out.read_text()


def test_the_unit_restarts_on_failure_has_a_watchdog_logs_to_the_journal_and_allows_real_time(tmp_path):
    cfg = _config(tmp_path, 'connect = "udpin:0.0.0.0:14550"\nlaps = 1')
    text = _unit(tmp_path, cfg, "--user", "companion")
    lines = text.splitlines()
    for want in (
        "Type=notify",
        "NotifyAccess=main",
        "Restart=on-failure",
        "WatchdogSec=10",
        "StandardOutput=journal",
        "StandardError=journal",
        "LimitRTPRIO=10",
        "User=companion",
        "WantedBy=multi-user.target",
    ):
        assert want in lines, (want, text)
    exec_start = next(ln for ln in lines if ln.startswith("ExecStart="))
    argv = shlex.split(exec_start.split("=", 1)[1])
    assert argv[-3:] == ["run", "--config", str(cfg.resolve())] and Path(argv[0]).is_file()
    assert not any(ln.startswith("CPUSchedulingPolicy=") for ln in lines)  # the service does it per thread
    # real time off in the file: no real-time limit
    off = _config(tmp_path, 'connect = "udpin:0.0.0.0:14550"\nrealtime = false')
    assert "LimitRTPRIO" not in _unit(tmp_path, off)
    assert "WatchdogSec" not in _unit(tmp_path, cfg, "--watchdog", "0")


def test_systemd_analyze_verifies_the_unit(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed (no systemd here)")
    cfg = _config(tmp_path, 'connect = "udpin:0.0.0.0:14550"')
    _unit(tmp_path, cfg)
    r = subprocess.run(
        [exe, "verify", str(tmp_path / "boundary-companion.service")], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "boundary-companion.service" not in r.stderr, r.stderr  # no warning about the unit itself


@pytest.mark.parametrize(
    "service,field",
    [
        ("nope = 1", "service.nope"),
        ('laps = "two"', "service.laps"),
        ('on_complete = "loiter"', "service.on_complete"),
        ('fence = "no"', "service.fence"),
        ("fence_margin = -1", "fence-margin"),
        ("sensor_component = [158, true]", "service.sensor_component"),
    ],
)
def test_a_bad_service_section_is_one_error_naming_the_key(tmp_path, capsys, service, field):
    cfg = _config(tmp_path, service)
    assert cli.main(["run", "--config", str(cfg), "--no-log", "--no-zenoh", "--duration", "0.1"]) == 2
    assert field in capsys.readouterr().err
    assert cli.main(["service-unit", "--config", str(cfg), "--check-config"]) == 2


def test_the_command_line_wins_over_the_file(tmp_path):
    import argparse

    from companion.commands import run as run_cmd
    from companion.commands import service_config

    p = argparse.ArgumentParser()
    run_cmd.add_arguments(p)
    argv = ["--laps", "3", "--no-fence"]
    args = p.parse_args(argv)
    applied = service_config.apply(
        args,
        {"laps": 1, "fence": True, "on_complete": "hold", "fence_margin": 2.5, "no_statustext": True},
        run_cmd.add_arguments,
        argv,
    )
    assert args.follow_laps == 3.0 and args.fence is False  # given on the command line
    assert args.on_complete == "hold" and args.fence_margin == 2.5 and args.statustext is False
    assert sorted(applied) == ["fence_margin", "no_statustext", "on_complete"]


def test_notifier_speaks_sd_notify(tmp_path):
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(2.0)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_s == 0.5
    n.ready("waiting")
    assert srv.recv(4096) == b"READY=1\nSTATUS=waiting"
    n.tick(10.0, "commanding")
    assert srv.recv(4096) == b"WATCHDOG=1\nSTATUS=commanding"
    n.tick(10.2, "commanding")  # not due, status unchanged: nothing
    n.tick(10.6, "commanding")
    assert srv.recv(4096) == b"WATCHDOG=1"
    n.stopping()
    assert srv.recv(4096) == b"STOPPING=1"
    assert Notifier({}).enabled is False and not Notifier({}).notify("READY=1")
    assert Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}).watchdog_s == float("inf")
    n.close()
    srv.close()


def test_the_service_runs_as_the_unit_starts_it_from_its_configuration_file(tmp_path):
    sitl = SitlVehicle(scenario="simple", seed=3, listen="udpin:127.0.0.1:0", speedup=2.0, sensor=SensorParams())
    with sitl:
        cfg = _config(
            tmp_path,
            "\n".join(
                [
                    f'connect = "{sitl.url}"',
                    "engage = true",
                    'name = "unit1"',
                    "no_zenoh = true",
                    'log_dir = "logs"',
                    "rate_hz = 10",
                    "fence_margin = 0.5",
                ]
            ),
            "[estimator]\nn_particles = 300\n",
        )
        text = _unit(tmp_path, cfg, "--companion", str(Path(sys.executable).parent / "companion"))
        exec_start = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
        argv = shlex.split(exec_start.split("=", 1)[1])
        if not Path(argv[0]).is_file():
            argv = [sys.executable, "-m", "companion", *argv[1:]]
        sock_path = str(tmp_path / "notify.sock")
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        srv.bind(sock_path)
        srv.settimeout(0.2)
        env = dict(
            os.environ,
            NOTIFY_SOCKET=sock_path,
            WATCHDOG_USEC="2000000",
            PYTHONUNBUFFERED="1",
            PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        )
        env.pop("WATCHDOG_PID", None)
        # the unit's working directory (StateDirectory): the relative log_dir lands there
        work = tmp_path / "state"
        work.mkdir()
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=work)
        got: list[str] = []
        gs = GroundStation(sitl.url)
        try:
            end = time.monotonic() + 120
            while time.monotonic() < end and not (sitl.counters["setpoints_accepted"] > 30 and sitl.truth().v > 0.1):
                assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
                gs.pump(0.05)
                try:
                    got.append(srv.recv(4096).decode())
                except TimeoutError:
                    pass
            assert sitl.truth().v > 0.1, "the service never got the vehicle moving"
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:  # a few watchdog periods more
                gs.pump(0.05)
                try:
                    got.append(srv.recv(4096).decode())
                except TimeoutError:
                    pass
            proc.send_signal(signal.SIGTERM)  # systemctl stop
            out, _ = proc.communicate(timeout=30)
            for _ in range(20):
                try:
                    got.append(srv.recv(4096).decode())
                except TimeoutError:
                    break
        finally:
            if proc.poll() is None:
                proc.kill()
            gs.close()
            srv.close()
    assert proc.returncode == 0, out
    joined = "\n".join(got)
    assert got and got[0].startswith("READY=1"), got[:3]
    assert joined.count("WATCHDOG=1") >= 3, got  # every half WatchdogSec from the loop
    assert "STATUS=commanding" in joined and "STOPPING=1" in joined
    assert gs.said("following the boundary", compid=191)
    assert list((work / "logs").glob("*.mcap")), "the log under the working directory"
    assert "[unit1" in out  # the file's name = "unit1"


def test_run_plans_with_the_vehicle_model_given_on_the_command_line_or_in_the_file(tmp_path):
    """`companion run --vehicle-model rover` (or `model = "rover"` in [service]) gives the planner
    the Ackermann preset, so it plans a car's moves against a real ArduRover; --config's
    [vehicle] section applies on top; without either it is the paper's unicycle."""
    import argparse

    from companion.commands import run as run_cmd
    from companion.commands import service_config
    from companion.commands.simulate import load_params
    from sim import vehicle_models

    def params(argv, service=None, extra=""):
        p = argparse.ArgumentParser()
        run_cmd.add_arguments(p)
        args = p.parse_args(argv)
        if service is not None:
            cfg = _config(tmp_path, "", extra)
            args.config = str(cfg)
            service_config.apply(args, service, run_cmd.add_arguments, argv)
        return load_params(args)

    rover = vehicle_models.get_model("rover")
    assert params(["--vehicle-model", "rover"]).vehicle == rover
    assert params([], {"model": "rover"}).vehicle == rover
    on_top = params(["--model", "rover"], {}, "[vehicle]\nturn_radius_min = 1.5\n").vehicle
    assert on_top.turn_radius_min == 1.5 and on_top.yaw_delay_s == rover.yaw_delay_s
    assert params([]).vehicle.turn_radius_min == 0.0
