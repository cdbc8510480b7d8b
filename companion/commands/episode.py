"""One campaign episode, as a worker runs it (a local process of ``companion campaign`` or a task
on a Dask worker, :mod:`companion.commands.cluster`): a job is a plain, picklable dict; its record
is the episode's JSON line."""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import time
from pathlib import Path

STALL_S = 60.0  # s without 5 cm of progress that ends an episode (not completed)


def _init_worker() -> None:
    os.environ["NUMBA_NUM_THREADS"] = "1"


@functools.cache
def code_fingerprint() -> str:
    """SHA-256 over this process's copy of the project's packages (source and data files): two
    processes with the same fingerprint run the same episodes."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]  # where companion/, sim/ and protocols/ are
    for pkg in ("companion", "sim", "protocols"):
        for f in sorted((root / pkg).rglob("*")):
            if f.is_file() and f.suffix in (".py", ".json", ".json5") and "__pycache__" not in f.parts:
                h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def episode_key(rec: dict) -> tuple[int, str]:
    """What identifies an episode within a campaign file: its seed and its sweep combination."""
    return int(rec["seed"]), json.dumps(rec.get("sweep") or {}, sort_keys=True)


def _make_spec(job: dict):
    if job.get("obstacle_data") is not None:  # the file's content, read by the client: workers need no shared disk
        from sim.obstacles import parse_obstacle

        return parse_obstacle(job["obstacle_data"], source=job["obstacle_file"])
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
    from companion.commands import closed_loop

    kw = dict(job.get("controller_kwargs") or {})
    run_kw = dict(job.get("run_kwargs") or {})
    args = dict(
        seed=job["seed"],
        laps=job["laps"],
        controller=job["controller"],
        noise=job["noise"],
        max_time=job.get("max_time"),
        stop_on_stall_s=job.get("stall_s"),
        wind=job.get("wind"),
        **run_kw,
    )
    if job["controller"] == "pf" or not kw:
        return closed_loop.run_episode(spec, params, controller_kwargs=kw or None, **args)
    from companion.core import baselines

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


STANDOFF_KEYS = (
    "standoff_rms_m",
    "standoff_p95_m",
    "standoff_straight_rms_m",
    "standoff_convex_rms_m",
    "standoff_concave_rms_m",
    "crossings_per_side_max",
    "crossings_per_side_mean",
)


def run_one(job: dict) -> dict:
    """Run one episode described by ``job`` (a plain dict, picklable) and return its JSON record."""
    wall0 = time.perf_counter()
    spec = _make_spec(job)
    fault_kw = None
    if job.get("faults"):
        from companion.commands import faults  # checked at the edge; see run()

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
        "model": job.get("model") or "unicycle",
        "wind": list(job["wind"]) if job.get("wind") else None,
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
        # the standoff after the approach (closed_loop.standoff_statistics)
        **{k: s.get(k, math.nan) for k in STANDOFF_KEYS},
        "update_ms_p50": s["update_ms_p50"],
        "update_ms_p99": s["update_ms_p99"],
        "particles": s["particles"] if job["controller"] == "pf" else None,
        "speed_mps": (job.get("controller_kwargs") or {}).get("speed"),
        "noise_m": job["noise"],
        "wall_time_s": time.perf_counter() - wall0,
    }
    if job.get("sweep"):
        out["sweep"] = dict(job["sweep"])
    if fault_kw is not None:
        out["faults"] = faults.episode_counters(fault_kw, res)
    if not completed or out["collisions"] > 0:
        out["_obstacle"] = spec.to_dict()
    return _clean(out)


def _clean(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
