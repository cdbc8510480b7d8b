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
    assert p.planner.short_commit is False and p.planner.yaw_smoothing_s == 0.0
    assert p.planner.memory_m == 0.0 and not p.planner.memory_inward and not p.planner.reverse_in_motion


def test_defaults_certify_by_the_short_commitment_and_the_past_disks():
    p = Params()
    assert p.planner.short_commit is True and p.planner.memory_m > 0


def test_defaults_filter_the_turns_and_the_unfiltered_preset_does_not():
    p = Params()
    pl = p.planner
    assert pl.short_commit and pl.memory_m > 0 and pl.yaw_smoothing_s > 0
    assert pl.yaw_smoothing_profile and pl.yaw_smoothing_fallback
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


def test_steer_at_hold_needs_eq8_turns_and_a_held_speed():
    with pytest.raises(ConfigError, match=r"planner\.steer_at_hold"):
        Params(planner=PlannerParams(steer_at_hold=True, extra_first_dv=(0.2, -0.2)))
    with pytest.raises(ConfigError, match=r"planner\.steer_at_hold"):
        Params(planner=PlannerParams(steer_at_hold=1))
    with pytest.raises(ConfigError, match=r"planner\.yaw_smoothing_room_m"):
        Params(planner=PlannerParams(yaw_smoothing_room_m=-0.5))


def test_paper_literal_has_no_yaw_filter():
    pl = Params.paper_literal().planner
    assert not pl.yaw_smoothing_profile and not pl.yaw_smoothing_fallback
    assert not pl.steer_at_hold and pl.yaw_smoothing_room_m == 0.0
    assert Params.paper_literal().estimator.kappa_sd == 5.0  # Fig. 5
    with pytest.raises(ConfigError, match=r"planner\.yaw_smoothing_fallback"):
        Params(planner=PlannerParams(yaw_smoothing_fallback="yes"))
    with pytest.raises(ConfigError, match=r"planner\.yaw_smoothing_s"):
        Params(planner=PlannerParams(yaw_smoothing_s=-1.0))


def test_past_disks_without_the_short_commitment_are_ignored_not_refused():
    assert Params(planner=PlannerParams(short_commit=False)).planner.memory_m > 0


@pytest.mark.parametrize(
    "key,value",
    [
        ("planner.memory_drift", -0.1),
        ("planner.memory_drift", 0.5),
        ("planner.memory_margin_m", float("nan")),
        ("vehicle.rest_speed", -0.01),
        ("planner.yaw_smoothing_room_m", float("inf")),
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
        # switches that no path turned on were removed: a file that names one is refused
        ("[planner]\narc_yaw_rates = [0.1]\n", "planner.arc_yaw_rates", "unknown field"),
        ("[planner]\nheading_targets = []\n", "planner.heading_targets", "unknown field"),
        ("[planner]\nhold_speed = false\n", "planner.hold_speed", "unknown field"),
        ("[planner]\nsamples_per_step = 10\n", "planner.samples_per_step", "unknown field"),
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


def test_the_departures_registry_matches_the_presets_field_by_field():
    """Every field where Params() and Params.paper_literal() differ is in the registry, and each
    entry's paper and default values are the presets' own; "default" entries depart by default,
    "ablation" entries do not."""
    from companion.core.config import departures

    def flat(p):
        return {f"{sec}.{k}": v for sec, sub in p.to_dict().items() if isinstance(sub, dict) for k, v in sub.items()}

    default, paper = flat(Params()), flat(Params.paper_literal())
    entries = {d.field: d for d in departures()}
    assert len(entries) == len(departures())  # no field twice
    differ = {k for k in default if default[k] != paper[k]}
    assert differ <= set(entries), differ - set(entries)
    for name, d in entries.items():
        assert name in default, name
        assert d.default == default[name] and d.paper == paper[name], name
        assert d.kind == ("default" if d.default != d.paper else "ablation"), name
        assert d.why.endswith(".") and len(d.why) < 160, name
    assert entries["vehicle.rest_speed"].kind == "ablation"
    # the --unfiltered preset changes only fields of the registry
    unfiltered = flat(Params.unfiltered())
    assert {k for k in default if default[k] != unfiltered[k]} <= set(entries)


def test_a_recorded_run_with_a_retired_field_replays_only_if_it_was_inert():
    from companion.core.config import RETIRED, from_dict, without_retired

    recorded = Params.paper_literal().to_dict()
    recorded["planner"].update({"arc_yaw_rates": [], "gamma_yaw": 0.0, "heading_gain": 1.0, "samples_per_step": 10})
    assert from_dict(without_retired(recorded), Params.paper_literal()) == Params.paper_literal()
    with pytest.raises(ConfigError, match="unknown field"):
        from_dict(recorded, Params.paper_literal())  # a file that names it is still refused
    recorded["planner"]["arc_yaw_rates"] = [0.1, -0.1]
    with pytest.raises(ConfigError) as exc:
        without_retired(recorded)
    assert exc.value.field == "planner.arc_yaw_rates" and "removed" in exc.value.rule
    assert all(k.split(".", 1)[1] not in {f for f in PlannerParams.__dataclass_fields__} for k in RETIRED)
