"""Fault injection end to end: the built-in SITL with a ``sim.faults.FaultPlan``, the service over
UDP (the shared Rig: lockstep, 300 particles), each fault's reaction (companion/DESIGN.md §9) asserted
from the SITL's own truth: never closer than d0 while the reaction is in force, and the run goes
on (resumes) afterwards. Plus the plan, the spec parser and the campaign hooks in one process."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import common as m2
from test_service_support import Rig, command, gcs

from protocols.errors import FieldError
from sim.faults import FaultPlan, FaultWindow, parse_spec

D0 = 0.3


def _safe(rig) -> None:
    t = rig.sitl.truth()
    assert t.collisions == 0, t
    assert t.min_clearance >= D0, t


def _states(rig) -> list[str]:
    return [tr.new.value for tr in rig.service.engagement.history]


def _rig(plan: FaultPlan, **kw) -> Rig:
    rig = Rig(**kw)
    rig.sitl.set_faults(plan)
    return rig


def _resumes(rig, t_after: float, metres: float = 0.3) -> None:
    """Commanding again after the fault and making progress along the boundary."""
    rig.wait_sim(t_after)
    rig.wait(lambda: rig.state == "commanding", 30, "commanding after the fault")
    p = rig.sitl.truth().progress_m
    rig.wait(lambda: rig.sitl.truth().progress_m > p + metres, 60, "progress after the fault")


def test_sensor_dropout_stops_then_resumes_safely():
    plan = FaultPlan((FaultWindow("dropout", 8.0, 9.5),))
    with _rig(plan) as rig:
        rig.wait_sim(9.4)
        assert "sensor_stale" in _states(rig)
        _safe(rig)
        _resumes(rig, 10.0)
        _safe(rig)
        assert rig.sitl.fault_counters.readings_dropped == 15
        assert rig.sitl.counters["setpoint_timeouts"] == 0  # stopped by zero setpoints, not the 3 s timeout


def test_invalid_burst_stops_then_resumes_safely():
    plan = FaultPlan((FaultWindow("invalid", 8.0, 9.0),))
    with _rig(plan) as rig:
        rig.wait_sim(8.9)
        assert "sensor_stale" in _states(rig)
        assert rig.service.link.counters.invalid_readings >= 5
        _resumes(rig, 9.5)
        _safe(rig)
        assert rig.service.stats.controller_resets == 0  # the estimator keeps its belief across the burst


def test_noise_beyond_the_bound_keeps_the_vehicle_clear():
    # several bursts of readings 0.1-0.4 m beyond the 0.1 m bound, both signs
    plan = FaultPlan(tuple(FaultWindow("overnoise", t, t + 0.3, 0.3) for t in (6.0, 9.0, 12.0, 15.0)))
    with _rig(plan) as rig:
        rig.wait_sim(20.0)
        _safe(rig)
        assert rig.sitl.fault_counters.readings_overnoise >= 10
        assert rig.state == "commanding"
        assert rig.sitl.truth().progress_m > 1.0


def test_delayed_and_reordered_frames():
    plan = FaultPlan(delay_ms=20.0, reorder_pct=20.0, seed=3)
    with _rig(plan) as rig:
        rig.wait_sim(15.0)
        _safe(rig)
        fc = rig.sitl.fault_counters
        assert fc.frames_delayed > 100 and fc.frames_reordered > 10
        assert rig.state == "commanding"
        assert rig.sitl.truth().progress_m > 1.0


def test_packet_loss_percent():
    plan = FaultPlan(loss_pct=10.0, seed=5)
    with _rig(plan) as rig:
        # the 20 s count from the engagement: before it, the lockstep vehicle stands still and its
        # clock runs at its idle pace while the handshake and the first fence downloads (two that
        # agree) retry their lost frames, which under load can take most of 20 s of vehicle time
        rig.wait(lambda: rig.state == "commanding", 60, "commanding")
        rig.wait_sim(rig.sitl.time_s + 20.0)
        _safe(rig)
        fc = rig.sitl.fault_counters
        assert fc.frames_lost_out > 20 and fc.frames_lost_in > 5
        rig.wait(lambda: rig.state == "commanding", 30, "commanding")
        assert rig.sitl.truth().progress_m > 1.0


def test_heartbeats_stop_link_lost_then_recovers():
    plan = FaultPlan((FaultWindow("heartbeat_stop", 8.0, 13.0),))
    with _rig(plan) as rig:
        # from the transition history: in lockstep the state may last only a few wall milliseconds
        rig.wait(lambda: "link_lost" in _states(rig), 60, "link_lost")
        _safe(rig)
        _resumes(rig, 13.5)
        _safe(rig)
        assert rig.service.stats.controller_resets >= 1  # a fresh estimator after the loss


def test_autopilot_reboot_time_boot_ms_resets():
    # a rebooted autopilot comes back disarmed in HOLD: the service treats that as an override (it
    # never re-arms by itself, even with --engage); the pilot arming in GUIDED again resumes
    plan = FaultPlan((FaultWindow("reboot", 10.0, 10.0),))
    with _rig(plan) as rig:
        rig.wait(lambda: rig.sitl.reboots == 1, 60, "the reboot")
        assert not rig.sitl.armed and rig.sitl.mode == "HOLD"
        rig.wait(lambda: rig.service.link.counters.reboots == 1, 30, "the service sees the reboot")
        rig.wait(lambda: rig.state == "override", 30, "override")
        assert any("rebooted" in line for line in rig.lines)
        assert rig.sitl.time_boot_ms < rig.sitl.t_ms - 5000  # the vehicle clock started again
        _safe(rig)
        c = gcs(rig.sitl.port)
        try:
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 15) == m2.MAV_RESULT_ACCEPTED
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
            _resumes(rig, rig.sitl.time_s + 0.5)
        finally:
            c.close()
        _safe(rig)
        assert rig.service.stats.controller_resets >= 1


def test_mode_switched_away_then_handed_back():
    plan = FaultPlan((FaultWindow("mode_away", 8.0, 10.0),))
    with _rig(plan) as rig:
        rig.wait(lambda: "override" in _states(rig), 60, "override")
        _safe(rig)
        rig.wait_sim(10.0)
        # the service stopped commanding while the pilot had it: at most a setpoint or two in
        # flight reached the vehicle in HOLD
        assert rig.sitl.counters["setpoints_not_engaged"] <= 2, rig.sitl.counters
        _resumes(rig, 10.5)
        _safe(rig)


def test_random_sensor_faults_over_a_run():
    plan = FaultPlan.random(7, 40.0, per_minute=12.0, first_s=5.0)
    assert len(plan.windows) >= 3
    with _rig(plan) as rig:
        rig.wait_sim(40.0, timeout=120)
        _safe(rig)
        rig.wait(lambda: rig.state == "commanding", 30, "commanding at the end")


# --- plan and spec ------------------------------------------------------------------------------


def test_spec_parses_and_is_deterministic():
    a = parse_spec(
        "loss=5,delay=30,reorder=2,dropout=0.02,invalid=0.01,overnoise=0.05,"
        "heartbeat_stop_at=20,reboot_at=60,mode_away_at=30,mode_away_s=2",
        seed=4,
    )
    b = parse_spec(
        "loss=5,delay=30,reorder=2,dropout=0.02,invalid=0.01,overnoise=0.05,"
        "heartbeat_stop_at=20,reboot_at=60,mode_away_at=30,mode_away_s=2",
        seed=4,
    )
    assert a == b and a.loss_pct == 5 and a.delay_ms == 30 and a.reorder_pct == 2
    kinds = {w.kind for w in a.windows}
    assert kinds == {"dropout", "invalid", "overnoise", "heartbeat_stop", "reboot", "mode_away"}
    assert a.active("mode_away", 31.0) is not None and a.active("mode_away", 32.5) is None
    assert a.active("reboot", 60.0) is not None
    assert parse_spec("", seed=1).empty


@pytest.mark.parametrize(
    "spec, field",
    [
        ("bogus=1", "faults"),
        ("loss=abc", "faults.loss"),
        ("loss=150", "faults.loss"),
        ("dropout=2", "faults.dropout"),
        ("reboot_at=3", "faults.reboot_at"),
        ("loss", "faults.loss"),
        ("delay=-1", "faults.delay"),
        ("delay=inf", "faults.delay"),
    ],
)
def test_bad_spec_names_the_field(spec, field):
    with pytest.raises(FieldError) as e:
        parse_spec(spec)
    assert e.value.field == field


def test_sim_cli_bad_faults_exits_2_with_one_line():
    r = subprocess.run(
        [sys.executable, "-m", "companion", "sim", "--faults", "loss=abc", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "faults.loss" in lines[0], r.stderr


def test_sim_cli_runs_with_faults_and_reports_them():
    import json

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion",
            "sim",
            "--listen",
            "udpin:127.0.0.1:0",
            "--speedup",
            "50",
            "--duration",
            "12",
            "--scenario",
            "simple",
            "--faults",
            "dropout=0.05,reboot_at=6",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["faults"]["reboots"] == 1 and out["faults"]["readings_dropped"] > 0
    assert out["counters"]["reboots"] == 1


def test_random_plan_is_seeded():
    a, b, c = FaultPlan.random(1, 300.0), FaultPlan.random(1, 300.0), FaultPlan.random(2, 300.0)
    assert a == b and a != c
    assert all(w.start_s >= 5.0 and w.end_s <= 300.0 + 3 for w in a.windows)
    assert math.isclose(len(a.windows) / 5.0, 2.0, rel_tol=0.8)  # about 2 a minute


# --- one process (campaign hooks) -----------------------------------------------------------------


def test_campaign_hook_runs_an_episode_with_faults_and_counts_them():
    from companion.commands import faults
    from companion.commands.closed_loop import run_episode
    from companion.core.config import Params, with_overrides
    from sim.scenarios import get_scenario

    params = with_overrides(Params(), {"estimator.n_particles": 300})
    kw = faults.run_episode_kwargs(3, per_minute=20.0)
    res = run_episode(get_scenario("simple"), params, seed=3, laps=0.5, max_time=40.0, **kw)
    c = faults.episode_counters(kw, res)
    assert c["faults_injected"] >= 5
    assert c["collisions"] == 0 and res.summary["collisions"] == 0
    assert c["min_clearance_m"] >= D0
    assert c["recoveries"] + c["unrecovered"] + c["cut_by_end"] == c["fault_windows"]
    assert c["recoveries"] >= 1
    assert c["time_stopped_s"] >= 0.0
