"""The telemetry messages of a run, as ``protocols.topics`` defines them: one control step's
(:func:`messages_from_step`: sensor, pose, tf, estimate, particles, plan, setpoint, truth, scene,
obstacle, log, status), and the others (:func:`tf_message`, :func:`log_message`,
:func:`config_message`, :func:`mavlink_frame_message`). Pure, no I/O: inputs and the core's
:class:`~companion.core.types.StepResult` in, ``[(topic, message_dict), ...]`` out. Encode once with
``protocols.topics.encode`` and give the same bytes to every sink (the Zenoh publisher, the MCAP
recorder, a Foxglove server): :class:`companion.telemetry.hub.TelemetryHub` does.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from companion.telemetry.scene import (
    MAX_CANDIDATES,
    chosen_path_rows,
    evenly,
    fence_scene_message,
    finite,
    obstacle_message,
    quat_yaw,
    scene_message,
    xy_rows,
)
from protocols import topics as T
from protocols.mavlink_frames import read_header

# Bound on the visual payload per step: Fig. 6 of the paper shows a few dozen hypotheses; more adds
# bytes, not insight.
MAX_HYPOTHESES = 24


def tf_message(vehicle: str, t_ns: int, pose: Any) -> dict:
    """foxglove.FrameTransform ``map`` -> ``<vehicle>/base_link``."""
    return {
        "timestamp": T.foxglove_time(t_ns),
        "parent_frame_id": "map",
        "child_frame_id": f"{vehicle}/base_link",
        "translation": {"x": float(pose.x), "y": float(pose.y), "z": 0.0},
        "rotation": quat_yaw(float(pose.theta)),
    }


LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5


def log_message(t_ns: int, level: int, text: str, name: str = "companion") -> dict:
    """foxglove.Log (level: 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL)."""
    return {
        "timestamp": T.foxglove_time(t_ns),
        "level": int(level),
        "message": str(text),
        "name": name,
        "file": "",
        "line": 0,
    }


def config_message(vehicle: str, t_ns: int, config: Mapping[str, Any], seed: int | None) -> dict:
    """companion.Config: the run's configuration (a JSON-able mapping) and seed."""
    return {
        "t_ns": int(t_ns),
        "vehicle": vehicle,
        "seed": None if seed is None else int(seed),
        "config": json.loads(json.dumps(config, default=str)),
    }


_MSG_NAMES: dict[int, str] | None = None


def _msg_name(msgid: int | None) -> str | None:
    global _MSG_NAMES
    if msgid is None:
        return None
    if _MSG_NAMES is None:
        try:
            from pymavlink.dialects.v20 import common

            _MSG_NAMES = {k: v.msgname for k, v in common.mavlink_map.items()}
        except Exception:  # pragma: no cover - pymavlink is a dependency
            _MSG_NAMES = {}
    return _MSG_NAMES.get(msgid)


def mavlink_frame_message(direction: str, t_ns: int, data: bytes) -> dict:
    """companion.MavlinkFrame for ``mavlink/in`` (direction "in") or ``mavlink/out`` ("out")."""
    data = bytes(data)
    h = read_header(data)  # None: not a frame (the bytes are recorded all the same)
    msgid = None if h is None else h.msgid
    return {
        "t_ns": int(t_ns),
        "direction": direction,
        "msgid": msgid,
        "name": _msg_name(msgid),
        "sysid": None if h is None else h.sysid,
        "compid": None if h is None else h.compid,
        "data": base64.b64encode(data).decode("ascii"),
    }


def frame_bytes(message: Mapping[str, Any]) -> bytes:
    """The raw bytes of a companion.MavlinkFrame message."""
    return base64.b64decode(message["data"])


def _health(result: Any, state: Mapping[str, Any]) -> str:
    if state.get("link") == "lost" or state.get("failsafe", "none") not in ("none", None):
        return "failed"
    if state.get("sensor") in ("stale", "invalid") or result.status not in ("ok",):
        return "degraded"
    return "ok"


def messages_from_step(
    vehicle: str,
    t_ns: int,
    measurement: Any,
    pose: Any,
    result: Any,
    truth: Any | None = None,
    *,
    state: Mapping[str, Any] | None = None,
    obstacle: Any | None = None,
    max_hypotheses: int = MAX_HYPOTHESES,
    max_candidates: int = MAX_CANDIDATES,
    visual: bool = True,
) -> list[tuple[str, dict]]:
    """The telemetry of one control step, as ``[(topic, message), ...]``.

    measurement : companion.core.types.Measurement; pose : companion.core.types.Pose;
    result : companion.core.types.StepResult (``estimate``/``plan`` may be None; the hypotheses
    sample is ``result.extra["hypotheses"]``, a (K, M, 2) float array, when the core provides it);
    truth : sim.world.Truth or None; state : service state for ``status`` (keys ``mode``, ``armed``,
    ``commanding``, ``link``, ``sensor``, ``failsafe``, ``extra``; missing ones read "unknown");
    obstacle : (M, 2) boundary polyline to include as ``scene/obstacle`` (pass it on the first
    step and now and then; it is not remembered here).
    visual : False leaves out ``particles`` and ``scene`` (the hub's steps between visual ones;
    the other messages are the same either way).
    """
    t_ns = int(t_ns)
    state = dict(state or {})
    est = result.estimate
    plan = result.plan
    out: list[tuple[str, dict]] = []
    out.append(
        (
            "sensor",
            {
                "t_ns": t_ns,
                "t": float(measurement.t),
                "d": finite(measurement.d),
                "side": int(measurement.side),
                "valid": bool(measurement.valid),
            },
        )
    )
    out.append(
        (
            "pose",
            {
                "t_ns": t_ns,
                "t": float(pose.t),
                "x": float(pose.x),
                "y": float(pose.y),
                "theta": float(pose.theta),
                "v": float(pose.v),
            },
        )
    )
    out.append(("tf", tf_message(vehicle, t_ns, pose)))
    if est is not None:
        out.append(
            (
                "estimate",
                {
                    "t_ns": t_ns,
                    "alpha_mean": finite(est.alpha_mean),
                    "alpha_std": finite(est.alpha_std),
                    "alpha_min": finite(est.alpha_min),
                    "alpha_max": finite(est.alpha_max),
                    "d_mean": finite(est.d_mean),
                    "d_std": finite(est.d_std),
                    "kappa_mean": finite(est.kappa_mean),
                    "kappa_std": finite(est.kappa_std),
                    "valid_particles": int(est.valid_particles),
                    "depletions": int(est.depletions),
                    "depleted": bool(est.depleted),
                    "nearest_mean_x": finite(est.nearest_mean_x),
                    "nearest_mean_y": finite(est.nearest_mean_y),
                },
            )
        )
    hyp = result.extra.get("hypotheses") if (visual and result.extra) else None
    sample = None
    sample_rows = None
    if hyp is not None:
        hyp = np.asarray(hyp, dtype=float)
        if hyp.ndim == 3 and hyp.shape[-1] == 2 and len(hyp):
            idx = evenly(len(hyp), max_hypotheses)
            sample = hyp if len(idx) == len(hyp) else hyp[idx]
            sample_rows = xy_rows(sample)
            out.append(("particles", {"t_ns": t_ns, "n_total": int(len(hyp)), "hypotheses": sample_rows}))
    chosen_rows = None
    if plan is not None:
        cand = [
            {"first_dv": finite(dv), "lambda": finite(lam), "cost": finite(c), "feasible": bool(ok)}
            for dv, lam, c, ok in zip(
                np.asarray(plan.candidate_first_dv).tolist(),
                np.asarray(plan.candidate_lambda).tolist(),
                np.asarray(plan.candidate_cost).tolist(),
                np.asarray(plan.candidate_feasible).tolist(),
            )
        ]
        chosen_full, chosen_rows = chosen_path_rows(plan.chosen_path)
        out.append(
            (
                "plan",
                {
                    "t_ns": t_ns,
                    "safe_radius": finite(plan.safe_radius),
                    "line_angle": finite(plan.line_angle),
                    "chosen": int(plan.chosen),
                    "fallback": bool(plan.fallback),
                    "recovery": bool(plan.recovery),
                    "chosen_path": chosen_full,
                    "candidates": cand,
                    # only when the live service set a delay: replay --verify plans with it
                    **({"latency_s": float(plan.latency_s)} if plan.latency_s > 0.0 else {}),
                },
            )
        )
    sp = result.setpoint
    setpoint = {"t_ns": t_ns, "v": float(sp.v), "yaw_rate": float(sp.yaw_rate), "status": str(result.status)}
    if result.extra and "step" in result.extra:
        setpoint["step"] = int(result.extra["step"])
    out.append(("setpoint", setpoint))
    if truth is not None:
        out.append(
            (
                "truth",
                {
                    "t_ns": t_ns,
                    "t": float(truth.t),
                    "x": float(truth.x),
                    "y": float(truth.y),
                    "theta": float(truth.theta),
                    "v": float(truth.v),
                    "distance": float(truth.distance),
                    "nearest_x": float(truth.nearest_x),
                    "nearest_y": float(truth.nearest_y),
                    "arc": float(truth.arc),
                    "side": int(truth.side),
                    "progress_m": float(truth.progress_m),
                    "laps": float(truth.laps),
                    "min_clearance": float(truth.min_clearance),
                    "collisions": int(truth.collisions),
                },
            )
        )
    if visual:
        out.append(
            (
                "scene",
                scene_message(
                    t_ns,
                    pose,
                    plan,
                    est,
                    sample,
                    result.extra,
                    truth,
                    max_candidates,
                    _hypothesis_rows_=sample_rows,
                    _chosen_rows_=chosen_rows,
                ),
            )
        )
    if obstacle is not None:
        out.append(("scene/obstacle", obstacle_message(t_ns, obstacle)))
    if est is not None and est.depleted:
        out.append(
            ("log", log_message(t_ns, LOG_WARNING, f"particle depletion #{int(est.depletions)}: filter re-initialised"))
        )
    if plan is not None and plan.recovery:
        out.append(("log", log_message(t_ns, LOG_INFO, "recovery move")))
    out.append(
        (
            "status",
            {
                "t_ns": t_ns,
                "vehicle": vehicle,
                "mode": str(state.get("mode", "unknown")),
                "armed": state.get("armed"),
                "commanding": bool(state.get("commanding", False)),
                "link": str(state.get("link", "unknown")),
                "sensor": str(state.get("sensor", "ok" if measurement.valid else "invalid")),
                "failsafe": str(state.get("failsafe", "none")),
                "step_status": str(result.status),
                "health": _health(result, state),
                "speed": float(pose.v),
                "depletions": int(est.depletions) if est is not None else int(state.get("depletions", 0)),
                "laps": float(truth.laps) if truth is not None else state.get("laps"),
                "timings_ms": {str(k): float(v) for k, v in (result.timings_ms or {}).items()},
                "extra": dict(state.get("extra", {})),
                **{k: state[k] for k in ("mission", "fence", "paused") if k in state},
            },
        )
    )
    return out


def fence_messages(t_ns: int, zones: Any, margin_m: float, version: int, source: str = "vehicle") -> list:
    """``fence`` (companion.Fence) and ``scene/fence`` for a fence in the map frame (a
    ``companion.core.fence.FenceZones``, or None for none): what the planner holds to. The
    ``fence`` message carries the vertices exactly (JSON floats round-trip), so a replay rebuilds
    the same fence bit for bit."""
    polygons, circles, outlines = [], [], []
    if zones is not None:
        for p in range(zones.n_polygons):
            pts = zones.polygon(p)
            polygons.append(
                {"inclusion": bool(zones.poly_inclusion[p]), "points": [[float(x), float(y)] for x, y in pts]}
            )
        for k in range(zones.n_circles):
            cx, cy, r = (float(v) for v in zones.circles[k])
            circles.append({"inclusion": bool(zones.circle_inclusion[k]), "x": cx, "y": cy, "r": r})
        outlines = zones.outlines()
    msg = {
        "t_ns": int(t_ns),
        "version": int(version),
        "margin_m": float(margin_m),
        "polygons": polygons,
        "circles": circles,
        "source": source,
    }
    return [("fence", msg), ("scene/fence", fence_scene_message(t_ns, outlines))]


def fence_from_message(msg: Mapping[str, Any]):
    """(FenceZones or None, margin_m) of a ``fence`` message (the inverse of :func:`fence_messages`)."""
    from companion.core.fence import FenceZones

    polys = [(bool(p["inclusion"]), [(float(x), float(y)) for x, y in p["points"]]) for p in msg.get("polygons", [])]
    circs = [(bool(c["inclusion"]), float(c["x"]), float(c["y"]), float(c["r"])) for c in msg.get("circles", [])]
    zones = FenceZones.from_shapes(polys, circs)
    return (None if zones.empty else zones), float(msg.get("margin_m", 0.0))
