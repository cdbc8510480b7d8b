"""``companion simulate``: the closed loop in one process without MAVLink, for fast experiments."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

from companion.core import config as config_mod


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by simulate, demo and campaign."""
    p.add_argument("--scenario", default="complex", help="scenario name from the library (default: complex)")
    p.add_argument("--obstacle", metavar="FILE", help="obstacle JSON file (overrides --scenario)")
    p.add_argument("--seed", type=int, default=0, help="seed for the sensor noise and the filter (default 0)")
    p.add_argument("--particles", type=int, help="number of particles (default: Fig. 5's 5000)")
    p.add_argument("--config", metavar="FILE", help="TOML parameters file (sections vehicle, estimator, planner)")
    p.add_argument("--paper-literal", action="store_true", help="switch every departure from the paper off")
    p.add_argument(
        "--unfiltered",
        action="store_true",
        help="the defaults without the filtered turns: eq. (8)'s turns chosen jointly with the first-step "
        'change, Fig. 5\'s kappa_sd (Params.unfiltered(), README "Smoothness")',
    )
    p.add_argument("--noise", type=float, default=0.1, help="sensor noise bound in m, uniform (default 0.1)")
    p.add_argument(
        "--controller", default="pf", choices=["pf", "sliding-mode", "pid-wall"], help="controller (default pf)"
    )
    p.add_argument(
        "--speed", type=float, help="constant speed of a baseline controller in m/s (default: its tuned speed)"
    )
    add_model_arguments(p)


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """--model (or --vehicle-model) and --wind: the simulated vehicle (sim.vehicle_models), which
    the planner is told."""
    from sim.vehicle_models import names

    p.add_argument(
        "--model",
        "--vehicle-model",
        dest="model",
        choices=names(),
        default=None,
        help="the vehicle: unicycle (the paper's, default), rover (Ackermann ArduRover), rover-skid, quad "
        "(ArduCopter); its response is fitted on ArduPilot's SITL (sim.vehicle_models). --config's "
        "[vehicle] section applies on top",
    )
    p.add_argument(
        "--wind",
        metavar="SPEED[,DIR_DEG[,TURB]]",
        default=None,
        help="wind for a copter model: mean speed m/s, the compass direction it comes from (default 180) and "
        "the gusts' std m/s (default 0); the planner's tracking_error_m grows by the wind's bound",
    )


def wind_of(args) -> tuple[float, float, float] | None:
    """The parsed --wind (ConfigError on a bad value or a vehicle that does not fly)."""
    text = getattr(args, "wind", None)
    if text is None:
        return None
    from sim.vehicle_models import COPTERS, parse_wind

    wind = parse_wind(text)
    if getattr(args, "model", None) not in COPTERS:
        raise config_mod.ConfigError("--wind", f"applies to a copter model (--model {'|'.join(sorted(COPTERS))})")
    return wind


def load_params(args) -> config_mod.Params:
    chosen = [
        flag
        for flag, on in (
            ("--paper-literal", getattr(args, "paper_literal", False)),
            ("--unfiltered", getattr(args, "unfiltered", False)),
        )
        if on
    ]
    if len(chosen) > 1:
        raise config_mod.ConfigError(chosen[1], f"cannot be combined with {chosen[0]}")
    if getattr(args, "paper_literal", False):
        base = config_mod.Params.paper_literal()
    elif getattr(args, "unfiltered", False):
        base = config_mod.Params.unfiltered()
    else:
        base = config_mod.Params()
    if getattr(args, "model", None):
        from sim.vehicle_models import with_model

        base = with_model(base, args.model)
    if getattr(args, "config", None):
        from companion.commands import service_config

        # the parameter sections; [service] is companion run's (companion.commands.service_config)
        params_part, _ = service_config.split(service_config.read_file(args.config))
        p = config_mod.from_dict(params_part, base)
    else:
        p = base
    wind = None if getattr(args, "models", None) else wind_of(args)  # campaign --models: per episode
    if wind is not None:
        from sim.vehicle_models import with_wind

        p = with_wind(p, wind)
    if getattr(args, "particles", None) is not None:
        p = config_mod.with_overrides(p, {"estimator.n_particles": args.particles})
    return p


HYPOTHESES_SAMPLE = 24  # boundary hypotheses handed to telemetry per step (topic particles, the scene)


def controller_kwargs(args) -> dict:
    """Keyword arguments for the chosen controller: a baseline's --speed; for pf, the sample of
    boundary hypotheses that telemetry draws (it only reads the particle arrays)."""
    if args.controller == "pf":
        if getattr(args, "speed", None) is not None:
            raise config_mod.ConfigError("--speed", "applies to the baseline controllers only (pf adapts its speed)")
        return {"hypotheses_sample": HYPOTHESES_SAMPLE}
    return {} if getattr(args, "speed", None) is None else {"speed": args.speed}


def flown_params(params: config_mod.Params, spec) -> config_mod.Params:
    """The parameters actually flown: the travel direction comes from the obstacle file."""
    from dataclasses import replace

    return params if params.direction == spec.direction else replace(params, direction=spec.direction)


def load_spec(args):
    from sim.obstacles import load_obstacle
    from sim.scenarios import get_scenario

    return load_obstacle(args.obstacle) if args.obstacle else get_scenario(args.scenario)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    p.add_argument("--laps", type=float, default=1.0, help="laps to complete (default 1)")
    p.add_argument(
        "--max-time", type=float, help="simulated time limit in s (default: 120 + laps * perimeter / 0.1 m/s)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON summary object")
    p.add_argument("--trace", metavar="FILE.csv", help="write the true state at every control period")
    p.add_argument("--plot", metavar="FILE.png", help="draw the obstacle and path, speed and turn rate")
    p.add_argument("--log-dir", default="logs", help="where the MCAP recording goes (default logs/)")
    p.add_argument("--no-log", action="store_true", help="do not record an MCAP file")


def run(args) -> int:
    from companion.commands.closed_loop import run_episode

    spec = load_spec(args)
    params = flown_params(load_params(args), spec)
    if args.noise < 0:
        raise config_mod.ConfigError("--noise", "must be >= 0")
    observers = []
    bar = None
    if sys.stderr.isatty() and not args.json:
        from tqdm import tqdm

        bar = tqdm(total=round(args.laps * 100), unit="%lap", desc=f"{spec.name}", leave=False)

        def _progress(meas, pose, res, truth):
            bar.n = min(int(truth.laps * 100), bar.total)
            bar.refresh() if int(truth.t * 10) % 20 == 0 else None

        observers.append(_progress)
    recorder = None
    if not args.no_log:
        recorder = _open_recorder(args, params, spec)
        if recorder is not None:
            observers.append(recorder.on_step)

    def on_step(meas, pose, res, truth):
        for ob in observers:
            ob(meas, pose, res, truth)

    try:
        result = run_episode(
            spec,
            params,
            seed=args.seed,
            laps=args.laps,
            controller=args.controller,
            noise=args.noise,
            max_time=args.max_time,
            on_step=on_step if observers else None,
            controller_kwargs=controller_kwargs(args),
            wind=wind_of(args),
        )
    finally:
        if bar is not None:
            bar.close()
        if recorder is not None:
            recorder.close()
    s = result.summary
    if recorder is not None:
        s["log_path"] = str(recorder.path)
        s["log_dropped"] = recorder.dropped  # telemetry items not in the recording (0: lockstep waits)
    if args.trace:
        write_trace(args.trace, result.records)
    if args.plot:
        r = result.records
        from companion.telemetry.plot import plot_run

        plot_run(
            args.plot,
            result.obstacle_polyline,
            [q.t for q in r],
            [q.x for q in r],
            [q.y for q in r],
            [q.v for q in r],
            [q.yaw_rate for q in r],
            title=f"{spec.name} ({args.controller}, seed {args.seed})",
        )
        s["plot_path"] = args.plot
    print(json.dumps(_jsonable(s)) if args.json else format_summary(s))
    return 0


def _open_recorder(args, params, spec):
    """MCAP recording of the run (companion.telemetry.recorder); None when recording is unavailable."""
    try:
        from companion.telemetry.session_log import SessionLog
    except ImportError:
        return None
    return SessionLog.open(
        args.log_dir, kind="simulate", params=params, spec=spec, seed=args.seed, controller=args.controller
    )


def write_trace(path, records) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "x_m", "y_m", "heading_deg", "speed_mps", "yaw_rate_dps", "d_meas_m", "side"])
        for r in records:
            w.writerow(
                [
                    f"{r.t:.2f}",
                    f"{r.x:.4f}",
                    f"{r.y:.4f}",
                    f"{math.degrees(r.theta) % 360:.3f}",
                    f"{r.v:.4f}",
                    f"{math.degrees(r.yaw_rate):.3f}",
                    f"{r.d_meas:.4f}",
                    r.side,
                ]
            )


def _jsonable(d):
    out = {}
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        else:
            out[k] = v
    return out


def format_summary(s: dict) -> str:
    lines = [
        f"scenario {s.get('scenario')}  controller {s.get('controller')}  seed {s.get('seed')}  particles "
        f"{s.get('particles')}",
        f"  laps {s['laps']:.2f} ({s['progress_m']:.1f} of {s['perimeter_m']:.1f} m)  lap time {s['lap_time_s']:.1f} s"
        if math.isfinite(s.get("lap_time_s", math.nan))
        else f"  laps {s['laps']:.2f} ({s['progress_m']:.1f} of {s['perimeter_m']:.1f} m)  no full lap",
        f"  min clearance {s['min_clearance_m']:.3f} m  collisions {s['collisions']}",
        f"  mean speed {s['mean_speed_mps']:.3f} m/s (concave {s['speed_concave_mps']:.3f}, straight "
        f"{s['speed_straight_mps']:.3f}, convex {s['speed_convex_mps']:.3f})",
        f"  safe-disk bound sqrt(2 u_sp R): concave {s.get('speed_bound_concave_mps', math.nan):.3f}, "
        f"straight {s.get('speed_bound_straight_mps', math.nan):.3f}, "
        f"convex {s.get('speed_bound_convex_mps', math.nan):.3f} m/s;  "
        f"yaw-rate TV {s.get('yaw_rate_tv_dps2', math.nan):.1f} deg/s^2",
        f"  standoff about {s.get('standoff_target_m', math.nan):.2f} m after the approach "
        f"({s.get('standoff_approach_s', math.nan):.1f} s): RMS {s.get('standoff_rms_m', math.nan):.3f} m, "
        f"p95 {s.get('standoff_p95_m', math.nan):.3f} m (RMS straight "
        f"{s.get('standoff_straight_rms_m', math.nan):.3f}, convex {s.get('standoff_convex_rms_m', math.nan):.3f}, "
        f"concave {s.get('standoff_concave_rms_m', math.nan):.3f}); crossings per straight side "
        f"max {s.get('crossings_per_side_max', math.nan):g}, mean {s.get('crossings_per_side_mean', math.nan):.2f} "
        f"over {s.get('crossings_side_visits', 0)} visits",
        f"  update {s['update_ms_p50']:.2f} ms p50, {s['update_ms_p99']:.2f} ms p99 over {s['updates']} updates",
        f"  bearing error {s['alpha_error_deg_p50']:.1f} deg p50, {s['alpha_error_deg_p95']:.1f} p95; "
        f"truth in spread {s['truth_in_spread']:.3f}",
        f"  depletions {s['depletions']}  fallbacks {s['fallbacks']}  recoveries {s['recoveries']}  "
        f"longest stall {s['max_stall_s']:.1f} s",
        f"  sim {s['sim_time_s']:.1f} s in {s['wall_time_s']:.1f} s wall "
        f"({s['sim_time_s'] / max(s['wall_time_s'], 1e-9):.1f}x real time)",
    ]
    if s.get("log_path"):
        lines.append(f"  log {s['log_path']}")
    if s.get("plot_path"):
        lines.append(f"  plot {s['plot_path']}")
    return "\n".join(lines)
