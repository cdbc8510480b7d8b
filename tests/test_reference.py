"""The compiled kernels against the plain-numpy reference backend: same setpoints, same states."""

import numpy as np
import pytest

from companion.commands.closed_loop import run_episode
from companion.core.config import Params, with_overrides
from companion.core.controller import BoundaryFollower
from sim.scenarios import get_scenario


def _inputs(params, scenario, seconds):
    out = []
    run_episode(
        get_scenario(scenario),
        params,
        seed=1,
        laps=10.0,
        max_time=seconds,
        on_step=lambda m, pose, res, truth: out.append((m, pose)),
    )
    return out


@pytest.mark.parametrize(
    "scenario,overrides",
    [
        ("complex", {}),  # the defaults: filtered turns, steer at hold, short commitment, past disks
        ("small-circle", {"direction": "cw"}),  # clockwise, tight curvature
        ("rounded-l", {"planner.distance_quantile": "mean"}),  # symmetric mean distance term
        ("rounded-l", "paper"),  # every departure off: the paper's min(c, d_des) term, hard filter
        ("rounded-l", "unfiltered"),  # eq. (8)'s turns chosen jointly, Fig. 5's kappa_sd
        ("complex", {"planner.memory_m": 0.0}),  # the short commitment against the current disk alone
    ],
)
def test_reference_backend_gives_identical_setpoints(scenario, overrides):
    if overrides == "paper":
        base = Params.paper_literal()
    elif overrides == "unfiltered":
        base = Params.unfiltered()
    else:
        base = with_overrides(Params(), overrides)
    params = with_overrides(base, {"estimator.n_particles": 150})
    inputs = _inputs(params, scenario, 8.0)
    fast = BoundaryFollower(params, seed=3)
    ref = BoundaryFollower(params, seed=3, backend="numpy")
    for k, (m, pose) in enumerate(inputs):
        a, b = fast.step(m, pose), ref.step(m, pose)
        assert a.setpoint == b.setpoint, f"step {k}"
        assert a.status == b.status
    np.testing.assert_array_equal(fast.estimator.px, ref.estimator.px)
    np.testing.assert_array_equal(fast.estimator.alpha, ref.estimator.alpha)
    assert fast.depletions == ref.depletions and fast.fallbacks == ref.fallbacks


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend"):
        BoundaryFollower(Params(), backend="cuda")


def test_warm_up_compiles_every_kernel_it_needs():
    """After warm_up, a fresh process answers its first real reading without compiling: every
    dispatcher a step can use already has its signature (checked in a new process, where nothing
    else has run the kernels)."""
    import json
    import subprocess
    import sys

    code = (
        "import json\n"
        "from companion.core import kernels\n"
        "from companion.core.config import Params\n"
        "from companion.core.controller import warm_up\n"
        "warm_up(Params())\n"
        "names = ['init_hypotheses', 'update_hypotheses', 'resample_hypotheses', 'rollout', 'rollout_rows',"
        " 'filter_profiles', 'check_safe_union', 'check_safe_inward', 'check_convergence', 'prepare_queries',"
        " 'score_lazily',"  # (the boundary queries and their statistics run inside it)
        " 'likelihood_cdf', 'systematic_sources', 'particle_summary']\n"
        "print(json.dumps({n: len(getattr(kernels, n).signatures) for n in names}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    compiled = json.loads(out.stdout.strip().splitlines()[-1])
    assert all(n >= 1 for n in compiled.values()), compiled
