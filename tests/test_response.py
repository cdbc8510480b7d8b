"""``companion response``: the response test flown by two vehicles, fitted and compared.

Without ArduPilot: two built-in models against each other (``--reference builtin:unicycle``), the
ArduPilot side's skip reason, and ``companion report``'s section ``response`` rendered from stored
data. With ``ARDUPILOT_ROVER`` / ``ARDUPILOT_COPTER`` (opt-in, skipped with the reason otherwise):
ArduPilot's SITL model against the built-in preset of the same name.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_report import TINY, check_provenance

from companion.cli import main
from companion.commands import report
from sim import ardupilot

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def builtin_pair(tmp_path_factory) -> tuple[Path, dict]:
    """The built-in rover flown against the built-in unicycle: (directory, the --data JSON)."""
    out = tmp_path_factory.mktemp("response")
    rc = main(
        [
            "response",
            "--model",
            "rover",
            "--reference",
            "builtin:unicycle",
            "--speedup",
            "20",
            "--log-dir",
            str(out / "logs"),
            "--data",
            str(out / "response-rover.json"),
            "--plot",
            str(out / "response-rover.png"),
        ]
    )
    assert rc == 0
    return out, json.loads((out / "response-rover.json").read_text())


def test_two_builtin_models_fly_the_same_sequence_and_their_fits_tell_them_apart(builtin_pair, capsys):
    out, data = builtin_pair
    ref, model = data["sides"]
    assert ref["outcome"] == model["outcome"] == "completed"
    assert ref["label"] == "built-in SITL --model unicycle" and model["label"] == "built-in SITL --model rover"
    assert Path(ref["log"]).is_file() and Path(model["log"]).is_file()
    # the unicycle follows at once and turns on the spot; the rover preset (sim/vehicle_models.ROVER)
    # is found again: its delays, its lags, its yaw gain below 1 m/s and no turn at standstill
    u, r = ref["fit"], model["fit"]
    assert u["speed_delay_s"] <= 0.04 and u["yaw_delay_s"] <= 0.04 and u["turned_at_standstill"] is True
    assert r["speed_delay_s"] == pytest.approx(0.16, abs=0.04) and r["speed_tau_s"] == pytest.approx(0.17, rel=0.25)
    assert r["yaw_delay_s"] == pytest.approx(0.14, abs=0.05) and r["yaw_tau_s"] == pytest.approx(0.19, rel=0.3)
    assert r["yaw_gain_speed"] == pytest.approx(1.0, rel=0.1) and r["turned_at_standstill"] is False
    assert r["rest_speed"] > u["rest_speed"]
    # the same commands on both, so what differs is the response; where a paced run's driver was
    # starved (a busy machine) its setpoints came late, and those stretches are left out and counted
    b = data["between"]
    print(f"late setpoints: {b['late_s']} s of {b['common_s']:.0f} s left out")
    assert b["late_s"] <= 0.1 * b["common_s"], b
    assert b["speed_command_rms"] < 0.01 and b["yaw_command_rms"] < 0.01
    assert b["yaw_rms"] > 0.1  # the rover reaches v / 1 m/s of the yaw rate, the unicycle all of it
    assert b["common_s"] >= 120
    for side in data["sides"]:
        assert set(side["series"]) == {"t", "u_v", "y_v", "u_w", "y_w"}
        assert len(side["series"]["t"]) >= 120 / 0.04 - 1
    assert (out / "response-rover.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_without_ardupilot_the_reference_is_skipped_with_the_reason(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("ARDUPILOT_ROVER", raising=False)
    rc = main(["response", "--model", "rover-skid", "--speedup", "20", "--log-dir", str(tmp_path)])
    text = capsys.readouterr().out
    assert rc == 0, text[-2000:]
    last = json.loads(text.strip().splitlines()[-1])
    ap, builtin = last["sides"]
    assert "ARDUPILOT_ROVER is not set" in ap["skipped"] and "fit" not in ap
    assert builtin["outcome"] == "completed" and builtin["fit"]["turned_at_standstill"] is True
    assert "between" not in last
    assert main(["response", "--model", "rover", "--reference", "builtin:nope"]) == 2
    assert main(["response", "--model", "rover", "--speedup", "0"]) == 2


def test_response_setup_adds_the_skid_parameters_or_says_why_not(tmp_path):
    binary = tmp_path / "build" / "sitl" / "bin" / "ardurover"
    binary.parent.mkdir(parents=True)
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o755)
    parms = tmp_path / "Tools" / "autotest" / "default_params"
    parms.mkdir(parents=True)
    (parms / "rover.parm").write_text("")
    env = {"ARDUPILOT_ROVER": str(binary)}
    reason = ardupilot.response_setup("rover-skid", env)
    assert isinstance(reason, str) and "rover-skid.parm" in reason
    (parms / "rover-skid.parm").write_text("")
    skid = ardupilot.response_setup("rover-skid", env)
    assert isinstance(skid, ardupilot.Setup) and skid.model == "rover-skid"
    assert [Path(d).name for d in skid.defaults] == ["rover.parm", "rover-skid.parm"]
    rover = ardupilot.response_setup("rover", env)
    assert isinstance(rover, ardupilot.Setup) and rover.model == "rover" and len(rover.defaults) == 1
    assert "ARDUPILOT_COPTER is not set" in ardupilot.response_setup("quad", env)
    assert "no ArduPilot SITL model" in ardupilot.response_setup("unicycle", env)


def test_the_report_section_keeps_a_stored_comparison_and_renders_it(builtin_pair, tmp_path, monkeypatch):
    """Stored data (a comparison of two built-in models standing in for ArduPilot's) is kept when
    ArduPilot is not there, its figure is drawn again from the data, and the document shows it."""
    src, data = builtin_pair
    out = tmp_path / "results"
    (out / "data").mkdir(parents=True)
    shutil.copy(src / "response-rover.json", out / "data" / "response-rover.json")
    brief = {**data, "sides": [{k: v for k, v in s.items() if k != "series"} for s in data["sides"]]}
    stored = {
        "section": "response",
        "provenance": {
            "scale": {"name": "full"},
            "started_utc": "2026-12-24T10:00:00Z",
            "finished_utc": "2026-12-24T10:10:00Z",
            "duration_s": 600.0,
            "host": {"cpu_model": "a CPU", "cores": 2},
            "git": {"commit": "0123456789abcdef0123456789abcdef01234567", "dirty": False},
        },
        "speedup": 2.0,
        "comparisons": [
            {
                "model": "rover",
                "data": "response-rover.json",
                "figure": "response-rover.png",
                "command": "companion response --model rover --speedup 2",
                "started_utc": "2026-12-24T10:00:00Z",
                "finished_utc": "2026-12-24T10:10:00Z",
                "returncode": 0,
                "result": brief,
            }
        ],
    }
    (out / "data" / "response.json").write_text(json.dumps(stored))
    monkeypatch.delenv("ARDUPILOT_ROVER", raising=False)
    monkeypatch.delenv("ARDUPILOT_COPTER", raising=False)
    monkeypatch.chdir(ROOT)
    scale = replace(TINY, response=("rover", "quad"))
    report.build(out, scale, only=("response",), log=lambda line: None, redraw=True)
    after = json.loads((out / "data" / "response.json").read_text())
    rover, quad = after["comparisons"]
    assert "ARDUPILOT_ROVER is not set" in rover["kept"] and rover["result"] == brief
    assert rover["kept_provenance"]["git"]["commit"].startswith("0123456789")
    assert "ARDUPILOT_COPTER is not set" in quad["skipped"]
    assert (out / "response-rover.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = (out / "RESULTS.md").read_text()
    section = doc.split("## Response against ArduPilot")[1]
    assert "### rover" in section and "Kept from an earlier run" in section
    assert "![rover:" in section and "(response-rover.png)" in section
    assert "| speed delay | 0.0" in section and "The measured responses, one against the other" in section
    assert "quad: skipped: ARDUPILOT_COPTER is not set" in section
    assert "Commit: `0123456789` (clean)" in section  # the stored run's commit, not this one's
    assert check_provenance(section) >= 2


@pytest.mark.parametrize("model", ["rover", "rover-skid", "quad"])
def test_ardupilot_against_the_builtin_preset(model, tmp_path, capsys):
    setup = ardupilot.response_setup(model)
    if isinstance(setup, str):
        pytest.skip(setup)
    if ardupilot.free_instance() is None:
        pytest.skip("no free ArduPilot instance ports on loopback")
    rc = main(
        ["response", "--model", model, "--speedup", "2", "--log-dir", str(tmp_path), "--data", str(tmp_path / "d.json")]
    )
    text = capsys.readouterr().out
    print(text[:4000])
    assert rc == 0, text[-3000:]
    data = json.loads((tmp_path / "d.json").read_text())
    ap, builtin = (s["fit"] for s in data["sides"])
    # the preset is ArduPilot's fitted response (sim/vehicle_models.py): the same figures, within
    # what one run varies (logs/results/RESULTS.md, section response)
    for key in ("speed_delay_s", "yaw_delay_s"):
        assert builtin[key] == pytest.approx(ap[key], abs=0.06), key
    for key in ("speed_tau_s", "yaw_tau_s", "course_tau_s"):
        assert builtin[key] == pytest.approx(ap[key], rel=0.3, abs=0.02), key
    assert builtin["turned_at_standstill"] == ap["turned_at_standstill"]
    b = data["between"]
    # the same sequence on both: only step edges a setpoint period apart differ (a wrong sequence: ~0.3)
    assert b["speed_command_rms"] < 0.1 and b["yaw_command_rms"] < 0.1
    # the measured responses, one against the other: about twice what one run of each model gave
    assert b["speed_rms"] < 0.06 and b["yaw_rms"] < 0.1


def test_late_setpoints_are_left_out_of_the_comparison_and_counted():
    """One side's driver starved for 2 s (its last command held, then nothing): those samples are
    not compared, the rest is, and the time left out is said."""
    from companion.commands.response import between

    t = np.arange(0.0, 20.0, 0.04)
    u = np.where(t < 10.0, 0.3, 0.6)
    a = {"t": t, "u_v": u, "u_w": 0 * t, "y_v": u.copy(), "y_w": 0 * t, "late": 0 * t}
    starved = (t >= 9.0) & (t < 11.0)
    b = {k: v.copy() for k, v in a.items()}
    b["u_v"][starved] = 0.3
    b["y_v"][starved] = 0.3
    b["late"] = starved.astype(float)
    out = between(a, b)
    assert out["late_s"] == pytest.approx(2.0, abs=0.05)
    assert out["speed_command_rms"] == pytest.approx(0.0, abs=1e-12) and out["speed_rms"] == pytest.approx(
        0.0, abs=1e-12
    )
    b.pop("late")
    assert between(a, b)["speed_command_rms"] > 0.05  # unmarked, the same stretch is a difference
