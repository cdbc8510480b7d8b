"""The command line of ``companion replay LOG`` (the edge): its options, the log it names, and the
modes it runs in turn, printing each one's result (or one JSON object with ``--json``)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from companion.commands.replay.foxglove import serve_foxglove
from companion.commands.replay.info import format_info, info
from companion.commands.replay.plot import plot_log
from companion.commands.replay.republish import republish
from companion.commands.replay.verify import format_verify, verify
from companion.telemetry import logreader
from protocols import topics as T
from protocols.errors import FieldError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG", help="MCAP recording (or a directory: its newest .mcap)")
    m = p.add_argument_group("modes (any combination; default --info)")
    m.add_argument("--info", action="store_true", help="topics, counts, duration, metadata, finished or not")
    m.add_argument(
        "--verify",
        action="store_true",
        help="re-run the controller on the recorded inputs; exit 1 unless every setpoint is bit-identical",
    )
    m.add_argument(
        "--zenoh", action="store_true", help="republish the recorded messages on Zenoh with their original spacing"
    )
    from companion.telemetry.foxglove import add_argument as add_foxglove_argument

    add_foxglove_argument(m, what="the log, paced as --zenoh,")
    m.add_argument(
        "--plot", metavar="FILE.png", help="draw obstacle and path, speed and turn rate (as simulate --plot)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--vehicle", help="vehicle to use when the log holds several (default: the recorded one)")
    v = p.add_argument_group("--verify options")
    v.add_argument(
        "--keep-going", action="store_true", help="after the first divergence, go on and count every mismatch"
    )
    v.add_argument("--limit", type=int, metavar="N", help="verify only the first N setpoints")
    z = p.add_argument_group("--zenoh and --foxglove options")
    z.add_argument(
        "--rate", type=float, default=1.0, metavar="R", help="speed factor: 2 plays twice as fast (default 1)"
    )
    z.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    z.add_argument("--loops", type=int, metavar="N", help="play N times (implies --loop)")
    z.add_argument("--start", type=float, default=0.0, metavar="S", help="begin S seconds after the log start")
    z.add_argument("--end", type=float, metavar="S", help="stop S seconds after the log start")
    z.add_argument(
        "--topics",
        metavar="a,b",
        help="only these topics, names without the vehicle prefix (e.g. pose,setpoint,scene/obstacle)",
    )
    z.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config; replaces every default below")
    z.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="connect to this endpoint (e.g. tcp/127.0.0.1:7447); repeatable; turns multicast scouting off",
    )
    z.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        help="listen on this endpoint (default without --connect: tcp/127.0.0.1:7447 or a free port)",
    )
    z.add_argument(
        "--wait",
        type=float,
        default=2.0,
        metavar="S",
        help="wait up to S s for a subscriber (Zenoh) or viewer (Foxglove) before starting (default 2)",
    )


def run(args) -> int:
    try:
        return _run(args)
    except BrokenPipeError:  # `companion replay LOG | head`: the reader left; not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _run(args) -> int:
    from companion.cli import UsageError

    path = resolve_log(args.log)
    modes = [
        name
        for name in ("info", "verify", "zenoh", "foxglove", "plot")
        if getattr(args, name) is not None and getattr(args, name) is not False
    ]
    if not modes:
        modes = ["info"]
    if args.rate is not None and not (args.rate > 0 and math.isfinite(args.rate)):
        raise UsageError(f"--rate must be a positive number, got {args.rate}")
    if args.limit is not None and args.limit < 0:
        raise UsageError("--limit must be >= 0")
    topics = parse_topics(args.topics)
    tty = sys.stderr.isatty() and not args.json
    out: dict[str, Any] = {}
    code = 0
    for mode in modes:
        if mode == "info":
            out["info"] = info(path)
            if not args.json:
                print(format_info(out["info"]))
        elif mode == "verify":
            res = verify(path, vehicle=args.vehicle, keep_going=args.keep_going, limit=args.limit, progress=tty)
            out["verify"] = res
            code = max(code, 0 if res["verified"] else 1)
            if not args.json:
                print(format_verify(res))
        elif mode == "plot":
            out["plot"] = plot_log(path, args.plot, vehicle=args.vehicle)
            if not args.json:
                print(
                    f"plot {out['plot']['plot_path']} ({out['plot']['steps']} steps, path from "
                    f"{out['plot']['path_from']})"
                )
        elif mode in ("zenoh", "foxglove"):
            loops = args.loops if args.loops is not None else (0 if args.loop else 1)
            if loops < 0:
                raise UsageError("--loops must be >= 0")
            try:
                out[mode], summary = _stream(mode, path, args, loops, topics, tty)
            except KeyboardInterrupt:
                return 130
            if not args.json:
                print(summary)
    if args.json:
        obj = out[modes[0]] if len(modes) == 1 else out
        print(json.dumps(obj, default=_json_default, allow_nan=False))
    return code


def _stream(mode: str, path: Path, args, loops: int, topics: list[str] | None, tty: bool) -> tuple[dict[str, Any], str]:
    """Play the window on Zenoh (``mode`` "zenoh") or Foxglove ("foxglove"): (its result, its
    summary line)."""
    common: dict[str, Any] = {
        "rate": args.rate,
        "loops": loops,
        "start_s": args.start,
        "end_s": args.end,
        "topics": topics,
        "vehicle": args.vehicle,
        "wait_s": args.wait,
        "progress": tty,
    }
    if mode == "zenoh":

        def announce(endpoint: str | None) -> None:
            if endpoint and not args.json:
                print(f"replay: Zenoh peer listening on {endpoint}", file=sys.stderr, flush=True)

        res = republish(
            path,
            zenoh_config=args.zenoh_config,
            connect=args.connect,
            listen=args.listen,
            on_open=announce,
            **common,
        )
        sent = f"published {res['published']} messages on {len(res['topics'])} topics"
    else:
        from companion.telemetry.foxglove import parse_address

        host, port = parse_address(args.foxglove)

        def announce_url(url: str) -> None:  # also with --json: where to connect
            print(f"replay: Foxglove: serving on {url}", file=sys.stderr, flush=True)

        res = serve_foxglove(path, host=host, port=port, on_open=announce_url, **common)
        sent = f"sent {res['published']} messages on {len(res['channels'])} channels"
    passes = f"{res['loops']} pass{'es' if res['loops'] != 1 else ''}"
    return res, f"{mode}: {sent} in {res['wall_s']:.1f} s ({passes}, rate {res['rate']}x)"


def _json_default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def resolve_log(arg: str) -> Path:
    """The log file named on the command line; a directory means its newest ``*.mcap``."""
    from companion.cli import UsageError

    path = Path(arg)
    if path.is_dir():
        logs = sorted(path.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
        if not logs:
            raise UsageError(f"{arg}: no .mcap file in this directory")
        print(f"replay: {logs[-1]}", file=sys.stderr)
        path = logs[-1]
    if not path.exists():
        raise UsageError(f"{arg}: no such file")
    if not path.is_file():
        raise UsageError(f"{arg}: not a regular file")
    try:
        with path.open("rb") as f:
            head = f.read(len(logreader.MAGIC))
    except OSError as exc:
        raise UsageError(f"{arg}: cannot read: {exc.strerror or exc}") from None
    if head != logreader.MAGIC:
        raise FieldError(str(arg), "not an MCAP file (bad or missing magic)")
    return path


def parse_topics(text: str | None) -> list[str] | None:
    """``"pose,setpoint"`` -> ``["pose", "setpoint"]``, each a known topic name (no vehicle)."""
    from companion.cli import UsageError

    if text is None:
        return None
    names = [s.strip().strip("/") for s in text.split(",") if s.strip()]
    for n in names:
        if n not in T.TOPICS:
            raise UsageError(f"--topics: unknown topic {n!r} (known: {', '.join(T.TOPICS)})")
    return names
