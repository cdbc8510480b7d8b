"""`python -m companion.commands.soak`, tiny: it reports the resident memory at the one-minute
mark (made shorter here), at the end and their ratio, stops on --duration, and its per-run timing
figures come from the service's fixed-size statistics. Nothing about the figures is judged."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from companion.commands import soak as soak_cmd


def test_soak_reports_rss_at_the_mark_and_the_end(monkeypatch):
    monkeypatch.setattr(soak_cmd, "RSS_MARK_S", 1.0)
    r = soak_cmd.soak(None, duration_s=4.0, particles=64, window=5, faults_per_minute=2.0)
    assert r["updates"] > 5 and r["duration_s"] == 4.0 and r["wall_time_s"] >= 4.0
    if math.isnan(r["rss_mb_end"]):  # no /proc and no resource here: nothing to judge
        return
    for key in ("rss_mb_before_start", "rss_mb_start", "rss_mb_1min", "rss_mb_end", "rss_mb_peak"):
        assert r[key] > 0, key
    assert r["rss_end_over_1min"] == r["rss_mb_end"] / r["rss_mb_1min"]
    assert r["rss_mb_peak"] >= max(r["rss_mb_1min"], r["rss_mb_before_start"])
    assert r["timing_samples"] == r["updates"] and r["update_first"]["n"] == 5 and r["update_last"]["n"] == 5
    assert r["update_all"]["update_ms_p50"] > 0 and r["latency_all"]["service_latency_ms_max"] > 0
    assert r["gc"]["during_steps"] == 0 and r["transitions"] >= 1


def test_soak_json_short_run_has_no_ratio():
    out = subprocess.run(
        [sys.executable, "-m", "companion.commands.soak", "--updates", "30", "--window", "10"]
        + ["--particles", "64", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)  # strict JSON: what was not measured is null
    assert r["updates"] == 30 and r["update_first"]["n"] == 10 and r["update_last"]["n"] == 10
    for key in ("rss_mb_1min", "rss_end_over_1min", "rss_mb_end", "rss_mb_peak"):
        assert key in r, key
    assert r["rss_mb_1min"] is None and r["rss_end_over_1min"] is None  # shorter than a minute


def test_soak_refuses_bad_limits(capsys):
    assert soak_cmd.main(["--updates", "10", "--window", "10"]) == 2
    assert soak_cmd.main(["--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err
