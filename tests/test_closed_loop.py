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
