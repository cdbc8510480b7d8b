"""The closed loop in one process: safety (Prop. 4.1), progress, adaptive speed, determinism.

Small particle counts keep the suite fast; the Fig. 5 configuration (5000 particles) runs on the
two reference scenarios. Larger batches run in `companion campaign` (README "Campaigns").
"""

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from companion.commands.closed_loop import run_episode
from companion.core.config import Params, with_overrides
from sim.obstacles import load_obstacle
from sim.scenarios import SCENARIOS, get_scenario, random_obstacle

D0 = Params().vehicle.d0
OBSTACLES = sorted((Path(__file__).parent / "obstacles").glob("*.json"))


def few(n=300, base=None):
    return with_overrides(base or Params(), {"estimator.n_particles": n})


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_is_safe_and_completes_a_lap(name):
    r = run_episode(get_scenario(name), few(), seed=1, laps=1.0)
    s = r.summary
    assert s["collisions"] == 0 and s["min_clearance_m"] >= D0, s
    assert s["laps"] >= 1.0, s
    assert s["max_stall_s"] < 30.0, s


@pytest.mark.parametrize("path", OBSTACLES, ids=[p.stem for p in OBSTACLES])
def test_regression_obstacles_are_safe(path):
    """Obstacle files kept because they are hard: concave corners, thin walls, tiny circles."""
    r = run_episode(load_obstacle(path), few(), seed=2, laps=1.0, max_time=400.0)
    assert r.summary["collisions"] == 0 and r.summary["min_clearance_m"] >= D0, r.summary


def test_fifty_random_obstacles_are_safe():
    worst = math.inf
    for seed in range(50):
        r = run_episode(random_obstacle(seed), few(150), seed=seed, laps=1.0, max_time=25.0)
        s = r.summary
        assert s["collisions"] == 0 and s["min_clearance_m"] >= D0, (seed, s)
        worst = min(worst, s["min_clearance_m"])
    assert worst >= D0


@pytest.mark.parametrize("name", ["simple", "complex"])
def test_fig5_parameters_full_lap_with_noise(name):
    r = run_episode(get_scenario(name), Params(), seed=0, laps=1.0, noise=0.1)
    s = r.summary
    assert s["particles"] == 5000
    assert s["laps"] >= 1.0 and s["collisions"] == 0 and s["min_clearance_m"] >= D0, s
    assert s["max_stall_s"] < 30.0, s
    if name == "complex":
        # adaptive speed: slower at the concave corners than on straight stretches
        assert s["speed_concave_mps"] < 0.9 * s["speed_straight_mps"], s


def test_paper_literal_variant_is_safe():
    r = run_episode(
        get_scenario("rounded-l"),
        Params.paper_literal(**{"estimator.n_particles": 300}),
        seed=0,
        laps=1.0,
        max_time=120.0,
    )
    assert r.summary["collisions"] == 0 and r.summary["min_clearance_m"] >= D0


def test_clockwise_small_circle():
    spec = get_scenario("small-circle")
    assert spec.direction == "cw"
    r = run_episode(spec, few(), seed=3, laps=1.0)
    assert r.summary["laps"] >= 1.0 and r.summary["collisions"] == 0


def _setpoints(seed):
    r = run_episode(get_scenario("rounded-l"), few(400), seed=seed, laps=1.0, max_time=30.0)
    return np.array([(q.v_cmd, q.yaw_rate_cmd) for q in r.records])


def test_same_seed_same_setpoints():
    a, b = _setpoints(7), _setpoints(7)
    assert a.shape == b.shape and np.array_equal(a, b)
    c = _setpoints(8)
    assert not (c.shape == a.shape and np.array_equal(a, c))


def test_noise_beyond_the_bound_still_keeps_d0():
    """Noise above Delta_d_meas voids the guarantee in theory; measured here, it still held."""
    r = run_episode(get_scenario("complex"), few(), seed=4, laps=0.5, noise=0.6, max_time=200.0)
    assert r.summary["collisions"] == 0


def test_summary_reports_yaw_rate_tv_and_the_safe_disk_bound():
    """yaw_rate_tv_dps2 is the mean |change of the yaw-rate command| per second; beside each
    stretch's mean speed, the mean of sqrt(2 u_sp R) over the same periods."""
    p = with_overrides(Params(), {"estimator.n_particles": 100})
    r = run_episode(get_scenario("rounded-l"), p, seed=0, laps=1.0, max_time=12.0)
    s, rec = r.summary, r.records
    w = np.array([q.yaw_rate_cmd for q in rec])
    assert s["yaw_rate_tv_dps2"] == pytest.approx(np.degrees(np.abs(np.diff(w)).mean() / p.planner.control_period))
    straight = [q for q in rec if not q.near_concave and abs(q.curvature) <= 0.05]
    bound = [math.sqrt(2 * p.planner.u_sp * max(q.d_meas - 0.4 - 0.3, 0.0)) if q.valid else 0.0 for q in straight]
    assert straight and s["speed_bound_straight_mps"] == pytest.approx(np.mean(bound))
    for k in ("speed_bound_concave_mps", "speed_bound_convex_mps"):
        assert k in s


def test_lap_time_counts_from_the_first_control_step():
    """Through MAVLink the first setpoint comes after a wall-clock handshake (the SITL's clock
    reads 1.1 or 1.2 s then, the vehicle standing still), so the lap time is measured from the
    first control step: the same steps shifted in time give the same lap time."""
    from dataclasses import replace as dc_replace

    from companion.commands.closed_loop import summarize

    p = with_overrides(Params(), {"estimator.n_particles": 100})
    r = run_episode(get_scenario("small-circle"), p, seed=0, laps=1.0)
    assert r.summary["laps"] >= 1.0 and r.records[0].t == 0.0
    truth = SimpleNamespace(
        progress_m=r.summary["progress_m"],
        t=r.summary["sim_time_s"],
        laps=r.summary["laps"],
        min_clearance=r.summary["min_clearance_m"],
        collisions=0,
    )
    for shift in (1.1, 1.2):
        later = [dc_replace(q, t=q.t + shift) for q in r.records]
        s = summarize(
            later, SimpleNamespace(**{**vars(truth), "t": truth.t + shift}), r.summary["perimeter_m"], 0.0, None, p, 1.0
        )
        assert s["lap_time_s"] == pytest.approx(r.summary["lap_time_s"], abs=1e-9)


# ---------------------------------------------------------------------------------------------
# the standoff: true distance - d_des after the approach, per stretch, and crossings per straight side


def test_approach_ends_near_d_des_or_15_s_after_the_first_step():
    from companion.commands.closed_loop import approach_end

    t = np.arange(300) * 0.1
    assert approach_end(t, np.where(np.arange(300) < 51, 0.5, 0.05)) == 51  # within 0.1 m from t = 5.1 s
    assert approach_end(t, np.where(np.arange(300) < 51, -0.5, -0.1)) == 51  # the band holds on both sides
    assert approach_end(t, np.full(300, 0.5)) == 150  # never near: 15 s after the first step
    assert approach_end(t + 1.1, np.full(300, 0.5)) == 150  # counted from the first step, not t = 0
    assert approach_end(t[:100], np.full(100, 0.5)) == 100  # neither within 10 s: no record after it
    assert approach_end(t[:0], t[:0]) == 0


def test_crossings_go_from_beyond_the_band_on_one_side_to_beyond_it_on_the_other():
    from companion.commands.closed_loop import crossings, side_visit_crossings

    assert crossings(np.array([0.1, 0.01, -0.01, 0.015, 0.1])) == 0  # inside the 2 cm band: not a crossing
    assert crossings(np.array([0.1, -0.03, 0.01, -0.05, 0.03])) == 2
    assert crossings(np.array([0.0, 0.01, -0.25, 0.25])) == 1  # the band before the first side seen counts nothing
    assert crossings(np.array([])) == 0
    e = np.array([0.1, -0.1, 0.1, 0.1, -0.1, 0.1, -0.1, 0.1])
    side = np.array([-1, 0, 0, -1, 0, 0, 1, 1])
    # side 0 twice (left for a curved stretch in between): two visits; each counted on its own
    assert side_visit_crossings(e, side) == [1, 1, 1]


def _standoff_case():
    """Nine periods at d_des = 1.5 m: an approach period 0.75 m out, two convex ones 1/16 m out,
    four straight ones on side 0 alternating +-0.25 m (three crossings), two concave ones on side 1
    at -0.5 and 0 m; binary fractions, so every figure below is exact."""
    err = np.array([0.75, 0.0625, 0.0625, 0.25, -0.25, 0.25, -0.25, -0.5, 0.0])
    straight = np.array([1, 0, 0, 1, 1, 1, 1, 0, 0], dtype=bool)
    convex = np.array([0, 1, 1, 0, 0, 0, 0, 0, 0], dtype=bool)
    concave = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1], dtype=bool)
    side = np.array([0, -1, -1, 0, 0, 0, 0, 1, 1])
    return np.arange(9) * 0.1, 1.5 + err, straight, convex, concave, side


def _check_standoff_case(s):
    assert s["standoff_approach_s"] == pytest.approx(0.1)  # the first period is the approach, left out
    assert s["standoff_rms_m"] == pytest.approx(math.sqrt((2 / 256 + 4 / 16 + 1 / 4) / 8))
    assert s["standoff_p95_m"] == pytest.approx(0.25 + 0.65 * 0.25)  # |e| sorted, 95 % of the way: 6.65 of 7
    assert s["standoff_mean_m"] == pytest.approx((0.125 - 0.5) / 8)
    assert s["standoff_straight_rms_m"] == pytest.approx(0.25) and s["standoff_straight_p95_m"] == pytest.approx(0.25)
    assert s["standoff_convex_rms_m"] == pytest.approx(0.0625) and s["standoff_convex_p95_m"] == pytest.approx(0.0625)
    assert s["standoff_concave_rms_m"] == pytest.approx(math.sqrt(0.125))
    assert s["standoff_concave_p95_m"] == pytest.approx(0.95 * 0.5)
    assert s["standoff_concave_inside_m"] == pytest.approx(0.5)
    # side 0's visit in the approach is left out: two visits, side 0 with 3 crossings and side 1 with none
    assert (s["crossings_per_side_max"], s["crossings_per_side_mean"], s["crossings_side_visits"]) == (3, 1.5, 2)


def test_standoff_statistics_of_a_hand_built_trace():
    from companion.commands.closed_loop import standoff_statistics

    t, distance, straight, convex, concave, side = _standoff_case()
    s = standoff_statistics(t, distance, 1.5, straight, convex, concave, side)
    assert s["standoff_target_m"] == 1.5
    _check_standoff_case(s)


def test_absent_stretches_are_nan_in_the_summary_and_null_in_its_json():
    import json

    from companion.commands.closed_loop import standoff_statistics
    from companion.commands.simulate import _jsonable

    t, distance, straight, convex, concave, side = _standoff_case()
    none = np.zeros(9, dtype=bool)
    s = standoff_statistics(t, distance, 1.5, straight | concave, convex, none, np.full(9, -1))
    assert math.isfinite(s["standoff_rms_m"]) and math.isfinite(s["standoff_straight_rms_m"])
    for k in ("standoff_concave_rms_m", "standoff_concave_p95_m", "standoff_concave_inside_m"):
        assert math.isnan(s[k]), k
    assert math.isnan(s["crossings_per_side_max"]) and math.isnan(s["crossings_per_side_mean"])
    assert s["crossings_side_visits"] == 0
    out = json.loads(json.dumps(_jsonable(s), allow_nan=False))
    assert out["standoff_concave_rms_m"] is None and out["crossings_per_side_max"] is None
    # never within 0.1 m and shorter than 15 s: no record after the approach, every figure NaN
    far = standoff_statistics(t, distance + 1.0, 1.5, straight, convex, concave, side)
    assert all(math.isnan(far[k]) for k in ("standoff_approach_s", "standoff_rms_m", "standoff_p95_m"))


def test_summarize_measures_from_a_baselines_own_target_or_d_des():
    """summarize classifies the records as the stretch speeds do (near a concave part, else by the
    curvature) and measures from the controller's d_target, or planner.d_des without one."""
    from companion.commands.closed_loop import StepRecord, summarize

    t, distance, straight, convex, concave, side = _standoff_case()
    records = [
        StepRecord(
            t=float(t[i]), x=0.0, y=0.0, theta=0.0, v=0.5, yaw_rate=0.0, d_meas=float(distance[i]), side=1,
            valid=True, true_distance=float(distance[i]), true_alpha=0.0, progress_m=0.05 * i,
            curvature=2.0 if convex[i] else (-2.0 if concave[i] else 0.0), near_concave=bool(concave[i]),
            v_cmd=0.5, yaw_rate_cmd=0.0, status="ok", update_ms=1.0, alpha_err=math.nan, in_spread=math.nan,
            straight_side=int(side[i]),
        )
        for i in range(9)
    ]  # fmt: skip
    truth = SimpleNamespace(progress_m=0.4, t=0.9, laps=0.1, min_clearance=1.0, collisions=0)
    p = Params()
    s = summarize(records, truth, 4.0, 0.0, SimpleNamespace(d_target=1.5), p, 1.0)
    assert s["standoff_target_m"] == 1.5
    _check_standoff_case(s)
    s = summarize(records, truth, 4.0, 0.0, None, p, 1.0)
    assert s["standoff_target_m"] == p.planner.d_des != 1.5
    assert s["standoff_rms_m"] != pytest.approx(math.sqrt((2 / 256 + 4 / 16 + 1 / 4) / 8))


def _side_lengths(spec, ds=0.01):
    from companion.commands.closed_loop import straight_sides

    side_at = straight_sides(spec.obstacle)
    idx = np.array([side_at(a) for a in np.arange(0.0, spec.obstacle.perimeter, ds)])
    return [float(np.count_nonzero(idx == k) * ds) for k in range(idx.max() + 1)], idx


def test_straight_sides_of_the_rounded_polygons():
    """complex: ten edges with 0.5 m corners, each side 1 m shorter than its edge; arc 0 is the middle
    of the bottom edge, so side 0 is the right edge and the bottom edge, through arc 0, the last."""
    lengths, idx = _side_lengths(get_scenario("complex"))
    assert lengths == pytest.approx([3, 2, 2, 3, 3, 7, 4, 2, 5, 9], abs=0.1)
    assert idx[0] == idx[-1] == 9 and (idx == -1).any()
    lengths, _ = _side_lengths(get_scenario("rounded-l"))  # edges 6, 2, 4, 4, 2, 6; the 1 m sides count
    assert sorted(lengths) == pytest.approx([1, 1, 3, 3, 5, 5], abs=0.1)
    lengths, _ = _side_lengths(get_scenario("wall"))  # a 12 x 0.4 m stadium: two long sides, round ends
    assert lengths == pytest.approx([11.6, 11.6], abs=0.1)
    _, idx = _side_lengths(get_scenario("circle"))
    assert (idx == -1).all()


@pytest.mark.parametrize("controller", ["pf", "sliding-mode"])
def test_simulate_json_reports_the_standoff(controller, capsys):
    """A real run past a straight side, a convex and a concave corner of rounded-l: every standoff
    figure present and finite, measured from d_des."""
    import json

    from companion.cli import main

    argv = ["simulate", "--scenario", "rounded-l", "--controller", controller, "--max-time", "35", "--no-log"]
    assert main([*argv, *(["--particles", "100"] if controller == "pf" else []), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["collisions"] == 0 and s["min_clearance_m"] >= D0
    assert s["standoff_target_m"] == Params().planner.d_des
    assert 0 <= s["standoff_approach_s"] <= 15.0
    for k in ("", "straight_", "convex_", "concave_"):
        assert s[f"standoff_{k}rms_m"] > 0 and s[f"standoff_{k}p95_m"] > 0, k
    assert s["crossings_side_visits"] >= 2
    assert 0 <= s["crossings_per_side_mean"] <= s["crossings_per_side_max"]


def test_a_baselines_own_target_is_the_standoffs():
    """sliding-mode told to hold 1.2 m is measured from 1.2 m, not from planner.d_des."""
    r = run_episode(
        get_scenario("rounded-l"), Params(), seed=0, controller="sliding-mode", max_time=8.0,
        controller_kwargs={"d_target": 1.2},
    )  # fmt: skip
    s = r.summary
    assert s["standoff_target_m"] == 1.2
    # the start is 1.2 m out (sim.scenarios.START_DISTANCE): no approach, the whole trace counts
    assert s["standoff_approach_s"] == 0.0
    err = np.array([q.true_distance for q in r.records]) - 1.2
    assert s["standoff_rms_m"] == pytest.approx(np.sqrt(np.mean(err**2)))
