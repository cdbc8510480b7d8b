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

Engines: without ``--scheduler`` the local pool above; with ``--scheduler tcp://HOST:PORT`` the
episodes run on a Dask distributed cluster (``companion.commands.cluster``), one task per episode, with the
same ``run_one`` and so the same record per episode (timings aside). Either engine streams records
into the same JSON-lines file and never writes an episode key twice; ``--resume`` skips the keys
already in the file whichever engine wrote them.

Sweeps: ``--sweep KEY=V1,V2,...`` (repeatable; KEY a ``Params`` field, dotted or by its unique
name, or ``noise``) runs the campaign for every combination of the values; each record carries its
combination under ``"sweep"`` and the episode key is (seed, combination). The summary gives one
entry per combination and ``--plot`` draws lap time and min clearance against the swept values.

Library use: ``run_campaign(jobs, workers, out_path, ...)`` and ``summarize(records)``; the CLI is
``add_arguments`` / ``run``.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import fields
from datetime import datetime
from pathlib import Path
from typing import Any

from companion.commands.episode import (  # noqa: F401  (run_one, code_fingerprint: the campaign's API)
    STALL_S,
    _clean,
    _init_worker,
    code_fingerprint,
    episode_key,
    run_one,
)

# ---------------------------------------------------------------------------------------------
# the driver


def read_records(path: Path) -> list[dict]:
    """Episode records already in ``path`` (unparsable lines, e.g. a line cut by a kill, skipped)."""
    out: list[dict] = []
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
    client: Any = None,
    written: set | None = None,
) -> tuple[list[dict], float]:
    """Run ``jobs`` on ``workers`` local processes, or on the Dask cluster of ``client`` (a
    ``distributed.Client``, see ``companion.commands.cluster``); append each record to ``out_path`` as it
    arrives.

    Returns (records in completion order, wall time in s). ``stop(record)`` True ends the campaign
    early (the pool is terminated or the cluster's tasks cancelled; episodes in flight are lost).
    ``written``: episode keys (``episode_key``) already in ``out_path``; a record whose key is in
    it, or was already written by this call, is neither written nor returned again."""
    t0 = time.perf_counter()
    records: list[dict] = []
    if not jobs:
        return records, 0.0
    written = set() if written is None else set(written)
    fh = None
    if out_path is not None:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(out_path, "a", encoding="utf-8")
        _lock(fh, out_path)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="ep", desc=f"campaign {jobs[0]['controller']}", file=sys.stderr)

    def handle(rec: dict) -> bool:
        key = episode_key(rec)
        if key in written:  # an episode delivered twice is recorded once
            return False
        written.add(key)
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
        if client is not None:
            from companion.commands import cluster

            results = cluster.map_unordered(client, cluster.run_episode_task, jobs)
            try:
                for rec in results:
                    if handle(rec):
                        break
            finally:
                results.close()  # cancels what is still queued or running
        elif workers <= 1:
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


class FileBusy(RuntimeError):
    """Another campaign is appending to the same JSON-lines file."""


def _lock(fh, path: Path) -> None:
    """An exclusive advisory lock on the records file for the campaign's life: two campaigns
    appending to one file would each miss the other's episodes and write some twice."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise FileBusy(f"{path}: another campaign is writing to this file") from None


def _pct(values: Iterable[float | None], q: float) -> float | None:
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
    if rec.get("model"):
        parts.append(f"--model {rec['model']}")
    if rec.get("wind"):
        parts.append("--wind " + ",".join(f"{x:g}" for x in rec["wind"]))
    if base.get("particles") is not None and rec["controller"] == "pf":
        parts.append(f"--particles {base['particles']}")
    if base.get("config"):
        parts.append(f"--config {base['config']}")
    if base.get("paper_literal"):
        parts.append("--paper-literal")
    if base.get("unfiltered"):
        parts.append("--unfiltered")
    if base.get("laps", 1.0) != 1.0:
        parts.append(f"--laps {base['laps']}")
    if base.get("max_time") is not None:
        parts.append(f"--max-time {base['max_time']}")
    cmd = " ".join(parts)
    if rec.get("speed_mps") is not None and rec["controller"] != "pf":
        from companion.core.baselines import DEFAULT_SPEED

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
        # the standoff after the approach, medians over the episodes that have it (older records do not)
        "standoff_rms_m_p50": _pct([r.get("standoff_rms_m") for r in records], 50),
        "standoff_p95_m_p50": _pct([r.get("standoff_p95_m") for r in records], 50),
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
    if fault_recs:  # sum the numeric per-episode fault counters (companion.commands.faults.episode_counters)
        agg: dict[str, float] = {}
        for fr in fault_recs:
            for k, v in fr.items():
                if (
                    isinstance(v, (int, float))
                    and not isinstance(v, bool)
                    and k not in ("collisions", "min_clearance_m")
                ):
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
        f"  standoff p50 over the episodes: RMS {f(s.get('standoff_rms_m_p50'), '.3f')} m, "
        f"p95 {f(s.get('standoff_p95_m_p50'), '.3f')} m",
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
    from companion.commands.simulate import add_scenario_arguments

    add_scenario_arguments(p)
    p.set_defaults(scenario=None)  # no --scenario means random obstacles
    for action in p._actions:  # the shared option's help names simulate's default
        if action.dest == "scenario":
            action.help = "run every episode on this library scenario (default: random obstacles)"
        elif action.dest == "seed":
            action.help = (
                "first seed: episode i uses random_obstacle(seed + i) and seed + i for noise and filter (default 0)"
            )
    p.add_argument(
        "--random", action="store_true", help="seeded random obstacles, random_obstacle(seed + i) (the default)"
    )
    p.add_argument(
        "--models",
        metavar="A,B,...",
        default=None,
        help="vehicle models mixed over the episodes: episode with seed n flies the (n mod k)-th of the k "
        "(sim.vehicle_models; --wind applies to the copters among them); recorded per episode",
    )
    p.add_argument("--episodes", type=int, default=100, help="number of episodes (default 100)")
    p.add_argument("--workers", type=int, help="local worker processes (default: all cores; not with --scheduler)")
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run the episodes on this Dask distributed scheduler's workers instead of local processes",
    )
    p.add_argument("--laps", type=float, default=1.0, help="laps per episode (default 1)")
    p.add_argument(
        "--max-time", type=float, help="simulated time limit per episode in s (default 120 + laps * perimeter / 0.1)"
    )
    p.add_argument(
        "--stall-s",
        type=float,
        default=STALL_S,
        help=f"end an episode after this long without progress (default {STALL_S:.0f} s)",
    )
    p.add_argument(
        "--out",
        metavar="FILE.jsonl",
        help="episode records, appended (default logs/campaign-<controller>-<time>.jsonl)",
    )
    p.add_argument("--resume", action="store_true", help="skip seeds already in --out")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object (last line)")
    p.add_argument(
        "--faults", action="store_true", help="inject faults in every episode (needs companion.commands.faults)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="parameter override, e.g. planner.j_max=10 or d_des=1.2 (repeatable)",
    )
    p.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="run the campaign for every combination of these values (repeatable; KEY a parameter as "
        "for --set, or noise)",
    )
    p.add_argument(
        "--plot", metavar="FILE.png", help="with --sweep: lap time and min clearance against the swept values"
    )
    p.add_argument(
        "--tune-speed", action="store_true", help="bisect the baseline's fastest collision-free constant speed"
    )
    p.add_argument("--speed-min", type=float, default=0.1, help="tuning: lowest speed in m/s (default 0.1)")
    p.add_argument("--speed-tol", type=float, default=0.025, help="tuning: bisection tolerance in m/s (default 0.025)")


def _check_args(args) -> None:
    from companion.cli import UsageError

    if args.episodes < 1:
        raise UsageError("--episodes must be >= 1")
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.workers is not None and args.scheduler:
        raise UsageError("--workers is for the local engine; with --scheduler the cluster's workers run the episodes")
    if args.plot and not args.sweep:
        raise UsageError("--plot draws a sweep: it needs --sweep")
    if args.tune_speed and args.sweep:
        raise UsageError("--tune-speed and --sweep exclude each other")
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
            from companion.commands import faults
        except ImportError:
            raise UsageError(
                "--faults needs fault injection (companion.commands.faults), which is not in this checkout yet"
            ) from None
        if not hasattr(faults, "run_episode_kwargs"):
            raise UsageError(
                "--faults: companion.commands.faults has no run_episode_kwargs(seed) -> dict hook for campaigns"
            )


def episode_models(args) -> list[str] | None:
    """The --models list (validated), or None."""
    if not getattr(args, "models", None):
        return None
    from companion.cli import UsageError
    from companion.commands.simulate import wind_of
    from sim.vehicle_models import COPTERS, get_model

    names = [m.strip() for m in args.models.split(",") if m.strip()]
    if not names:
        raise UsageError("--models: give at least one model")
    for name in names:
        get_model(name)  # ConfigError naming the known ones
    if getattr(args, "model", None):
        raise UsageError("--models and --model exclude each other")
    if getattr(args, "wind", None) is not None:
        wind_of(argparse.Namespace(wind=args.wind, model=next(iter(COPTERS))))  # its syntax, checked once
        if not any(n in COPTERS for n in names):
            raise UsageError(f"--wind applies to a copter model, and --models has none ({', '.join(names)})")
    return names


def _episode_vehicle(args, params, seed: int) -> tuple[Any, str | None, tuple[float, float, float] | None]:
    """(params, model name, wind) of the episode with ``seed``: --models mixes the models by seed."""
    from companion.commands.simulate import wind_of

    models = episode_models(args)
    if models is None:
        wind = wind_of(args)
        return params, getattr(args, "model", None), wind
    from sim.vehicle_models import COPTERS, parse_wind, with_model, with_wind

    name = models[seed % len(models)]
    p = with_model(params, name)
    wind = None
    if name in COPTERS and getattr(args, "wind", None) is not None:
        wind = parse_wind(args.wind)
        p = with_wind(p, wind)
    return p, name, wind


def _jobs(
    args, params, speed: float | None, seeds: Iterable[int], *, noise: float | None = None, sweep: dict | None = None
) -> list[dict]:
    kw = {"speed": speed} if speed is not None else {}
    jobs = []
    for s in seeds:
        p, model, wind = _episode_vehicle(args, params, s)
        jobs.append(_job(args, p, s, kw, noise, sweep, model, wind))
    return jobs


def _job(args, params, s: int, kw: dict, noise, sweep, model: str | None, wind) -> dict:
    return {
        "seed": s,
        "model": model,
        "wind": wind,
        "controller": args.controller,
        "params": params,
        "noise": args.noise if noise is None else noise,
        "laps": args.laps,
        "sweep": sweep or None,
        "max_time": args.max_time,
        "stall_s": args.stall_s,
        "controller_kwargs": kw,
        "scenario": None if args.obstacle else args.scenario,
        "obstacle_file": str(Path(args.obstacle).resolve()) if args.obstacle else None,
        "obstacle_data": _obstacle_data(args.obstacle) if args.obstacle else None,
        "faults": bool(args.faults),
    }


@functools.cache
def _obstacle_data(path: str):
    return json.loads(Path(path).read_text(encoding="utf-8"))


def _base(args) -> dict:
    return {
        "controller": args.controller,
        "particles": args.particles,
        "config": args.config,
        "paper_literal": args.paper_literal,
        "unfiltered": getattr(args, "unfiltered", False),
        "laps": args.laps,
        "max_time": args.max_time,
        "obstacle_file": args.obstacle,
    }


# ---------------------------------------------------------------------------------------------
# --set and --sweep


def _param_key(key: str, flag: str, *, allow_noise: bool = False) -> str:
    """The dotted Params field for ``key`` (dotted already, or a field name unique across sections)."""
    from companion.cli import UsageError
    from companion.core.config import Params

    key = key.strip()
    if allow_noise and key == "noise":
        return key
    sections = {f.name: type(getattr(Params(), f.name)) for f in fields(Params) if f.name != "direction"}
    if key == "direction":
        raise UsageError(f"{flag} direction: each obstacle sets its own travel direction")
    if "." in key:
        sec, name = key.split(".", 1)
        if sec in sections and name in {f.name for f in fields(sections[sec])}:
            return key
    else:
        hits = [f"{sec}.{key}" for sec, cls in sections.items() if key in {f.name for f in fields(cls)}]
        if len(hits) == 1:
            return hits[0]
    known = ", ".join(f"{sec}.{f.name}" for sec, cls in sections.items() for f in fields(cls))
    raise UsageError(f"{flag} {key}: not a parameter ({'or noise, ' if allow_noise else ''}known: {known})")


def _parse_value(text: str) -> Any:
    text = text.strip()
    try:
        return json.loads(text)
    except ValueError:
        return text  # e.g. distance_cost=paper, distance_quantile=none


def _split_values(text: str) -> list[str]:
    """``1,2,[3,4]`` -> ``['1', '2', '[3,4]']`` (commas inside brackets belong to a list value)."""
    out, depth, cur = [], 0, ""
    for ch in text:
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        depth += {"[": 1, "(": 1, "]": -1, ")": -1}.get(ch, 0)
        cur += ch
    out.append(cur)
    return out


def parse_set(items: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` items as dotted overrides."""
    from companion.cli import UsageError

    out = {}
    for item in items:
        key, eq, val = item.partition("=")
        if not eq or not val.strip():
            raise UsageError(f"--set {item!r}: expected KEY=VALUE")
        out[_param_key(key, "--set")] = _parse_value(val)
    return out


def parse_sweep(items: list[str]) -> list[tuple[str, list[Any]]]:
    """``--sweep KEY=V1,V2,...`` items as (dotted key or ``noise``, values), in the given order."""
    from companion.cli import UsageError

    out: list[tuple[str, list[Any]]] = []
    for item in items:
        key, eq, vals = item.partition("=")
        if not eq:
            raise UsageError(f"--sweep {item!r}: expected KEY=V1,V2,...")
        k = _param_key(key, "--sweep", allow_noise=True)
        if any(k == o for o, _ in out):
            raise UsageError(f"--sweep {k} given twice")
        values = [_parse_value(v) for v in _split_values(vals)]
        if any(v == "" for v in values):
            raise UsageError(f"--sweep {item!r}: an empty value")
        if len({json.dumps(v) for v in values}) != len(values):
            raise UsageError(f"--sweep {item!r}: a value given twice")
        out.append((k, values))
    return out


def sweep_combinations(params, sweep: list[tuple[str, list[Any]]], noise: float) -> list[tuple[dict, Any, float]]:
    """Every combination as (values by key, its Params, its noise bound), each validated: a bad
    value or combination is a ConfigError naming the field, before any episode runs."""
    from companion.core.config import ConfigError, with_overrides

    if not sweep:
        return [({}, params, noise)]
    keys = [k for k, _ in sweep]
    out = []
    for values in itertools.product(*(v for _, v in sweep)):
        combo = dict(zip(keys, values))
        over = {k: v for k, v in combo.items() if k != "noise"}
        n = combo.get("noise", noise)
        if isinstance(n, bool) or not isinstance(n, (int, float)) or not math.isfinite(n) or n < 0:
            raise ConfigError("noise", f"must be a number >= 0, got {n!r}")
        try:
            p = with_overrides(params, over) if over else params
        except ConfigError as exc:
            raise ConfigError(exc.field, f"{exc.rule} (in --sweep combination {_combo_label(combo)})") from None
        out.append((combo, p, float(n)))
    return out


def _combo_label(combo: dict) -> str:
    return " ".join(f"{k.split('.')[-1]}={v}" for k, v in combo.items())


def plot_sweep(rows: list[dict], keys: list[str], path: Path, title: str = "") -> None:
    """Lap time p50 and min clearance against the first swept key, one line per combination of
    the others; episodes with collisions marked. d0 drawn on the clearance panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_key, rest = keys[0], keys[1:]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        label = _combo_label({k: r["values"][k] for k in rest}) or None
        groups.setdefault(label or "", []).append(r)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for label, rs in groups.items():
        rs = sorted(rs, key=lambda r: r["values"][x_key])
        xs = [r["values"][x_key] for r in rs]
        lap = [math.nan if r["lap_time_s_p50"] is None else r["lap_time_s_p50"] for r in rs]
        clr = [math.nan if r["min_clearance_m"] is None else r["min_clearance_m"] for r in rs]
        (line,) = ax1.plot(xs, lap, "o-", label=label or None)
        ax2.plot(xs, clr, "o-", color=line.get_color(), label=label or None)
        for r, x, c in zip(rs, xs, clr):
            if r["collisions"]:
                ax2.plot([x], [c], "x", color="red", markersize=10, mew=2)
            if r["completion_rate"] is not None and r["completion_rate"] < 1:
                ax1.annotate(
                    f"{r['completion_rate']:.0%}",
                    (x, lap[xs.index(x)]),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=8,
                )
    d0 = rows[0].get("d0_m")
    if d0 is not None:
        ax2.axhline(d0, color="red", lw=1, ls="--", label=f"d0 = {d0} m")
    ax1.set_xlabel(x_key)
    ax2.set_xlabel(x_key)
    ax1.set_ylabel("lap time p50 (s), completed laps")
    ax2.set_ylabel("min clearance over all episodes (m)")
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    if rest or d0 is not None:
        ax2.legend(fontsize=8)
    if rest:
        ax1.legend(fontsize=8)
    fig.suptitle(title or "companion campaign --sweep", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# run


def _connect(address: str):
    from companion.cli import UsageError

    try:
        from companion.commands import cluster
    except ImportError:
        raise UsageError(
            "--scheduler needs the distributed package: pip install 'boundary-companion[cluster]'"
        ) from None
    try:
        client, info = cluster.connect(address)
    except cluster.ClusterError as exc:
        raise UsageError(f"--scheduler: {exc}") from None
    many = sorted(a for a, w in info.items() if w.get("nthreads", 1) > 1)
    if many:
        print(
            f"companion campaign: warning: {len(many)} Dask worker(s) with more than one thread (e.g. {many[0]}); "
            "one thread per worker process uses the cores best (dask worker ... --nthreads 1 --nworkers N)",
            file=sys.stderr,
        )
    return client, info


def _engine_fields(args, client, info) -> dict:
    if client is None:
        return {"engine": "local", "workers": args.workers}
    return {
        "engine": "dask",
        "scheduler": args.scheduler,
        "workers": len(info),
        "worker_threads": sum(w.get("nthreads", 1) for w in info.values()),
        "worker_warm_up_s_max": max((w.get("warm_up_s", 0.0) for w in info.values()), default=None),
    }


def run(args) -> int:
    from companion.commands.simulate import load_params
    from companion.core.config import with_overrides

    _check_args(args)
    params = load_params(args)
    if args.set:
        params = with_overrides(params, parse_set(args.set))
    sweep = parse_sweep(args.sweep)
    combos = sweep_combinations(params, sweep, args.noise)
    if args.obstacle:
        from sim.obstacles import load_obstacle

        load_obstacle(args.obstacle)  # a bad file is one clear error here, not one per worker
    elif args.scenario:
        from sim.scenarios import get_scenario

        get_scenario(args.scenario)
    speed = args.speed
    if args.controller != "pf" and not args.tune_speed:
        from companion.core import baselines

        speed = speed if speed is not None else baselines.DEFAULT_SPEED[args.controller]
        for _, p, _ in combos:
            baselines.make(args.controller, p, speed=speed)  # validate gains at the edge
    if args.workers is None and not args.scheduler:
        args.workers = os.cpu_count() or 1
    progress = sys.stderr.isatty()
    seeds = list(range(args.seed, args.seed + args.episodes))
    client = info = None
    if args.scheduler:
        client, info = _connect(args.scheduler)
    try:
        if args.tune_speed:
            return _tune(args, params, seeds, progress, client)
        return _run(args, combos, sweep, speed, seeds, progress, client, info)
    finally:
        if client is not None:
            client.close()


def _run(args, combos, sweep, speed, seeds, progress, client, info) -> int:
    if args.out:
        out = Path(args.out)
    else:
        out = Path("logs") / f"campaign-{args.controller}-{datetime.now().strftime('%Y%m%d-%H%M%S')}.jsonl"
    done = {episode_key(r): r for r in read_records(out)} if args.resume else {}
    jobs = []
    for s in seeds:  # seed-major: a stopped sweep has every combination equally far
        for combo, p, noise in combos:
            jobs += [j for j in _jobs(args, p, speed, [s], noise=noise, sweep=combo) if episode_key(j) not in done]
    try:
        new, wall = run_campaign(jobs, args.workers or 0, out, progress=progress, client=client, written=set(done))
    except FileBusy as exc:
        from companion.cli import UsageError

        raise UsageError(str(exc)) from None
    by_key = {**done, **{episode_key(r): r for r in new}}
    engine = _engine_fields(args, client, info)
    ran = {
        "out": str(out),
        "ran": len(new),
        **engine,
        "seed": args.seed,
        "speed_mps": speed,
        "episodes_per_s": (len(new) / wall) if wall > 0 else None,
    }
    all_records, rows = [], []
    for combo, p, _noise in combos:
        recs = [by_key[k] for k in ((s, json.dumps(combo, sort_keys=True)) for s in seeds) if k in by_key]
        all_records += recs
        if sweep:
            base = {**_base(args), "particles": p.estimator.n_particles if args.controller == "pf" else None}
            row = {"values": combo, **summarize(recs, base)}
            row["d0_m"] = p.vehicle.d0
            extra = {k: v for k, v in combo.items() if k not in ("noise", "estimator.n_particles")}
            if extra:
                note = "  # with " + " ".join(f"{k}={v}" for k, v in extra.items()) + " (in a --config file)"
                for fs in row["failed_seeds"]:
                    fs["replay"] += note
            rows.append(row)
    summary = summarize(all_records, _base(args), wall)
    summary.update(
        {
            "resumed": len(all_records) - len(new),
            **ran,
            "noise_m": args.noise,
            "particles": combos[0][1].estimator.n_particles if args.controller == "pf" else None,
        }
    )
    if sweep:
        summary["failed_seeds"] = [dict(fs, sweep=r["values"]) for r in rows for fs in r["failed_seeds"]]
        summary["sweep"] = {"keys": [k for k, _ in sweep], "values": {k: v for k, v in sweep}, "combinations": rows}
        if args.plot:
            plot_sweep(
                rows,
                summary["sweep"]["keys"],
                Path(args.plot),
                f"companion campaign: {len(seeds)} episodes per combination (seed {args.seed}), "
                f"{args.controller}, noise {args.noise} m",
            )
            summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
        if sweep:
            print(format_sweep(summary["sweep"]))
        print(f"  records {out}" + (f"  plot {args.plot}" if args.plot else ""))
    return 0


def format_sweep(sw: dict) -> str:
    def f(x, fmt):
        return "n/a" if x is None else format(x, fmt)

    keys = sw["keys"]
    head = (
        "  "
        + "  ".join(f"{k.split('.')[-1]:>12}" for k in keys)
        + "  episodes  complete  collisions  min clear  lap p50"
    )
    lines = ["sweep:", head]
    for r in sw["combinations"]:
        lines.append(
            "  "
            + "  ".join(f"{str(r['values'][k]):>12}" for k in keys)
            + f"  {r['episodes']:>8}  {f(r['completion_rate'], '8.3f')}  {r['collisions']:>10}"
            + f"  {f(r['min_clearance_m'], '9.3f')}  {f(r['lap_time_s_p50'], '7.1f')}"
        )
    return "\n".join(lines)


def _tune(args, params, seeds: list[int], progress: bool, client=None) -> int:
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
        recs, wall = run_campaign(
            _jobs(args, params, v, seeds),
            args.workers or 0,
            out,
            progress=progress,
            stop=lambda r: r["collisions"] > 0,
            client=client,
        )
        s = summarize(recs, _base(args), wall)
        res = {
            "speed_mps": round(v, 4),
            "episodes_run": len(recs),
            "collision_free": s["collisions"] == 0 and len(recs) == len(seeds),
            "completion_rate": s["completion_rate"],
            "min_clearance_m": s["min_clearance_m"],
            "lap_time_s_p50": s["lap_time_s_p50"],
            "wall_time_s": wall,
            "out": str(out),
            "first_collision_seed": next((r["seed"] for r in recs if r["collisions"]), None),
        }
        probes.append(res)
        if not args.json:
            print(
                f"  speed {v:.3f} m/s: "
                + ("collision-free" if res["collision_free"] else f"collision at seed {res['first_collision_seed']}")
                + f" ({len(recs)} episodes, {wall:.0f} s)",
                flush=True,
            )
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
    result = {
        "controller": args.controller,
        "episodes": len(seeds),
        "seed": args.seed,
        "noise_m": args.noise,
        "tuned_speed_mps": best["speed_mps"] if best else None,
        "at_tuned": best,
        "probes": probes,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"tuned {args.controller}: fastest collision-free speed "
            f"{'none >= ' + str(lo) if best is None else format(best['speed_mps'], '.3f') + ' m/s'}"
            f" over {len(seeds)} episodes (seed {args.seed})"
        )
    return 0
