"""Soak benchmark: many control updates of the service against the built-in SITL over MAVLink
(UDP loopback, lockstep) with faults injected at random, reporting whether memory or update time
grow. A benchmark, never a timed test.

    python -m companion.commands.soak --updates 10000 --json
    python -m companion.commands.soak --updates 10000 --particles 1000 --scenario complex --seed 3

What runs: ``sim.sitl.SitlVehicle`` (lockstep) with a random ``sim.faults.FaultPlan`` (sensor
dropouts, invalid bursts, over-noise readings, heartbeat stops, the mode switched away and back,
plus ``--loss`` % frame loss and ``--reorder`` % reordering), and ``companion.mavlink.service.CompanionService``
with ``--engage`` in a thread, exactly as ``companion demo`` wires them (no Zenoh, no log), until
the service has made ``--updates`` control updates.

Reported (``--json``: one object): RSS of this process (both endpoints live in it) after the first
and the last ``--window`` updates, and its peak; controller update time (median, p99) over the
first and the last window; service latency (reading in -> setpoint out) likewise; faults injected
by kind, collisions and the minimum clearance from the SITL's truth, engagement transitions and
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
from dataclasses import replace
from typing import Any

import numpy as np


def rss_mb() -> float:
    """Resident set size of this process in MiB (Linux /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def _stats(a: list[float]) -> dict[str, float]:
    x = np.asarray(a, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median_ms": math.nan, "p99_ms": math.nan, "n": 0}
    return {"median_ms": float(np.median(x)), "p99_ms": float(np.percentile(x, 99)), "n": int(x.size)}


def soak(
    updates: int = 10_000,
    *,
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

    horizon_s = updates * 0.1 * 3 + 600  # sim time is >= updates x period; faults stop the clock's updates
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

    def on_step(meas, pose, res, state, truth) -> None:
        n = svc.stats.updates
        if n == window:
            marks["rss_start_mb"] = rss_mb()
            marks["wall_start"] = time.perf_counter()
        if progress is not None and n % 500 == 0:
            progress(n)
        if n >= updates:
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
            peak = max(peak, rss_mb())
            if sitl.error is not None:
                raise sitl.error
    finally:
        svc.request_stop()
        thread.join(10)
        sitl.stop()
        transport.close()
    wall = time.perf_counter() - wall0
    upd = svc.stats.update_ms
    lat = svc.stats.service_latency_ms
    truth = sitl.truth()
    fc = sitl.fault_counters.as_dict()
    return {
        "updates": svc.stats.updates,
        "particles": int(particles),
        "scenario": scenario,
        "seed": seed,
        "window": window,
        "rss_mb_before_start": rss0,
        "rss_mb_start": marks.get("rss_start_mb", math.nan),
        "rss_mb_end": marks.get("rss_end_mb", rss_mb()),
        "rss_mb_peak": peak,
        "update_first": _stats(upd[:window]),
        "update_last": _stats(upd[-window:]),
        "latency_first": _stats(lat[:window]),
        "latency_last": _stats(lat[-window:]),
        "faults": {"plan": plan.describe(), **fc},
        "collisions": int(truth.collisions),
        "min_clearance_m": float(truth.min_clearance),
        "laps": float(truth.laps),
        "sim_time_s": float(truth.t),
        "transitions": len(svc.engagement.history),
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
            f"  RSS {r['rss_mb_start']:.1f} MiB after {r['window']} updates -> {r['rss_mb_end']:.1f} MiB at the end "
            f"(peak {r['rss_mb_peak']:.1f})",
            f"  update first {r['window']}: {uf['median_ms']:.2f} ms median, {uf['p99_ms']:.2f} ms p99; "
            f"last {r['window']}: {ul['median_ms']:.2f} / {ul['p99_ms']:.2f} ms",
            f"  faults: {r['faults']['plan']}; injected {r['faults']['faults_injected']}",
            f"  collisions {r['collisions']}  min clearance {r['min_clearance_m']:.3f} m  transitions "
            f"{r['transitions']}  "
            f"controller resets {r['controller_resets']}",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.commands.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--updates", type=int, default=10_000, help="control updates to run (default 10000)")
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
    if args.updates < 2 * args.window or args.window < 1:
        print("soak: error: --updates must be >= 2 x --window", file=sys.stderr)
        return 2
    prog = None if args.json else (lambda n: print(f"  {n} updates", file=sys.stderr, flush=True))
    r = soak(
        args.updates,
        particles=args.particles,
        scenario=args.scenario,
        seed=args.seed,
        faults_per_minute=args.faults_per_minute,
        loss_pct=args.loss,
        reorder_pct=args.reorder,
        window=args.window,
        progress=prog,
    )
    print(json.dumps(r) if args.json else format_report(r))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    sys.exit(main())
