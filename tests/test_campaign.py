"""companion campaign: parallel episodes, JSON lines, resume, summary, replayable failures."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from companion.cli import main
from companion.commands import campaign

PY = sys.executable


def _run_cli(args, capsys):
    rc = main(["campaign", *args])
    out = capsys.readouterr().out.strip().splitlines()
    return rc, out


def test_pf_campaign_lines_resume_and_summary(tmp_path, capsys):
    out = tmp_path / "c.jsonl"
    args = [
        "--episodes",
        "4",
        "--workers",
        "2",
        "--particles",
        "200",
        "--max-time",
        "15",
        "--seed",
        "5",
        "--out",
        str(out),
        "--json",
    ]
    rc, lines = _run_cli(args, capsys)
    assert rc == 0
    summary = json.loads(lines[-1])
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(recs) == 4 and sorted(r["seed"] for r in recs) == [5, 6, 7, 8]
    for key in (
        "episodes",
        "completion_rate",
        "collisions",
        "min_clearance_m",
        "lap_time_s_p50",
        "failed_seeds",
        "min_clearance_m_p1",
        "min_clearance_m_p5",
        "min_clearance_m_p50",
        "mean_speed_mps",
        "standoff_rms_m_p50",
        "standoff_p95_m_p50",
    ):
        assert key in summary
    # the median standoff over the episodes' own (each episode's record carries its figures)
    rms = [r["standoff_rms_m"] for r in recs if r["standoff_rms_m"] is not None]
    assert rms and summary["standoff_rms_m_p50"] == pytest.approx(float(np.median(rms)))
    assert summary["episodes"] == 4 and summary["ran"] == 4
    assert summary["min_clearance_m"] == min(r["min_clearance_m"] for r in recs)
    assert summary["collisions"] == sum(1 for r in recs if r["collisions"] > 0)
    assert summary["completion_rate"] == sum(r["completed"] for r in recs) / 4
    assert all(r["particles"] == 200 and r["controller"] == "pf" for r in recs)
    for key in (
        "completed",
        "collisions",
        "min_clearance_m",
        "lap_time_s",
        "mean_speed_mps",
        "path_length_m",
        "depletions",
        "fallbacks",
        "wall_time_s",
        "standoff_rms_m",
        "standoff_p95_m",
        "standoff_straight_rms_m",
        "crossings_per_side_max",
    ):
        assert key in recs[0]
    # 15 s is too short for a lap: every seed failed and each has a replayable obstacle file
    failed = {f["seed"]: f for f in summary["failed_seeds"]}
    assert set(failed) == {5, 6, 7, 8}
    for r in recs:
        assert not r["completed"]
        f = r["obstacle_file"]
        assert f in failed[r["seed"]]["replay"] and f"--seed {r['seed']}" in failed[r["seed"]]["replay"]
        from sim.obstacles import load_obstacle
        from sim.scenarios import random_obstacle

        spec, orig = load_obstacle(f), random_obstacle(r["seed"])
        assert spec.direction == orig.direction
        assert spec.obstacle.perimeter == pytest.approx(orig.obstacle.perimeter, rel=1e-6)
        assert spec.start.x == pytest.approx(orig.start.x) and spec.start.theta == pytest.approx(orig.start.theta)
    # resume: nothing left to run, the file is unchanged, the summary is the same
    rc, lines = _run_cli([*args, "--resume"], capsys)
    again = json.loads(lines[-1])
    assert rc == 0 and again["ran"] == 0 and again["resumed"] == 4
    assert len(out.read_text().splitlines()) == 4
    assert again["min_clearance_m"] == summary["min_clearance_m"]
    # one more episode on resume runs only the new seed
    rc, lines = _run_cli([*args[:1], "5", *args[2:], "--resume"], capsys)
    more = json.loads(lines[-1])
    assert more["ran"] == 1 and more["episodes"] == 5 and len(out.read_text().splitlines()) == 5


def test_replayed_failure_matches_the_campaign(tmp_path, capsys):
    """The printed command reruns the episode: same obstacle, seed and (pf) result."""
    out = tmp_path / "b.jsonl"
    rc, lines = _run_cli(
        [
            "--controller",
            "sliding-mode",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--max-time",
            "20",
            "--seed",
            "11",
            "--out",
            str(out),
            "--json",
        ],
        capsys,
    )
    rec = json.loads(out.read_text().splitlines()[0])
    fs = json.loads(lines[-1])["failed_seeds"][0]
    cmd = fs["replay"].split("#")[0].split()[1:]  # drop "companion"; default speed, so no "#" note
    assert "#" not in fs["replay"]
    rc = main([*cmd, "--json", "--no-log"])
    sim = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0
    assert sim["min_clearance_m"] == pytest.approx(rec["min_clearance_m"])
    assert sim["progress_m"] == pytest.approx(rec["progress_m"])


def test_baseline_scenario_campaign_and_bad_args(tmp_path, capsys):
    out = tmp_path / "s.jsonl"
    rc, lines = _run_cli(
        [
            "--controller",
            "pid-wall",
            "--scenario",
            "circle",
            "--episodes",
            "2",
            "--workers",
            "1",
            "--speed",
            "0.6",
            "--out",
            str(out),
            "--json",
        ],
        capsys,
    )
    s = json.loads(lines[-1])
    assert rc == 0 and s["completion_rate"] == 1.0 and s["collisions"] == 0 and s["failed_seeds"] == []
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r["scenario"] for r in recs] == ["circle", "circle"] and recs[0]["speed_mps"] == 0.6
    assert s["lap_time_s_p50"] == pytest.approx(sum(r["lap_time_s"] for r in recs) / 2)  # median of two
    assert main(["campaign", "--episodes", "0"]) == 2
    assert main(["campaign", "--resume"]) == 2
    assert main(["campaign", "--random", "--scenario", "circle"]) == 2
    assert main(["campaign", "--speed", "0.5"]) == 2  # pf has no constant speed
    err = capsys.readouterr().err
    assert "--resume needs --out" in err


def test_faults_flag(tmp_path, capsys):
    try:
        import companion.commands.faults  # noqa: F401
    except ImportError:
        assert main(["campaign", "--faults", "--episodes", "1"]) == 2
        assert "companion.commands.faults" in capsys.readouterr().err
    else:  # fault injection is in: a short baseline campaign carries its counters
        rc = main(
            [
                "campaign",
                "--faults",
                "--controller",
                "sliding-mode",
                "--episodes",
                "1",
                "--workers",
                "1",
                "--max-time",
                "30",
                "--out",
                str(tmp_path / "f.jsonl"),
                "--json",
            ]
        )
        s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rc == 0 and isinstance(s.get("faults"), dict)


def test_tune_speed_on_a_circle(tmp_path, capsys):
    rc, lines = _run_cli(
        [
            "--controller",
            "sliding-mode",
            "--scenario",
            "circle",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--tune-speed",
            "--out",
            str(tmp_path / "t.jsonl"),
            "--json",
        ],
        capsys,
    )
    res = json.loads(lines[-1])
    assert rc == 0 and res["tuned_speed_mps"] == pytest.approx(0.8)  # a 3 m circle is safe at v_max
    assert res["probes"][0]["collision_free"]


def test_summary_of_records_directly():
    recs = [
        {
            "seed": 1,
            "controller": "pf",
            "completed": True,
            "collisions": 0,
            "min_clearance_m": 0.9,
            "lap_time_s": 50.0,
            "mean_speed_mps": 0.4,
            "path_length_m": 20.0,
            "depletions": 1,
            "fallbacks": 2,
            "wall_time_s": 1.0,
            "noise_m": 0.1,
            "laps": 1.0,
            "scenario": "random-1",
        },
        {
            "seed": 2,
            "controller": "pf",
            "completed": False,
            "collisions": 3,
            "min_clearance_m": 0.2,
            "lap_time_s": None,
            "mean_speed_mps": 0.2,
            "path_length_m": 10.0,
            "depletions": 0,
            "fallbacks": 0,
            "wall_time_s": 1.0,
            "noise_m": 0.1,
            "laps": 0.4,
            "scenario": "random-2",
            "obstacle_file": "x.json",
        },
    ]
    s = campaign.summarize(recs, {"particles": 300})
    assert s["episodes"] == 2 and s["completion_rate"] == 0.5 and s["collisions"] == 1
    assert s["min_clearance_m"] == 0.2 and s["lap_time_s_p50"] == 50.0 and s["depletions"] == 1
    assert [f["seed"] for f in s["failed_seeds"]] == [2]
    assert "--obstacle x.json --seed 2 --controller pf" in s["failed_seeds"][0]["replay"]
    assert "--particles 300" in s["failed_seeds"][0]["replay"]


def test_summary_gives_the_median_standoff_over_the_episodes_that_have_it():
    base = {"controller": "pf", "completed": True, "collisions": 0, "min_clearance_m": 0.9, "lap_time_s": 50.0}
    base |= {"mean_speed_mps": 0.4, "path_length_m": 20.0, "depletions": 0, "fallbacks": 0, "wall_time_s": 1.0}
    recs = [
        {**base, "seed": 1, "standoff_rms_m": 0.1, "standoff_p95_m": 0.3},
        {**base, "seed": 2, "standoff_rms_m": 0.4, "standoff_p95_m": 0.5},
        {**base, "seed": 3, "standoff_rms_m": 0.2, "standoff_p95_m": None},  # no figure (null in the JSON)
        {**base, "seed": 4},  # a record from before the standoff figures
    ]
    s = campaign.summarize(recs)
    assert s["standoff_rms_m_p50"] == pytest.approx(0.2) and s["standoff_p95_m_p50"] == pytest.approx(0.4)
    assert "standoff p50 over the episodes: RMS 0.200 m, p95 0.400 m" in campaign.format_summary(s)
    assert campaign.summarize(recs[3:])["standoff_rms_m_p50"] is None
