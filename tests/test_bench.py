"""`companion bench --json` as a user runs it, tiny: the figures are there and the fast update chose
the same setpoints as the numpy reference on the same inputs (timings are not judged here)."""

import json
import subprocess
import sys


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
    doc = json.loads(out.stdout.strip().splitlines()[-1])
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
