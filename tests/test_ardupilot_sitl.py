"""Opt-in: the service against ArduPilot's own SITL binaries (Rover, Copter).

Runs the real autopilot, the service (``companion run --engage``) on its SERIAL0 and the virtual
rangefinder (``companion sim --attach``) on its SERIAL1, all on free loopback UDP ports
(``sim.ardupilot.run_lap``, which ``companion report`` uses too), and checks from the
rangefinder's truth that the vehicle goes one lap around a 1 m circle placed 1.2 m to its left and
never comes closer than d0 = 0.3 m to it.

Environment (skipped with the reason when unset, as in CI): ``ARDUPILOT_ROVER`` /
``ARDUPILOT_COPTER`` (the binaries), optionally ``ARDUPILOT_ROVER_DEFAULTS`` /
``ARDUPILOT_COPTER_DEFAULTS`` and ``ARDUPILOT_SPEEDUP``; see ``sim/ardupilot.py``.
"""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from ardupilot_support import model_setup_or_skip, setup_or_skip

from sim import ardupilot

D0 = 0.3


def _check(lap: ardupilot.LapResult) -> None:
    truth = lap.truth
    print("attach truth:", json.dumps(truth))  # the figures (pytest -s shows them)
    msg = f"truth {truth}\nattach: {lap.attach_stdout[-2000:]} {lap.attach_stderr[-2000:]}\n"
    msg += f"service: {lap.service_log[-3000:]}"
    assert lap.service_returncode == 0, msg
    assert truth is not None, msg
    assert "commanding" in lap.service_log, msg
    assert truth["readings"] > 100, msg
    assert truth["min_clearance"] is not None and truth["min_clearance"] >= D0, msg
    assert truth["collisions"] == 0, msg
    assert truth["laps"] >= 1.0 and truth["lap_time_s"] is not None, msg


@pytest.mark.parametrize("vehicle", ["rover", "copter"])
def test_ardupilot_laps_a_circle(tmp_path, vehicle):
    setup = setup_or_skip(vehicle)
    service_args, budget = ardupilot.CIRCLE_LAPS[vehicle]
    lap = ardupilot.run_lap(setup, tmp_path, service_args, budget)
    _check(lap)
    assert f"ardupilot-{vehicle}" in lap.service_log
    if vehicle == "copter":  # ArduCopter's circle flies fast and smooth with its model (--vehicle-model quad)
        print("flight:", json.dumps(lap.flight))
        assert lap.flight is not None
        assert lap.flight["mean_speed_mps"] >= 0.5 and lap.flight["yaw_rate_tv_dps2"] <= 30.0, lap.flight


# `complex` (an L with a notch) on each vehicle, the planner told the vehicle's preset
# (--vehicle-model), the copter also in wind; three held-out concave obstacles on the skid rover
# and the copter (sim.ardupilot.OBSTACLE_LAPS)
@pytest.mark.parametrize("name", list(ardupilot.OBSTACLE_LAPS))
def test_ardupilot_laps_concave_obstacles_with_its_vehicle_model(tmp_path, name):
    model_setup_or_skip(ardupilot.OBSTACLE_LAPS[name].model)
    _, lap = ardupilot.run_obstacle_lap(name, tmp_path)
    assert lap is not None
    _check(lap)


def test_setup_from_env_gives_a_reason_when_a_binary_is_missing(tmp_path):
    assert "ARDUPILOT_ROVER is not set" in ardupilot.setup_from_env("rover", {})
    missing = tmp_path / "ardurover"
    assert "is not an executable file" in ardupilot.setup_from_env("rover", {"ARDUPILOT_ROVER": str(missing)})
    missing.write_text("#!/bin/sh\n")
    missing.chmod(0o755)
    reason = ardupilot.setup_from_env("rover", {"ARDUPILOT_ROVER": str(missing)})
    assert isinstance(reason, str) and "rover.parm" in reason
    parm = tmp_path / "rover.parm"
    parm.write_text("")
    setup = ardupilot.setup_from_env(
        "rover", {"ARDUPILOT_ROVER": str(missing), "ARDUPILOT_ROVER_DEFAULTS": str(parm), "ARDUPILOT_SPEEDUP": "2"}
    )
    assert isinstance(setup, ardupilot.Setup)
    assert setup.model == "rover" and setup.defaults == (str(parm),) and setup.speedup == 2.0


def test_ardupilot_skid_rover_without_its_output_mapping_is_caught_as_not_following(tmp_path):
    """ArduPilot's skid Rover model with rover.parm alone (SERVO1/3 still steering and throttle, not
    ThrottleLeft/Right): it drives much faster than commanded. The service says so and hands it back
    to HOLD before it reaches the wall."""
    setup = setup_or_skip("rover")
    setup = replace(setup, model="rover-skid", defaults=tuple(d for d in setup.defaults if "skid" not in d))
    service_args, _ = ardupilot.CIRCLE_LAPS["rover"]
    lap = ardupilot.run_lap(setup, tmp_path, service_args, 120.0)
    truth = lap.truth
    print("attach truth:", json.dumps(truth))
    lines = [ln for ln in lap.service_log.splitlines() if "not following" in ln or "vehicle parameters" in ln]
    print("\n".join(lines))
    msg = f"truth {truth}\nservice: {lap.service_log[-3000:]}"
    assert any("vehicle not following:" in ln for ln in lines), msg
    assert "handing back: HOLD (vehicle not following)" in lap.service_log, msg
    assert "control handed back (HOLD)" in lap.service_log, msg
    assert "skid_steer False (autopilot SERVOn_FUNCTION)" in lap.service_log, msg
    assert truth is not None and truth["collisions"] == 0 and truth["min_clearance"] >= D0, msg
