"""Invalid obstacle and configuration files at the command line: one line on stderr naming the
field (and the rule), exit code 2, nothing on stdout, one case per rule. (tests/test_obstacles.py
and tests/test_config.py check the rules in the library; this checks what a user sees.)

The runs go through ``companion.cli.main`` in this process (the same code path as the console
script; a subprocess per rule would cost ~1 s each) plus one real subprocess for the exit code."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.cli import main

CIRCLE = {"shape": {"type": "circle", "center": [0, 0], "radius": 2}}
SQUARE = [[0, 0], [4, 0], [4, 4], [0, 4]]

OBSTACLE_RULES = [
    ({"shape": {"type": "circle", "center": [0, 0], "radius": -1}}, "shape.radius"),
    ({"shape": {"type": "circle", "center": [0], "radius": 1}}, "shape.center"),
    ({"shape": {"type": "circle", "radius": 1}}, "shape.center"),
    ({"shape": {"type": "hexagon"}}, "shape.type"),
    ({}, "shape"),
    ({"shape": {"type": "circle", "center": [0, 0], "radius": 2}, "colour": "red"}, "colour"),
    ({"shape": {"type": "polygon", "vertices": [[0, 0], [1, 0]], "corner_radius": 0.2}}, "shape.vertices"),
    (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [4, 4], [4, 0], [0, 4]], "corner_radius": 0.2}},
        "shape.vertices",
    ),
    ({"shape": {"type": "polygon", "vertices": SQUARE, "corner_radius": 0}}, "shape.corner_radius"),
    (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [1, 1], [2, 2], [3, 3]], "corner_radius": 0.1}},
        "shape.vertices",
    ),
    ({"shape": {"type": "spline", "points": [[0, 0], [0, 0], [1, 1], [2, 0]]}}, "shape.points"),
    ({**CIRCLE, "direction": "up"}, "direction"),
    ({**CIRCLE, "start": {"x": 0, "y": 0, "heading_deg": 0}}, "start"),
    ({**CIRCLE, "start": {"x": 5, "heading_deg": 0}}, "start.y"),
]


def _one_error_line(capsys) -> str:
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert not out.strip(), out
    return lines[0]


@pytest.mark.parametrize("doc, field", OBSTACLE_RULES, ids=[f for _, f in OBSTACLE_RULES])
def test_simulate_bad_obstacle_file_one_line_exit_2(doc, field, tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    code = main(["simulate", "--obstacle", str(path), "--no-log", "--laps", "0.01"])
    line = _one_error_line(capsys)
    assert code == 2
    assert field in line, line
    assert line.startswith("companion simulate: error: ")


def test_not_json_and_missing_obstacle_file(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{ shape: ")
    assert main(["simulate", "--obstacle", str(bad), "--no-log"]) == 2
    assert "not valid JSON" in _one_error_line(capsys)
    assert main(["simulate", "--obstacle", str(tmp_path / "none.json"), "--no-log"]) == 2
    assert "cannot read" in _one_error_line(capsys)


@pytest.mark.parametrize("cmd", ["sim", "demo"])
def test_other_commands_reject_the_obstacle_file_the_same_way(cmd, tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"shape": {"type": "circle", "center": [0, 0], "radius": 0}}))
    assert (
        main(
            [cmd, "--obstacle", str(path), "--no-log", "--no-zenoh"]
            if cmd == "demo"
            else [cmd, "--obstacle", str(path), "--duration", "1"]
        )
        == 2
    )
    assert "shape.radius" in _one_error_line(capsys)


CONFIG_RULES = [
    ("[estimator]\nn_particles = 0\n", "estimator.n_particles"),
    ("[estimator]\nn_particles = 2.5\n", "estimator.n_particles"),
    ("[estimator]\nkappa_sd = -1\n", "estimator.kappa_sd"),
    ("[estimator]\nbogus = 1\n", "estimator.bogus"),
    ("[planner]\nd_des = 0.1\n", "planner.d_des"),
    ('[planner]\ndistance_cost = "other"\n', "planner.distance_cost"),
    ("[planner]\nlambdas = []\n", "planner.lambdas"),
    ('[vehicle]\nv_max = "fast"\n', "vehicle.v_max"),
    ("[nothing]\nx = 1\n", "nothing"),
    ('direction = "up"\n', "direction"),
    ("this is = not toml [\n", "not valid TOML"),
]


@pytest.mark.parametrize("text, field", CONFIG_RULES, ids=[f for _, f in CONFIG_RULES])
def test_simulate_bad_config_file_one_line_exit_2(text, field, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code = main(["simulate", "--config", str(path), "--no-log", "--scenario", "simple", "--laps", "0.01"])
    line = _one_error_line(capsys)
    assert code == 2 and field in line, line


def test_real_process_exit_code_and_single_line(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"shape": {"type": "circle", "center": [0, 0], "radius": -3}}))
    r = subprocess.run(
        [sys.executable, "-m", "companion", "simulate", "--obstacle", str(path), "--no-log"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert r.stdout == ""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "shape.radius" in lines[0], r.stderr
