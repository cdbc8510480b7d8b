"""`companion bench --json` as a user runs it, tiny: the figures are there and the fast update chose
the same setpoints as the numpy reference on the same inputs (timings are not judged here)."""

import json
import os
import subprocess
import sys

import pytest


def test_bench_json_reports_every_figure_per_particle_count():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "bench",
            "--json",
            "--particles",
            "64",
            "200",
            "--steps",
            "6",
            "--warmup",
            "2",
            "--reference-steps",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout.strip().splitlines()[-1], parse_constant=_refuse)  # strict JSON
    assert [r["particles"] for r in doc["results"]] == [64, 200]
    for r in doc["results"]:
        for key in (
            "update_ms_p50",
            "update_ms_p99",
            "reference_ms_p50",
            "speedup_vs_reference",
            "estimator_share",
            "estimator_ms_p50",
            "planner_ms_p50",
            "queries_per_s",
            "fixed_work_ms_p99",
        ):
            assert isinstance(r[key], float) and r[key] > 0.0, key
        assert r["updates"] == 6
        assert r["setpoints_match_reference"] == "3/3"
        assert r["gc"]["during_steps"] == 0  # no cyclic GC inside a timed update
    _check_machine(doc)


def _refuse(name: str):
    raise AssertionError(f"not JSON: {name}")


def _check_machine(doc: dict) -> dict:
    """The machine section: CPU model and flags, numba's target, threads, affinity (unknowns are None)."""
    m = doc["machine"]
    for key in ("cpus", "cpu_model", "cpu_flags", "affinity", "pinned", "numba", "machine", "system"):
        assert key in m, key
    for flag in ("avx2", "avx512f", "fma"):
        assert m["cpu_flags"][flag] in (True, False, None), flag
    if os.path.exists("/proc/cpuinfo"):
        assert isinstance(m["cpu_model"], str) and m["cpu_model"]
        assert all(isinstance(v, bool) for v in m["cpu_flags"].values())
    if hasattr(os, "sched_getaffinity"):
        assert m["affinity"] == sorted(m["affinity"]) and len(m["affinity"]) >= 1
    nb = m["numba"]
    for key in ("llvm_triple", "llvm_cpu", "threading_layer", "threads"):
        assert nb[key], key
    assert doc["threads"] == nb["threads"] >= 1
    return m


def test_bench_period_paces_the_updates():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "bench",
            "--json",
            "--particles",
            "64",
            "--steps",
            "5",
            "--warmup",
            "1",
            "--reference-steps",
            "0",
            "--no-jitter",
            "--period",
            "0.05",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])["results"][0]
    assert r["period_s"] == 0.05 and r["updates"] == 5
    assert "reference_ms_p50" not in r and "fixed_work_ms_p99" not in r


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or (os.cpu_count() or 1) < 2, reason="needs 2 cores")
def test_bench_pinned_to_one_core_runs_one_thread_and_says_so():
    core = min(os.sched_getaffinity(0))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_NUM_THREADS"}  # the count follows the affinity
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "--json", "--particles", "64", "--steps", "3"]
        + ["--warmup", "1", "--reference-steps", "0", "--no-jitter"],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        preexec_fn=lambda: os.sched_setaffinity(0, {core}),  # as taskset -c does
    )
    assert out.returncode == 0, out.stderr
    m = _check_machine(json.loads(out.stdout.strip().splitlines()[-1]))
    assert m["affinity"] == [core] and m["pinned"] is True
    assert m["numba"]["threads"] == 1 and m["env"]["NUMBA_NUM_THREADS"] is None  # the user's setting: none


def test_bench_help_tells_how_to_run_on_one_core():
    out = subprocess.run([sys.executable, "-m", "companion.cli", "bench", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "taskset -c 0" in out.stdout and "NUMBA_NUM_THREADS=1" in out.stdout
