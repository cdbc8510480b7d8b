"""Live telemetry over Eclipse Zenoh, and the builders that turn a control step into messages.

Two halves:

* **Builders** (pure, no I/O): :func:`messages_from_step` turns one control step's inputs and
  :class:`~companion.core.types.StepResult` into ``[(topic, message_dict), ...]`` following
  ``protocols.topics``; :func:`obstacle_message`, :func:`config_message`, :func:`log_message` and
  :func:`mavlink_frame_message` build the others. Encode once with ``protocols.topics.encode`` and
  give the same bytes to :class:`TelemetryPublisher` and :class:`companion.telemetry.recorder.Recorder`.
* **Transport**: :class:`TelemetryPublisher` owns one Zenoh session. ``publish()`` only appends
  to a bounded in-memory queue (dropping the oldest message when full, counted in ``.drops``);
  a background thread encodes and puts with ``CongestionControl.DROP``, so neither a slow
  subscriber, nor a dead router, nor Zenoh itself can stall the control loop.
  :class:`NullPublisher` has the same interface and does nothing (``--no-zenoh``).

Zenoh layout for vehicle ``<v>`` (see ``protocols/topics.py`` for the topic table)::

    companion/<v>/<topic>     put, JSON (encoding application/json;<schema name>)
    companion/<v>/alive       liveliness token while the service runs
    companion/<v>/status      also a queryable: answers the latest status message
    companion/<v>/config      also a queryable: answers the configuration and seed

Default session (DESIGN section 4): peer mode, listening on ``tcp/127.0.0.1:7447``; when that port
is taken (a second service on the same machine), on a free loopback port that is reported in
``.endpoint`` and printed by the CLI, and the session also connects to ``tcp/127.0.0.1:7447`` so the
services on one machine form one mesh. Zenoh's own multicast and gossip scouting stay on by
default, so ``companion watch`` connected to 7447 learns the other services' endpoints by gossip
and a LAN needs no configuration. ``multicast=False`` turns multicast scouting off (tests do).
``zenoh_config=FILE`` (``--zenoh-config``, a standard Zenoh JSON5 file) replaces all defaults:
use it for routers, TLS, access control or to listen on a LAN interface.

Across machines: start ``companion router --listen tcp/0.0.0.0:7447`` on a reachable host and
give every service a config with ``{mode: "peer", connect: {endpoints: ["tcp/<router>:7447"]}}``;
run ``companion watch --connect tcp/<router>:7447`` anywhere.

Measured on this 2-core machine (tests/test_telemetry.py::test_publish_cost_report prints it):
``publish()`` costs about 0.6 us per call with no subscriber and 0.8 us with a subscriber that
takes 20 ms per sample, since it only touches the in-memory queue. ``TelemetryHub.step()`` costs
about 5 us; the hub's thread then spends about 0.5 ms of CPU per step building and encoding
(steps of the complex scenario at 5000 particles, the scene on every second step: ~0.95 ms for a
step with the scene, ~0.1 ms without; before: ~1.9 and ~1.7 ms), and with the MCAP writer about
0.7 ms in all. In the control loop's process that competes for the GIL and the cores, so ``run``,
``demo`` and ``simulate`` run the hub in a child process (:mod:`companion.telemetry.process`);
``scene_every`` thins the visual topics. The builders round and convert each stack of points
(hypotheses, candidate paths) with one numpy pass and one ``tolist``, and the visual topics of the
steps in between are not built.
"""

from __future__ import annotations

import base64
import json
import math
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from functools import lru_cache
from typing import Any

import numpy as np

from protocols import topics as T
from protocols.mavlink_frames import read_header

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

# Bounds on the visual payload per step: Fig. 6 of the paper shows a few dozen hypotheses; more
# adds bytes, not insight. Candidates: the paper's set has 2 x 11 (+ rotate-in-place) entries.
MAX_HYPOTHESES = 24
MAX_CANDIDATES = 64
_ROUND = 4  # decimals (0.1 mm) for visual coordinates; sensor/pose keep full precision


# --------------------------------------------------------------------------------------------
# Builders (pure)
# --------------------------------------------------------------------------------------------


def _f(x: Any) -> float | None:
    """Float or None when not finite (JSON has no NaN/inf)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _xy_list(a: Any) -> list[list[float]]:
    """(S, 2) array -> [[x, y], ...] rounded to 0.1 mm, non-finite rows dropped."""
    a = np.asarray(a, dtype=float).reshape(-1, 2)
    ok = np.isfinite(a).all(axis=1)
    if not ok.all():
        a = a[ok]
    return a.round(_ROUND).tolist()


def _xy_lists(a: np.ndarray, keep: np.ndarray | None = None) -> list[list[list[float]]]:
    """(K, S, 2) float array -> K lists of [[x, y], ...] as :func:`_xy_list` makes them (rounding
    is elementwise, so one call over the stack gives the same numbers), dropping non-finite rows
    and, with ``keep`` (K, S) bool, the rows where it is False. One numpy pass for all K."""
    ok = np.isfinite(a).all(axis=2)
    if keep is not None:
        ok &= keep
    rows = a.round(_ROUND).tolist()
    if ok.all():
        return rows
    return [[xy for xy, k in zip(r, m) if k] for r, m in zip(rows, ok.tolist())]


def _points3_rows(rows: list[list[float]], z: float = 0.0) -> list[dict[str, float]]:
    return [{"x": x, "y": y, "z": z} for x, y in rows]


def _points3(a: Any, z: float = 0.0) -> list[dict[str, float]]:
    return _points3_rows(_xy_list(a), z)


def _quat_yaw(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2.0), "w": math.cos(theta / 2.0)}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _quat_yaw(0.0)}


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _line(points: Any, color: dict, thickness: float, loop: bool = False) -> dict:
    return _line_rows(_xy_list(points), color, thickness, loop)


def _line_rows(rows: list[list[float]], color: dict, thickness: float, loop: bool = False) -> dict:
    """A LinePrimitive through ``rows`` ([[x, y], ...], already rounded and filtered)."""
    return {
        "type": 1 if loop else 0,
        "pose": _IDENTITY,
        "thickness": thickness,
        "scale_invariant": False,
        "points": _points3_rows(rows),
        "color": color,
        "colors": [],
        "indices": [],
    }


def _entity(stamp: dict, entity_id: str, **primitives: list) -> dict:
    e = {
        "timestamp": stamp,
        "frame_id": "map",
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[kind] = primitives.get(kind, [])
    return e


@lru_cache(maxsize=64)
def _evenly_cached(n: int, k: int) -> np.ndarray:
    idx = np.arange(n) if n <= k else np.unique(np.linspace(0, n - 1, k).round().astype(int))
    idx.flags.writeable = False  # shared between calls
    return idx


def _evenly(n: int, k: int) -> np.ndarray:
    """Deterministic, evenly spaced sample of k of n indices (no RNG: same log every run)."""
    return _evenly_cached(int(n), int(k))


def _circle(cx: float, cy: float, r: float, n: int = 48) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def convergence_halfdisk(
    x: float, y: float, r: float, line_angle: float, side_sign: float, strip: float = 0.0, n: int = 24
) -> np.ndarray:
    """Outline (P, 2) of the safe disk's half on the ``side_sign`` side of the line through (x, y)
    at ``line_angle``, minus a strip of half-width ``strip`` along that line (paper's d_dec)."""
    ux, uy = math.cos(line_angle), math.sin(line_angle)
    nx, ny = -uy * side_sign, ux * side_sign  # unit normal pointing into the kept half
    if r <= strip:
        return np.zeros((0, 2))
    h = math.sqrt(max(r * r - strip * strip, 0.0))
    # arc from the line (+u end) through the normal to (-u end), at radius r, offset by the strip
    a0 = math.asin(min(strip / r, 1.0)) if r > 0 else 0.0
    a = np.linspace(a0, math.pi - a0, n)
    arc = np.column_stack([x + r * (np.cos(a) * ux + np.sin(a) * nx), y + r * (np.cos(a) * uy + np.sin(a) * ny)])
    chord = np.array(
        [[x - h * ux + strip * nx, y - h * uy + strip * ny], [x + h * ux + strip * nx, y + h * uy + strip * ny]]
    )
    return np.vstack([arc, chord])


CANDIDATE_PATH_STRIDE = 5  # draw candidates every 5th path sample (0.5 s); the chosen path in full


def _compact_path(path: np.ndarray, stride: int) -> np.ndarray:
    """Every ``stride``-th point plus the last, without the repeats of a trajectory at rest."""
    if path.ndim != 2 or len(path) < 2:
        return path
    pts, keep = _compact_paths(path[None], stride)
    return pts[0][keep[0]]


def _compact_paths(paths: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_compact_path` of every path of a (C, S, 2) stack at once: the sampled points
    (C, S', 2) and which of them :func:`_compact_path` keeps (C, S') bool."""
    n = paths.shape[1]
    if n < 2:
        return paths, np.ones(paths.shape[:2], dtype=bool)
    pts = paths[:, ::stride]
    if (n - 1) % stride:
        pts = np.concatenate([pts, paths[:, -1:]], axis=1)
    keep = np.ones(pts.shape[:2], dtype=bool)
    keep[:, 1:] = (np.abs(np.diff(pts, axis=1)) > 1e-9).any(axis=2)
    return pts, keep


def _chosen_rows(chosen_path: Any) -> tuple[list[list[float]], list[list[float]]]:
    """(``plan.chosen_path`` as the plan topic carries it, the same compacted for the scene):
    ``_xy_list(path)`` and ``_xy_list(_compact_path(path, 1))`` from one rounding."""
    path = np.asarray(chosen_path, dtype=float)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
        return _xy_list(path), _xy_list(_compact_path(path, 1))
    finite = np.isfinite(path).all(axis=1)
    keep = _compact_paths(path[None], 1)[1][0] & finite
    rows = path.round(_ROUND).tolist()
    full = rows if finite.all() else [xy for xy, k in zip(rows, finite.tolist()) if k]
    compact = rows if keep.all() else [xy for xy, k in zip(rows, keep.tolist()) if k]
    return full, compact


def _hypothesis_rows(hypotheses: Any) -> list[list[list[float]]]:
    """``[_xy_list(h) for h in hypotheses]`` in one numpy pass."""
    h = np.asarray(hypotheses, dtype=float)
    if h.ndim == 3 and h.shape[-1] == 2:
        return _xy_lists(h)
    return [_xy_list(x) for x in h]


def _candidate_lines(plan: Any, max_candidates: int) -> list[dict]:
    """The thin candidate lines of the ``plan`` entity (green feasible, red infeasible)."""
    paths = np.asarray(plan.candidate_paths, dtype=float)
    if paths.ndim != 3:
        return []
    feas = np.asarray(plan.candidate_feasible, dtype=bool)
    idx = _evenly(len(paths), max_candidates)
    green, red = _rgba(0.2, 0.8, 0.2, 0.5), _rgba(0.9, 0.2, 0.2, 0.25)
    if paths.shape[-1] != 2:  # not (C, S, 2): the general, per-candidate way
        return [_line(_compact_path(paths[i], CANDIDATE_PATH_STRIDE), green if feas[i] else red, 0.008) for i in idx]
    sel = paths if len(idx) == len(paths) else paths[idx]
    pts, keep = _compact_paths(sel, CANDIDATE_PATH_STRIDE)
    rows = _xy_lists(pts, keep)
    ok = feas[idx].tolist()
    return [_line_rows(r, green if f else red, 0.008) for r, f in zip(rows, ok)]


def scene_message(
    t_ns: int,
    pose: Any,
    plan: Any | None,
    estimate: Any | None,
    hypotheses: np.ndarray | None,
    extra: Mapping[str, Any] | None = None,
    truth: Any | None = None,
    max_candidates: int = MAX_CANDIDATES,
    *,
    _hypothesis_rows_: list | None = None,
    _chosen_rows_: list | None = None,
) -> dict:
    """foxglove.SceneUpdate with entities ``safe_disk``, ``convergence_halfdisk``, ``hypotheses``,
    ``plan`` (chosen thick orange, candidates thin: green feasible, red infeasible),
    ``nearest_mean`` and, with truth, ``truth_nearest``. Entities missing this step are deleted
    (so a depleted filter does not leave stale drawings). (``_hypothesis_rows_`` /
    ``_chosen_rows_``: the rounded points already made for ``particles`` / ``plan``, so
    :func:`messages_from_step` rounds them once.)"""
    extra = extra or {}
    stamp = T.foxglove_time(t_ns)
    entities: list[dict] = []
    present: set[str] = set()

    def add(e: dict) -> None:
        entities.append(e)
        present.add(e["id"])

    if plan is not None and _f(plan.safe_radius) is not None and plan.safe_radius > 0:
        r = float(plan.safe_radius)
        disk = {
            "pose": {"position": {"x": float(pose.x), "y": float(pose.y), "z": -0.01}, "orientation": _quat_yaw(0.0)},
            "size": {"x": 2 * r, "y": 2 * r, "z": 0.005},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": _rgba(0.2, 0.8, 0.3, 0.12),
        }
        add(
            _entity(
                stamp,
                "safe_disk",
                cylinders=[disk],
                lines=[_line(_circle(pose.x, pose.y, r), _rgba(0.2, 0.8, 0.3, 0.8), 0.02, loop=True)],
            )
        )
        if _f(plan.line_angle) is not None:
            # Kept half: the one toward the travel direction. The planner may report it
            # (extra["travel_side"] = +1 left of the line, -1 right); otherwise the half that
            # contains the heading is drawn, which is the travel side when following normally.
            side = extra.get("travel_side")
            if side is None:
                la = float(plan.line_angle)
                side = (
                    1.0 if (-math.sin(la) * math.cos(pose.theta) + math.cos(la) * math.sin(pose.theta)) >= 0 else -1.0
                )
            outline = convergence_halfdisk(
                pose.x, pose.y, r, float(plan.line_angle), float(side), float(extra.get("d_dec", 0.0))
            )
            if len(outline):
                add(
                    _entity(
                        stamp,
                        "convergence_halfdisk",
                        lines=[_line(outline, _rgba(0.3, 0.5, 1.0, 0.9), 0.015, loop=True)],
                    )
                )
    if hypotheses is not None and len(hypotheses):
        rows = _hypothesis_rows_ if _hypothesis_rows_ is not None else _hypothesis_rows(hypotheses)
        color = _rgba(0.1, 0.4, 1.0, 0.35)
        add(_entity(stamp, "hypotheses", lines=[_line_rows(h, color, 0.01) for h in rows]))
    if plan is not None:
        lines = _candidate_lines(plan, max_candidates)
        chosen = _chosen_rows_ if _chosen_rows_ is not None else _chosen_rows(plan.chosen_path)[1]
        lines.append(_line_rows(chosen, _rgba(1.0, 0.55, 0.0, 1.0), 0.04))
        add(_entity(stamp, "plan", lines=lines))
    if estimate is not None and _f(estimate.nearest_mean_x) is not None and _f(estimate.nearest_mean_y) is not None:
        sph = {
            "pose": {
                "position": {
                    "x": round(float(estimate.nearest_mean_x), _ROUND),
                    "y": round(float(estimate.nearest_mean_y), _ROUND),
                    "z": 0.0,
                },
                "orientation": _quat_yaw(0.0),
            },
            "size": {"x": 0.08, "y": 0.08, "z": 0.08},
            "color": _rgba(0.1, 0.3, 1.0, 1.0),
        }
        add(_entity(stamp, "nearest_mean", spheres=[sph]))
    if truth is not None:
        sph = {
            "pose": {
                "position": {
                    "x": round(float(truth.nearest_x), _ROUND),
                    "y": round(float(truth.nearest_y), _ROUND),
                    "z": 0.0,
                },
                "orientation": _quat_yaw(0.0),
            },
            "size": {"x": 0.06, "y": 0.06, "z": 0.06},
            "color": _rgba(0.0, 0.0, 0.0, 1.0),
        }
        add(_entity(stamp, "truth_nearest", spheres=[sph]))
    ids = ("safe_disk", "convergence_halfdisk", "hypotheses", "plan", "nearest_mean", "truth_nearest")
    deletions = [{"timestamp": stamp, "type": 0, "id": i} for i in ids if i not in present]
    return {"deletions": deletions, "entities": entities}


def obstacle_message(t_ns: int, polyline: Any, closed: bool = True) -> dict:
    """``scene/obstacle``: the obstacle boundary (M, 2) m as one grey line (loop when closed)."""
    stamp = T.foxglove_time(t_ns)
    return {
        "deletions": [],
        "entities": [
            _entity(stamp, "obstacle", lines=[_line(polyline, _rgba(0.35, 0.35, 0.35, 1.0), 0.05, loop=closed)])
        ],
    }


def tf_message(vehicle: str, t_ns: int, pose: Any) -> dict:
    """foxglove.FrameTransform ``map`` -> ``<vehicle>/base_link``."""
    return {
        "timestamp": T.foxglove_time(t_ns),
        "parent_frame_id": "map",
        "child_frame_id": f"{vehicle}/base_link",
        "translation": {"x": float(pose.x), "y": float(pose.y), "z": 0.0},
        "rotation": _quat_yaw(float(pose.theta)),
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
                "d": _f(measurement.d),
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
                    "alpha_mean": _f(est.alpha_mean),
                    "alpha_std": _f(est.alpha_std),
                    "alpha_min": _f(est.alpha_min),
                    "alpha_max": _f(est.alpha_max),
                    "d_mean": _f(est.d_mean),
                    "d_std": _f(est.d_std),
                    "kappa_mean": _f(est.kappa_mean),
                    "kappa_std": _f(est.kappa_std),
                    "valid_particles": int(est.valid_particles),
                    "depletions": int(est.depletions),
                    "depleted": bool(est.depleted),
                    "nearest_mean_x": _f(est.nearest_mean_x),
                    "nearest_mean_y": _f(est.nearest_mean_y),
                },
            )
        )
    hyp = result.extra.get("hypotheses") if (visual and result.extra) else None
    sample = None
    sample_rows = None
    if hyp is not None:
        hyp = np.asarray(hyp, dtype=float)
        if hyp.ndim == 3 and hyp.shape[-1] == 2 and len(hyp):
            idx = _evenly(len(hyp), max_hypotheses)
            sample = hyp if len(idx) == len(hyp) else hyp[idx]
            sample_rows = _xy_lists(sample)
            out.append(("particles", {"t_ns": t_ns, "n_total": int(len(hyp)), "hypotheses": sample_rows}))
    chosen_rows = None
    if plan is not None:
        cand = [
            {"first_dv": _f(dv), "lambda": _f(lam), "cost": _f(c), "feasible": bool(ok)}
            for dv, lam, c, ok in zip(
                np.asarray(plan.candidate_first_dv).tolist(),
                np.asarray(plan.candidate_lambda).tolist(),
                np.asarray(plan.candidate_cost).tolist(),
                np.asarray(plan.candidate_feasible).tolist(),
            )
        ]
        chosen_full, chosen_rows = _chosen_rows(plan.chosen_path)
        out.append(
            (
                "plan",
                {
                    "t_ns": t_ns,
                    "safe_radius": _f(plan.safe_radius),
                    "line_angle": _f(plan.line_angle),
                    "chosen": int(plan.chosen),
                    "fallback": bool(plan.fallback),
                    "recovery": bool(plan.recovery),
                    "chosen_path": chosen_full,
                    "candidates": cand,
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
            },
        )
    )
    return out


# --------------------------------------------------------------------------------------------
# Transport
# --------------------------------------------------------------------------------------------


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A currently free TCP port (bind to 0, read, close). Small race; callers retry."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def zenoh_config(
    mode: str = "peer",
    listen: Sequence[str] | None = (),
    connect: Sequence[str] | None = (),
    multicast: bool = True,
    config_file: str | None = None,
):
    """A ``zenoh.Config``: from ``config_file`` (JSON5, replaces every default) or built from the
    arguments (None leaves Zenoh's default for that field)."""
    import zenoh

    if config_file:
        return zenoh.Config.from_file(config_file)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    return conf


class NullPublisher:
    """Same interface as :class:`TelemetryPublisher`; publishes nothing (``--no-zenoh``)."""

    endpoint: str | None = None
    enabled = False

    def __init__(self, vehicle: str = "v1", *_: Any, **__: Any) -> None:
        self.vehicle = T.check_vehicle(vehicle)
        self.published = 0
        self.drops = 0
        self.errors = 0

    def __enter__(self) -> NullPublisher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def publish(self, topic: str, message: Mapping[str, Any] | bytes) -> None:
        self.published += 1

    def set_config(self, config: Mapping[str, Any], seed: int | None = None) -> None:
        pass

    def flush(self, timeout: float = 1.0) -> bool:
        return True

    @contextmanager
    def paused(self) -> Iterator[None]:
        yield

    def close(self) -> None:
        pass


CLOSE_LINGER_S = 0.3  # s between the last put and closing the session


class TelemetryPublisher:
    """A Zenoh session publishing one vehicle's telemetry without ever blocking the caller.

    vehicle : key chunk ``<vehicle>`` ([A-Za-z0-9_-]+).
    zenoh_config : path of a Zenoh JSON5 config that replaces all defaults, or None.
    enabled : False makes every call a no-op (as :class:`NullPublisher`).
    listen, connect : endpoints when no config file is given; ``listen=None`` means
        ``tcp/127.0.0.1:7447`` or, if taken, a free loopback port (then ``connect`` defaults to
        7447 so the local services form one mesh).
    multicast : Zenoh multicast scouting (default on, as Zenoh's default; tests turn it off).
    queue_size : messages held for the background thread; when full the oldest is dropped and
        ``.drops`` counts it.

    Attributes: ``endpoint`` (the endpoint listened on, or None), ``published`` (messages put on
    Zenoh), ``drops``, ``errors`` (puts that raised; never propagated).
    """

    def __init__(
        self,
        vehicle: str,
        zenoh_config: str | None = None,
        enabled: bool = True,
        *,
        listen: Sequence[str] | None = None,
        connect: Sequence[str] | None = None,
        multicast: bool = True,
        queue_size: int = 1024,
    ) -> None:
        self.vehicle = T.check_vehicle(vehicle)
        self.enabled = bool(enabled)
        self.endpoint: str | None = None
        self.published = 0
        self.drops = 0
        self.errors = 0
        self._config_file = zenoh_config
        self._listen = listen
        self._connect = connect
        self._multicast = multicast
        self._queue: deque = deque()
        self._queue_size = max(1, int(queue_size))
        self._cv = threading.Condition()
        self._gate = threading.Event()
        self._gate.set()
        self._busy = False
        self._closing = False
        self._session: Any = None
        self._publishers: dict[str, Any] = {}
        self._latest_status: bytes = b"{}"
        self._config_bytes: bytes = b"{}"
        self._thread: threading.Thread | None = None
        self._keepalive: list[Any] = []

    # -- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> TelemetryPublisher:
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def open(self) -> TelemetryPublisher:
        if not self.enabled or self._session is not None:
            return self
        import zenoh

        if self._config_file:
            self._session = zenoh.open(zenoh_config(config_file=self._config_file))
            try:
                conf = zenoh.Config.from_file(self._config_file)
                listen = conf.get_json("listen/endpoints")
                self.endpoint = listen[0] if isinstance(listen, list) and listen else None
            except Exception:
                self.endpoint = None
        elif self._listen is not None:
            self._session = zenoh.open(zenoh_config("peer", self._listen, self._connect or [], self._multicast))
            self.endpoint = self._listen[0] if self._listen else None
        else:
            try:
                self._session = zenoh.open(
                    zenoh_config("peer", [DEFAULT_ENDPOINT], self._connect or [], self._multicast)
                )
                self.endpoint = DEFAULT_ENDPOINT
            except zenoh.ZError:
                last: Exception | None = None
                for _ in range(5):
                    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
                    connect = list(self._connect) if self._connect is not None else [DEFAULT_ENDPOINT]
                    try:
                        self._session = zenoh.open(zenoh_config("peer", [ep], connect, self._multicast))
                        self.endpoint = ep
                        break
                    except zenoh.ZError as exc:  # lost the race for that port: try another
                        last = exc
                else:
                    raise RuntimeError(f"could not open a Zenoh session: {last}")
        s = self._session
        self._keepalive.append(s.liveliness().declare_token(T.zenoh_key(self.vehicle, T.ALIVE)))
        status_key = T.zenoh_key(self.vehicle, T.QUERY_STATUS)
        config_key = T.zenoh_key(self.vehicle, T.QUERY_CONFIG)
        json_enc = zenoh.Encoding.APPLICATION_JSON
        # Replies run on Zenoh's threads and read a bytes reference: no lock with the loop needed.
        self._keepalive.append(
            s.declare_queryable(status_key, lambda q: q.reply(status_key, self._latest_status, encoding=json_enc))
        )
        self._keepalive.append(
            s.declare_queryable(config_key, lambda q: q.reply(config_key, self._config_bytes, encoding=json_enc))
        )
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{self.vehicle}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Send what is queued (best effort, up to ~1 s), then close the session."""
        if self._session is None:
            return
        self._gate.set()
        self.flush(1.0)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(2.0)
        for obj in reversed(self._keepalive):
            try:
                obj.undeclare()
            except Exception:
                pass
        self._keepalive.clear()
        # Zenoh batches puts and drops unsent batches when the session closes: give the last
        # messages a moment on the wire (measured: without it the final ~0.4 s of a demo was lost)
        time.sleep(CLOSE_LINGER_S)
        try:
            self._session.close()
        except Exception:
            pass
        self._session = None

    # -- the caller's side (never blocks) ---------------------------------------------------

    def publish(self, topic: str, message: Mapping[str, Any] | bytes) -> None:
        """Queue one message (a dict, or bytes already made by ``protocols.topics.encode``).

        Constant time, no I/O, no encoding: the dict must not be mutated afterwards. When the
        queue is full the oldest message is dropped and counted in ``.drops``.
        """
        if self._session is None:
            return
        with self._cv:
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self.drops += 1
            self._queue.append((topic, message))
            self._cv.notify()

    def set_config(self, config: Mapping[str, Any], seed: int | None = None) -> None:
        """What the ``companion/<vehicle>/config`` queryable answers (companion.Config JSON)."""
        self._config_bytes = T.encode("config", config_message(self.vehicle, 0, config, seed))

    def flush(self, timeout: float = 1.0) -> bool:
        """Wait until the queue is empty (tests, shutdown). True if it emptied in time."""
        if self._session is None:
            return True
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._busy, timeout)

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Hold the background thread (messages queue up and the oldest drop): for tests and for
        measuring ``publish()`` under a full queue."""
        self._gate.clear()
        try:
            yield
        finally:
            self._gate.set()

    # -- the background thread -----------------------------------------------------------------

    def _publisher(self, topic: str):
        pub = self._publishers.get(topic)
        if pub is None:
            import zenoh

            pub = self._session.declare_publisher(
                T.zenoh_key(self.vehicle, topic),
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(T.topic(topic).schema),
                congestion_control=zenoh.CongestionControl.DROP,  # never wait for the network
            )
            self._publishers[topic] = pub
        return pub

    def _run(self) -> None:
        while True:
            self._gate.wait()
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closing)
                if not self._queue and self._closing:
                    return
                batch = list(self._queue)
                self._queue.clear()
                self._busy = True
            for topic, message in batch:
                try:
                    data = message if isinstance(message, (bytes, bytearray)) else T.encode(topic, message)
                    if topic == "status":
                        self._latest_status = bytes(data)
                    self._publisher(topic).put(data)
                    self.published += 1
                except Exception as exc:  # a bad message or a closed session must not kill the thread
                    self.errors += 1
                    if self.errors == 1:
                        print(f"telemetry: publish failed on {topic}: {exc}", file=sys.stderr)
            with self._cv:
                self._busy = False
                self._cv.notify_all()


def make_publisher(vehicle: str, enabled: bool = True, zenoh_config: str | None = None, **kwargs: Any):
    """TelemetryPublisher when enabled, else NullPublisher (what ``--no-zenoh`` selects)."""
    if not enabled:
        return NullPublisher(vehicle)
    return TelemetryPublisher(vehicle, zenoh_config, True, **kwargs)


class LoopQueue:
    """The control loop's side of a telemetry worker: :meth:`step`, :meth:`emit` and :meth:`frame`
    append to a bounded queue in constant time and wake the worker (a thread for
    :class:`TelemetryHub`, a feeder to a child process for
    :class:`companion.telemetry.process.TelemetryProcess`).

    when_full : "drop" (live runs: drop the oldest item, counted in ``.drops``) or "wait" (lockstep
    simulation: the loop waits, so the log stays complete; ``.waits`` counts the waits and
    ``.wait_s_max`` is the longest, in s of wall time: a lockstep run that stalled can tell whether
    its telemetry held it). Subclasses set ``.live`` (False: every call returns at once) and may
    override :meth:`_wake_for` and :meth:`_gone`.
    The objects given to :meth:`step` must not be mutated afterwards (the core returns new ones).
    """

    live = False

    def _init_queue(self, queue_size: int, when_full: str) -> None:
        if when_full not in ("drop", "wait"):
            raise ValueError("when_full must be 'drop' or 'wait'")
        self.when_full = when_full
        self.drops = 0
        self.waits = 0
        self.wait_s_max = 0.0
        self._queue: deque = deque()
        self._queue_size = max(1, int(queue_size))
        self._cv = threading.Condition()
        self._busy = False  # the worker holds a batch taken from the queue
        self._wake = False
        self._closing = False

    def _wake_for(self, item: tuple) -> bool:
        """Whether queuing ``item`` wakes the worker at once (default: every item)."""
        return True

    def _gone(self) -> bool:
        """True when the worker will take nothing more (a "wait" must not wait for it)."""
        return self._closing

    def _put(self, item: tuple) -> None:
        if not self.live:
            return
        with self._cv:
            if len(self._queue) >= self._queue_size:
                if self.when_full == "wait" and not self._gone():
                    self._wake = True
                    self._cv.notify_all()
                    t0 = time.monotonic()
                    self._cv.wait_for(lambda: len(self._queue) < self._queue_size or self._gone())
                    self.waits += 1
                    self.wait_s_max = max(self.wait_s_max, time.monotonic() - t0)
                else:
                    self._queue.popleft()
                    self.drops += 1
            self._queue.append(item)
            if self._wake_for(item):
                self._wake = True
                self._cv.notify_all()

    def _drain(self, timeout: float) -> bool:
        """Wait until the worker has taken and finished everything queued so far."""
        with self._cv:
            self._wake = True
            self._cv.notify_all()
            return self._cv.wait_for(lambda: (not self._queue and not self._busy) or self._gone(), timeout)

    def step(
        self,
        t_ns: int,
        measurement: Any,
        pose: Any,
        result: Any,
        truth: Any | None = None,
        state: Mapping[str, Any] | None = None,
        obstacle: Any | None = None,
    ) -> None:
        """Queue one control step (see :func:`messages_from_step` for the arguments)."""
        self._put(("step", int(t_ns), measurement, pose, result, truth, dict(state) if state else None, obstacle))

    def emit(self, topic: str, t_ns: int, message: Mapping[str, Any] | bytes) -> None:
        """Queue one ready message (dict or encoded bytes)."""
        if not isinstance(message, (bytes, bytearray)):
            message = dict(message)
        self._put(("msg", int(t_ns), topic, message))

    def frame(self, direction: str, t_ns: int, data: bytes) -> None:
        """Queue one raw MAVLink frame, ``direction`` "in" or "out"."""
        self._put(("frame", int(t_ns), direction, bytes(data)))

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError


class TelemetryHub(LoopQueue):
    """Fan-out off the control loop: build, encode once, publish on Zenoh and record in MCAP.

    Building and encoding one step's messages costs up to ~1 ms of Python (the scene is ~1000
    points), too much to add to a 5 ms control update, so the loop only queues the step's objects
    (:meth:`step`, :meth:`emit`, :meth:`frame`: constant time) and one background thread does the
    rest. The same bytes go to ``publisher.publish`` and ``recorder.write``.

    publisher : TelemetryPublisher, NullPublisher or None. recorder : Recorder, NullRecorder or
    None. queue_size : queued items. when_full : see :class:`LoopQueue`.
    scene_every : publish ``scene``/``particles`` on every n-th step only (1 = every step).
    sinks : more receivers of the same bytes, each with the recorder's ``write(topic, t_ns, data)``
    (e.g. :class:`companion.telemetry.foxglove.FoxgloveForwarder`); ``write`` must not block.
    With neither sink enabled (``NullPublisher`` and ``NullRecorder``, i.e. ``--no-zenoh
    --no-log``) ``.live`` is False and every call returns at once: nothing is built.
    """

    def __init__(
        self,
        vehicle: str,
        publisher: Any | None = None,
        recorder: Any | None = None,
        *,
        queue_size: int = 4096,
        when_full: str = "drop",
        scene_every: int = 1,
        sinks: Sequence[Any] = (),
    ) -> None:
        self._init_queue(queue_size, when_full)
        self.vehicle = T.check_vehicle(vehicle)
        self.publisher = publisher
        self.recorder = recorder
        self.sinks = tuple(sinks)
        self.scene_every = max(1, int(scene_every))
        self.processed = 0
        self.errors = 0
        self._steps = 0
        # with neither a transport nor a recording (--no-zenoh --no-log) nothing would receive the
        # messages: the loop's calls return at once instead of building and encoding for nobody
        self.live = any(s is not None and getattr(s, "enabled", True) for s in (publisher, recorder, *self.sinks))
        self._thread = threading.Thread(target=self._run, name=f"telemetry-hub-{vehicle}", daemon=True)
        self._thread.start()

    def flush(self, timeout: float = 5.0) -> bool:
        return self._drain(timeout)

    def close(self) -> None:
        """Drain the queue (up to 10 s), stop the thread. Does not close publisher/recorder."""
        self.flush(10.0)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join(2.0)

    def _send(self, topic: str, t_ns: int, data: bytes) -> None:
        if self.publisher is not None:
            self.publisher.publish(topic, data)
        if self.recorder is not None:
            self.recorder.write(topic, t_ns, data)
        for sink in self.sinks:
            sink.write(topic, t_ns, data)

    def _handle(self, item: tuple) -> None:
        kind, t_ns = item[0], item[1]
        if kind == "step":
            _, _, measurement, pose, result, truth, state, obstacle = item
            self._steps += 1
            visual = (self._steps - 1) % self.scene_every == 0
            # the visual topics of the steps in between are not even built
            for topic, msg in messages_from_step(
                self.vehicle, t_ns, measurement, pose, result, truth, state=state, obstacle=obstacle, visual=visual
            ):
                self._send(topic, t_ns, T.encode(topic, msg))
        elif kind == "msg":
            _, _, topic, message = item
            data = message if isinstance(message, (bytes, bytearray)) else T.encode(topic, message)
            self._send(topic, t_ns, bytes(data))
        else:
            _, _, direction, data = item
            topic = f"mavlink/{direction}"
            self._send(topic, t_ns, T.encode(topic, mavlink_frame_message(direction, t_ns, data)))

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closing)
                if not self._queue and self._closing:
                    return
                item = self._queue.popleft()
                self._busy = True
                self._cv.notify_all()  # a waiting producer may go on
            try:
                self._handle(item)
                self.processed += 1
            except Exception as exc:  # never let one bad message stop telemetry
                self.errors += 1
                if self.errors == 1:
                    print(f"telemetry: dropped a {item[0]}: {type(exc).__name__}: {exc}", file=sys.stderr)
            with self._cv:
                self._busy = False
                self._cv.notify_all()
