"""``companion router``: a Zenoh router, so telemetry crosses machines and networks.

A router is a Zenoh session in router mode: it accepts connections from peers and clients and
forwards data between them (peers on one LAN find each other by multicast scouting and need no
router; across subnets, NAT or the Internet, they connect to a router).

Across machines::

    # on a host every machine can reach (ground station, cloud VM):
    companion router --listen tcp/0.0.0.0:7447

    # on each vehicle, a Zenoh JSON5 config (e.g. zenoh-vehicle.json5):
    #   { mode: "peer", connect: { endpoints: ["tcp/<router-host>:7447"] } }
    companion run --connect udpin:0.0.0.0:14550 --zenoh-config zenoh-vehicle.json5

    # anywhere:
    companion watch --connect tcp/<router-host>:7447

TLS, access control and the like go in the config file (``--zenoh-config``, standard Zenoh JSON5,
which replaces the defaults here). The router runs until Ctrl-C (or ``--duration`` seconds).
"""

from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tcp/0.0.0.0:7447)",
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", default=[], help="another router to connect to (repeatable)"
    )
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config; replaces the defaults")
    parser.add_argument("--no-scouting", action="store_true", help="turn multicast scouting off")
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until Ctrl-C)"
    )


def main(
    listen: list[str], connect: list[str], multicast: bool, config_file: str | None, duration: float | None
) -> int:
    import zenoh

    from companion.telemetry.publisher import zenoh_config

    conf = zenoh_config("router", listen, connect, multicast, config_file)
    with zenoh.open(conf) as session:
        where = ", ".join(listen) if not config_file else f"the endpoints of {config_file}"
        print(f"companion router {session.zid()} listening on {where} (Ctrl-C to stop)", flush=True)
        t_end = None if duration is None else time.monotonic() + duration
        try:
            while t_end is None or time.monotonic() < t_end:
                time.sleep(0.2 if t_end is None else max(0.0, min(0.2, t_end - time.monotonic())))
        except KeyboardInterrupt:
            pass
    return 0


def run(args: argparse.Namespace) -> int:
    return main(
        args.listen or ["tcp/0.0.0.0:7447"], args.connect, not args.no_scouting, args.zenoh_config, args.duration
    )
