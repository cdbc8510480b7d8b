"""Soak benchmark: many control updates of the service against the built-in SITL over MAVLink
(UDP loopback, lockstep) with faults injected at random, reporting whether memory or update time
grow. A benchmark, never a timed test.

    python -m companion.commands.soak --updates 10000 --json
    python -m companion.commands.soak --updates 10000 --particles 1000 --scenario complex --seed 3
    python -m companion.commands.soak --duration 7200 --particles 5000 --json   # two hours

What runs: ``sim.sitl.SitlVehicle`` (lockstep) with a random ``sim.faults.FaultPlan`` (sensor
dropouts, invalid bursts, over-noise readings, heartbeat stops, the mode switched away and back,
plus ``--loss`` % frame loss and ``--reorder`` % reordering), and ``companion.mavlink.service.CompanionService``
with ``--engage`` in a thread, exactly as ``companion demo`` wires them (no Zenoh, no log), until
the service has made ``--updates`` control updates or ``--duration`` seconds of wall time have
passed, whichever comes first (``--duration`` alone: no update limit).

Reported (``--json``: one object): RSS of this process (both endpoints live in it) after the first
``--window`` updates, at one minute of wall time (``rss_mb_1min``), at the end and its peak, and
``rss_end_over_1min`` (the end over the one-minute value: 1.0 is flat; null for runs shorter than
a minute); controller update time (median, p99) over the first and the last window and over the
whole run (the service's fixed-size histograms, companion.telemetry.stats); service latency
(reading in -> setpoint out) likewise; the service's garbage collections; faults injected by
kind, collisions and the minimum clearance from the SITL's truth, engagement transitions and
controller resets, wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import replace
from typing import Any

import numpy as np

from companion.telemetry.stats import rss_mb

RSS_MARK_S = 60.0  # the "one minute" resident size is taken this long (wall) after the start
# lockstep runs faster than real time: the fault plan of a --duration run covers this many
# simulated seconds per wall second (beyond it the run goes on without faults, and says so)
DURATION_SIM_FACTOR = 200.0


def _stats(a: Iterable[float]) -> dict[str, float]:
    x = np.asarray(a, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median_ms": math.nan, "p99_ms": math.nan, "n": 0}
    return {"median_ms": float(np.median(x)), "p99_ms": float(np.percentile(x, 99)), "n": int(x.size)}


def soak(
    updates: int | None = 10_000,
    *,
    duration_s: float | None = None,
    particles: int = 300,
    scenario: str = "complex",
    seed: int = 0,
    faults_per_minute: float = 4.0,
    loss_pct: float = 2.0,
    reorder_pct: float = 2.0,
    window: int = 1000,
    progress: Any = None,
) -> dict[str, Any]:
    from companion.commands.closed_loop import make_controller
    from companion.core.config import Params, with_overrides
    from companion.mavlink.link import LinkConfig
    from companion.mavlink.service import CompanionService, ServiceConfig
    from companion.mavlink.transport import Transport
    from sim.faults import SENSOR_KINDS, FaultPlan
    from sim.sensor import SensorParams
    from sim.sitl import SitlVehicle

    if updates is None and duration_s is None:
        raise ValueError("soak needs updates or duration_s")
    # sim time is >= updates x period (faults stop the clock's updates); a --duration run in lockstep
    # simulates faster than real time
    horizon_s = 600.0 + max(
        updates * 0.1 * 3 if updates is not None else 0.0,
        duration_s * DURATION_SIM_FACTOR if duration_s is not None else 0.0,
    )
    plan = FaultPlan.random(
        seed,
        horizon_s,
        kinds=SENSOR_KINDS + ("heartbeat_stop", "mode_away"),
        per_minute=faults_per_minute,
        loss_pct=loss_pct,
        reorder_pct=reorder_pct,
    )
    sitl = SitlVehicle(
        scenario=scenario,
        seed=seed,
        listen="udpin:127.0.0.1:0",
        lockstep=True,
        lockstep_timeout_s=0.25,
        sensor=SensorParams(noise_bound=0.1),
        faults=plan,
    )
    params = replace(
        with_overrides(Params(), {"estimator.n_particles": int(particles)}), direction=sitl.world.spec.direction
    )
    controller = make_controller("pf", params, seed)
    cfg = ServiceConfig(link=LinkConfig(sysid=sitl.sysid, target_system=sitl.sysid), engage=True, status_s=math.inf)
    transport = Transport(sitl.url, source_system=cfg.link.sysid, source_component=cfg.link.compid)
    marks: dict[str, float] = {}
    done = threading.Event()
    svc: CompanionService
    # the first and the latest `window` updates (fixed size: the whole run is in the service's histograms)
    first_upd: list[float] = []
    first_lat: list[float] = []
    last_upd: deque[float] = deque(maxlen=window)
    last_lat: deque[float] = deque(maxlen=window)

    def on_step(meas, pose, res, state, truth) -> None:
        n = svc.stats.updates
        upd = float(res.timings_ms.get("update", math.nan)) if res.timings_ms else math.nan
        lat = svc.stats.service_latency_ms.last
        if n <= window:
            first_upd.append(upd)
            first_lat.append(lat)
        last_upd.append(upd)
        last_lat.append(lat)
        if n == window:
            marks["rss_start_mb"] = rss_mb()
            marks["wall_start"] = time.perf_counter()
        if progress is not None and n % 500 == 0:
            progress(n)
        if updates is not None and n >= updates:
            marks["rss_end_mb"] = rss_mb()
            done.set()
            svc.request_stop()

    svc = CompanionService(cfg, controller, transport, on_step=on_step)
    thread = threading.Thread(target=svc.run, daemon=True, name="soak-service")
    rss0 = rss_mb()
    wall0 = time.perf_counter()
    sitl.start()
    thread.start()
    peak = rss0
    try:
        while thread.is_alive():
            thread.join(0.5)
            now = rss_mb()
            peak = max(peak, now)
            elapsed = time.perf_counter() - wall0
            if "rss_1min_mb" not in marks and elapsed >= RSS_MARK_S:
                marks["rss_1min_mb"] = now
            if duration_s is not None and elapsed >= duration_s and not done.is_set():
                marks["rss_end_mb"] = now
                done.set()
                svc.request_stop()
            if sitl.error is not None:
                raise sitl.error
    finally:
        svc.request_stop()
        thread.join(10)
        sitl.stop()
        transport.close()
    wall = time.perf_counter() - wall0
    truth = sitl.truth()
    fc = sitl.fault_counters.as_dict()
    svc_summary = svc.summary()
    rss_1min = marks.get("rss_1min_mb", math.nan)
    rss_end = marks.get("rss_end_mb", rss_mb())
    return {
        "updates": svc.stats.updates,
        "particles": int(particles),
        "scenario": scenario,
        "seed": seed,
        "window": window,
        "duration_s": duration_s,
        "rss_mb_before_start": rss0,
        "rss_mb_start": marks.get("rss_start_mb", math.nan),
        "rss_mb_1min": rss_1min,
        "rss_mb_end": rss_end,
        "rss_end_over_1min": rss_end / rss_1min if rss_1min > 0 else math.nan,
        "rss_mb_peak": peak,
        "update_first": _stats(first_upd),
        "update_last": _stats(last_upd),
        "latency_first": _stats(first_lat),
        "latency_last": _stats(last_lat),
        "update_all": {k: svc_summary[k] for k in ("update_ms_p50", "update_ms_p99", "update_ms_max")},
        "latency_all": {
            k: svc_summary[k] for k in ("service_latency_ms_p50", "service_latency_ms_p99", "service_latency_ms_max")
        },
        "timing_samples": svc.stats.update_ms.count,
        "gc": svc_summary["gc"],
        "faults_horizon_s": horizon_s,
        "faults": {"plan": plan.describe(), **fc},
        "collisions": int(truth.collisions),
        "min_clearance_m": float(truth.min_clearance),
        "laps": float(truth.laps),
        "sim_time_s": float(truth.t),
        "transitions": svc.engagement.transitions,
        "controller_resets": svc.stats.controller_resets,
        "zero_setpoints": svc.stats.zero_setpoints,
        "link_counters": {k: v for k, v in svc.link.counters.as_dict().items() if v},
        "sitl_lockstep_timeouts": sitl.counters["lockstep_timeouts"],
        "wall_time_s": wall,
    }


def format_report(r: dict[str, Any]) -> str:
    uf, ul = r["update_first"], r["update_last"]
    return "\n".join(
        [
            f"soak: {r['updates']} updates, {r['particles']} particles, {r['scenario']}, seed {r['seed']}, "
            f"{r['sim_time_s']:.0f} s simulated ({r['laps']:.1f} laps) in {r['wall_time_s']:.0f} s wall",
            f"  RSS {r['rss_mb_start']:.1f} MiB after {r['window']} updates, {r['rss_mb_1min']:.1f} MiB at "
            f"{RSS_MARK_S:g} s -> {r['rss_mb_end']:.1f} MiB at the end (x{r['rss_end_over_1min']:.3f} of the "
            f"{RSS_MARK_S:g} s value; peak {r['rss_mb_peak']:.1f})",
            f"  update first {r['window']}: {uf['median_ms']:.2f} ms median, {uf['p99_ms']:.2f} ms p99; "
            f"last {r['window']}: {ul['median_ms']:.2f} / {ul['p99_ms']:.2f} ms; all {r['timing_samples']}: "
            f"{r['update_all']['update_ms_p50']:.2f} / {r['update_all']['update_ms_p99']:.2f} ms",
            f"  garbage collections in idle time {sum(r['gc']['collections'])} "
            f"({r['gc']['ms_total']:.0f} ms), during control steps {r['gc']['during_steps']}",
            f"  faults: {r['faults']['plan']}; injected {r['faults']['faults_injected']}",
            f"  collisions {r['collisions']}  min clearance {r['min_clearance_m']:.3f} m  transitions "
            f"{r['transitions']}  "
            f"controller resets {r['controller_resets']}",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.commands.soak", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--updates",
        type=int,
        default=None,
        help="control updates to run (default 10000, or no limit with --duration)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S s of wall time (with --updates: whichever comes first); the resident size is "
        f"also taken at {RSS_MARK_S:g} s, for the end-over-one-minute ratio",
    )
    p.add_argument("--particles", type=int, default=300, help="particles (default 300)")
    p.add_argument("--scenario", default="complex", help="built-in scenario (default complex)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world, filter and faults (default 0)")
    p.add_argument(
        "--faults-per-minute", type=float, default=4.0, help="random faults per simulated minute (default 4)"
    )
    p.add_argument("--loss", type=float, default=2.0, help="frame loss %% each way (default 2)")
    p.add_argument("--reorder", type=float, default=2.0, help="reordered frames %% (default 2)")
    p.add_argument("--window", type=int, default=1000, help="updates in the first/last window (default 1000)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.updates is None and args.duration is None:
        args.updates = 10_000
    if args.window < 1 or (args.updates is not None and args.updates < 2 * args.window):
        print("soak: error: --updates must be >= 2 x --window", file=sys.stderr)
        return 2
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"soak: error: --duration must be a number of seconds > 0, got {args.duration}", file=sys.stderr)
        return 2
    prog = None if args.json else (lambda n: print(f"  {n} updates", file=sys.stderr, flush=True))
    r = soak(
        args.updates,
        duration_s=args.duration,
        particles=args.particles,
        scenario=args.scenario,
        seed=args.seed,
        faults_per_minute=args.faults_per_minute,
        loss_pct=args.loss,
        reorder_pct=args.reorder,
        window=args.window,
        progress=prog,
    )
    from companion.commands.run import jsonable_deep

    print(json.dumps(jsonable_deep(r)) if args.json else format_report(r))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    sys.exit(main())
