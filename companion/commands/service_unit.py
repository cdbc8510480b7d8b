"""``companion service-unit``: a systemd unit that starts the service on boot from its configuration
file, with no shell open.

    companion service-unit --config /etc/boundary-companion/companion.toml --user companion \\
        > boundary-companion.service
    sudo cp boundary-companion.service /etc/systemd/system/
    sudo systemctl daemon-reload && sudo systemctl enable --now boundary-companion
    journalctl -u boundary-companion -f

What the unit does (companion/DESIGN.md §8):

- ``ExecStart=<companion> run --config FILE``: every option comes from the file's ``[service]``
  section (``companion.commands.service_config``), the parameters from its other sections.
- ``Type=notify`` with ``WatchdogSec``: the service says READY=1 when its control loop runs and
  WATCHDOG=1 from that loop (``companion.mavlink.sdnotify``); a loop that stops is killed and, with
  ``Restart=on-failure``, started again, as is a service that exits with an error.
- logs to the journal (stdout and stderr, ``SyslogIdentifier``); the MCAP logs under
  ``StateDirectory`` (``/var/lib/boundary-companion``, the working directory: ``log_dir = "logs"``
  lands there); numba's compiled kernels cached under ``CacheDirectory``, so a restart is quick.
- real time: the service asks for SCHED_FIFO for its control loop and numba's workers itself
  (``companion.mavlink.realtime``); ``LimitRTPRIO`` lets it do so without root. The unit does not set
  ``CPUSchedulingPolicy=fifo``, which would put every thread and child (Zenoh, the telemetry and
  Foxglove processes) at real-time priority. With ``realtime = false`` in the file the limit is
  left out.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import sys
from pathlib import Path

from protocols.errors import FieldError

UNIT_NAME = "boundary-companion"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="FILE", help="the service's TOML file (made absolute)")
    p.add_argument(
        "--companion",
        metavar="PATH",
        default=None,
        help="the companion executable (default: the one next to this Python, else python -m companion)",
    )
    p.add_argument("--user", default=None, help="run as this user (and its group); default: root")
    p.add_argument(
        "--watchdog",
        type=float,
        default=10.0,
        metavar="S",
        help="WatchdogSec: restart when the loop has not pinged for S s (default 10; 0: none)",
    )
    p.add_argument("--restart-sec", type=float, default=3.0, metavar="S", help="RestartSec (default 3)")
    p.add_argument(
        "--check-config",
        action="store_true",
        help="read the configuration file first (its [service] options and parameters) and refuse a bad one",
    )
    p.add_argument("--output", "-o", metavar="FILE", default=None, help="write the unit here (default: stdout)")


def _executable(given: str | None) -> list[str]:
    if given:
        return [str(Path(given).resolve())]
    here = Path(sys.executable).parent / "companion"
    if here.is_file():
        return [str(here)]
    found = shutil.which("companion")
    if found:
        return [str(Path(found).resolve())]
    return [str(Path(sys.executable).resolve()), "-m", "companion"]


def _realtime(config: Path) -> tuple[bool, int]:
    """(real-time asked for, its priority) from the file's [service] (the defaults when unreadable)."""
    from companion.commands import service_config
    from companion.mavlink.realtime import DEFAULT_PRIORITY

    try:
        _, service = service_config.split(service_config.read_file(config))
    except Exception:
        return True, DEFAULT_PRIORITY
    on = service.get("realtime", not service.get("no_realtime", False))
    prio = service.get("rt_priority", service.get("rt-priority", DEFAULT_PRIORITY))
    return bool(on), int(prio) if isinstance(prio, int) and not isinstance(prio, bool) else DEFAULT_PRIORITY


def unit_text(
    config: str | Path,
    *,
    companion: str | None = None,
    user: str | None = None,
    watchdog_s: float = 10.0,
    restart_s: float = 3.0,
) -> str:
    """The unit file's text."""
    cfg = Path(config).resolve()
    cmd = [*_executable(companion), "run", "--config", str(cfg)]
    realtime, prio = _realtime(cfg)
    lines = [
        f"# {UNIT_NAME}: the boundary-following companion, started on boot (written by companion service-unit)",
        f"#   install: cp THIS /etc/systemd/system/{UNIT_NAME}.service",
        f"#            systemctl daemon-reload && systemctl enable --now {UNIT_NAME}",
        f"#   logs:    journalctl -u {UNIT_NAME} -f      state: systemctl status {UNIT_NAME}",
        "[Unit]",
        "Description=Boundary-following companion (MAVLink service)",
        "Wants=network-online.target",
        "After=network-online.target",
        "",
        "[Service]",
        "Type=notify",
        "NotifyAccess=main",
        "ExecStart=" + " ".join(shlex.quote(c) for c in cmd),
        "Restart=on-failure",
        f"RestartSec={restart_s:g}",
    ]
    if watchdog_s > 0:
        lines.append(f"WatchdogSec={watchdog_s:g}")
    lines += [
        "# the first start compiles the kernels (tens of seconds on a small board); READY=1 comes after",
        "TimeoutStartSec=300",
        "TimeoutStopSec=30",
        "StandardOutput=journal",
        "StandardError=journal",
        f"SyslogIdentifier={UNIT_NAME}",
        "Environment=PYTHONUNBUFFERED=1",
        f"StateDirectory={UNIT_NAME}",
        f"WorkingDirectory=/var/lib/{UNIT_NAME}",
        f"CacheDirectory={UNIT_NAME}",
        f"Environment=NUMBA_CACHE_DIR=/var/cache/{UNIT_NAME}",
    ]
    if realtime:
        lines += [
            "# the service puts its control loop (and numba's workers) at SCHED_FIFO itself; this lets it",
            "# without root. CPUSchedulingPolicy=fifo is not set: it would make every thread and child real-time",
            f"LimitRTPRIO={prio}",
        ]
    if user:
        lines += [f"User={user}", f"Group={user}"]
    lines += ["", "[Install]", "WantedBy=multi-user.target", ""]
    return "\n".join(lines)


def run(args) -> int:
    cfg = Path(args.config)
    if args.check_config:
        from companion.commands import run as run_cmd
        from companion.commands import service_config
        from companion.core import config as config_mod

        params, service = service_config.split(service_config.read_file(cfg))
        config_mod.from_dict(params)  # ConfigError -> exit 2
        ns = argparse.ArgumentParser(add_help=False)
        run_cmd.add_arguments(ns)
        probe = ns.parse_args([])
        service_config.apply(probe, service, run_cmd.add_arguments, [])
        run_cmd._check(probe)
    elif not cfg.is_file():
        raise FieldError("config", f"{cfg} is not a file (the unit would not start)")
    if not (args.watchdog >= 0 and args.restart_sec >= 0):
        raise FieldError("watchdog", "WatchdogSec and RestartSec must be >= 0")
    text = unit_text(
        cfg, companion=args.companion, user=args.user, watchdog_s=args.watchdog, restart_s=args.restart_sec
    )
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0
