"""``companion sim``: the built-in SITL vehicle alone, or ``--attach`` as a virtual rangefinder.

Connection strings are pymavlink's (see ``sim.sitl`` for which side listens)::

    companion sim                                   # serve on udpin:127.0.0.1:14550, sysid 1
    companion sim --instance 1                      # udpin:127.0.0.1:14560, sysid 2
    companion sim --connect udpout:127.0.0.1:14540  # also push to a listening client (MAVSDK udpin://)
    companion sim --lockstep --scenario simple --seed 3
    companion sim --attach tcp:127.0.0.1:5762 --obstacle obstacle.json   # for ArduPilot SITL
    companion sim --attach udpin:127.0.0.1:14561 --scenario complex --place-start 0,0,353 --laps 1 --json
    companion sim --lockstep --faults loss=5,dropout=0.02,reboot_at=60   # fault injection (sim.faults)
    companion sim --signing-key key.txt             # MAVLink 2 signing (companion.mavlink.signing)
    companion sim --vehicle copter                  # an ArduCopter look-alike (GUIDED 4, take-off, LAND)
    companion sim --autopilot px4 --vehicle copter  # a PX4 multicopter (OFFBOARD, proof of life)
    companion sim --vehicle copter --model quad --wind 3,180,1   # ArduCopter's response, gusty wind
    companion sim --model rover                     # an Ackermann ArduRover's response (sim.vehicle_models)

Prints one line with where it listens and its sysid, then runs until Ctrl-C or ``--duration``
simulated seconds. A bad obstacle file raises ObstacleError (a FieldError): the top-level CLI
prints it and exits 2.
"""

from __future__ import annotations

import argparse
import json
import math

from protocols.errors import FieldError

LOCKSTEP_GUARD_S = 30.0  # --lockstep: wall s to wait for a client that answers every reading


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        metavar="URL",
        default=None,
        help="serve on this UDP address (udpin:HOST:PORT; default udpin:127.0.0.1:14550 + 10*instance)",
    )
    p.add_argument(
        "--connect",
        metavar="URL",
        action="append",
        default=[],
        help="also push to a listening client (udpout:HOST:PORT); repeatable",
    )
    p.add_argument("--scenario", default="complex", help="built-in obstacle scenario (default: complex)")
    p.add_argument("--obstacle", metavar="FILE", default=None, help="obstacle JSON file (overrides --scenario)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1; +instance)")
    p.add_argument("--instance", type=int, default=0, help="instance N: ports +10*N, sysid +N")
    p.add_argument("--speedup", type=float, default=1.0, help="pace at X times real time (default 1)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="advance one sensor period per answering setpoint, as fast as the client (a client that "
        "answers every reading is waited for, up to 30 s wall; otherwise, or with --faults, 0.5 s)",
    )
    p.add_argument("--noise", type=float, default=None, metavar="M", help="sensor noise bound in m (default 0.1)")
    p.add_argument(
        "--setpoint-timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="stop when no setpoint for S simulated seconds (default 3, ArduPilot's GUIDED timeout)",
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S simulated seconds")
    p.add_argument(
        "--attach",
        metavar="URL",
        default=None,
        help="virtual rangefinder for an external vehicle on URL (tcp:HOST:PORT, udpout:..., udpin:...)",
    )
    p.add_argument(
        "--place-start",
        metavar="N,E,YAW",
        default=None,
        help="--attach: put the obstacle's start pose (scenario, file 'start', or 1.2 m out at arc 0) at this "
        "local NED position (m) and yaw (deg clockwise from north) of the vehicle, e.g. 0,0,353",
    )
    p.add_argument(
        "--laps",
        type=float,
        default=None,
        metavar="N",
        help="--attach: stop once the vehicle has gone N laps around the obstacle (truth)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="on exit print counters, truth and the answers (reading -> setpoint latency at the socket, "
        "setpoints late or missing) as one JSON object",
    )
    p.add_argument(
        "--faults",
        metavar="SPEC",
        default=None,
        help="inject faults, e.g. loss=5,delay=30,dropout=0.02,invalid=0.01,overnoise=0.05,"
        "heartbeat_stop_at=20,reboot_at=60,mode_away_at=30 (keys: sim.faults)",
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        default=None,
        help="MAVLink 2 signing: file with the secret (64 hex chars) or a passphrase (SHA-256); "
        "sign everything, refuse unsigned or replayed input",
    )
    p.add_argument(
        "--vehicle",
        choices=("rover", "copter"),
        default="rover",
        help="identity: an ArduPilot Rover (default) or Copter, or with --autopilot px4 a PX4 one",
    )
    p.add_argument(
        "--autopilot",
        choices=("ardupilot", "px4"),
        default="ardupilot",
        help="identity's autopilot: ardupilot (default) or px4 (sim.vehicle_protocol)",
    )
    from companion.commands.simulate import add_model_arguments

    add_model_arguments(p)
    p.add_argument(
        "--sensor",
        choices=("distance", "proximity", "obstacle-distance"),
        default="distance",
        help="rangefinder messages: distance (one DISTANCE_SENSOR, default), proximity (8 sector "
        "DISTANCE_SENSOR) or obstacle-distance (OBSTACLE_DISTANCE, 72 x 5 deg)",
    )
    p.add_argument(
        "--mission",
        metavar="FILE",
        default=None,
        help="start with this mission loaded (QGC WPL 110, as MAVProxy's wp save writes; item 0 is home)",
    )
    p.add_argument(
        "--fence",
        metavar="FILE",
        default=None,
        help="start with this fence loaded (QGC WPL 110 of fence items, as MAVProxy's fence save writes)",
    )
    p.add_argument(
        "--track",
        metavar="FILE",
        default=None,
        help="--attach: write the truth at every reading as JSON lines (t, x, y, distance, ...) to FILE",
    )


def _plans(args: argparse.Namespace) -> list:
    """[(mission type, items)] of --mission and --fence (FieldError naming the file and line)."""
    from protocols import mission as pm

    out = []
    for path, kind in ((args.mission, pm.MISSION_TYPE_MISSION), (args.fence, pm.MISSION_TYPE_FENCE)):
        if not path:
            continue
        try:
            text = open(path, encoding="utf-8").read()
            items = pm.read_plan(text, kind)
            if kind == pm.MISSION_TYPE_FENCE:
                pm.fence_zones(items)
        except OSError as exc:
            raise FieldError(path, f"cannot read file: {exc.strerror or exc}") from None
        except ValueError as exc:
            raise FieldError(path, str(exc)) from None
        out.append((kind, items))
    return out


def _check(args: argparse.Namespace) -> None:
    if not 1 <= args.sysid + args.instance <= 255:
        raise FieldError("sysid", f"sysid + instance must be in 1..255, got {args.sysid + args.instance}")
    if args.instance < 0:
        raise FieldError("instance", "must be >= 0")
    if not args.speedup > 0:
        raise FieldError("speedup", f"must be > 0, got {args.speedup}")
    if args.noise is not None and not args.noise >= 0:
        raise FieldError("noise", f"must be >= 0, got {args.noise}")
    if not args.setpoint_timeout > 0:
        raise FieldError("setpoint-timeout", f"must be > 0, got {args.setpoint_timeout}")
    if args.place_start is not None:
        try:
            vals = tuple(float(v) for v in args.place_start.split(","))
        except ValueError:
            vals = ()
        if not (args.attach and len(vals) == 3 and all(math.isfinite(v) for v in vals)):
            raise FieldError(
                "place-start", f"needs --attach and three finite numbers N,E,YAW, got {args.place_start!r}"
            )
        args.place_start = vals
    if args.laps is not None and not (args.attach and args.laps > 0 and args.laps < float("inf")):
        raise FieldError("laps", f"needs --attach and a finite number > 0, got {args.laps}")


def run(args: argparse.Namespace) -> int:
    from companion.commands.simulate import wind_of
    from sim import vehicle_models
    from sim.sensor import SensorParams

    _check(args)
    sensor = SensorParams() if args.noise is None else SensorParams(noise_bound=args.noise)
    if args.obstacle is not None:
        from sim.obstacles import load_obstacle

        spec = load_obstacle(args.obstacle)  # ObstacleError propagates -> exit 2
    else:
        from sim.scenarios import get_scenario

        spec = get_scenario(args.scenario)

    if args.attach:
        from sim.attach import run_attach

        vr = run_attach(
            args.attach,
            spec=spec,
            sensor=sensor,
            seed=args.seed,
            duration=args.duration,
            laps=args.laps,
            place_start=args.place_start,
            track=args.track,
        )
        s = vr.summary()
        if args.json:
            from companion.commands.run import jsonable_deep

            print(json.dumps(jsonable_deep({"counters": vr.counters.as_dict(), "truth": s})))
        else:
            lap = "-" if s["lap_time_s"] is None else f"{s['lap_time_s']:.1f} s"
            mc_ = "-" if s["min_clearance"] is None else f"{s['min_clearance']:.2f} m"
            print(
                f"companion sim --attach: {s['laps']:.2f} laps, lap time {lap}, min clearance {mc_}, "
                f"{s['collisions']} readings below d0, {s['readings']} readings",
                flush=True,
            )
        return 0

    from sim.sitl import run_sitl

    faults = None
    if args.faults:
        from sim.faults import parse_spec

        faults = parse_spec(args.faults, seed=args.seed, period_s=1.0 / sensor.rate_hz)  # FieldError -> exit 2
    key = None
    if args.signing_key:
        from companion.mavlink.signing import load_key

        key = load_key(args.signing_key)  # FieldError -> exit 2
    taps = []
    plans = _plans(args)

    def tap(sitl) -> None:  # --json: reading -> setpoint latency at the socket (sim.wiretap.WireTap)
        from sim.wiretap import WireTap

        for kind, items in plans:
            sitl.link.missions.set_plan(kind, items)
        if args.json:
            taps.append(WireTap(sitl.transport, period_s=sitl.period_s))
            sitl.transport = taps[-1]

    # lockstep without faults: a client that answers every reading is waited for (up to a guard),
    # so its run does not depend on this machine's speed (sim.sitl, lockstep_guard_s)
    guard = LOCKSTEP_GUARD_S if args.lockstep and faults is None else None
    sitl = run_sitl(
        faults=faults,
        signing_key=key,
        before_run=tap,
        spec=spec,
        seed=args.seed,
        sysid=args.sysid,
        instance=args.instance,
        listen=args.listen,
        connect=args.connect,
        speedup=args.speedup,
        lockstep=args.lockstep,
        vehicle=vehicle_models.get_model(args.model or "unicycle"),
        wind=wind_of(args),
        sensor=sensor,
        setpoint_timeout=args.setpoint_timeout,
        duration=args.duration,
        lockstep_guard_s=guard,
        autopilot=args.autopilot,
        vehicle_type=args.vehicle,
        sensor_form=args.sensor,
    )
    if args.json:
        t = sitl.truth()
        truth = {
            k: (float(v) if hasattr(v, "__float__") and not isinstance(v, (bool, int)) else v)
            for k, v in getattr(t, "__dict__", {}).items()
        }
        out = {"counters": sitl.counters, "truth": truth, "sim_time_s": sitl.time_s}
        if sitl.fault_counters is not None:
            out["faults"] = sitl.fault_counters.as_dict()
        if sitl.link.signing is not None:
            out["signing"] = sitl.link.signing.counters.as_dict()
        if taps:  # the span the client commanded: answered within a period, late, never
            out["answers"] = taps[0].answer_stats()
        from companion.commands.run import jsonable_deep

        print(json.dumps(jsonable_deep(out)))  # NaN (nothing measured) as null: strict JSON
    return 0
