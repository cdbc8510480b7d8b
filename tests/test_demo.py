"""``companion demo``: a lap over real UDP sockets (subprocess, like a user), and a small fleet on Zenoh."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from companion.cli import main


def test_demo_json_completes_a_lap_of_simple_safely(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion",
            "demo",
            "--json",
            "--scenario",
            "simple",
            "--particles",
            "500",
            "--no-zenoh",
            "--log-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=400,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    for key in (
        "laps",
        "progress_m",
        "perimeter_m",
        "min_clearance_m",
        "collisions",
        "sim_time_s",
        "wall_time_s",
        "updates",
        "update_ms_p50",
        "update_ms_p99",
        "mean_speed_mps",
        "depletions",
        "log_path",
        "latency_ms_p50",
        "latency_ms_p99",
    ):
        assert key in s, key
    assert s["laps"] >= 1.0
    assert s["collisions"] == 0
    assert s["min_clearance_m"] >= 0.3
    assert s["updates"] > 100 and s["latency_samples"] > 100
    assert Path(s["log_path"]).exists() and Path(s["log_path"]).suffix == ".mcap"
    assert s["plot_path"].endswith(".png")
    # the standoff through MAVLink, from d_des: simple is convex all round (no straight side to cross on)
    assert s["standoff_target_m"] == 1.4 and 0 < s["standoff_rms_m"] and 0 < s["standoff_p95_m"]
    assert s["standoff_convex_rms_m"] > 0 and s["standoff_concave_rms_m"] is None
    assert s["crossings_side_visits"] == 0 and s["crossings_per_side_max"] is None


def test_demo_two_vehicles_on_zenoh(tmp_path, capsys):
    rc = main(
        [
            "demo",
            "--json",
            "--vehicles",
            "2",
            "--scenario",
            "simple",
            "--particles",
            "200",
            "--max-time",
            "6",
            "--log-dir",
            str(tmp_path),
            "--plot",
            str(tmp_path / "fleet.png"),
        ]
    )
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n_vehicles"] == 2
    v1, v2 = s["vehicles"]
    assert (v1["vehicle"], v2["vehicle"]) == ("v1", "v2")
    assert (v1["sysid"], v2["sysid"]) == (1, 2) and v1["sitl"] != v2["sitl"]
    for v in (v1, v2):
        assert v["progress_m"] > 0.3 and v["collisions"] == 0 and v["stop_reason"] == "max time"
        assert v["zenoh_published"] > 0 and v["zenoh_endpoint"]
    assert (tmp_path / "fleet_v1.png").exists() and (tmp_path / "fleet_v2.png").exists()


def test_lockstep_demo_is_reproducible_with_and_without_telemetry(tmp_path):
    """Same seed, same setpoints: Zenoh on or off, two runs command the same sequence. (How many
    0.1 s steps the engagement handshake takes before the first setpoint depends on scheduling;
    the vehicle stands still and the SITL repeats its reading meanwhile, so the commanded
    sequences agree from the first setpoint on, up to the shorter run's end.)"""
    from companion.telemetry.logreader import read_messages

    def run(name, *extra):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "companion",
                "demo",
                "--json",
                "--scenario",
                "rounded-l",
                "--particles",
                "300",
                "--max-time",
                "25",
                "--log-dir",
                str(tmp_path / name),
                *extra,
            ],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
        )
        assert out.returncode == 0, out.stderr
        log = json.loads(out.stdout)["log_path"]
        return [(m["v"], m["yaw_rate"]) for m in (x.decode() for x in read_messages(log, topics=["setpoint"]).messages)]

    a, b = run("on"), run("off", "--no-zenoh")
    n = min(len(a), len(b))
    assert n > 200 and a[:n] == b[:n]
