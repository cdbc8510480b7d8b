"""Parameters: Fig. 5 defaults, TOML loading, one clear error per broken rule, exit code 2."""

import math
import subprocess
import sys
from dataclasses import replace

import pytest

from companion.core.config import ConfigError, Params, PlannerParams, load, with_overrides


def test_defaults_are_fig5_but_kappa_sd():
    p = Params()
    assert (p.planner.dt_plan, p.vehicle.yaw_rate_max, p.planner.u_sp, p.vehicle.v_max, p.vehicle.d0) == (
        1.0,
        0.8,
        0.4,
        0.8,
        0.3,
    )
    assert (p.estimator.delta_d_meas, p.estimator.n_particles, p.estimator.d_step, p.estimator.d_hor) == (
        0.4,
        5000,
        0.2,
        2.0,
    )
    assert p.estimator.kappa_max == 5.0
    assert Params.paper_literal().estimator.kappa_sd == 5.0 and p.estimator.kappa_sd == 1.5  # a departure (README)
    assert p.planner.lambdas == tuple(0.5 * k * s for s in (-1,) for k in range(5, 0, -1)) + (0.0,) + tuple(
        0.5 * k for k in range(1, 6)
    )
    assert (p.planner.d_des, p.planner.d_max, p.planner.gamma1, p.planner.gamma2) == (1.4, 10.0, 100.0, 200.0)
    # Assumption 3.1 holds for the defaults
    assert p.planner.j_max > math.pi / (p.vehicle.yaw_rate_max * p.planner.dt_plan) + 2
    assert p.planner.d_dec < p.vehicle.accel_max * p.planner.dt_plan**2


def test_paper_literal_switches_every_departure_off():
    p = Params.paper_literal()
    assert p.planner.extra_first_dv == () and p.planner.distance_cost == "paper"
    assert p.planner.distance_quantile is None and p.planner.recovery is False and p.planner.fit_perturbation is False
    assert p.estimator.fresh_ahead is False and p.estimator.likelihood_sigma == 0.0
    assert p.planner.short_commit is False and p.planner.arc_yaw_rates == ()
    assert p.planner.gamma_yaw == 0.0 and p.planner.yaw_smoothing_s == 0.0
    assert p.planner.memory_m == 0.0 and p.planner.lateral_jerk_max == 0.0 and p.planner.heading_targets == ()
    assert p.planner.hold_speed is False and p.planner.cost_spacing_m == 0.0 and p.planner.heading_ff_s == 0.0


def test_defaults_certify_by_the_short_commitment_and_the_past_disks():
    p = Params()
    assert p.planner.short_commit is True and p.planner.memory_m > 0 and p.planner.arc_yaw_rates == ()


def test_defaults_filter_the_turns_and_the_unfiltered_preset_does_not():
    p = Params()
    pl = p.planner
    assert pl.short_commit and pl.memory_m > 0 and pl.yaw_smoothing_s > 0
    assert pl.yaw_smoothing_profile and pl.yaw_smoothing_fallback and not pl.heading_targets and not pl.hold_speed
    assert pl.steer_at_hold and pl.yaw_smoothing_room_m > 0 and 0.0 in pl.extra_first_dv
    assert p.estimator.kappa_sd < Params.unfiltered().estimator.kappa_sd == 5.0  # Fig. 5
    u = Params.unfiltered().planner
    assert u.yaw_smoothing_s == 0.0 and not u.yaw_smoothing_profile and not u.yaw_smoothing_fallback
    assert not u.steer_at_hold and u.yaw_smoothing_room_m == 0.0
    assert (
        replace(
            u,
            yaw_smoothing_s=pl.yaw_smoothing_s,
            yaw_smoothing_profile=True,
            yaw_smoothing_fallback=True,
            steer_at_hold=True,
            yaw_smoothing_room_m=pl.yaw_smoothing_room_m,
        )
        == pl
    )  # nothing else differs
    with pytest.raises(ConfigError, match=r"planner\.steer_at_hold"):
        with_overrides(Params(), {"planner.arc_yaw_rates": (0.1,)})  # the arcs need the unfiltered preset
    assert with_overrides(Params.unfiltered(), {"planner.arc_yaw_rates": (0.1,)}).planner.arc_yaw_rates == (0.1,)


def test_steer_at_hold_needs_eq8_turns_and_a_held_speed():
    with pytest.raises(ConfigError, match=r"planner\.steer_at_hold"):
        Params(planner=PlannerParams(steer_at_hold=True, extra_first_dv=(0.2, -0.2)))
    with pytest.raises(ConfigError, match=r"planner\.steer_at_hold"):
        Params(planner=PlannerParams(steer_at_hold=True, arc_yaw_rates=(0.1,)))
    with pytest.raises(ConfigError, match=r"planner\.steer_at_hold"):
        Params(planner=PlannerParams(steer_at_hold=1))
    with pytest.raises(ConfigError, match=r"planner\.yaw_smoothing_room_m"):
        Params(planner=PlannerParams(yaw_smoothing_room_m=-0.5))


def test_heading_family_preset():
    pl = Params.heading_family().planner
    assert pl.short_commit and pl.hold_speed and pl.memory_m > 0 and pl.heading_targets and pl.lateral_jerk_max > 0
    assert pl.cost_spacing_m > 0 and pl.heading_ff_s > 0 and pl.arc_yaw_rates == ()


def test_paper_literal_has_no_yaw_filter():
    pl = Params.paper_literal().planner
    assert not pl.yaw_smoothing_profile and not pl.yaw_smoothing_fallback
    assert pl.gamma_heading == 0.0 and not pl.steer_at_hold and pl.yaw_smoothing_room_m == 0.0
    assert Params.paper_literal().estimator.kappa_sd == 5.0  # Fig. 5
    with pytest.raises(ConfigError, match=r"planner\.yaw_smoothing_fallback"):
        Params(planner=PlannerParams(yaw_smoothing_fallback="yes"))
    with pytest.raises(ConfigError, match=r"planner\.gamma_heading"):
        Params(planner=PlannerParams(gamma_heading=-1.0))


def test_held_speed_needs_the_short_commitment():
    with pytest.raises(ConfigError, match=r"planner\.hold_speed"):
        Params(planner=PlannerParams(short_commit=False, hold_speed=True))
    assert Params(planner=PlannerParams(short_commit=False)).planner.memory_m > 0  # ignored without it, no error


@pytest.mark.parametrize(
    "key,value",
    [
        ("planner.heading_targets", (4.0,)),
        ("planner.heading_gain", 0.0),
        ("planner.memory_drift", -0.1),
        ("planner.lateral_jerk_max", -1.0),
        ("planner.cost_spacing_m", float("nan")),
    ],
)
def test_new_planner_fields_are_validated(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        with_overrides(Params(), {key: value})


def test_toml_round_trip(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text(
        'direction = "cw"\n[estimator]\nn_particles = 700\ndelta_d_meas = 0.1\n[planner]\nlambdas = [-1, 0, 1]\n'
    )
    p = load(f)
    assert p.direction == "cw" and p.gamma_trans == -1
    assert p.estimator.n_particles == 700 and p.estimator.delta_d_meas == 0.1
    assert p.planner.lambdas == (-1, 0, 1)


@pytest.mark.parametrize(
    "toml,field,rule",
    [
        ("[planner]\nj_max = 5\n", "planner.j_max", "Assumption 3.1 (eq. 5)"),
        ("[planner]\nd_dec = 0.5\n", "planner.d_dec", "Assumption 3.1 (eq. 6)"),
        ("[vehicle]\nv_max = -1\n", "vehicle.v_max", "must be > 0"),
        ('[vehicle]\nv_max = "fast"\n', "vehicle.v_max", "must be a number"),
        ("[estimator]\nn_particles = 10.5\n", "estimator.n_particles", "must be an integer"),
        ("[estimator]\nn_particles = 0\n", "estimator.n_particles", "must be > 0"),
        ("[estimator]\nbogus = 1\n", "estimator.bogus", "unknown field"),
        ("[nonsense]\nx = 1\n", "nonsense", "unknown section"),
        ('direction = "up"\n', "direction", "must be 'ccw' or 'cw'"),
        ('[planner]\ndistance_cost = "other"\n', "planner.distance_cost", "must be 'paper' or 'symmetric'"),
        ("[planner]\ncontrol_period = 0.3\n", "planner.control_period", "whole multiple"),
        ("[planner]\nu_sp = 0.5\n", "planner.u_sp", "accel_max"),
        ("[planner]\nlambdas = []\n", "planner.lambdas", "non-empty"),
        ("[estimator]\nd_hor = 0.1\n", "estimator.d_hor", "2 * d_step"),
        ("[planner]\nd_des = 0.2\n", "planner.d_des", "d0"),
        ("[estimator]\nlikelihood_sigma = -1\n", "estimator.likelihood_sigma", ">= 0"),
        ("[planner\n", None, "not valid TOML"),
    ],
)
def test_each_rule_has_a_clear_error(tmp_path, toml, field, rule):
    f = tmp_path / "bad.toml"
    f.write_text(toml)
    with pytest.raises(ConfigError) as exc:
        load(f)
    if field is not None:
        assert exc.value.field == field
    assert rule in exc.value.rule


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read file"):
        load(tmp_path / "absent.toml")


def test_cli_bad_config_exits_2_with_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[planner]\nj_max = 3\n")
    r = subprocess.run(
        [sys.executable, "-m", "companion", "simulate", "--config", str(f), "--no-log"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and "planner.j_max" in lines[0] and "Assumption 3.1" in lines[0]


def test_overrides():
    p = with_overrides(Params(), {"estimator.n_particles": 123, "direction": "cw"})
    assert p.estimator.n_particles == 123 and p.direction == "cw"
