"""``companion run``: the service against any MAVLink vehicle (``--connect URL``), and the
command-line pieces ``demo`` shares with it (the link, profile and sensor options, the service
configuration from them, the session log).

The service itself is :class:`companion.mavlink.service.CompanionService`; this module parses the
command line, builds the controller (:func:`companion.commands.closed_loop.make_controller`), opens
the transport, the telemetry and the Foxglove relay, runs the service until it stops and prints
its summary.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time

import numpy as np

from companion.mavlink import profiles
from companion.mavlink.link import LinkConfig
from companion.mavlink.service import (
    LOCKSTEP_PAIR_WAIT_S,
    CompanionService,
    ServiceConfig,
    bound_omp_spinning,
    freeze_start_up_objects,
)
from companion.mavlink.transport import Transport
from protocols import mavlink_contract as mc


def add_profile_arguments(p: argparse.ArgumentParser) -> None:
    """Vehicle profile options (``companion.mavlink.profiles``), shared by ``run``, ``demo`` and ``sim``."""
    p.add_argument(
        "--vehicle",
        choices=profiles.VEHICLES,
        default=None,
        help="vehicle type: rover or copter (default: from the vehicle's HEARTBEAT; sim/demo: rover)",
    )
    p.add_argument(
        "--autopilot",
        choices=profiles.AUTOPILOTS,
        default=None,
        help="autopilot: ardupilot or px4 (default: from the vehicle's HEARTBEAT; sim/demo: ardupilot)",
    )
    p.add_argument(
        "--altitude",
        type=float,
        default=3.0,
        metavar="M",
        help="copters: take-off and hold altitude above home in m (default 3)",
    )
    p.add_argument(
        "--sensor",
        choices=("distance", "proximity", "obstacle-distance"),
        default="distance",
        help="sensor form: distance (one DISTANCE_SENSOR, side in its orientation; default), proximity "
        "(ArduPilot's 8 DISTANCE_SENSOR sectors) or obstacle-distance (OBSTACLE_DISTANCE, 72 sectors)",
    )
    p.add_argument(
        "--sector-side-margin",
        type=float,
        default=None,
        metavar="M",
        help="sector forms: keep the last side while a sector on it reads within M m of the minimum "
        "(side hysteresis; set 2 x the sensor's noise bound + 0.01; default 0.21 on run, "
        "2 x --noise + 0.01 on demo)",
    )


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``run`` and ``demo`` (identity, timeouts, logging)."""
    add_profile_arguments(p)
    p.add_argument("--land-on-exit", action="store_true", help="copters: land when the service stops")
    p.add_argument(
        "--no-latency-margin",
        dest="latency_margin",
        action="store_false",
        help="do not shrink the planner's safe disks by the measured reading-to-setpoint delay (default: "
        "by what its running p99 lets the vehicle move; never in lockstep)",
    )
    p.add_argument("--sysid", type=int, default=None, help="our MAVLink system id (default: the target system's)")
    p.add_argument("--compid", type=int, default=mc.COMPANION_COMPONENT_ID, help="our component id (default 191)")
    p.add_argument(
        "--target-component", type=int, default=mc.AUTOPILOT_COMPONENT_ID, help="autopilot component (default 1)"
    )
    p.add_argument(
        "--sensor-component",
        type=int,
        action="append",
        default=None,
        metavar="ID",
        help="also accept DISTANCE_SENSOR from this component of the target system (repeatable; default 158)",
    )
    p.add_argument("--rate-hz", type=float, default=10.0, help="sensor/pose stream rate to request (default 10)")
    p.add_argument(
        "--sensor-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="sensor_stale after S s without a fresh reading (default 0.5)",
    )
    p.add_argument(
        "--link-timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="link_lost after S s without a heartbeat (default 3)",
    )
    p.add_argument("--log-dir", default="logs", help="where the MCAP log goes (default logs/)")
    p.add_argument("--no-log", action="store_true", help="do not record an MCAP log")
    p.add_argument("--no-zenoh", action="store_true", help="do not publish telemetry on Zenoh")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration (replaces the defaults)")
    from companion.telemetry.foxglove import add_argument as add_foxglove_argument

    add_foxglove_argument(p)
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        default=None,
        help="MAVLink 2 signing: file with the secret (64 hex chars) or a passphrase (SHA-256); "
        "sign everything sent, refuse unsigned input (companion.mavlink.signing)",
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        default="udpout:127.0.0.1:14550",
        metavar="URL",
        help="vehicle connection (pymavlink form: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, "
        "/dev/ttyUSB0,57600; default udpout:127.0.0.1:14550, the built-in SITL)",
    )
    p.add_argument("--engage", action="store_true", help="request GUIDED and arming (otherwise wait for the pilot)")
    p.add_argument("--target-system", type=int, default=mc.DEFAULT_SYSTEM_ID, help="vehicle system id (default 1)")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML file: the parameters (sections vehicle, estimator, planner) and the service's options "
        "(section service: connect, laps, on_complete, ...; the command line wins)",
    )
    p.add_argument("--particles", type=int, help="number of particles (default: Fig. 5's 5000)")
    p.add_argument("--paper-literal", action="store_true", help="switch every departure from the paper off")
    from companion.commands.simulate import add_model_arguments

    add_model_arguments(p)  # the planner's vehicle model: a preset fitted on ArduPilot's SITL
    p.add_argument("--seed", type=int, default=0, help="seed of the filter (default 0)")
    p.add_argument(
        "--controller", default="pf", choices=["pf", "sliding-mode", "pid-wall"], help="controller (default pf)"
    )
    p.add_argument(
        "--speed", type=float, help="constant speed of a baseline controller in m/s (default: its tuned speed)"
    )
    p.add_argument(
        "--direction",
        choices=["ccw", "cw"],
        default=None,
        help="travel direction around the obstacle (default: config)",
    )
    p.add_argument("--name", default="v1", help="vehicle name in telemetry and logs (default v1)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop the service after S s wall time")
    add_operation_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no status lines")
    p.add_argument(
        "--json", action="store_true", help="no status lines; at the end print the summary as one JSON object"
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="the vehicle is a lockstep simulator (companion sim --lockstep): link and sensor timeouts "
        "count on its clock, so the run does not depend on this machine's speed",
    )
    add_scheduling_arguments(p)
    add_service_arguments(p)


def add_operation_arguments(p: argparse.ArgumentParser) -> None:
    """The operation inside a flight (companion.mavlink.follow, companion.mavlink.mission): how long to
    follow, what then, the fence, the ground station's messages."""
    from companion.mavlink.follow import ON_COMPLETE

    p.add_argument(
        "--laps",
        dest="follow_laps",
        type=float,
        default=None,
        metavar="N",
        help="follow the boundary for N laps per engagement (counted from the heading's turns), then --on-complete",
    )
    p.add_argument(
        "--follow-duration",
        type=float,
        default=None,
        metavar="S",
        help="follow the boundary for S s of the vehicle's clock per engagement, then --on-complete "
        "(with --laps: whichever comes first)",
    )
    p.add_argument(
        "--on-complete",
        choices=ON_COMPLETE,
        default="continue",
        help="after --laps / --follow-duration or a stop at the fence: hold (stop and hold in place), rtl, "
        "land (copters; a rover holds), or continue (default: the mission goes on at the item after the "
        "hand-over; outside a mission: keep following)",
    )
    p.add_argument(
        "--handover-at-loiter",
        action="store_true",
        help="take control when the mission reaches a NAV_LOITER_UNLIM item (PX4: OFFBOARD inside a mission; "
        "the service asks for the control mode) and hand back per --on-complete",
    )
    p.add_argument(
        "--handover-only",
        action="store_true",
        help="command only when a mission hands over (NAV_GUIDED_ENABLE, or --handover-at-loiter), never in "
        "a GUIDED / OFFBOARD the pilot chose (e.g. a copter taking off in GUIDED before its mission)",
    )
    p.add_argument(
        "--no-mission",
        dest="mission",
        action="store_false",
        help="ignore missions (AUTO's NAV_GUIDED_ENABLE hand-overs): command in GUIDED / OFFBOARD only",
    )
    p.add_argument(
        "--no-fence",
        dest="fence",
        action="store_false",
        help="do not read the vehicle's fence (the planner then holds to none)",
    )
    p.add_argument(
        "--fence-margin",
        type=float,
        default=1.0,
        metavar="M",
        help="every planned backup stays M m inside the fence (default 1)",
    )
    p.add_argument(
        "--fence-check",
        type=float,
        default=5.0,
        metavar="S",
        help="read the fence again every S s where MISSION_CURRENT carries no fence_id (ArduPilot; default 5)",
    )
    p.add_argument(
        "--no-statustext",
        dest="statustext",
        action="store_false",
        help="do not send STATUSTEXT to the ground station",
    )
    from companion.mavlink.params import FACTS

    p.add_argument(
        "--no-read-params",
        dest="read_params",
        action="store_false",
        help="do not read the vehicle's limits from its parameters (by default they are read, reported and "
        "checked against the planner's)",
    )
    p.add_argument(
        "--vehicle-limit",
        action="append",
        default=[],
        metavar="FACT=VALUE",
        help="give one of the vehicle's limits instead of reading it (SI units; wins over the autopilot's): "
        + ", ".join(f for f, _ in FACTS),
    )
    p.add_argument(
        "--no-following-check",
        dest="following_check",
        action="store_false",
        help="do not hand back a vehicle that moves or turns much faster than commanded",
    )


def vehicle_limits(items: list[str]) -> dict[str, float | bool]:
    """``--vehicle-limit FACT=VALUE`` items as a dict (a clear error for a bad one)."""
    from companion.mavlink.params import FACTS
    from protocols.errors import FieldError

    known = {f for f, _ in FACTS}
    out: dict[str, float | bool] = {}
    for item in items or []:
        key, sep, val = str(item).partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise FieldError("vehicle-limit", f"expected FACT=VALUE with FACT one of {sorted(known)}, got {item!r}")
        if key == "skid_steer":
            if val.strip().lower() not in ("true", "false", "1", "0"):
                raise FieldError("vehicle-limit", f"skid_steer must be true or false, got {val!r}")
            out[key] = val.strip().lower() in ("true", "1")
            continue
        try:
            num = float(val)
        except ValueError:
            num = math.nan
        if not (math.isfinite(num) and num >= 0):
            raise FieldError("vehicle-limit", f"{key} must be a number >= 0, got {val!r}")
        out[key] = num
    return out


def add_scheduling_arguments(p: argparse.ArgumentParser) -> None:
    """Real-time scheduling and core affinity of the service loop (companion.mavlink.realtime)."""
    from companion.mavlink.realtime import DEFAULT_PRIORITY, MAX_PRIORITY

    p.add_argument(
        "--no-realtime",
        dest="realtime",
        action="store_false",
        help="do not ask for real-time scheduling (default: the loop thread and numba's workers ask for "
        f"SCHED_FIFO priority {DEFAULT_PRIORITY}, falling back to the normal policy when not permitted; one "
        "line says what it got)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=DEFAULT_PRIORITY,
        metavar="N",
        help=f"SCHED_FIFO priority, 1..{MAX_PRIORITY} (default {DEFAULT_PRIORITY}: above every normal task, "
        "below the kernel's interrupt threads)",
    )
    p.add_argument(
        "--cpu-affinity",
        default=None,
        metavar="LIST",
        help="run the whole process on these cores, e.g. 0 or 0,2 or 0-1 (threads and child processes "
        "inherit it; numba's thread count follows it unless NUMBA_NUM_THREADS is set)",
    )


def _check(args) -> None:
    from protocols.errors import FieldError

    ssm = getattr(args, "sector_side_margin", None)
    if ssm is not None and not (math.isfinite(ssm) and 0 <= ssm <= 5):
        raise FieldError("sector-side-margin", f"must be a number of metres in [0, 5], got {ssm}")
    alt = getattr(args, "altitude", 3.0)
    if not (isinstance(alt, (int, float)) and math.isfinite(alt) and 0.5 <= alt <= 100.0):
        raise FieldError("altitude", f"must be a number of metres in [0.5, 100], got {alt}")
    for name in ("rate_hz", "sensor_timeout", "link_timeout"):
        v = getattr(args, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise FieldError(name.replace("_", "-"), f"must be a number > 0, got {v}")
    for name, opt in (("follow_laps", "laps"), ("follow_duration", "follow-duration"), ("fence_check", "fence-check")):
        v = getattr(args, name, None)
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise FieldError(opt, f"must be a number > 0, got {v}")
    vehicle_limits(getattr(args, "vehicle_limit", []))
    fm = getattr(args, "fence_margin", 1.0)
    if not (isinstance(fm, (int, float)) and math.isfinite(fm) and 0 <= fm <= 100):
        raise FieldError("fence-margin", f"must be a number of metres in [0, 100], got {fm}")
    for name in ("sysid", "compid", "target_system", "target_component"):
        v = getattr(args, name, None)
        if v is not None and not 1 <= v <= 255:
            raise FieldError(name.replace("_", "-"), f"must be in 1..255, got {v}")


def service_config(args, *, target_system: int, vehicle: str, engage: bool) -> ServiceConfig:
    sensors = tuple(args.sensor_component) if args.sensor_component else (mc.VIRTUAL_RANGEFINDER_COMPONENT_ID,)
    key = None
    if getattr(args, "signing_key", None):
        from companion.mavlink.signing import load_key

        key = load_key(args.signing_key)  # FieldError -> exit 2
    link = LinkConfig(
        sysid=args.sysid if args.sysid is not None else target_system,
        compid=args.compid,
        target_system=target_system,
        target_component=args.target_component,
        sensor_components=sensors,
        signing_key=key,
        autopilot=getattr(args, "autopilot", None),
        vehicle_type=getattr(args, "vehicle", None),
        sensor_form=getattr(args, "sensor", "distance"),
        sector_side_margin_m=(
            0.21 if getattr(args, "sector_side_margin", None) is None else float(args.sector_side_margin)
        ),
    )
    return ServiceConfig(
        link=link,
        engage=engage,
        rate_hz=args.rate_hz,
        sensor_timeout_s=args.sensor_timeout,
        link_timeout_s=args.link_timeout,
        vehicle=vehicle,
        altitude_m=getattr(args, "altitude", 3.0),
        land_on_exit=bool(getattr(args, "land_on_exit", False)),
        laps=getattr(args, "follow_laps", None),
        follow_duration_s=getattr(args, "follow_duration", None),
        on_complete=getattr(args, "on_complete", "continue"),
        mission=bool(getattr(args, "mission", True)),
        handover_at_loiter=bool(getattr(args, "handover_at_loiter", False)),
        handover_only=bool(getattr(args, "handover_only", False)),
        fence=bool(getattr(args, "fence", True)),
        fence_margin_m=float(getattr(args, "fence_margin", 1.0)),
        fence_check_s=float(getattr(args, "fence_check", 5.0)),
        statustext=bool(getattr(args, "statustext", True)),
        latency_margin=bool(getattr(args, "latency_margin", True)),
        read_params=bool(getattr(args, "read_params", True)),
        vehicle_limits=vehicle_limits(getattr(args, "vehicle_limit", [])),
        following_check=bool(getattr(args, "following_check", True)),
    )


def open_session_log(
    args,
    *,
    kind: str,
    params,
    spec=None,
    seed: int,
    vehicle: str,
    controller: str,
    lockstep: bool,
    extra_meta: dict | None = None,
):
    """The SessionLog for ``run``/``demo`` per --log-dir/--no-log/--no-zenoh; a failure to log
    never stops the service (it says so and goes on without)."""
    from companion.telemetry.session_log import SessionLog

    relay = getattr(args, "foxglove_relay", None)  # companion.telemetry.foxglove.start_relay
    try:
        return SessionLog.open(
            None if args.no_log else args.log_dir,
            kind=kind,
            params=params,
            spec=spec,
            seed=seed,
            vehicle=vehicle,
            controller=controller,
            zenoh=not args.no_zenoh,
            zenoh_config=args.zenoh_config,
            lockstep=lockstep,
            extra_meta=extra_meta or {},
            foxglove=relay.sink_config() if relay is not None else None,
        )
    except Exception as exc:  # e.g. Zenoh unavailable
        print(
            f"companion {kind}: telemetry/log unavailable ({type(exc).__name__}: {exc}); continuing without",
            file=sys.stderr,
        )
        return None


def run(args) -> int:
    from dataclasses import replace

    from companion.commands.closed_loop import make_controller
    from companion.commands.simulate import controller_kwargs, load_params
    from companion.mavlink import realtime as rt

    if getattr(args, "config", None):
        # the [service] section: the connection and the options, so the service runs from its file
        # (a systemd unit: companion service-unit); the command line wins
        from companion.commands import service_config as service_file

        _, service = service_file.split(service_file.read_file(args.config))
        service_file.apply(args, service, add_arguments, getattr(args, "_argv", []))
    _check(args)
    cpus = rt.parse_cpu_list(args.cpu_affinity) if getattr(args, "cpu_affinity", None) else None  # FieldError
    if getattr(args, "realtime", True):
        rt.check_priority(args.rt_priority)  # FieldError -> exit 2, before anything starts
    saved_affinity = rt.current_affinity()
    if cpus is not None:
        try:
            rt.apply_affinity(cpus)  # first: every thread and child process started from here inherits it
        except OSError as exc:
            print(
                f"companion run: --cpu-affinity {args.cpu_affinity}: refused ({exc}); running unpinned", file=sys.stderr
            )
    numba_threads, _ = rt.numba_threads_follow_affinity()
    bound_omp_spinning()
    params = load_params(args)
    if args.direction:
        params = replace(params, direction=args.direction)
    cfg = service_config(args, target_system=args.target_system, vehicle=args.name, engage=args.engage)
    if getattr(args, "lockstep", False):
        cfg = replace(cfg, lockstep=True, pair_wait_s=LOCKSTEP_PAIR_WAIT_S)
    threads_before = rt.native_threads()
    controller = make_controller(args.controller, params, args.seed, **controller_kwargs(args))
    if args.controller == "pf":
        from companion.core.controller import warm_up

        warm_up(params)  # kernels loaded before the first reading arrives
    # the threads numba's first parallel kernels started: its workers (they share the update)
    numba_workers = rt.native_threads() - threads_before - {t.native_id for t in threading.enumerate()}
    from companion.telemetry.foxglove import start_relay

    relay = start_relay(args, None if args.quiet else (lambda line: print(line, flush=True)))  # a taken port: exit 2
    transport = Transport(args.connect, source_system=cfg.link.sysid, source_component=cfg.link.compid)
    lockstep = bool(getattr(args, "lockstep", False))
    log = open_session_log(
        args,
        kind="run",
        params=params,
        seed=args.seed,
        vehicle=args.name,
        controller=args.controller,
        lockstep=lockstep,
        extra_meta={"connect": args.connect, "lockstep": lockstep},
    )
    as_json = bool(getattr(args, "json", False))
    console = None if (args.quiet or as_json) else (lambda line: print(line, flush=True))
    from companion.mavlink.sdnotify import Notifier

    notifier = Notifier()  # systemd (Type=notify, WatchdogSec); nothing without $NOTIFY_SOCKET
    svc = CompanionService(cfg, controller, transport, log=log, console=console, notifier=notifier)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, svc.request_stop)
    freeze_start_up_objects()
    # last: the telemetry and Foxglove children and the feeder threads started above at the normal
    # policy; whatever starts later does too (SCHED_RESET_ON_FORK)
    got = rt.request_realtime(
        getattr(args, "realtime", True), args.rt_priority, workers=numba_workers, numba_threads=numba_threads
    )
    if not args.quiet:
        line = f"companion run: {got.line()}"
        if console:
            console(line)
        else:
            print(line, file=sys.stderr, flush=True)
    if console:
        console(
            f"companion run: {args.connect} as {cfg.link.sysid}/{cfg.link.compid}, vehicle "
            f"{cfg.link.target_system}/{cfg.link.target_component}, "
            + (
                "--engage: will request the control mode (GUIDED / OFFBOARD), arming and take-off (copters)"
                if args.engage
                else "waiting for the pilot (armed in GUIDED / OFFBOARD)"
            )
            + (f", log {log.path}" if log is not None and log.path else "")
        )
    try:
        svc.run(max_wall_s=args.duration)
    finally:
        got.restore()  # closing and reporting at the normal policy (and a caller in-process goes on as before)
        if cpus is not None and saved_affinity is not None:
            try:
                rt.apply_affinity(saved_affinity)
            except OSError:
                pass
        t_close = time.perf_counter()
        if log is not None:
            log.close()
        close_s = time.perf_counter() - t_close
        if relay is not None:
            relay.close()
        transport.close()
        notifier.close()
    if as_json:
        s = svc.summary()
        s.pop("transitions", None)
        s.update(
            {
                "log_path": str(log.path) if log is not None and log.path else None,
                "log_close_s": close_s,
                "realtime": got.as_dict(),
            }
        )
        print(json.dumps(jsonable_deep(s)))
    if console:
        s = svc.summary()
        console(
            "companion run: "
            + json.dumps(
                {
                    k: s[k]
                    for k in (
                        "updates",
                        "setpoints",
                        "zero_setpoints",
                        "controller_resets",
                        "depletions",
                        "log_dropped",
                    )
                }
                | {
                    "ignored": {
                        k: v
                        for k, v in s["link_counters"].items()
                        if k
                        in (
                            "bad_frames",
                            "truncated",
                            "other_system",
                            "other_component",
                            "other_target",
                            "signature_refused",
                        )
                        and v
                    }
                }
            )
        )
    return 0


def jsonable_deep(v):
    """A summary made JSON-able: numpy scalars to Python, NaN and infinities to null."""
    if isinstance(v, dict):
        return {k: jsonable_deep(x) for k, x in v.items()}
    if isinstance(v, list):
        return [jsonable_deep(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return jsonable_deep(v.item())
    return v
