"""``companion campaign``: many seeded closed-loop episodes in parallel, one JSON line each.

Episode i of a campaign with ``--seed S`` runs on ``sim.scenarios.random_obstacle(S + i)`` (a
seeded obstacle meeting the paper's assumptions, with its own start pose and direction), or on the
named ``--scenario`` / ``--obstacle``, with ``S + i`` seeding the sensor noise and the controller,
exactly as ``companion simulate --seed S+i`` does. So every episode replays alone: for each failure
the summary prints a ``companion simulate`` command, and a random obstacle is written as an obstacle
file next to the JSON-lines output (``<out>.obstacles/seed-<n>.json``).

Episodes run in a ``multiprocessing`` pool with the ``spawn`` start method (no forked numba or
thread state); workers get ``NUMBA_NUM_THREADS=1`` so W processes use W cores instead of W x the
numba pool, and the numba kernels are ``cache=True`` so a worker is ready in well under a second
once the cache is warm. Results are appended to ``--out`` as they arrive (one object per line,
flushed), so a killed campaign loses at most the episodes in flight and ``--resume`` skips every
seed already in the file.

An episode ends after ``--laps`` laps, at the time limit (default 120 s + laps x perimeter / 0.1 m/s,
as ``run_episode``), or after ``--stall-s`` (60 s) without 5 cm of progress. ``completed`` means
all laps within the limit; ``collisions`` counts control periods during which the true distance
fell below d0 (sub-step resolution, ``sim.world``).

``--tune-speed`` (baselines): bisection over the constant speed on the campaign's obstacle set for
the fastest speed with zero collisions in every episode. Collisions are assumed to appear
monotonically with speed (checked afterwards: the chosen speed's campaign is the last probe that
passed, and the report lists every probe). A probe stops at its first collision.

Library use: ``run_campaign(jobs, workers, out_path, ...)`` and ``summarize(records)``; the CLI is
``add_arguments`` / ``run``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterable

STALL_S = 60.0  # s without 5 cm of progress that ends an episode (not completed)

# ---------------------------------------------------------------------------------------------
# one episode (runs in a worker)


def _init_worker() -> None:
    os.environ["NUMBA_NUM_THREADS"] = "1"


def _make_spec(job: dict):
    if job.get("obstacle_file"):
        from sim.obstacles import load_obstacle

        return load_obstacle(job["obstacle_file"])
    if job.get("scenario"):
        from sim.scenarios import get_scenario

        return get_scenario(job["scenario"])
    from sim.scenarios import random_obstacle

    return random_obstacle(job["seed"])


def _run_with_kwargs(spec, params, job: dict):
    """``run_episode`` with the baseline's gains passed through.

    ``closed_loop.make_controller`` forwards keyword arguments only to ``pf``; until it forwards
    them to ``baselines.make`` too, this worker-local shim does (workers are single-threaded and
    the original is restored)."""
    from companion import closed_loop

    kw = dict(job.get("controller_kwargs") or {})
    run_kw = dict(job.get("run_kwargs") or {})
    args = dict(seed=job["seed"], laps=job["laps"], controller=job["controller"], noise=job["noise"],
                max_time=job.get("max_time"), stop_on_stall_s=job.get("stall_s"), **run_kw)
    if job["controller"] == "pf" or not kw:
        return closed_loop.run_episode(spec, params, controller_kwargs=kw or None, **args)
    from companion import baselines

    original = closed_loop.make_controller

    def make_controller(name, params, seed, **kwargs):
        if name == "pf":
            return original(name, params, seed, **kwargs)
        return baselines.make(name, params, seed=seed, **kwargs)

    closed_loop.make_controller = make_controller
    try:
        return closed_loop.run_episode(spec, params, controller_kwargs=kw, **args)
    finally:
        closed_loop.make_controller = original


def run_one(job: dict) -> dict:
    """Run one episode described by ``job`` (a plain dict, picklable) and return its JSON record."""
    wall0 = time.perf_counter()
    spec = _make_spec(job)
    fault_kw = None
    if job.get("faults"):
        from companion import faults  # checked at the edge; see run()

        fault_kw = faults.run_episode_kwargs(job["seed"])
        job = {**job, "run_kwargs": {**(job.get("run_kwargs") or {}), **fault_kw}}
    res = _run_with_kwargs(spec, job["params"], job)
    s = res.summary
    rec = res.records
    path = 0.0
    for a, b in zip(rec, rec[1:]):
        path += math.hypot(b.x - a.x, b.y - a.y)
    target = job["laps"] * s["perimeter_m"]
    completed = s["progress_m"] >= target - 1e-9
    out = {
        "seed": job["seed"],
        "controller": job["controller"],
        "scenario": spec.name,
        "direction": spec.direction,
        "completed": bool(completed),
        "collisions": int(s["collisions"]),
        "min_clearance_m": s["min_clearance_m"],
        "lap_time_s": s["lap_time_s"],
        "mean_speed_mps": s["mean_speed_mps"],
        "path_length_m": path,
        "depletions": int(s["depletions"]),
        "fallbacks": int(s["fallbacks"]),
        "recoveries": int(s.get("recoveries", 0)),
        "progress_m": s["progress_m"],
        "perimeter_m": s["perimeter_m"],
        "laps": s["laps"],
        "sim_time_s": s["sim_time_s"],
        "stalled": bool(not completed and s["max_stall_s"] >= (job.get("stall_s") or math.inf) - 0.15),
        "max_stall_s": s["max_stall_s"],
        "update_ms_p50": s["update_ms_p50"],
        "update_ms_p99": s["update_ms_p99"],
        "particles": s["particles"] if job["controller"] == "pf" else None,
        "speed_mps": (job.get("controller_kwargs") or {}).get("speed"),
        "noise_m": job["noise"],
        "wall_time_s": time.perf_counter() - wall0,
    }
    if fault_kw is not None:
        out["faults"] = faults.episode_counters(fault_kw, res)
    if not completed or out["collisions"] > 0:
        out["_obstacle"] = spec.to_dict()
    return _clean(out)


def _clean(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


# ---------------------------------------------------------------------------------------------
# the driver


def read_records(path: Path) -> list[dict]:
    """Episode records already in ``path`` (unparsable lines, e.g. a line cut by a kill, skipped)."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict) and "seed" in obj:
            out.append(obj)
    return out


def obstacle_dir(out_path: Path) -> Path:
    return out_path.with_name(out_path.name + ".obstacles")


def run_campaign(
    jobs: list[dict],
    workers: int,
    out_path: Path | None,
    *,
    progress: bool = False,
    stop: Callable[[dict], bool] | None = None,
) -> tuple[list[dict], float]:
    """Run ``jobs`` on ``workers`` processes; append each record to ``out_path`` as it arrives.

    Returns (records in completion order, wall time in s). ``stop(record)`` True ends the campaign
    early (the pool is terminated; episodes in flight are lost)."""
    t0 = time.perf_counter()
    records: list[dict] = []
    if not jobs:
        return records, 0.0
    fh = None
    if out_path is not None:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(out_path, "a", encoding="utf-8")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="ep", desc=f"campaign {jobs[0]['controller']}", file=sys.stderr)

    def handle(rec: dict) -> bool:
        obst = rec.pop("_obstacle", None)
        if obst is not None and out_path is not None and rec.get("scenario", "").startswith("random-"):
            d = obstacle_dir(out_path)
            d.mkdir(parents=True, exist_ok=True)
            f = d / f"seed-{rec['seed']}.json"
            f.write_text(json.dumps(obst, indent=1) + "\n", encoding="utf-8")
            rec["obstacle_file"] = str(f)
        records.append(rec)
        if fh is not None:
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
        if bar is not None:
            bar.update(1)
            fails = sum(1 for r in records if not r["completed"] or r["collisions"])
            bar.set_postfix(fail=fails, refresh=False)
        return bool(stop and stop(rec))

    try:
        if workers <= 1:
            for job in jobs:
                if handle(run_one(job)):
                    break
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            saved = os.environ.get("NUMBA_NUM_THREADS")
            os.environ["NUMBA_NUM_THREADS"] = "1"  # inherited by the spawned workers only
            try:
                pool = ctx.Pool(processes=min(workers, len(jobs)), initializer=_init_worker)
            finally:
                if saved is None:
                    os.environ.pop("NUMBA_NUM_THREADS", None)
                else:
                    os.environ["NUMBA_NUM_THREADS"] = saved
            try:
                for rec in pool.imap_unordered(run_one, jobs, chunksize=1):
                    if handle(rec):
                        pool.terminate()
                        break
                else:
                    pool.close()
            except BaseException:
                pool.terminate()
                raise
            finally:
                pool.join()
    finally:
        if bar is not None:
            bar.close()
        if fh is not None:
            fh.close()
    return records, time.perf_counter() - t0


def _pct(values: list[float], q: float) -> float | None:
    vals = sorted(v for v in values if v is not None and math.isfinite(v))
    if not vals:
        return None
    import numpy as np

    return float(np.percentile(vals, q))


def replay_command(rec: dict, base: dict) -> str:
    """The ``companion simulate`` command that reruns episode ``rec`` alone."""
    parts = ["companion simulate"]
    if rec.get("obstacle_file"):
        parts.append(f"--obstacle {rec['obstacle_file']}")
    elif base.get("obstacle_file"):
        parts.append(f"--obstacle {base['obstacle_file']}")
    else:
        parts.append(f"--scenario {rec.get('scenario')}")
    parts.append(f"--seed {rec['seed']} --controller {rec['controller']} --noise {rec['noise_m']}")
    if base.get("particles") is not None and rec["controller"] == "pf":
        parts.append(f"--particles {base['particles']}")
    if base.get("config"):
        parts.append(f"--config {base['config']}")
    if base.get("paper_literal"):
        parts.append("--paper-literal")
    if base.get("fast"):
        parts.append("--fast")
    if base.get("laps", 1.0) != 1.0:
        parts.append(f"--laps {base['laps']}")
    if base.get("max_time") is not None:
        parts.append(f"--max-time {base['max_time']}")
    cmd = " ".join(parts)
    if rec.get("speed_mps") is not None and rec["controller"] != "pf":
        from companion.baselines import DEFAULT_SPEED

        if abs(rec["speed_mps"] - DEFAULT_SPEED.get(rec["controller"], math.nan)) > 1e-9:
            cmd += f"  # at speed {rec['speed_mps']} m/s (simulate runs the default {DEFAULT_SPEED[rec['controller']]})"
    return cmd


def summarize(records: list[dict], base: dict | None = None, wall_time_s: float | None = None) -> dict[str, Any]:
    """Campaign summary over episode records (the JSON lines)."""
    base = base or {}
    n = len(records)
    completed = [r for r in records if r["completed"]]
    collided = [r for r in records if r["collisions"] > 0]
    clear = [r["min_clearance_m"] for r in records]
    failed = sorted((r for r in records if not r["completed"] or r["collisions"] > 0), key=lambda r: r["seed"])
    s: dict[str, Any] = {
        "controller": records[0]["controller"] if records else base.get("controller"),
        "episodes": n,
        "completed": len(completed),
        "completion_rate": len(completed) / n if n else None,
        "collisions": len(collided),
        "collision_periods": sum(r["collisions"] for r in records),
        "min_clearance_m": min((c for c in clear if c is not None), default=None),
        "min_clearance_m_p1": _pct(clear, 1),
        "min_clearance_m_p5": _pct(clear, 5),
        "min_clearance_m_p50": _pct(clear, 50),
        "lap_time_s_p50": _pct([r["lap_time_s"] for r in completed], 50),
        "lap_time_s_mean": (sum(r["lap_time_s"] for r in completed) / len(completed)) if completed else None,
        "mean_speed_mps": (sum(r["mean_speed_mps"] for r in records) / n) if n else None,
        "path_length_m_p50": _pct([r["path_length_m"] for r in records], 50),
        "depletions": sum(r["depletions"] for r in records),
        "episodes_with_depletions": sum(1 for r in records if r["depletions"]),
        "fallbacks": sum(r["fallbacks"] for r in records),
        "stalled": sum(1 for r in records if r.get("stalled")),
        "episode_wall_s_mean": (sum(r["wall_time_s"] for r in records) / n) if n else None,
        "failed_seeds": [
            {
                "seed": r["seed"],
                "reason": "collision" if r["collisions"] else ("stalled" if r.get("stalled") else "time limit"),
                "collisions": r["collisions"],
                "laps": r["laps"],
                "replay": replay_command(r, base),
            }
            for r in failed
        ],
    }
    fault_recs = [r["faults"] for r in records if isinstance(r.get("faults"), dict)]
    if fault_recs:  # sum the numeric per-episode fault counters (companion.faults.episode_counters)
        agg: dict[str, float] = {}
        for fr in fault_recs:
            for k, v in fr.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ("collisions", "min_clearance_m"):
                    agg[k] = agg.get(k, 0) + v
        s["faults"] = agg
    if wall_time_s is not None:
        s["wall_time_s"] = wall_time_s
    return s


def format_summary(s: dict) -> str:
    def f(x, fmt):
        return "n/a" if x is None else format(x, fmt)

    lines = [
        f"campaign {s.get('controller')}: {s['episodes']} episodes"
        + (f" in {s['wall_time_s']:.0f} s wall" if s.get("wall_time_s") is not None else ""),
        f"  completion {f(s['completion_rate'], '.3f')} ({s['completed']}/{s['episodes']})  "
        f"collisions {s['collisions']} episodes ({s['collision_periods']} periods)  stalled {s['stalled']}",
        f"  min clearance {f(s['min_clearance_m'], '.3f')} m (p1 {f(s['min_clearance_m_p1'], '.3f')}, "
        f"p5 {f(s['min_clearance_m_p5'], '.3f')}, p50 {f(s['min_clearance_m_p50'], '.3f')})",
        f"  lap time p50 {f(s['lap_time_s_p50'], '.1f')} s  mean speed {f(s['mean_speed_mps'], '.3f')} m/s  "
        f"path p50 {f(s['path_length_m_p50'], '.1f')} m",
        f"  depletions {s['depletions']} (in {s['episodes_with_depletions']} episodes)  fallbacks {s['fallbacks']}",
    ]
    for fs in s["failed_seeds"][:50]:
        lines.append(f"  failed seed {fs['seed']} ({fs['reason']}): {fs['replay']}")
    if len(s["failed_seeds"]) > 50:
        lines.append(f"  ... {len(s['failed_seeds']) - 50} more failed seeds in the JSON summary")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    from companion.simulate import add_scenario_arguments

    add_scenario_arguments(p)
    p.set_defaults(scenario=None)  # no --scenario means random obstacles
    for action in p._actions:  # the shared option's help names simulate's default
        if action.dest == "scenario":
            action.help = "run every episode on this library scenario (default: random obstacles)"
        elif action.dest == "seed":
            action.help = "first seed: episode i uses random_obstacle(seed + i) and seed + i for noise and filter (default 0)"
    p.add_argument("--random", action="store_true", help="seeded random obstacles, random_obstacle(seed + i) (the default)")
    p.add_argument("--episodes", type=int, default=100, help="number of episodes (default 100)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    p.add_argument("--laps", type=float, default=1.0, help="laps per episode (default 1)")
    p.add_argument("--max-time", type=float, help="simulated time limit per episode in s (default 120 + laps * perimeter / 0.1)")
    p.add_argument("--stall-s", type=float, default=STALL_S, help=f"end an episode after this long without progress (default {STALL_S:.0f} s)")
    p.add_argument("--out", metavar="FILE.jsonl", help="episode records, appended (default logs/campaign-<controller>-<time>.jsonl)")
    p.add_argument("--resume", action="store_true", help="skip seeds already in --out")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object (last line)")
    p.add_argument("--faults", action="store_true", help="inject faults in every episode (needs companion.faults)")
    p.add_argument("--tune-speed", action="store_true", help="bisect the baseline's fastest collision-free constant speed")
    p.add_argument("--speed-min", type=float, default=0.1, help="tuning: lowest speed in m/s (default 0.1)")
    p.add_argument("--speed-tol", type=float, default=0.025, help="tuning: bisection tolerance in m/s (default 0.025)")


def _check_args(args) -> None:
    from companion.cli import UsageError

    if args.episodes < 1:
        raise UsageError("--episodes must be >= 1")
    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.noise < 0:
        raise UsageError("--noise must be >= 0")
    if args.random and (args.scenario or args.obstacle):
        raise UsageError("--random and --scenario/--obstacle exclude each other")
    if args.resume and not args.out:
        raise UsageError("--resume needs --out FILE.jsonl (the campaign to resume)")
    if args.controller == "pf" and (args.speed is not None or args.tune_speed):
        raise UsageError("--speed and --tune-speed are for the baselines (pf adapts its speed)")
    if args.laps <= 0:
        raise UsageError("--laps must be > 0")
    if args.faults:
        try:
            from companion import faults
        except ImportError:
            raise UsageError("--faults needs fault injection (companion.faults), which is not in this checkout yet") from None
        if not hasattr(faults, "run_episode_kwargs"):
            raise UsageError("--faults: companion.faults has no run_episode_kwargs(seed) -> dict hook for campaigns")


def _jobs(args, params, speed: float | None, seeds: Iterable[int]) -> list[dict]:
    kw = {"speed": speed} if speed is not None else {}
    return [
        {
            "seed": s, "controller": args.controller, "params": params, "noise": args.noise, "laps": args.laps,
            "max_time": args.max_time, "stall_s": args.stall_s, "controller_kwargs": kw,
            "scenario": None if args.obstacle else args.scenario,
            "obstacle_file": str(Path(args.obstacle).resolve()) if args.obstacle else None,
            "faults": bool(args.faults),
        }
        for s in seeds
    ]


def _base(args) -> dict:
    return {"controller": args.controller, "particles": args.particles, "config": args.config,
            "paper_literal": args.paper_literal, "fast": getattr(args, "fast", False), "laps": args.laps, "max_time": args.max_time,
            "obstacle_file": args.obstacle}


def run(args) -> int:
    from companion.simulate import load_params

    _check_args(args)
    params = load_params(args)
    if args.obstacle:
        from sim.obstacles import load_obstacle

        load_obstacle(args.obstacle)  # a bad file is one clear error here, not one per worker
    elif args.scenario:
        from sim.scenarios import get_scenario

        get_scenario(args.scenario)
    progress = sys.stderr.isatty()
    seeds = list(range(args.seed, args.seed + args.episodes))
    if args.tune_speed:
        return _tune(args, params, seeds, progress)
    speed = args.speed
    if args.controller != "pf":
        from companion import baselines

        speed = speed if speed is not None else baselines.DEFAULT_SPEED[args.controller]
        baselines.make(args.controller, params, speed=speed)  # validate gains at the edge
    if args.out:
        out = Path(args.out)
    else:
        out = Path("logs") / f"campaign-{args.controller}-{datetime.now().strftime('%Y%m%d-%H%M%S')}.jsonl"
    done = {r["seed"]: r for r in read_records(out)} if args.resume else {}
    todo = [s for s in seeds if s not in done]
    new, wall = run_campaign(_jobs(args, params, speed, todo), args.workers, out, progress=progress)
    by_seed = {**{s: done[s] for s in seeds if s in done}, **{r["seed"]: r for r in new}}
    records = [by_seed[s] for s in seeds if s in by_seed]
    summary = summarize(records, _base(args), wall)
    summary.update({"out": str(out), "resumed": len(seeds) - len(todo), "ran": len(new), "workers": args.workers,
                    "seed": args.seed, "noise_m": args.noise, "speed_mps": speed,
                    "particles": params.estimator.n_particles if args.controller == "pf" else None})
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
        print(f"  records {out}")
    return 0


def _tune(args, params, seeds: list[int], progress: bool) -> int:
    """Bisection over the constant speed for the fastest with zero collisions on ``seeds``."""
    from companion.cli import UsageError

    v_max = params.vehicle.v_max
    lo, hi = args.speed_min, v_max
    if not 0 < lo < hi:
        raise UsageError(f"--speed-min must be in (0, v_max = {v_max})")
    out_dir = Path(args.out).parent if args.out else Path("logs")
    stem = Path(args.out).stem if args.out else f"tune-{args.controller}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    probes: list[dict] = []

    def probe(v: float) -> dict:
        out = out_dir / f"{stem}-v{v:.3f}.jsonl"
        if out.exists():
            out.unlink()
        recs, wall = run_campaign(_jobs(args, params, v, seeds), args.workers, out, progress=progress,
                                  stop=lambda r: r["collisions"] > 0)
        s = summarize(recs, _base(args), wall)
        res = {"speed_mps": round(v, 4), "episodes_run": len(recs), "collision_free": s["collisions"] == 0 and len(recs) == len(seeds),
               "completion_rate": s["completion_rate"], "min_clearance_m": s["min_clearance_m"],
               "lap_time_s_p50": s["lap_time_s_p50"], "wall_time_s": wall, "out": str(out),
               "first_collision_seed": next((r["seed"] for r in recs if r["collisions"]), None)}
        probes.append(res)
        if not args.json:
            print(f"  speed {v:.3f} m/s: {'collision-free' if res['collision_free'] else 'collision at seed ' + str(res['first_collision_seed'])}"
                  f" ({len(recs)} episodes, {wall:.0f} s)", flush=True)
        return res

    best = None
    top = probe(hi)
    if top["collision_free"]:
        best = top
    else:
        bottom = probe(lo)
        if bottom["collision_free"]:
            best = bottom
            while hi - lo > args.speed_tol:
                mid = 0.5 * (lo + hi)
                r = probe(mid)
                if r["collision_free"]:
                    lo, best = mid, r
                else:
                    hi = mid
    result = {"controller": args.controller, "episodes": len(seeds), "seed": args.seed, "noise_m": args.noise,
              "tuned_speed_mps": best["speed_mps"] if best else None, "at_tuned": best, "probes": probes}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"tuned {args.controller}: fastest collision-free speed "
              f"{'none >= ' + str(lo) if best is None else format(best['speed_mps'], '.3f') + ' m/s'}"
              f" over {len(seeds)} episodes (seed {args.seed})")
    return 0
