"""Estimator consistency on scripted paths: straight walls and circles of several radii.

The estimator alone (no planner) on a vehicle moving at constant speed along a path parallel to
the boundary, with the sensor noise uniform within ``noise``. Reports, after a warm-up of 2 s,
how often the true bearing of the nearest point lies inside the particles' bearing range
(``truth_in_spread``) and the error of the mean estimated bearing, against the prior's spread
(a bearing uniform on one side: std pi / sqrt(12) = 52 degrees).

    python -m companion.commands.consistency [--particles 5000] [--noise 0.1] [--json]
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from companion.core.config import EstimatorParams
from companion.core.estimator import BoundaryEstimator
from companion.core.kinematics import advance_py
from protocols.frames import wrap_pi

PRIOR_SPREAD = math.pi / math.sqrt(12)  # rad


def scripted_run(obstacle, x, y, th, v, w, gamma, *, seconds=40.0, noise=0.1, params=None, seed=0, warmup=20):
    """Run the estimator along a constant-speed, constant-turn path; returns (errors, hits, estimator).

    errors (rad) and hits (bool) per update after ``warmup`` updates.
    """
    params = params or EstimatorParams()
    est = BoundaryEstimator(params, gamma_trans=gamma, rng=np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 100)
    errs, hits = [], []
    t = 0.0
    while t < seconds:
        qx, qy, dist, _ = obstacle.nearest(x, y)
        side = -1 if math.cos(th) * (qy - y) - math.sin(th) * (qx - x) > 0 else 1
        e = est.update(x, y, th, max(0.0, dist + rng.uniform(-noise, noise)), side)
        true_alpha = wrap_pi(math.atan2(qy - y, qx - x) - th)
        errs.append(abs(wrap_pi(e.alpha_mean - true_alpha)))
        rel = wrap_pi(true_alpha - e.alpha_mean)
        hits.append(e.alpha_min - e.alpha_mean - 1e-9 <= rel <= e.alpha_max - e.alpha_mean + 1e-9)
        x, y, th, v = advance_py(x, y, th, v, 0.0, w, 0.1, 0.8)
        t += 0.1
    return np.array(errs[warmup:]), np.array(hits[warmup:]), est


def cases():
    """(name, obstacle, start x, y, heading, speed, turn rate, gamma_trans)."""
    from sim.shapes import Circle, RoundedPolygon

    wall = RoundedPolygon([[-60, -1], [60, -1], [60, 0], [-60, 0]], corner_radius=0.2)
    out = [("straight wall", wall, -10.0, 1.2, 0.0, 0.4, 0.0, -1)]
    for r in (1.0, 3.0, 10.0):
        out.append((f"circle r={r:g} m", Circle([0, 0], r), r + 1.2, 0.0, math.pi / 2, 0.4, 0.4 / (r + 1.2), 1))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.commands.consistency", description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=5000)
    ap.add_argument("--noise", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for name, obstacle, x, y, th, v, w, g in cases():
        errs, hits, est = scripted_run(
            obstacle,
            x,
            y,
            th,
            v,
            w,
            g,
            noise=args.noise,
            seed=args.seed,
            params=EstimatorParams(n_particles=args.particles),
        )
        rows.append(
            {
                "case": name,
                "truth_in_spread": float(hits.mean()),
                "alpha_error_deg_p50": math.degrees(float(np.median(errs))),
                "alpha_error_deg_p95": math.degrees(float(np.percentile(errs, 95))),
                "depletions": est.depletions,
            }
        )
    if args.json:
        print(
            json.dumps(
                {
                    "particles": args.particles,
                    "noise_m": args.noise,
                    "prior_spread_deg": math.degrees(PRIOR_SPREAD),
                    "cases": rows,
                }
            )
        )
    else:
        for r in rows:
            print(
                f"{r['case']:>16}: truth in spread {r['truth_in_spread']:.3f}, bearing error "
                f"{r['alpha_error_deg_p50']:.1f} deg p50 "
                f"({r['alpha_error_deg_p95']:.1f} p95; prior spread {math.degrees(PRIOR_SPREAD):.0f}), "
                f"depletions {r['depletions']}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
