"""Faults in one-process campaigns (``companion campaign --faults``): random sensor dropouts,
bursts of invalid readings, readings with noise beyond the bound and odometry glitches, injected
into ``closed_loop.run_episode`` through a wrapper around ``sim.world.World``.

API (what ``companion.commands.campaign`` calls)::

    from companion.commands import faults
    kw = faults.run_episode_kwargs(seed)                 # {"world_wrapper": FaultInjection}
    res = closed_loop.run_episode(spec, params, seed=seed, ..., **kw)
    counters = faults.episode_counters(kw, res)          # plain dict, one episode

``run_episode_kwargs(seed, *, duration_s=3600, per_minute=2.0, kinds=DEFAULT_KINDS)`` draws a
seeded :class:`FaultPlan` (``FaultPlan.random(seed, duration_s, ...)``, re-exported from
``sim.faults``): about ``per_minute`` faults per simulated minute, none in the first 5 s. The same
seed gives the same faults. Lower level: ``faulty_world(world, plan)`` returns the wrapper itself
(``read_sensor()`` gives the faulty readings, ``state`` the glitched odometry; ``step`` and
``truth`` are the real world's, so collisions and clearance are always the truth).

In one process a dropout has no "missing message": the controller gets an invalid reading (NaN
distance), which is what the service hands it after a sensor gap too (it never steps the
controller without a reading; the controller's own reaction to an invalid reading is the
fallback stop inside the last safe disk).

Stand-alone figure (sequential, random obstacles): ``python -m companion.commands.faults --episodes 10
--per-minute 6`` prints the totals of the counters below over the episodes.

``episode_counters`` keys (all per episode; the campaign aggregates):

- ``faults_injected``: fault windows that took effect; ``fault_windows`` the same,
  ``by_kind`` {kind: windows};
- ``faulted_readings``: readings dropped, invalid or over-noisy; ``odometry_glitches``;
- ``recoveries``: windows after which the vehicle made >= 5 cm of progress along the boundary
  within 20 s of the window's end; ``unrecovered``: windows after which it did not;
  ``cut_by_end``: windows the episode ended in or right after (no time to judge);
  recoveries + unrecovered + cut_by_end == fault_windows;
- ``time_stopped_s``: simulated time with speed < 0.02 m/s after the vehicle first moved;
- ``collisions``, ``min_clearance_m``: from the truth, as in the episode summary.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from sim.faults import (  # noqa: F401  (re-exported: the campaign's one import)
    KINDS,
    ODOMETRY_KINDS,
    SENSOR_KINDS,
    FaultCounters,
    FaultPlan,
    FaultWindow,
    SensorFaults,
    parse_spec,
)

DEFAULT_KINDS = SENSOR_KINDS + ODOMETRY_KINDS
RECOVERY_PROGRESS_M = 0.05
RECOVERY_WITHIN_S = 20.0
STOPPED_MPS = 0.02


class FaultyWorld:
    """A ``sim.world.World`` seen through a faulty sensor and faulty odometry."""

    def __init__(self, world: Any, plan: FaultPlan, counters: FaultCounters | None = None):
        self.world = world
        self.plan = plan
        self.counters = counters or FaultCounters()
        sp = world.sensor_params
        self.sensor_faults = SensorFaults(plan, sp.noise_bound, sp.min_distance, sp.max_distance, self.counters)
        self._odo_rng = np.random.default_rng([plan.seed, 0x0D0])
        self._odo_seen: set = set()
        self._glitch: tuple[float, Any, Any] | None = None  # (t, true state, glitched state)

    def __getattr__(self, name: str) -> Any:  # obstacle, spec, sensor_params, ...
        return getattr(self.world, name)

    def read_sensor(self) -> Any:
        from sim.sensor import SensorReading

        r = self.world.read_sensor()
        out = self.sensor_faults.apply(r, self.world.state.t)
        if out is None:  # dropout: nothing arrived -> an invalid reading for the controller
            return SensorReading(d_meas=math.nan, side=r.side, valid=False, true_distance=r.true_distance)
        return out

    @property
    def state(self) -> Any:
        s = self.world.state
        w = self.plan.active("odometry", s.t)
        if w is None:
            return s
        if self._glitch is None or self._glitch[1] is not s:
            if w not in self._odo_seen:
                self.counters.started(w, self._odo_seen)
            self.counters.odometry_glitches += 1
            a = float(self._odo_rng.uniform(-math.pi, math.pi))
            g = replace(s, x=s.x + w.magnitude * math.cos(a), y=s.y + w.magnitude * math.sin(a))
            self._glitch = (s.t, s, g)
        return self._glitch[2]

    def step(self, v_cmd: float, yaw_rate_cmd: float, dt: float) -> None:
        self.world.step(v_cmd, yaw_rate_cmd, dt)

    def truth(self) -> Any:
        return self.world.truth()


def faulty_world(world: Any, plan: FaultPlan) -> FaultyWorld:
    return FaultyWorld(world, plan)


class FaultInjection:
    """``world_wrapper`` for ``run_episode``: wraps the episode's world, keeps what it injected."""

    def __init__(self, plan: FaultPlan):
        self.plan = plan
        self.counters = FaultCounters()
        self.world: FaultyWorld | None = None

    def __call__(self, world: Any) -> FaultyWorld:
        self.world = FaultyWorld(world, self.plan, self.counters)
        return self.world


def run_episode_kwargs(
    seed: int, *, duration_s: float = 3600.0, per_minute: float = 2.0, kinds: tuple[str, ...] = DEFAULT_KINDS
) -> dict[str, Any]:
    """Keyword arguments for ``closed_loop.run_episode`` that inject random faults (seeded)."""
    plan = FaultPlan.random(int(seed), duration_s, kinds=kinds, per_minute=per_minute)
    return {"world_wrapper": FaultInjection(plan)}


def episode_counters(kwargs_or_injection: Any, result: Any) -> dict[str, Any]:
    """Per-episode fault figures (keys in the module docstring)."""
    inj = kwargs_or_injection
    if isinstance(inj, dict):
        inj = inj["world_wrapper"]
    recs = result.records
    s = result.summary
    t = np.array([r.t for r in recs]) if recs else np.zeros(0)
    prog = np.array([r.progress_m for r in recs]) if recs else np.zeros(0)
    v = np.array([r.v for r in recs]) if recs else np.zeros(0)
    t_end = float(s.get("sim_time_s", t[-1] if t.size else 0.0))
    # the windows that took effect (met a reading or a pose before the episode ended)
    seen = set()
    if inj.world is not None:
        seen = inj.world.sensor_faults._seen | inj.world._odo_seen
    started = sorted(seen, key=lambda w: (w.start_s, w.kind))
    recoveries = unrecovered = cut = 0
    for w in started:
        after = np.nonzero(t >= w.end_s)[0]
        if after.size == 0 or t_end - w.end_s < 1.0:
            cut += 1
            continue
        p0 = prog[after[0]]
        within = after[t[after] <= w.end_s + RECOVERY_WITHIN_S]
        if within.size and float(prog[within].max()) >= p0 + RECOVERY_PROGRESS_M:
            recoveries += 1
        elif t_end - w.end_s < RECOVERY_WITHIN_S:
            cut += 1
        else:
            unrecovered += 1
    moved = np.nonzero(v > 0.05)[0]
    stopped = 0.0
    if moved.size and t.size > 1:
        dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
        k0 = moved[0]
        stopped = float(dt[k0:][v[k0:] < STOPPED_MPS].sum())
    c = inj.counters
    return {
        "faults_injected": len(started),
        "fault_windows": len(started),
        "by_kind": dict(c.windows_started),
        "faulted_readings": c.readings_dropped + c.readings_invalid + c.readings_overnoise,
        "odometry_glitches": c.odometry_glitches,
        "recoveries": recoveries,
        "unrecovered": unrecovered,
        "cut_by_end": cut,
        "time_stopped_s": stopped,
        "collisions": int(s["collisions"]),
        "min_clearance_m": float(s["min_clearance_m"]),
    }


def run_fault_episodes(
    episodes: int,
    *,
    particles: int = 300,
    laps: float = 1.0,
    per_minute: float = 4.0,
    seed0: int = 0,
    scenario: str | None = None,
) -> dict[str, Any]:
    """Seeded episodes with random faults (random obstacles unless ``scenario``), one process;
    the per-episode counters and their totals. What ``python -m companion.commands.faults`` prints."""
    from dataclasses import replace as _replace

    from companion.commands.closed_loop import run_episode
    from companion.core.config import Params, with_overrides
    from sim.scenarios import get_scenario, random_obstacle

    params = with_overrides(Params(), {"estimator.n_particles": int(particles)})
    rows = []
    for seed in range(seed0, seed0 + episodes):
        spec = get_scenario(scenario) if scenario else random_obstacle(seed)
        kw = run_episode_kwargs(seed, per_minute=per_minute)
        res = run_episode(
            spec, _replace(params, direction=spec.direction), seed=seed, laps=laps, stop_on_stall_s=60.0, **kw
        )
        c = episode_counters(kw, res)
        c.update(seed=seed, completed=bool(res.summary["progress_m"] >= laps * res.summary["perimeter_m"] - 1e-9))
        rows.append(c)
    total = {
        k: sum(r[k] for r in rows)
        for k in (
            "faults_injected",
            "faulted_readings",
            "odometry_glitches",
            "recoveries",
            "unrecovered",
            "cut_by_end",
            "collisions",
        )
    }
    total.update(
        episodes=len(rows),
        completed=sum(r["completed"] for r in rows),
        time_stopped_s=sum(r["time_stopped_s"] for r in rows),
        min_clearance_m=min((r["min_clearance_m"] for r in rows), default=math.nan),
    )
    return {"total": total, "episodes": rows}


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    p = argparse.ArgumentParser(
        prog="python -m companion.commands.faults",
        description="one-process episodes with random sensor and odometry faults",
    )
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--particles", type=int, default=300)
    p.add_argument("--laps", type=float, default=1.0)
    p.add_argument("--per-minute", type=float, default=4.0, help="faults per simulated minute (default 4)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--scenario", default=None, help="built-in scenario (default: random obstacles)")
    args = p.parse_args(argv)
    r = run_fault_episodes(
        args.episodes,
        particles=args.particles,
        laps=args.laps,
        per_minute=args.per_minute,
        seed0=args.seed,
        scenario=args.scenario,
    )
    print(json.dumps(r["total"]))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
