"""``companion demo``: the built-in SITL and the service as two MAVLink endpoints over UDP loopback.

The SITL (``sim.sitl.SitlVehicle``, lockstep by default, ``--realtime`` paces it at 1x) runs in
one thread, the service (``companion.mavlink.service.CompanionService``, the same loop as
``companion run``, with ``--engage``) in another; they talk only through real UDP sockets on
127.0.0.1. The demo engages, follows the boundary for ``--laps`` of the scenario, then stops the
service (one last zero setpoint) and prints the summary (``--json``: companion/DESIGN.md §8 fields plus
latency), writes the MCAP log and a PNG plot into ``logs/``. Ground truth (clearance, collisions,
laps) comes from the SITL's world, never from the service's own report.

``--vehicles N`` runs N SITL instances (instance i: sysid 1 + i, its own port, the obstacle
shifted 30 m * i east) each with its own service thread and vehicle name v1..vN, all publishing on
one Zenoh network.

Latency (``latency_ms_p50/p99``) is measured at the SITL's socket by :class:`WireTap`: from a
DISTANCE_SENSOR datagram leaving the SITL to the SET_POSITION_TARGET_LOCAL_NED stamped with its
time_boot_ms arriving back (so it includes both UDP hops, the service's parsing and pairing and
the control update). ``service_latency_ms_*`` is the service's own arrival-to-send time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.commands.run import jsonable_deep
from companion.commands.simulate import (
    add_scenario_arguments,
    controller_kwargs,
    format_summary,
    load_params,
    load_spec,
)
from sim.wiretap import WireTap

VEHICLE_SPACING_M = 30.0  # east shift of the obstacle per extra vehicle
# lockstep: wall s the SITL waits for the service's answer (and the service for the vehicle's heartbeat
# and readings) before it concludes that the other side is gone; a guard, not a budget
LOCKSTEP_GUARD_S = 30.0


def shifted_spec(spec: Any, dx: float) -> Any:
    """The same obstacle file moved ``dx`` m east (start pose included)."""
    from sim.obstacles import parse_obstacle

    if dx == 0:
        return spec
    d = spec.to_dict()
    shape = d["shape"]
    if shape["type"] == "circle":
        shape["center"] = [shape["center"][0] + dx, shape["center"][1]]
    else:
        key = "vertices" if shape["type"] == "polygon" else "points"
        shape[key] = [[p[0] + dx, p[1]] for p in shape[key]]
    if "start" in d:
        d["start"]["x"] += dx
    return parse_obstacle(d)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from companion.commands.run import add_service_arguments

    add_scenario_arguments(p)
    p.add_argument("--laps", type=float, default=1.0, help="laps to complete (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON summary object")
    p.add_argument("--realtime", action="store_true", help="pace the SITL at 1x real time (default: lockstep)")
    p.add_argument(
        "--max-time", type=float, help="simulated time limit in s (default: 120 + laps * perimeter / 0.1 m/s)"
    )
    p.add_argument("--plot", metavar="FILE.png", help="plot file (default logs/<log name>.png)")
    p.add_argument(
        "--fence",
        metavar="FILE",
        default=None,
        help="load this geofence into the SITL (QGC WPL 110 fence items, as MAVProxy's fence save writes); "
        "the service reads it and the planner holds to it",
    )
    p.add_argument(
        "--vehicles", type=int, default=1, help="number of vehicles, each with its SITL and service (default 1)"
    )
    p.add_argument(
        "--faults",
        metavar="SPEC",
        default=None,
        help="inject faults into the SITL (same SPEC as companion sim --faults; keys: sim.faults)",
    )
    add_service_arguments(p)


@dataclass
class VehicleRun:
    """One vehicle of the demo: its SITL, tap, service and what was recorded."""

    name: str
    spec: Any
    params: Any
    sitl: Any
    tap: WireTap
    service: Any
    controller: Any
    log: Any
    transport: Any
    target_m: float
    max_time: float
    records: list = field(default_factory=list)
    thread: threading.Thread | None = None
    error: BaseException | None = None
    wall_s: float = 0.0
    done_reason: str = ""
    sitl_url: str = ""
    altitudes: list = field(default_factory=list)  # copters: true altitude (m) at every control step
    log_close_s: float = 0.0  # the run's end -> every record written and the log closed


def _open_sitl(spec, args, instance: int, lockstep: bool, signing_key: bytes | None = None, vehicle=None):
    """The built-in SITL of vehicle ``instance``, flying ``vehicle`` (the planner's VehicleParams:
    one model for both) with the --wind of a copter model."""
    from companion.commands.simulate import wind_of
    from sim.sensor import SensorParams
    from sim.sitl import BASE_PORT, PORT_STRIDE, SitlVehicle

    # lockstep waits for the setpoint answering each reading as long as the service keeps answering
    # (up to LOCKSTEP_GUARD_S), so a slow update (a busy machine) delays the run instead of letting
    # the vehicle step on an old command. With injected faults a lost frame is expected and leaves
    # a reading unanswered: the SITL then waits 1 s, as before (such a run is reproducible only on a
    # machine fast enough to answer within it).
    faults = getattr(args, "faults", None) or None
    kw = dict(
        spec=spec,
        seed=args.seed + instance,
        instance=instance,
        lockstep=lockstep,
        speedup=1.0,
        lockstep_timeout_s=1.0,
        lockstep_guard_s=None if faults else LOCKSTEP_GUARD_S,
        sensor=SensorParams(noise_bound=args.noise),
        signing_key=signing_key,
        faults=faults,
        autopilot=getattr(args, "autopilot", None) or "ardupilot",
        vehicle_type=getattr(args, "vehicle", None) or "rover",
        sensor_form=getattr(args, "sensor", "distance"),
        wind=wind_of(args),
    )
    if vehicle is not None:
        kw["vehicle"] = vehicle
    try:
        return SitlVehicle(listen=f"udpin:127.0.0.1:{BASE_PORT + PORT_STRIDE * instance}", **kw)
    except OSError:  # the usual port is taken (another SITL): any free one will do
        return SitlVehicle(listen="udpin:127.0.0.1:0", **kw)


def build_vehicle(args, params, base_spec, i: int, *, console=None) -> VehicleRun:
    """SITL instance ``i`` (not started) + tapped transport + service, ready to run."""
    from companion.commands.closed_loop import (
        StepRecord,
        bearing_check,
        concave_neighbourhood,
        make_controller,
        straight_sides,
    )
    from companion.commands.run import open_session_log, service_config
    from companion.mavlink.service import LOCKSTEP_PAIR_WAIT_S, CompanionService, ServiceConfig
    from companion.mavlink.transport import Transport

    spec = shifted_spec(base_spec, VEHICLE_SPACING_M * i)
    if params.direction != spec.direction:
        params = replace(params, direction=spec.direction)
    name = f"v{i + 1}"
    # lockstep: the SITL sends a reading and its pose in one flush, so waiting for the pose of the
    # reading's own time_boot_ms costs nothing and keeps a busy machine from pairing a reading with
    # the previous pose (which would make the run depend on scheduling); the link and sensor
    # timeouts count on the vehicle's clock (ServiceConfig.lockstep)
    lockstep = not args.realtime
    pair_wait = LOCKSTEP_PAIR_WAIT_S if lockstep else ServiceConfig.pair_wait_s
    clock_kw: dict[str, Any] = dict(
        status_s=math.inf, pair_wait_s=pair_wait, lockstep=lockstep, lockstep_guard_s=LOCKSTEP_GUARD_S
    )
    cfg = replace(service_config(args, target_system=1 + i, vehicle=name, engage=True), **clock_kw)
    sitl = _open_sitl(
        spec, args, i, lockstep=not args.realtime, signing_key=cfg.link.signing_key, vehicle=params.vehicle
    )
    if sitl.sysid != cfg.link.target_system:
        cfg = replace(service_config(args, target_system=sitl.sysid, vehicle=name, engage=True), **clock_kw)
    # --vehicle / --autopilot choose the SITL's identity; the service finds it from the HEARTBEAT
    cfg = replace(cfg, link=replace(cfg.link, autopilot=None, vehicle_type=None))
    if cfg.link.sensor_form != "distance" and getattr(args, "sector_side_margin", None) is None:
        # the demo knows its sensor's noise bound: side hysteresis of 2 b + 1 cm (companion.mavlink.sectors)
        cfg = replace(cfg, link=replace(cfg.link, sector_side_margin_m=2.0 * args.noise + 0.01))
    if getattr(args, "fence", None):
        from companion.commands.sim import _plans

        for kind, items in _plans(argparse.Namespace(mission=None, fence=args.fence)):
            sitl.link.missions.set_plan(kind, items)
    tap = WireTap(sitl.transport, period_s=sitl.period_s)
    sitl.transport = tap
    controller = make_controller(args.controller, params, args.seed + i, **controller_kwargs(args))
    if args.controller == "pf":
        from companion.core.controller import warm_up

        warm_up(params)
    transport = Transport(sitl.url, source_system=cfg.link.sysid, source_component=cfg.link.compid)
    log = open_session_log(
        args,
        kind="demo",
        params=params,
        spec=spec,
        seed=args.seed + i,
        vehicle=name,
        controller=args.controller,
        lockstep=not args.realtime,
        extra_meta={"sitl": sitl.url, "realtime": bool(args.realtime)},
    )
    perimeter = spec.obstacle.perimeter
    max_time = args.max_time if args.max_time is not None else 120.0 + args.laps * perimeter / 0.1
    vr = VehicleRun(name, spec, params, sitl, tap, None, controller, log, transport, args.laps * perimeter, max_time)
    vr.sitl_url = sitl.url
    concave_at = concave_neighbourhood(spec.obstacle)
    side_at = straight_sides(spec.obstacle)
    obstacle = spec.obstacle

    def on_step(meas, pose, res, state, truth):
        if truth is None:
            return
        true_alpha, err, spread = bearing_check(res.estimate, truth, truth.x, truth.y, truth.theta)
        vr.records.append(
            StepRecord(
                t=truth.t,
                x=truth.x,
                y=truth.y,
                theta=truth.theta,
                v=truth.v,
                yaw_rate=res.setpoint.yaw_rate,
                d_meas=meas.d,
                side=meas.side,
                valid=meas.valid,
                true_distance=truth.distance,
                true_alpha=true_alpha,
                progress_m=truth.progress_m,
                curvature=obstacle.curvature_at(truth.arc),
                near_concave=concave_at(truth.arc),
                v_cmd=res.setpoint.v,
                yaw_rate_cmd=res.setpoint.yaw_rate,
                status=res.status,
                update_ms=res.timings_ms.get("update", math.nan),
                alpha_err=err,
                in_spread=spread,
                straight_side=side_at(truth.arc),
            )
        )
        vr.altitudes.append(float(getattr(truth, "altitude", 0.0)))
        if truth.progress_m >= vr.target_m:
            vr.done_reason = "laps"
            vr.service.request_stop()
        elif truth.t >= vr.max_time:
            vr.done_reason = "max time"
            vr.service.request_stop()

    vr.service = CompanionService(
        cfg, controller, transport, log=log, truth=sitl.truth, on_step=on_step, console=console
    )
    return vr


def _run_vehicle(vr: VehicleRun) -> None:
    t0 = time.perf_counter()
    try:
        vr.service.run()
    except BaseException as exc:  # surfaced by the main thread
        vr.error = exc
    finally:
        vr.wall_s = time.perf_counter() - t0


def vehicle_summary(vr: VehicleRun, args) -> dict[str, Any]:
    from companion.commands.closed_loop import summarize

    truth = vr.sitl.truth()
    s = summarize(vr.records, truth, vr.spec.obstacle.perimeter, vr.wall_s, vr.controller, vr.params, args.laps)
    svc = vr.service.summary()
    hub = getattr(vr.log, "hub", None)  # the telemetry worker (None without a log)
    s.update(
        {
            "vehicle": vr.name,
            "scenario": vr.spec.name,
            "seed": args.seed,
            "controller": args.controller,
            "noise_m": args.noise,
            "sysid": vr.sitl.sysid,
            "sitl": vr.sitl_url,
            "clock": "realtime" if args.realtime else "lockstep",
            "latency_ms_p50": vr.tap.latencies_ms.percentile(50),
            "latency_ms_p99": vr.tap.latencies_ms.percentile(99),
            "latency_samples": vr.tap.latencies_ms.count,
            "service_latency_ms_p50": svc["service_latency_ms_p50"],
            "service_latency_ms_p99": svc["service_latency_ms_p99"],
            "gc": svc["gc"],  # the service's idle-time collections, and any during a control step
            "setpoints_accepted": vr.sitl.counters.get("setpoints_accepted"),
            "lockstep_timeouts": vr.sitl.counters.get("lockstep_timeouts"),
            "lockstep_guard_fired": vr.sitl.counters.get("lockstep_guard_fired"),
            "link_lost": svc["link_lost"],
            "log_dropped": svc["log_dropped"],  # telemetry items not in the recording (0 in lockstep)
            "controller_resets": svc["controller_resets"],
            "final_state": svc["state"],
            "stop_reason": vr.done_reason,
            "startup_s": svc.get("startup_s"),  # process start -> first setpoint computed
            "profile": svc.get("profile"),
            "sensor": vr.service.config.link.sensor_form,
            "sector_sides_guessed": vr.service.link.counters.side_guessed,
            "incomplete_sector_sets": vr.service.link.counters.incomplete_sector_sets,
            "sim_speedup": truth.t / vr.wall_s if vr.wall_s > 0 else math.nan,
            "log_path": str(vr.log.path) if vr.log is not None and vr.log.path else None,
            "zenoh_endpoint": getattr(_publisher(vr), "endpoint", None),
            "zenoh_published": int(getattr(_publisher(vr), "published", 0)),
            "zenoh_drops": int(getattr(_publisher(vr), "drops", 0)),
            # lockstep: the longest the SITL waited for an answer, and the waits of the loop for its
            # telemetry child (a full queue): what held a run that took longer than its updates
            "lockstep_wait_s_max": vr.sitl.counters.get("lockstep_wait_s_max"),
            "telemetry_waits": int(getattr(hub, "waits", 0)),
            "telemetry_wait_s_max": float(getattr(hub, "wait_s_max", 0.0)),
        }
    )
    fox = getattr(hub, "foxglove", None)  # the telemetry child's forwarder counts
    if fox is not None and getattr(fox, "enabled", False):
        s.update(
            {
                "foxglove_forwarded": int(fox.forwarded),
                "foxglove_drops": int(fox.drops),
                "foxglove_errors": int(fox.errors),
            }
        )
    if vr.sitl.link.profile.multicopter:
        # the copter's altitude over the lap: every control step (commanding), from the SITL's truth
        alt = np.asarray(vr.altitudes, dtype=float)
        target = float(vr.service.config.altitude_m)
        s.update(
            {
                "altitude_target_m": target,
                "altitude_min_m": float(alt.min()) if alt.size else math.nan,
                "altitude_max_m": float(alt.max()) if alt.size else math.nan,
                "altitude_max_error_m": float(np.abs(alt - target).max()) if alt.size else math.nan,
                "altitude_samples": int(alt.size),
            }
        )
    return s


def _publisher(vr: VehicleRun) -> Any:
    pub = getattr(vr.log, "publisher", None)
    return pub if getattr(pub, "enabled", False) else None


def _plot(vr: VehicleRun, s: dict, path: str) -> str:
    from companion.telemetry.plot import plot_run

    r = vr.records
    plot_run(
        path,
        vr.spec.obstacle.polyline(0.05),
        [q.t for q in r],
        [q.x for q in r],
        [q.y for q in r],
        [q.v for q in r],
        [q.yaw_rate for q in r],
        title=f"demo {vr.spec.name} {vr.name} ({s['controller']}, seed {s['seed']}, {s['clock']})",
        d0=vr.params.vehicle.d0,
        fence=vr.service.fence_zones.outlines() if vr.service.fence_zones is not None else None,
    )
    return path


def _plot_path(args, vr: VehicleRun, s: dict, n: int) -> str:
    if args.plot:
        if n == 1:
            return args.plot
        p = Path(args.plot)
        return str(p.with_name(f"{p.stem}_{vr.name}{p.suffix or '.png'}"))
    if s.get("log_path"):
        return str(Path(s["log_path"]).with_suffix(".png"))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return str(Path(args.log_dir) / f"demo_{vr.spec.name}_{vr.name}_{stamp}.png")


def _check(args) -> None:
    from companion.core.config import ConfigError

    if not 1 <= args.vehicles <= 20:
        raise ConfigError("--vehicles", f"must be in 1..20, got {args.vehicles}")
    if not (math.isfinite(args.laps) and args.laps > 0):
        raise ConfigError("--laps", f"must be > 0, got {args.laps}")
    if args.noise < 0:
        raise ConfigError("--noise", "must be >= 0")


def run(args) -> int:
    from companion.commands.run import _check as check_service
    from companion.mavlink.service import bound_omp_spinning, freeze_start_up_objects

    _check(args)
    check_service(args)
    bound_omp_spinning()  # before the first kernel runs (warm_up in build_vehicle)
    params = load_params(args)
    if getattr(args, "sensor", "distance") != "distance":
        from companion.core.config import ConfigError
        from companion.mavlink.sectors import effective_delta_d_meas

        need = effective_delta_d_meas(args.noise)
        if params.estimator.delta_d_meas < need:
            raise ConfigError(
                "estimator.delta_d_meas",
                f"must be >= {need:g} m for --sensor {args.sensor} "
                f"(noise bound {args.noise:g} m + 0.005 m cm rounding: companion.mavlink.sectors)",
            )
    base = load_spec(args)
    tty = sys.stderr.isatty() and not args.json
    bar = None
    if tty:
        from tqdm import tqdm

        bar = tqdm(total=round(args.laps * 100), unit="%lap", desc=f"demo {base.name}", leave=False)
    say: Callable[[str], None] | None = None
    if not args.json:

        def _say(line: str) -> None:
            (bar.write if bar is not None else (lambda s: print(s, file=sys.stderr, flush=True)))(line)

        say = _say

    from companion.telemetry.foxglove import start_relay

    relay = start_relay(args, say)  # one server for every vehicle (before their telemetry opens)
    try:
        runs = [build_vehicle(args, params, base, i, console=say) for i in range(args.vehicles)]
    except BaseException:
        if relay is not None:
            relay.close()
        raise
    if say:
        for vr in runs:
            say(
                f"{vr.name}: SITL {vr.sitl.describe().split(': ', 1)[-1]}; service connects {vr.sitl.url}"
                + (f"; log {vr.log.path}" if vr.log is not None and vr.log.path else "")
            )
    freeze_start_up_objects()  # set-up done: full collections during the run stay short
    wall0 = time.perf_counter()
    interrupted = False
    try:
        threads = []
        for vr in runs:
            vr.sitl.start()
            vr.thread = threading.Thread(target=_run_vehicle, args=(vr,), name=f"service-{vr.name}", daemon=True)
            vr.thread.start()
            threads.append(vr.thread)
        while any(t.is_alive() for t in threads):
            time.sleep(0.1)
            for vr in runs:
                if vr.sitl.error is not None:
                    vr.service.request_stop()
            if bar is not None:
                laps = min(vr.sitl.truth().laps for vr in runs)
                bar.n = max(0, min(int(laps * 100), bar.total))
                bar.set_postfix_str(f"sim {runs[0].sitl.time_s:.0f} s", refresh=False)
                bar.refresh()
    except KeyboardInterrupt:
        interrupted = True
        for vr in runs:
            vr.service.request_stop()
            vr.done_reason = "interrupted"
        for vr in runs:
            if vr.thread is not None:
                vr.thread.join(5.0)
    finally:
        if bar is not None:
            bar.close()
        for vr in runs:
            vr.service.request_stop()
            if vr.thread is not None:
                vr.thread.join(10.0)
            vr.sitl.stop()
            vr.transport.close()
            if vr.log is not None:
                t_close = time.perf_counter()
                vr.log.close()
                vr.log_close_s = time.perf_counter() - t_close
        if relay is not None:
            relay.close()
    wall = time.perf_counter() - wall0
    for vr in runs:
        if vr.error is not None:
            raise vr.error
        if vr.sitl.error is not None:
            raise vr.sitl.error
    summaries = []
    for vr in runs:
        s = vehicle_summary(vr, args)
        s["wall_time_s"] = vr.wall_s
        s["log_close_s"] = vr.log_close_s
        try:
            t_plot = time.perf_counter()
            s["plot_path"] = _plot(vr, s, _plot_path(args, vr, s, len(runs)))
            s["plot_s"] = time.perf_counter() - t_plot
        except Exception as exc:  # a plot must not lose the run's summary
            print(f"companion demo: plot failed: {exc}", file=sys.stderr)
        summaries.append(s)
    out = summaries[0] if len(summaries) == 1 else _fleet_summary(summaries, wall)
    if relay is not None:  # the server process's counts: messages sent, its CPU time
        out["foxglove_server"] = relay.stats | {"url": relay.url}
    if args.json:
        print(json.dumps(jsonable_deep(out)))
    else:
        for s in summaries:
            print(f"{s['vehicle']}: " + format_summary(s))
            print(
                f"  latency DISTANCE_SENSOR -> setpoint at the SITL {s['latency_ms_p50']:.1f} ms p50, "
                f"{s['latency_ms_p99']:.1f} ms p99 ({s['latency_samples']} samples); in the service "
                f"{s['service_latency_ms_p50']:.1f} / {s['service_latency_ms_p99']:.1f} ms"
            )
            print(
                f"  {s['clock']}: sim {s['sim_time_s']:.1f} s in {s['wall_time_s']:.1f} s wall; "
                f"stopped on {s['stop_reason'] or 'request'}"
            )
    return 130 if interrupted else 0


def _fleet_summary(summaries: list[dict], wall: float) -> dict[str, Any]:
    """One JSON object for N vehicles: the worst case of each safety figure on top, then each."""
    return {
        "vehicles": summaries,
        "n_vehicles": len(summaries),
        "laps": min(s["laps"] for s in summaries),
        "progress_m": min(s["progress_m"] for s in summaries),
        "perimeter_m": summaries[0]["perimeter_m"],
        "min_clearance_m": min(s["min_clearance_m"] for s in summaries),
        "collisions": sum(s["collisions"] for s in summaries),
        "sim_time_s": max(s["sim_time_s"] for s in summaries),
        "wall_time_s": wall,
        "updates": sum(s["updates"] for s in summaries),
        "update_ms_p50": float(np.nanmedian([s["update_ms_p50"] for s in summaries])),
        "update_ms_p99": float(np.nanmax([s["update_ms_p99"] for s in summaries])),
        "mean_speed_mps": float(np.mean([s["mean_speed_mps"] for s in summaries])),
        "depletions": sum(s["depletions"] for s in summaries),
        "latency_ms_p50": float(np.nanmedian([s["latency_ms_p50"] for s in summaries])),
        "latency_ms_p99": float(np.nanmax([s["latency_ms_p99"] for s in summaries])),
        "log_path": [s["log_path"] for s in summaries],
    }
