"""``companion bench``: the control update (estimator + planner) timed on simulated inputs.

For each particle count: run the closed loop on a scenario to record ``--steps`` inputs
(measurement + pose), then feed those same inputs to a fresh compiled controller (timed per
update) and, for the first ``--reference-steps``, to the plain-numpy reference
(``backend="numpy"``) from the same seed, checking that both choose the same setpoints. Prints
per count: update p50/p99, estimator and planner shares, reference p50 and the speed-up, and the
throughput of the point-to-boundary kernel (distance queries of one point to one hypothesis per
second, and segment evaluations per second).

Timing is a benchmark, never a test: quote medians and ratios from one run.

``--json`` records the machine with the figures (:func:`machine_info`): the CPU model and its
vector extensions (from /proc/cpuinfo, or ``platform`` elsewhere; nothing here requires x86),
numba's target (LLVM triple and CPU name, any ``NUMBA_CPU_NAME`` override, the threading layer),
the thread count, the cores this process may run on and whether it ran pinned.

One-core mode (a companion computer's budget, or a crowded machine's share):
``taskset -c 0 env NUMBA_NUM_THREADS=1 companion bench --particles 5000 100000 --json``
(the affinity and the thread count appear under ``machine``; without ``NUMBA_NUM_THREADS`` numba's
thread count follows the affinity). As in the service, the cyclic garbage collector does not run
during a timed update: the collection that is due runs between updates
(companion.mavlink.realtime.HotPathGC).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import time
from typing import Any

import numpy as np

from companion.core.config import Params, with_overrides

ONE_CORE_NOTE = (
    "one-core mode: taskset -c 0 env NUMBA_NUM_THREADS=1 companion bench --particles 5000 100000 --json "
    "(the JSON's machine section records the core affinity, whether it ran pinned, the thread count, the CPU "
    "and numba's target; without NUMBA_NUM_THREADS numba's thread count follows the affinity)"
)

# vector extensions worth recording (x86 and Arm names as /proc/cpuinfo and LLVM spell them)
CPU_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "asimd", "sve", "sve2")
LLVM_FEATURES = {"sse4_2": "sse4.2", "asimd": "neon"}  # /proc/cpuinfo name -> LLVM's, where they differ


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = ONE_CORE_NOTE
    p.add_argument(
        "--particles",
        type=int,
        nargs="+",
        default=[1000, 5000, 20000, 50000],
        help="particle counts (default 1000 5000 20000 50000)",
    )
    p.add_argument("--scenario", default="complex", help="scenario the inputs come from (default complex)")
    p.add_argument("--steps", type=int, default=300, help="timed updates per particle count (default 300)")
    p.add_argument("--warmup", type=int, default=20, help="updates before timing starts (default 20)")
    p.add_argument(
        "--reference-steps",
        type=int,
        default=15,
        help="updates of the numpy reference per count (default 15; 0 skips it)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--period",
        type=float,
        default=0.0,
        metavar="S",
        help="start one update every S seconds, sleeping in between, as a live 10 Hz loop does with 0.1 "
        "(default 0: back to back)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="parameter override, e.g. planner.j_max=10 (repeatable)",
    )
    p.add_argument(
        "--no-jitter",
        dest="jitter",
        action="store_false",
        help="skip timing a fixed compute loop as long as the median update (the machine's own p99)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, val = item.partition("=")
        out[key] = json.loads(val) if val[:1] in "[{0123456789-tfn" else val
        if isinstance(out[key], list):
            out[key] = tuple(out[key])
    return out


def record_inputs(params: Params, scenario: str, seed: int, count: int):
    """(measurement, pose) pairs of a closed-loop run of ``count`` control periods."""
    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario

    inputs = []
    spec = get_scenario(scenario)
    run_episode(
        spec,
        params,
        seed=seed,
        laps=100.0,
        max_time=count * params.planner.control_period,
        on_step=lambda m, pose, res, truth: inputs.append((m, pose)),
    )
    return inputs, spec.direction


@functools.cache
def _spin_kernel():
    """A fixed compute loop, compiled on first use (numba is not imported with the CLI)."""
    from numba import njit

    @njit(nogil=True, cache=True)
    def spin(n):
        s = 0.0
        for i in range(n):
            s += (i % 7) * 1e-9
        return s

    return spin


def machine_jitter(work_ms: float, reps: int) -> dict:
    """p50 / p99 / max of a fixed single-threaded compute loop sized to ``work_ms``, timed like an
    update: what this machine's scheduling adds to a constant workload (the floor under any p99)."""
    spin = _spin_kernel()
    spin(10)
    n = 1_000_000
    t0 = time.perf_counter()
    spin(n)
    n = max(int(n * work_ms * 1e-3 / max(time.perf_counter() - t0, 1e-9)), 1)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        spin(n)
        ts.append((time.perf_counter() - t0) * 1e3)
    return {
        "fixed_work_ms_p50": float(np.median(ts)),
        "fixed_work_ms_p99": float(np.percentile(ts, 99)),
        "fixed_work_ms_max": float(np.max(ts)),
    }


def bench_one(params: Params, inputs, warmup: int, reference_steps: int, seed: int, period: float = 0.0) -> dict:
    """Time the compiled update on ``inputs`` (back to back, or one every ``period`` s with the
    process asleep in between, as in a live loop) and, for ``reference_steps``, the numpy one."""
    from companion.core.controller import BoundaryFollower
    from companion.mavlink.realtime import HotPathGC

    fast = BoundaryFollower(params, seed=seed)
    upd, est, pla, setpoints = [], [], [], []
    collector = HotPathGC()  # as in the service: no cyclic GC during an update, the due one after it
    next_start = time.perf_counter()
    collector.start()
    try:
        for k, (m, pose) in enumerate(inputs):
            if period > 0.0:
                time.sleep(max(0.0, next_start - time.perf_counter()))
                next_start = max(next_start + period, time.perf_counter())
            collector.step_begin()
            t0 = time.perf_counter()
            r = fast.step(m, pose)
            dt = (time.perf_counter() - t0) * 1e3
            collector.step_end()
            setpoints.append(r.setpoint)
            if k >= warmup:
                upd.append(dt)
                est.append(r.timings_ms.get("estimator", np.nan))
                pla.append(r.timings_ms.get("planner", np.nan))
            collector.idle()
    finally:
        collector.stop()
    worst = np.argsort(upd)[-5:]
    n = params.estimator.n_particles
    m_points = 2 * int(round(params.estimator.d_hor / params.estimator.d_step)) + 1
    q_rate = fast.planner.queries / fast.planner.query_seconds if fast.planner.query_seconds else float("nan")
    res: dict[str, Any] = {
        "particles": n,
        "period_s": period,
        "updates": len(upd),
        "update_ms_p50": float(np.median(upd)),
        "update_ms_p99": float(np.percentile(upd, 99)),
        "update_ms_max": float(np.max(upd)),
        "update_ms_worst": [round(upd[k], 2) for k in worst],
        "worst_at_step": [int(k) + warmup for k in worst],
        "estimator_ms_p50": float(np.nanmedian(est)),
        "planner_ms_p50": float(np.nanmedian(pla)),
        "estimator_share": float(np.nansum(est) / max(np.nansum(est) + np.nansum(pla), 1e-12)),
        "queries_per_update": fast.planner.queries / max(len(inputs), 1),
        "queries_per_s": q_rate,
        "segment_evals_per_s": q_rate * (m_points - 1),
        "depletions": fast.depletions,
        "fallbacks": fast.fallbacks,
        "gc": collector.as_dict(),
    }
    if reference_steps > 0:
        ref = BoundaryFollower(params, seed=seed, backend="numpy")
        times, same = [], 0
        for k, (m, pose) in enumerate(inputs[:reference_steps]):
            t0 = time.perf_counter()
            r = ref.step(m, pose)
            times.append((time.perf_counter() - t0) * 1e3)
            same += int(r.setpoint == setpoints[k])
        first = times[1:] if len(times) > 1 else times  # the first update includes initialisation
        res["reference_ms_p50"] = float(np.median(first))
        res["reference_updates"] = len(times)
        res["setpoints_match_reference"] = f"{same}/{len(times)}"
        res["speedup_vs_reference"] = res["reference_ms_p50"] / res["update_ms_p50"]
    return res


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo, plus the machine-wide ones (Arm's "Hardware",
    "Model"); {} where there is none."""
    out: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return out
    for line in text.splitlines():
        key, sep, val = line.partition(":")
        key = key.strip()
        if sep and key and key not in out:
            out[key] = val.strip()
    return out


# the settings that shape the figures, as the user gave them
ENV_KEYS = (
    "NUMBA_NUM_THREADS",
    "NUMBA_THREADING_LAYER",
    "NUMBA_CPU_NAME",
    "NUMBA_CPU_FEATURES",
    "OMP_WAIT_POLICY",
    "GOMP_SPINCOUNT",
)


def machine_info(env: dict[str, str | None] | None = None) -> dict[str, Any]:
    """The machine the figures were measured on: CPU model and vector extensions, numba's target
    and thread count, the core affinity (nothing here requires x86 or Linux: unknown is None).
    ``env``: the settings as the user gave them (default: the environment now)."""
    from companion.mavlink.realtime import current_affinity, format_cpus

    info = _cpuinfo()
    model = (
        info.get("model name")
        or info.get("Model")
        or info.get("Hardware")
        or info.get("cpu model")
        or platform.processor()
        or platform.machine()
        or None
    )
    if not info.get("model name") and info.get("CPU implementer"):  # Arm: implementer and part numbers
        model = f"{model or 'Arm'} (implementer {info['CPU implementer']}, part {info.get('CPU part', '?')})"
    raw_flags = info.get("flags") or info.get("Features")
    flags = set(raw_flags.split()) if raw_flags else None
    affinity = current_affinity()
    ncpu = os.cpu_count()
    out: dict[str, Any] = {
        "cpus": ncpu,
        "processor": platform.processor() or platform.machine(),
        "machine": platform.machine(),
        "system": platform.system(),
        "python": platform.python_version(),
        "cpu_model": model,
        "cpu_flags": {f: (f in flags) if flags is not None else None for f in CPU_FLAGS},
        "affinity": affinity,
        "affinity_list": format_cpus(affinity) if affinity is not None else None,
        "pinned": affinity is not None and ncpu is not None and len(affinity) < ncpu,
        "env": dict(env) if env is not None else {k: os.environ.get(k) for k in ENV_KEYS},
    }
    try:
        import llvmlite.binding as ll
        import numba

        try:
            layer = numba.threading_layer()
        except ValueError:  # no parallel kernel has run yet
            layer = None
        try:
            features = ll.get_host_cpu_features()
            llvm_flags = {f: bool(features.get(LLVM_FEATURES.get(f, f), False)) for f in CPU_FLAGS}
        except RuntimeError:  # LLVM cannot tell on this host
            llvm_flags = None
        out["numba"] = {
            "version": numba.__version__,
            "llvm_triple": ll.get_default_triple(),
            "llvm_cpu": ll.get_host_cpu_name(),
            "cpu_name": numba.config.CPU_NAME,  # type: ignore[attr-defined]
            "cpu_features": numba.config.CPU_FEATURES,  # type: ignore[attr-defined]
            "llvm_cpu_flags": llvm_flags,
            "threading_layer": layer,
            "threads": numba.get_num_threads(),
            "pool_threads": int(numba.config.NUMBA_NUM_THREADS),  # type: ignore[attr-defined]
        }
    except ImportError:
        out["numba"] = None
    return out


def run(args) -> int:
    from companion.mavlink.realtime import numba_threads_follow_affinity
    from companion.mavlink.service import bound_omp_spinning, freeze_start_up_objects

    user_env = {k: os.environ.get(k) for k in ENV_KEYS}  # before the settings below
    numba_threads_follow_affinity()  # unless NUMBA_NUM_THREADS is set (taskset -c 0: one thread)
    bound_omp_spinning()  # the process settings of `companion run` and `demo`, so the figures are theirs
    base = with_overrides(Params(), _overrides(args.set)) if args.set else Params()
    results = []
    for n in args.particles:
        params = with_overrides(base, {"estimator.n_particles": n})
        inputs, direction = record_inputs(params, args.scenario, args.seed, args.warmup + args.steps)
        from dataclasses import replace

        params = replace(params, direction=direction)
        freeze_start_up_objects()  # as the service does once set up: full GC passes stay short
        r = bench_one(params, inputs, args.warmup, args.reference_steps, args.seed, period=args.period)
        if args.jitter:
            r.update(machine_jitter(r["update_ms_p50"], min(r["updates"], max(int(2000 / r["update_ms_p50"]), 20))))
        results.append(r)
        if not args.json:
            line = (
                f"{n:>7} particles: update {r['update_ms_p50']:.2f} ms p50, {r['update_ms_p99']:.2f} ms p99 "
                f"(estimator {r['estimator_ms_p50']:.2f}, planner {r['planner_ms_p50']:.2f}); "
                f"{r['queries_per_s'] / 1e6:.1f} M queries/s"
            )
            if "fixed_work_ms_p99" in r:
                line += (
                    f"; fixed work of the same length: {r['fixed_work_ms_p50']:.2f} ms p50, "
                    f"{r['fixed_work_ms_p99']:.2f} ms p99"
                )
            if "reference_ms_p50" in r:
                line += (
                    f"; numpy reference {r['reference_ms_p50']:.1f} ms "
                    f"({r['speedup_vs_reference']:.0f}x), setpoints equal {r['setpoints_match_reference']}"
                )
            print(line, flush=True)
    machine = machine_info(user_env)
    out = {
        "scenario": args.scenario,
        "steps": args.steps,
        "threads": (machine.get("numba") or {}).get("threads", os.cpu_count() or 1),
        "machine": machine,
        "results": results,
    }
    if args.json:
        from companion.commands.run import jsonable_deep

        print(json.dumps(jsonable_deep(out)))  # strict JSON: what was not measured is null
    return 0
