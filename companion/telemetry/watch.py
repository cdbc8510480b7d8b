"""``companion watch``: a live table of every vehicle on the Zenoh network.

Vehicles are found through their liveliness tokens (``companion/<vehicle>/alive``: appears when a
service starts, disappears when it stops or its session dies); rows are filled from
``companion/**`` (``status`` for mode, health and speed, ``truth`` for laps when a SITL runs,
``estimate`` for depletions). On a terminal the table is redrawn in place; otherwise (a pipe,
a log) it prints plain lines once per ``--interval``. ``--json`` prints one final JSON snapshot.

Finding the services: by default this connects to ``tcp/127.0.0.1:7447`` (where the first service
on a machine listens; the others connect to it and are learned by gossip) and also uses Zenoh's
multicast scouting (LAN). ``--connect ENDPOINT`` (repeatable) connects elsewhere, e.g. a router
(``companion router``, see its docs for running across machines); ``--no-scouting`` turns
multicast off; ``--zenoh-config FILE`` replaces everything.

    companion watch                          # same machine or LAN
    companion watch --connect tcp/gcs:7447   # through a router
    companion watch --once --json            # one snapshot for scripts
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

from protocols import topics as T


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)",
    )
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config; replaces the defaults")
    parser.add_argument("--no-scouting", action="store_true", help="turn multicast scouting off")
    parser.add_argument(
        "--once",
        action="store_true",
        help="exit as soon as every vehicle found has reported a status (or after --duration)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: until Ctrl-C; 5 s with --once)",
    )
    parser.add_argument("--interval", type=float, default=1.0, metavar="S", help="refresh period (default 1 s)")
    parser.add_argument("--json", action="store_true", help="print a final JSON snapshot instead of a table")


class Fleet:
    """What is known about each vehicle; fed from Zenoh callbacks (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.vehicles: dict[str, dict[str, Any]] = {}
        self.last_new = time.monotonic()  # when a vehicle was last discovered

    def _row(self, vehicle: str) -> dict[str, Any]:
        row = self.vehicles.get(vehicle)
        if row is None:
            self.last_new = time.monotonic()
            row = self.vehicles[vehicle] = {
                "alive": False,
                "mode": None,
                "armed": None,
                "health": None,
                "link": None,
                "sensor": None,
                "step_status": None,
                "speed": None,
                "laps": None,
                "depletions": None,
                "messages": {},
                "last_seen": None,
            }
        return row

    def on_alive(self, sample: Any) -> None:
        import zenoh

        split = T.split_zenoh_key(str(sample.key_expr))
        if split is None or split[1] != T.ALIVE:
            return
        with self._lock:
            self._row(split[0])["alive"] = sample.kind == zenoh.SampleKind.PUT

    def on_sample(self, sample: Any) -> None:
        split = T.split_zenoh_key(str(sample.key_expr))
        if split is None:
            return
        vehicle, topic = split
        if topic == T.ALIVE:
            return
        with self._lock:
            row = self._row(vehicle)
            row["messages"][topic] = row["messages"].get(topic, 0) + 1
            row["last_seen"] = time.time()
            if topic not in ("status", "truth", "estimate"):
                return
            try:
                msg = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            if topic == "status":
                for k in ("mode", "armed", "health", "link", "sensor", "step_status", "speed", "depletions"):
                    row[k] = msg.get(k)
                if msg.get("laps") is not None:
                    row["laps"] = msg["laps"]
            elif topic == "truth":
                row["laps"] = msg.get("laps")
            elif topic == "estimate":
                row["depletions"] = msg.get("depletions")

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return json.loads(json.dumps(self.vehicles))

    def ready(self, settle: float = 1.5) -> bool:
        """Every live vehicle has reported a status, at least one is live, and no new vehicle
        appeared for ``settle`` seconds (the others of a mesh are learned by gossip)."""
        with self._lock:
            live = [r for r in self.vehicles.values() if r["alive"]]
            quiet = time.monotonic() - self.last_new >= settle
            return quiet and bool(live) and all(r["mode"] is not None for r in live)


def _fmt(v: Any, spec: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return format(v, spec) if spec else str(v)


def table(snapshot: dict[str, dict[str, Any]]) -> list[str]:
    head = (
        f"{'vehicle':<12} {'alive':<5} {'mode':<10} {'armed':<5} {'health':<8} {'sensor':<8} "
        f"{'speed':>6} {'laps':>6} {'depl':>5} {'msgs':>7}"
    )
    lines = [head]
    for name in sorted(snapshot):
        r = snapshot[name]
        lines.append(
            f"{name:<12} {_fmt(r['alive']):<5} {_fmt(r['mode']):<10} {_fmt(r['armed']):<5} {_fmt(r['health']):<8} "
            f"{_fmt(r['sensor']):<8} {_fmt(r['speed'], '.2f'):>6} {_fmt(r['laps'], '.2f'):>6} "
            f"{_fmt(r['depletions']):>5} {sum(r['messages'].values()):>7}"
        )
    if not snapshot:
        lines.append("(no vehicle found yet)")
    return lines


def main(
    connect: list[str],
    multicast: bool,
    config_file: str | None,
    once: bool,
    duration: float | None,
    interval: float,
    as_json: bool,
    out: Any = None,
    mode: str = "peer",
) -> int:
    import zenoh

    from companion.telemetry.publisher import zenoh_config

    out = out or sys.stdout
    tty = hasattr(out, "isatty") and out.isatty() and not as_json
    if once and duration is None:
        duration = 5.0
    fleet = Fleet()
    conf = zenoh_config(mode, [], connect, multicast, config_file)
    with zenoh.open(conf) as session:
        alive_key = f"{T.KEY_PREFIX}/*/{T.ALIVE}"
        lsub = session.liveliness().declare_subscriber(alive_key, fleet.on_alive, history=True)
        sub = session.declare_subscriber(f"{T.KEY_PREFIX}/**", fleet.on_sample)
        t0 = time.monotonic()
        last_draw = 0.0
        try:
            while True:
                now = time.monotonic()
                if once and fleet.ready():
                    break
                if duration is not None and now - t0 >= duration:
                    break
                if not as_json and now - last_draw >= interval:
                    last_draw = now
                    lines = table(fleet.snapshot())
                    if tty:
                        out.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
                    elif not once:
                        out.write("\n".join(lines) + "\n")
                    out.flush()
                time.sleep(0.05)
        except KeyboardInterrupt:
            pass
        snap = fleet.snapshot()
        sub.undeclare()
        lsub.undeclare()
    if as_json:
        out.write(json.dumps({"vehicles": snap}, sort_keys=True) + "\n")
    elif once or not tty:
        out.write("\n".join(table(snap)) + "\n")
    out.flush()
    return 0 if (snap or not once) else 1


def run(args: argparse.Namespace) -> int:
    # an explicit --connect (a router, a remote vehicle) is used as a client: everything comes
    # through that one endpoint; by default it joins the local peers (gossip finds the others)
    return main(
        args.connect or ["tcp/127.0.0.1:7447"],
        not args.no_scouting,
        args.zenoh_config,
        args.once,
        args.duration,
        args.interval,
        args.json,
        mode="client" if args.connect else "peer",
    )
