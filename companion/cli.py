"""The ``companion`` command line: one entry point, one module per subcommand.

Each subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``; modules are
imported only when their subcommand runs, so ``companion --help`` stays fast. Argument parsing
lives only here and in those functions (the edge); the core never sees argv.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from protocols.errors import FieldError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "companion.commands.demo",
        "the main job: built-in SITL + service over MAVLink/UDP, telemetry, log and plot",
    ),
    "run": ("companion.commands.run", "the service against any MAVLink vehicle (--connect URL)"),
    "sim": ("companion.commands.sim", "the built-in SITL vehicle alone, or --attach as a virtual rangefinder"),
    "simulate": ("companion.commands.simulate", "the closed loop in one process, without MAVLink"),
    "replay": ("companion.commands.replay.cli", "replay an MCAP log: --verify, --zenoh, --plot, --info"),
    "bench": ("companion.commands.bench", "performance benchmark of the control update"),
    "campaign": (
        "companion.commands.campaign",
        "many seeded episodes in parallel, on local cores or a Dask cluster; parameter sweeps",
    ),
    "identify": ("companion.commands.identify", "fit the vehicle's response (delays, lags, limits) from a log"),
    "response": (
        "companion.commands.response",
        "the same command sequence flown by ArduPilot's SITL and the built-in model, fitted and drawn side by side",
    ),
    "report": (
        "companion.commands.report",
        "run the measurement suite and write logs/results/RESULTS.md (--quick: a reduced suite)",
    ),
    "service-unit": (
        "companion.commands.service_unit",
        "a systemd unit that starts the service on boot from its configuration file",
    ),
    "watch": ("companion.telemetry.watch", "live table of every vehicle on the Zenoh network"),
    "router": ("companion.telemetry.router", "a Zenoh router for telemetry across machines"),
}


class UsageError(Exception):
    """Bad command-line input: printed as one line, exit code 2."""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Boundary following with a minimum-distance sensor over MAVLink (Hoy & Ahmad, ICCA 2014).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = argv[0] if argv and not argv[0].startswith("-") else None
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    args = parser.parse_args(argv)
    args._argv = argv[1:]  # the subcommand's own arguments (``run --config``: which options were given)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0 if wanted is None and not argv else 2
    try:
        return int(args._run(args) or 0)
    except (FieldError, UsageError) as exc:
        print(f"companion {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
