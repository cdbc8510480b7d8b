"""``companion replay LOG``: look into, re-run, republish and plot an MCAP recording.

Modes (any combination; with none, ``--info``):

* ``--info``: topics, message counts, duration, vehicles, the run's metadata (kind, seed,
  controller, particles, obstacle) and whether the file was finished or cut off (a SIGKILLed
  service leaves an unfinished file; ``companion.telemetry.logreader`` reads it up to its last whole chunk).
* ``--verify``: re-runs the controller on the recorded inputs and checks that every recorded
  setpoint comes out bit-identical (``==`` on the floats, never approximately), and the recorded
  ``estimate`` and ``plan`` messages byte-identical. See :func:`verify` for the pairing and reset
  rules. Exit 1 on a divergence.
* ``--zenoh``: republishes the recorded bytes under ``companion/<vehicle>/<topic>`` with the live
  encoding (``application/json;<schema name>``), the original spacing of the log times divided
  by ``--rate``, optionally ``--loop``-ed, cut to ``--start``/``--end`` seconds from the log
  start and to ``--topics``. Like the live service it also holds the liveliness token
  ``companion/<vehicle>/alive`` and answers the ``status`` and ``config`` queries, so
  ``companion watch`` shows a replay as it showed the run. See :func:`republish`.
* ``--foxglove [HOST:]PORT``: serves the recording to Foxglove (or Lichtblick) on a WebSocket
  (``companion.telemetry.foxglove``; default 127.0.0.1:8765): every recorded message on its MCAP
  channel ``/<vehicle>/<topic>`` with its schema, its exact bytes and its recorded log time, paced
  and cut as for ``--zenoh`` (``--rate``, ``--loop``/``--loops``, ``--start``/``--end``,
  ``--topics``, ``--wait``; all vehicles of the log unless ``--vehicle``). See :func:`serve_foxglove`.
* ``--plot FILE.png``: the figure ``simulate --plot`` draws (companion.telemetry.plot.plot_run).

``--json`` prints one JSON object: the mode's object when one mode is chosen, otherwise
``{"info": ..., "verify": ..., "zenoh": ..., "foxglove": ..., "plot": ...}``. A missing, unreadable or
foreign file is one error line and exit code 2.

Measured on this shared 2-core machine (simple scenario, one lap, 659-689 steps): ``--verify``
runs at about 26 setpoints/s with 300 particles and 12 setpoints/s with the default 5000, i.e. at
the speed of ``simulate`` itself (the controller step is the cost; rebuilding the estimate and
plan messages for the comparison adds ~3 ms per step). A ``simulate`` log takes about 5.0 MB per
minute of flight at 10 Hz (nearly all of it ``scene``), whatever the particle count.

Library use: :func:`verify`, :func:`republish` and :func:`plot_log` take a path and plain
arguments and return a dict; ``run(args)`` is only the edge that parses and prints.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.telemetry import logreader
from protocols import topics as T
from protocols.errors import FieldError

#: Inputs that ``--verify`` needs from the recording.
VERIFY_TOPICS = ("sensor", "pose", "estimate", "plan", "setpoint")


# --------------------------------------------------------------------------------------------
# command line (the edge)
# --------------------------------------------------------------------------------------------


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
        elif mode == "zenoh":
            loops = args.loops if args.loops is not None else (0 if args.loop else 1)
            if loops < 0:
                raise UsageError("--loops must be >= 0")

            def announce(endpoint: str | None) -> None:
                if endpoint and not args.json:
                    print(f"replay: Zenoh peer listening on {endpoint}", file=sys.stderr, flush=True)

            try:
                out["zenoh"] = republish(
                    path,
                    rate=args.rate,
                    loops=loops,
                    start_s=args.start,
                    end_s=args.end,
                    topics=topics,
                    vehicle=args.vehicle,
                    zenoh_config=args.zenoh_config,
                    connect=args.connect,
                    listen=args.listen,
                    wait_s=args.wait,
                    progress=tty,
                    on_open=announce,
                )
            except KeyboardInterrupt:
                return 130
            if not args.json:
                z = out["zenoh"]
                print(
                    f"zenoh: published {z['published']} messages on {len(z['topics'])} topics in {z['wall_s']:.1f} s "
                    f"({z['loops']} pass{'es' if z['loops'] != 1 else ''}, rate {z['rate']}x)"
                )
        elif mode == "foxglove":
            from companion.telemetry.foxglove import parse_address

            loops = args.loops if args.loops is not None else (0 if args.loop else 1)
            if loops < 0:
                raise UsageError("--loops must be >= 0")
            host, port = parse_address(args.foxglove)

            def announce_url(url: str) -> None:  # also with --json: where to connect
                print(f"replay: Foxglove: serving on {url}", file=sys.stderr, flush=True)

            try:
                out["foxglove"] = serve_foxglove(
                    path,
                    host=host,
                    port=port,
                    rate=args.rate,
                    loops=loops,
                    start_s=args.start,
                    end_s=args.end,
                    topics=topics,
                    vehicle=args.vehicle,
                    wait_s=args.wait,
                    progress=tty,
                    on_open=announce_url,
                )
            except KeyboardInterrupt:
                return 130
            if not args.json:
                z = out["foxglove"]
                print(
                    f"foxglove: sent {z['published']} messages on {len(z['channels'])} channels in {z['wall_s']:.1f} s "
                    f"({z['loops']} pass{'es' if z['loops'] != 1 else ''}, rate {z['rate']}x)"
                )
    if args.json:
        obj = out[modes[0]] if len(modes) == 1 else out
        print(json.dumps(obj, default=_json_default, allow_nan=False))
    return code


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


# --------------------------------------------------------------------------------------------
# --info
# --------------------------------------------------------------------------------------------


def run_metadata(meta: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The "run" metadata record with its JSON values decoded ({} when absent)."""
    run_meta = meta.get("run") or {}
    out: dict[str, Any] = {}
    for k, v in run_meta.items():
        if isinstance(v, str):
            try:
                out[k] = json.loads(v)
            except ValueError:
                out[k] = v
        else:
            out[k] = v
    return out


def info(path: str | Path) -> dict[str, Any]:
    """``logreader.info`` plus a short ``run`` summary (kind, vehicle, seed, controller,
    particles, obstacle name) and the per-topic mean rate in Hz."""
    d = logreader.info(path)
    if d["messages"] == 0 and d["error"] and "magic" in d["error"]:
        raise FieldError(str(path), d["error"])
    run_meta = (d.get("metadata") or {}).get("run") or {}
    cfg = run_meta.get("config") if isinstance(run_meta.get("config"), dict) else {}
    obstacle = run_meta.get("obstacle") if isinstance(run_meta.get("obstacle"), dict) else None
    d["run"] = {
        "kind": run_meta.get("kind"),
        "vehicle": run_meta.get("vehicle"),
        "seed": run_meta.get("seed"),
        "controller": run_meta.get("controller"),
        "format": run_meta.get("format"),
        "particles": (cfg.get("estimator") or {}).get("n_particles") if cfg else None,
        "direction": cfg.get("direction") if cfg else None,
        "obstacle": obstacle.get("name") if obstacle else None,
    }
    # "complete" means the whole run is in the file, not only that the file was closed: its "end"
    # record (written at close, after the last message) says nothing was dropped. A file without
    # one (a run that never closed it, or written before end records) is not called complete.
    end = (d.get("metadata") or {}).get("end")
    d["closed"] = bool(d["complete"])
    d["end"] = end
    d["dropped"] = int(end.get("dropped", 0)) + int(end.get("unrecorded", 0)) if isinstance(end, dict) else None
    if d["closed"]:
        if not isinstance(end, dict):
            d["complete"], d["error"] = False, "closed, but no end record: whether the run's end is in it is unknown"
        elif end.get("complete") is not True:
            d["complete"] = False
            d["error"] = (f"closed by {end.get('closed_by')}" if end.get("closed_by") != "service" else "closed") + (
                f", {d['dropped']} items dropped" if d["dropped"] else ""
            )
    dur = d["duration_s"]
    for t in d["topics"].values():
        t["rate_hz"] = (t["count"] - 1) / dur if dur > 0 and t["count"] > 1 else None
    return d


def format_info(d: Mapping[str, Any]) -> str:
    r = d["run"]
    mb = d["bytes"] / 1e6
    state = (
        "complete"
        if d["complete"]
        else (f"INCOMPLETE ({d['error']})" if d.get("closed") else f"UNFINISHED ({d['error']})")
    )
    lines = [f"log       {d['path']}  ({mb:.2f} MB, {state})"]
    if any(v is not None for v in r.values()):
        lines.append(
            f"run       kind {r['kind']}  vehicle {r['vehicle']}  controller {r['controller']}  seed {r['seed']}  "
            f"particles {r['particles']}  obstacle {r['obstacle']}  direction {r['direction']}"
        )
    else:
        lines.append('run       no "run" metadata record')
    start = (d["start_ns"] or 0) / 1e9
    end = (d["end_ns"] or 0) / 1e9
    lines.append(f"duration  {d['duration_s']:.3f} s ({start:.3f} .. {end:.3f} s log time), {d['messages']} messages")
    lines.append(f"vehicles  {', '.join(d['vehicles']) or '-'}")
    end = d.get("end")
    if isinstance(end, dict):
        lines.append(
            f"end       {end.get('messages')} messages recorded, {end.get('dropped')} items dropped before the"
            f" recorder, {end.get('unrecorded')} not written; closed by {end.get('closed_by')}"
        )
    elif d.get("closed"):
        lines.append("end       no end record")
    if d["duration_s"] > 0:
        lines.append(f"size      {d['bytes'] / (d['duration_s'] / 60.0) / 1e6:.2f} MB per minute of log time")
    w = max([len(k) for k in d["topics"]] + [5])
    lines.append(f"  {'topic':<{w}}  {'count':>7}  {'rate':>8}  schema")
    for name, t in d["topics"].items():
        rate = f"{t['rate_hz']:.2f} Hz" if t.get("rate_hz") else "-"
        lines.append(f"  {name:<{w}}  {t['count']:>7}  {rate:>8}  {t['schema']}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# --verify
# --------------------------------------------------------------------------------------------


def _recorded_run(path: Path, vehicle: str | None) -> tuple[dict[str, Any], str]:
    """(decoded "run" metadata, vehicle). Raises FieldError when the log cannot be re-run."""
    rec = logreader.Recovered(str(path))
    # Metadata sits right after the header; stop reading at the first message.
    for _ in logreader.iter_messages(path, (), rec):
        break
    if rec.error and "magic" in rec.error:
        raise FieldError(str(path), rec.error)
    meta = run_metadata(rec.metadata)
    if not meta:
        raise FieldError(f"{path}: metadata", 'no "run" record (not a companion recording, or cut off before it)')
    for key in ("config", "seed"):
        if key not in meta:
            raise FieldError(f"{path}: metadata.run.{key}", "missing; needed to re-run the controller")
    return meta, vehicle or str(meta.get("vehicle") or "v1")


def controller_from_metadata(meta: Mapping[str, Any]):
    """(controller, params, notes): the recorded controller, rebuilt from the recorded
    configuration, seed and controller name with ``closed_loop.make_controller``."""
    from companion.commands.closed_loop import make_controller
    from companion.core import config as config_mod

    cfg = meta["config"]
    if not isinstance(cfg, Mapping):
        raise FieldError("metadata.run.config", "must be a JSON object (Params.to_dict())")
    # a field the recording lacks did not exist when it was made, and every departure from the
    # paper came in as a new field: such a run flew the paper's value, not today's default; a
    # field that was removed since is dropped if it held its inert value (config.RETIRED)
    params = config_mod.from_dict(config_mod.without_retired(cfg), config_mod.Params.paper_literal())
    notes: list[str] = []
    # closed_loop.run_episode flies the obstacle's travel direction whatever the parameters say
    # (replace(params, direction=spec.direction)), and the session log records the parameters
    # before that: follow the obstacle, as the run did.
    obstacle = meta.get("obstacle")
    if (
        isinstance(obstacle, Mapping)
        and obstacle.get("direction") in ("ccw", "cw")
        and obstacle["direction"] != params.direction
    ):
        notes.append(
            f"direction {params.direction} in the config, {obstacle['direction']} from the obstacle: using "
            "the obstacle's (as run_episode does)"
        )
        params = replace(params, direction=obstacle["direction"])
    seed = meta["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise FieldError("metadata.run.seed", f"must be an integer, got {seed!r}")
    name = str(meta.get("controller") or "pf")
    try:
        ctrl = make_controller(name, params, seed)
    except ImportError as exc:
        raise FieldError("metadata.run.controller", f"controller {name!r} is not available here: {exc}") from None
    return ctrl, params, notes


def _measurement(msg: Mapping[str, Any]):
    from companion.core.types import Measurement

    d = msg.get("d")
    return Measurement(float(msg["t"]), math.nan if d is None else float(d), int(msg["side"]), bool(msg["valid"]))


def _pose(msg: Mapping[str, Any]):
    from companion.core.types import Pose

    return Pose(float(msg["t"]), float(msg["x"]), float(msg["y"]), float(msg["theta"]), float(msg["v"]))


def _bar(total: int | None, enabled: bool, desc: str, unit: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=False, file=sys.stderr)


def count_messages(path: str | Path, topics: Iterable[str], vehicle: str | None = None) -> int:
    return sum(1 for m in logreader.iter_messages(path, list(topics)) if vehicle is None or m.vehicle == vehicle)


def verify(
    path: str | Path,
    *,
    vehicle: str | None = None,
    keep_going: bool = False,
    limit: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Re-run the recorded controller on the recorded inputs; compare its outputs exactly.

    Inputs: the vehicle's ``sensor`` and ``pose`` messages, paired with each ``setpoint`` by
    ``t_ns`` (the latest sensor and pose recorded at the setpoint's ``t_ns``; each control step
    records sensor, pose, ..., estimate, plan, setpoint in that order). The controller is
    rebuilt from the "run" metadata (config, seed, controller name) and reset before every
    recorded setpoint whose ``step`` is 1, except the first (a reset in the run, e.g. after a
    link loss, re-seeds it).

    Compared per step: the setpoint's ``v`` and ``yaw_rate`` with ``==``, and, where the step's
    ``estimate`` and ``plan`` were recorded, their bytes against the same builder's bytes
    (``telemetry.messages_from_step`` + ``topics.encode``; JSON floats round-trip exactly). A
    changed reading moves the filter at once but often not the setpoint (saturated speed ramp
    or turn rate), so the estimate pins a divergence to the step that caused it.

    Returns ``{"verified", "setpoints" (steps compared), "first_divergence" (None or {index, t,
    t_ns, topics (which outputs differ), fields, recorded, reproduced, input, reason}),
    "first_setpoint_divergence" (index), "mismatches", "compared" (per topic), "complete",
    "error", "resets", "unpaired", "setpoints_per_s", "wall_s", ...}``. Without ``keep_going``
    it stops at the first divergence. ``verified`` needs at least one step compared.
    """
    from companion.telemetry.hub import messages_from_step

    path = Path(path)
    meta, vehicle = _recorded_run(path, vehicle)
    ctrl, params, notes = controller_from_metadata(meta)
    total = None
    if progress:
        total = count_messages(path, ["setpoint"], vehicle)
        if limit is not None:
            total = min(total, limit)
    bar = _bar(total, progress, "verify", "setpoint")
    rec = logreader.Recovered(str(path))
    # latest recorded message of each kind per t_ns, until its step's setpoint arrives
    pending: dict[str, dict[int, Any]] = {t: {} for t in ("sensor", "pose", "estimate", "plan")}
    n = 0
    mismatches = 0
    resets = 0
    unpaired = 0
    compared = {"setpoint": 0, "estimate": 0, "plan": 0}
    first: dict[str, Any] | None = None
    first_sp: int | None = None
    wall0 = time.perf_counter()
    try:
        for m in logreader.iter_messages(path, VERIFY_TOPICS, rec):
            if m.vehicle != vehicle:
                continue
            if m.topic != "setpoint":
                pending[m.topic][int(T.decode(m.data)["t_ns"])] = m
                continue
            if limit is not None and n >= limit:
                break
            sp = m.decode()
            t_ns = int(sp["t_ns"])
            got = {t: d.pop(t_ns, None) for t, d in pending.items()}
            for d in pending.values():  # inputs of steps whose setpoint was not recorded
                for k in [k for k in d if k < t_ns]:
                    del d[k]
            s_m, p_m = got["sensor"], got["pose"]
            s_msg = s_m.decode() if s_m is not None else None
            p_msg = p_m.decode() if p_m is not None else None
            div = None
            if s_msg is None or p_msg is None:
                unpaired += 1
                div = {
                    "reason": "no sensor and pose recorded at this setpoint's t_ns",
                    "topics": ["setpoint"],
                    "fields": {},
                    "recorded": _sp_view(sp),
                    "reproduced": None,
                }
            else:
                if sp.get("step") == 1 and n > 0:
                    ctrl.reset()
                    resets += 1
                meas, pose = _measurement(s_msg), _pose(p_msg)
                res = ctrl.step(meas, pose)
                mine = {
                    "v": res.setpoint.v,
                    "yaw_rate": res.setpoint.yaw_rate,
                    "status": res.status,
                    "step": (res.extra or {}).get("step"),
                }
                diff_topics: list[str] = []
                fields: dict[str, list[str]] = {}
                compared["setpoint"] += 1
                if not (res.setpoint.v == sp["v"] and res.setpoint.yaw_rate == sp["yaw_rate"]):
                    diff_topics.append("setpoint")
                    fields["setpoint"] = [k for k in ("v", "yaw_rate") if mine[k] != sp[k]]
                    if first_sp is None:
                        first_sp = n
                if got["estimate"] is not None or got["plan"] is not None:
                    # only estimate and plan are compared: the visual topics are not built
                    built = dict(messages_from_step(vehicle, t_ns, meas, pose, res, visual=False))
                    for topic in ("estimate", "plan"):
                        recorded = got[topic]
                        if recorded is None:
                            continue
                        compared[topic] += 1
                        produced = T.encode(topic, built[topic]) if topic in built else None
                        if produced != recorded.data:
                            diff_topics.append(topic)
                            want = recorded.decode()
                            have = built.get(topic) or {}
                            fields[topic] = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
                if diff_topics:
                    div = {
                        "reason": f"{', '.join(diff_topics)} differ{'s' if len(diff_topics) == 1 else ''}",
                        "topics": diff_topics,
                        "fields": fields,
                        "recorded": _sp_view(sp),
                        "reproduced": mine,
                    }
            if div is not None:
                mismatches += 1
                if first is None:
                    first = {
                        "index": n,
                        "t_ns": t_ns,
                        "t": float(s_msg["t"]) if s_msg else t_ns / 1e9,
                        **div,
                        "input": {
                            "sensor": s_msg,
                            "pose": p_msg,
                            "sensor_sequence": s_m.sequence if s_m is not None else None,
                        },
                    }
            n += 1
            if bar is not None:
                bar.update(1)
            if first is not None and not keep_going:
                break
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - wall0
    if rec.error and "magic" in rec.error:
        raise FieldError(str(path), rec.error)
    complete, error = file_state(path) if (first is not None or limit is not None) else (rec.complete, rec.error)
    return {
        "verified": first is None and n > 0,
        "setpoints": n,
        "first_divergence": first,
        "first_setpoint_divergence": first_sp,
        "mismatches": mismatches if (keep_going or first is None) else None,
        "compared": compared,
        "resets": resets,
        "unpaired": unpaired,
        "complete": complete,
        "error": error,
        "path": str(path),
        "vehicle": vehicle,
        "controller": str(meta.get("controller") or "pf"),
        "seed": meta["seed"],
        "particles": params.estimator.n_particles,
        "notes": notes,
        "wall_s": wall,
        "setpoints_per_s": n / wall if wall > 0 else None,
    }


def file_state(path: str | Path) -> tuple[bool, str | None]:
    """(finished, why not) from the record framing alone, without decompressing chunks (for
    when reading stopped early). A torn chunk or bad CRC is only found by reading it."""
    prefix, footer, size = logreader._complete_prefix(Path(path))
    if footer:
        return True, None
    return False, (
        f"truncated: {size - prefix} trailing bytes of an unfinished record dropped"
        if size > prefix
        else "unfinished: no footer"
    )


def _sp_view(sp: Mapping[str, Any]) -> dict[str, Any]:
    return {"v": sp.get("v"), "yaw_rate": sp.get("yaw_rate"), "status": sp.get("status"), "step": sp.get("step")}


def format_verify(r: Mapping[str, Any]) -> str:
    lines = []
    for note in r["notes"]:
        lines.append(f"note: {note}")
    if not r["complete"]:
        lines.append(f"file is unfinished ({r['error']}): verifying the {r['setpoints']} setpoints it holds")
    head = f"{r['controller']} seed {r['seed']} particles {r['particles']}, {r['setpoints']} setpoints in "
    f"{r['wall_s']:.1f} s"
    if r["setpoints_per_s"]:
        head += f" ({r['setpoints_per_s']:.1f}/s)"
    if r["resets"]:
        head += f", {r['resets']} controller resets"
    d = r["first_divergence"]
    if r["verified"]:
        c = r["compared"]
        lines.append(
            f"verified: all {r['setpoints']} setpoints bit-identical, and {c['estimate']} estimates and "
            f"{c['plan']} plans byte-identical ({head})"
        )
    elif d is None:
        lines.append(f"NOT verified: nothing to compare ({head})")
    else:
        lines.append(
            f"DIVERGED at setpoint {d['index']} (t = {d['t']:.3f} s, t_ns {d['t_ns']}): {d['reason']} ({head})"
        )
        for topic, names in d.get("fields", {}).items():
            lines.append(f"  {topic} fields that differ: {', '.join(names) or '(presence)'}")
        rec, rep = d["recorded"], d["reproduced"]
        lines.append(
            f"  recorded   v {rec['v']!r}  yaw_rate {rec['yaw_rate']!r}  status {rec['status']}  step {rec['step']}"
        )
        if rep is not None:
            lines.append(
                f"  reproduced v {rep['v']!r}  yaw_rate {rep['yaw_rate']!r}  status {rep['status']}  step {rep['step']}"
            )
        lines.append(f"  input sensor {json.dumps(d['input'].get('sensor'))}")
        lines.append(f"  input pose   {json.dumps(d['input'].get('pose'))}")
        if r["mismatches"] is not None:
            lines.append(
                f"  {r['mismatches']} of {r['setpoints']} steps differ; first setpoint divergence at "
                f"{r['first_setpoint_divergence']}"
            )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# --zenoh
# --------------------------------------------------------------------------------------------


def _open_session(zenoh_config: str | None, connect: list[str] | None, listen: list[str] | None):
    """(session, endpoint listened on or None), as the live service opens its own
    (companion.telemetry.hub): a config file replaces every default; ``connect`` endpoints turn
    multicast scouting off (the user said where to go); without ``connect`` or ``listen`` the
    peer listens on tcp/127.0.0.1:7447 or, when taken, a free loopback port."""
    import zenoh

    from companion.telemetry import hub as tel

    if zenoh_config:
        try:
            return zenoh.open(tel.zenoh_config(config_file=zenoh_config)), None
        except zenoh.ZError as exc:
            raise FieldError(f"--zenoh-config {zenoh_config}", str(exc)) from None
    if connect or listen:
        try:
            session = zenoh.open(tel.zenoh_config("peer", listen or [], connect or [], multicast=not connect))
            return session, (listen[0] if listen else None)
        except zenoh.ZError as exc:
            raise FieldError("--connect/--listen", str(exc)) from None
    try:
        return zenoh.open(tel.zenoh_config("peer", [tel.DEFAULT_ENDPOINT], [], True)), tel.DEFAULT_ENDPOINT
    except zenoh.ZError:
        ep = f"tcp/127.0.0.1:{tel.free_tcp_port()}"
        return zenoh.open(tel.zenoh_config("peer", [ep], [tel.DEFAULT_ENDPOINT], True)), ep


def republish(
    path: str | Path,
    *,
    rate: float = 1.0,
    loops: int = 1,
    start_s: float = 0.0,
    end_s: float | None = None,
    topics: list[str] | None = None,
    vehicle: str | None = None,
    zenoh_config: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    wait_s: float = 2.0,
    progress: bool = False,
    on_open: Callable[[str | None], None] | None = None,
    session=None,
) -> dict[str, Any]:
    """Put every selected recorded message on ``companion/<vehicle>/<topic>`` with its exact
    recorded bytes and the live encoding (``application/json;<schema>``), at the recorded
    spacing of log times divided by ``rate``. ``loops`` 0 repeats until interrupted.

    The window is ``[start_s, end_s]`` seconds after the log's first message. Puts use
    ``CongestionControl.BLOCK`` (unlike the live service's DROP): a replay has no control loop
    to protect and should deliver everything. Before the first put it waits up to ``wait_s``
    for a matching subscriber, so a subscriber that is already connected misses nothing.
    ``session``: an open zenoh.Session to use instead of opening one (tests, embedding).
    """
    import zenoh

    path = Path(path)
    from companion.cli import UsageError

    if not rate > 0:
        raise UsageError("--rate must be > 0")
    if end_s is not None and end_s < start_s:
        raise UsageError(f"--end {end_s} is before --start {start_s}")
    rec = logreader.Recovered(str(path))
    for _ in logreader.iter_messages(path, (), rec):
        break
    meta = run_metadata(rec.metadata)
    if vehicle is None:
        vehicle = str(meta.get("vehicle") or "")
    # Read the window once: replays are paced by wall time and must not stall on decompression.
    log_start = None
    msgs = []
    config_bytes = None
    lo: int = 0
    hi: int | None = None
    full = logreader.Recovered(str(path))
    for m in logreader.iter_messages(path, None, full):
        if log_start is None:
            log_start = m.log_time
            lo = log_start + int(round(start_s * 1e9))
            hi = None if end_s is None else log_start + int(round(end_s * 1e9))
            if not vehicle:
                vehicle = m.vehicle
        if m.vehicle != vehicle:
            continue
        if m.topic == "config" and config_bytes is None:
            config_bytes = m.data
        if topics is not None and m.topic not in topics:
            continue
        if m.log_time < lo or (hi is not None and m.log_time > hi):
            continue
        msgs.append(m)
    if log_start is None:
        raise FieldError(str(path), "no messages to replay" + (f" ({rec.error})" if rec.error else ""))
    T.check_vehicle(vehicle)
    own = session is None
    endpoint = None
    if own:
        session, endpoint = _open_session(zenoh_config, connect, listen)
    if on_open is not None:
        on_open(endpoint)
    keep: list[Any] = []
    publishers: dict[str, Any] = {}
    counts: dict[str, int] = {}
    latest_status = [b"{}"]
    bar = None
    wall0 = time.perf_counter()
    try:
        keep.append(session.liveliness().declare_token(T.zenoh_key(vehicle, T.ALIVE)))
        json_enc = zenoh.Encoding.APPLICATION_JSON
        status_key, config_key = T.zenoh_key(vehicle, T.QUERY_STATUS), T.zenoh_key(vehicle, T.QUERY_CONFIG)
        if config_bytes is not None:
            keep.append(
                session.declare_queryable(config_key, lambda q: q.reply(config_key, config_bytes, encoding=json_enc))
            )
        keep.append(
            session.declare_queryable(status_key, lambda q: q.reply(status_key, latest_status[0], encoding=json_enc))
        )
        for m in msgs:
            if m.topic not in publishers:
                schema = m.schema or (T.TOPICS[m.topic].schema if m.topic in T.TOPICS else "")
                enc = json_enc.with_schema(schema) if schema else json_enc
                publishers[m.topic] = session.declare_publisher(
                    T.zenoh_key(vehicle, m.topic),
                    encoding=enc,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
        _wait_for_subscriber(publishers.values(), wait_s)
        bar = _bar(len(msgs) * loops if loops else None, progress, "zenoh", "msg")
        wall0 = time.perf_counter()

        def put(m) -> None:
            publishers[m.topic].put(m.data)
            if m.topic == "status":
                latest_status[0] = m.data

        published, passes = _play(msgs, rate, loops, put, counts, bar)
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall0
        for obj in reversed([*publishers.values(), *keep]):
            try:
                obj.undeclare()
            except Exception:
                pass
        if own:
            session.close()
    span = (msgs[-1].log_time - msgs[0].log_time) / 1e9 if msgs else 0.0
    return {
        "published": published,
        "topics": dict(sorted(counts.items())),
        "loops": passes,
        "rate": rate,
        "vehicle": vehicle,
        "keys": sorted(T.zenoh_key(vehicle, t) for t in publishers),
        "endpoint": endpoint,
        "window_s": [start_s, end_s],
        "log_span_s": span,
        "wall_s": wall,
        "complete": full.complete,
        "error": full.error,
    }


def _play(
    msgs: list, rate: float, loops: int, send: Callable[[Any], None], counts: dict[str, int], bar: Any
) -> tuple[int, int]:
    """Send ``msgs`` with their recorded spacing divided by ``rate``, ``loops`` times (0: until
    interrupted); count each topic in ``counts``. Returns (messages sent, passes made)."""
    published = passes = 0
    while loops == 0 or passes < loops:
        if msgs:
            t0_log = msgs[0].log_time
            t0_wall = time.perf_counter()
            for m in msgs:
                delay = t0_wall + (m.log_time - t0_log) / 1e9 / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                send(m)
                counts[m.topic] = counts.get(m.topic, 0) + 1
                published += 1
                if bar is not None:
                    bar.update(1)
        passes += 1
        if not msgs:
            break
    return published, passes


def _wait_for_subscriber(publishers: Iterable[Any], wait_s: float) -> bool:
    """Up to ``wait_s`` s for any publisher to have a matching subscriber (True if one does)."""
    pubs = list(publishers)
    deadline = time.monotonic() + max(0.0, wait_s)
    while True:
        try:
            if any(p.matching_status.matching for p in pubs):
                # a matching subscriber is known; give the remaining declarations a moment
                time.sleep(0.05)
                return True
        except Exception:  # pragma: no cover - matching status unsupported: just wait
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


# --------------------------------------------------------------------------------------------
# --foxglove
# --------------------------------------------------------------------------------------------

# after the first viewer subscribed: its remaining subscriptions arrive within this quiet time
SUBSCRIBE_SETTLE_S = 0.5


def serve_foxglove(
    path: str | Path,
    *,
    host: str = "127.0.0.1",
    port: int = 8765,
    rate: float = 1.0,
    loops: int = 1,
    start_s: float = 0.0,
    end_s: float | None = None,
    topics: list[str] | None = None,
    vehicle: str | None = None,
    wait_s: float = 2.0,
    progress: bool = False,
    on_open: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Serve the recording on a Foxglove WebSocket server (:class:`companion.telemetry.foxglove.
    FoxgloveServer`): every selected message on its MCAP channel with its schema, its exact
    recorded bytes and its recorded log time, at the recorded spacing divided by ``rate``;
    ``loops`` 0 repeats until interrupted. ``vehicle`` None serves every vehicle of the log.

    Every channel is advertised before the first message; then it waits up to ``wait_s`` for a
    viewer to subscribe (and :data:`SUBSCRIBE_SETTLE_S` for the rest of its subscriptions), so a
    viewer that is already connected misses nothing. A viewer that does not keep up loses its
    oldest messages (the SDK's per-viewer backlog); the replay's pace never waits for it.
    """
    from companion.cli import UsageError
    from companion.telemetry.foxglove import FoxgloveServer

    path = Path(path)
    if not rate > 0:
        raise UsageError("--rate must be > 0")
    if end_s is not None and end_s < start_s:
        raise UsageError(f"--end {end_s} is before --start {start_s}")
    log_start = None
    msgs = []
    lo: int = 0
    hi: int | None = None
    full = logreader.Recovered(str(path))
    for m in logreader.iter_messages(path, None, full):
        if log_start is None:
            log_start = m.log_time
            lo = log_start + int(round(start_s * 1e9))
            hi = None if end_s is None else log_start + int(round(end_s * 1e9))
        if vehicle is not None and m.vehicle != vehicle:
            continue
        if topics is not None and m.topic not in topics:
            continue
        if m.log_time < lo or (hi is not None and m.log_time > hi):
            continue
        msgs.append(m)
    if log_start is None:
        raise FieldError(str(path), "no messages to replay" + (f" ({full.error})" if full.error else ""))
    server = FoxgloveServer(host, port)
    server.open()
    if on_open is not None:
        on_open(server.url)
    counts: dict[str, int] = {}
    bar = None
    viewer = False
    wall0 = time.perf_counter()
    try:
        for m in msgs:  # advertise every channel before the first message
            server.channel(m.channel, m.schema or None)
        viewer = server.wait_for_subscriber(wait_s)
        if viewer:  # let the viewer's other subscriptions arrive
            seen = -1
            while seen != server.subscriptions:
                seen = server.subscriptions
                time.sleep(SUBSCRIBE_SETTLE_S)
        bar = _bar(len(msgs) * loops if loops else None, progress, "foxglove", "msg")
        wall0 = time.perf_counter()
        published, passes = _play(
            msgs, rate, loops, lambda m: server.write(m.channel, m.log_time, m.data, m.schema or None), counts, bar
        )
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall0
        port_used = server.port
        errors = server.errors
        server.close()
    span = (msgs[-1].log_time - msgs[0].log_time) / 1e9 if msgs else 0.0
    return {
        "published": published,
        "topics": dict(sorted(counts.items())),
        "channels": sorted({m.channel for m in msgs}),
        "loops": passes,
        "rate": rate,
        "url": server.url,
        "port": port_used,
        "viewer": viewer,
        "errors": errors,
        "window_s": [start_s, end_s],
        "log_span_s": span,
        "wall_s": wall,
        "complete": full.complete,
        "error": full.error,
    }


# --------------------------------------------------------------------------------------------
# --plot
# --------------------------------------------------------------------------------------------


def obstacle_polyline(path: str | Path, meta: Mapping[str, Any] | None = None, vehicle: str | None = None):
    """(M, 2) obstacle boundary: from the recorded obstacle file (metadata ``obstacle``) or else
    from the first ``scene/obstacle`` message; None when the log has neither."""
    import numpy as np

    meta = meta if meta is not None else _recorded_meta(path)
    obstacle = meta.get("obstacle")
    if isinstance(obstacle, Mapping):
        from sim.obstacles import parse_obstacle

        return parse_obstacle(dict(obstacle), source=f"{path}: metadata.run.obstacle").obstacle.polyline(0.05)
    for m in logreader.iter_messages(path, ["scene/obstacle"]):
        if vehicle is not None and m.vehicle != vehicle:
            continue
        for e in m.decode().get("entities", []):
            for line in e.get("lines", []):
                pts = [(p["x"], p["y"]) for p in line.get("points", [])]
                if len(pts) >= 3:
                    return np.array(pts, dtype=float)
    return None


def _recorded_meta(path: str | Path) -> dict[str, Any]:
    rec = logreader.Recovered(str(path))
    for _ in logreader.iter_messages(path, (), rec):
        break
    return run_metadata(rec.metadata)


def plot_log(path: str | Path, out_png: str | Path, *, vehicle: str | None = None) -> dict[str, Any]:
    """Draw the run with companion.telemetry.plot.plot_run: the obstacle, the path (truth when recorded,
    else the odometry pose) coloured by speed, the speed (pose ``v``) and the commanded yaw rate
    (setpoint) against time. One row per recorded pose."""
    import numpy as np

    from companion.telemetry.plot import plot_run

    path = Path(path)
    meta = _recorded_meta(path)
    vehicle = vehicle or meta.get("vehicle")
    rows: dict[int, dict[str, float]] = {}
    truth: dict[int, tuple[float, float]] = {}
    yaw: dict[int, float] = {}
    for m in logreader.iter_messages(path, ["pose", "truth", "setpoint"]):
        if vehicle is not None and m.vehicle != vehicle:
            continue
        d = m.decode()
        t_ns = int(d["t_ns"])
        if m.topic == "pose":
            rows[t_ns] = {"t": float(d["t"]), "x": float(d["x"]), "y": float(d["y"]), "v": float(d["v"])}
        elif m.topic == "truth":
            truth[t_ns] = (float(d["x"]), float(d["y"]))
        else:
            yaw[t_ns] = float(d["yaw_rate"])
    if not rows:
        raise FieldError(str(path), "no pose messages to plot")
    poly = obstacle_polyline(path, meta, vehicle)
    if poly is None:
        raise FieldError(str(path), "no obstacle in the metadata or on scene/obstacle to draw")
    keys = sorted(rows)
    use_truth = bool(truth)
    t = [rows[k]["t"] for k in keys]
    x = [truth[k][0] if use_truth and k in truth else rows[k]["x"] for k in keys]
    y = [truth[k][1] if use_truth and k in truth else rows[k]["y"] for k in keys]
    v = [rows[k]["v"] for k in keys]
    w = [yaw.get(k, math.nan) for k in keys]
    obstacle: Mapping[str, Any] = meta["obstacle"] if isinstance(meta.get("obstacle"), Mapping) else {}
    title = (
        f"{obstacle.get('name', Path(path).stem)} ({meta.get('controller', '?')}, seed {meta.get('seed', '?')}) replay"
    )
    plot_run(out_png, np.asarray(poly), t, x, y, v, w, title=title)
    return {"plot_path": str(out_png), "steps": len(keys), "path_from": "truth" if use_truth else "pose"}
