"""The scene a viewer draws of one control step: a ``foxglove.SceneUpdate`` with the safe disk, the
convergence half-disk, the boundary hypotheses, the candidate paths and the chosen one, the
estimated and the true nearest point (:func:`scene_message`), and the obstacle outline
(:func:`obstacle_message`). Pure: arrays and the core's results in, JSON-able dicts out.

Also the point rounding that the ``particles`` and ``plan`` topics share with the scene
(:func:`xy_rows`, :func:`chosen_rows`, :func:`evenly`): each stack of points (hypotheses,
candidate paths) is rounded and converted with one numpy pass and one ``tolist``, and the rows made
for a topic are handed to the scene rather than made twice.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import numpy as np

from protocols import topics as T

# Bound on the visual payload per step: the paper's candidate set has 2 x 11 (+ rotate-in-place)
# entries; more adds bytes, not insight.
MAX_CANDIDATES = 64
_ROUND = 4  # decimals (0.1 mm) for visual coordinates; sensor/pose keep full precision


def finite(x: Any) -> float | None:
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


def xy_rows(a: np.ndarray, keep: np.ndarray | None = None) -> list[list[list[float]]]:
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


def quat_yaw(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2.0), "w": math.cos(theta / 2.0)}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": quat_yaw(0.0)}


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


def evenly(n: int, k: int) -> np.ndarray:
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


def chosen_path_rows(chosen_path: Any) -> tuple[list[list[float]], list[list[float]]]:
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
        return xy_rows(h)
    return [_xy_list(x) for x in h]


def _candidate_lines(plan: Any, max_candidates: int) -> list[dict]:
    """The thin candidate lines of the ``plan`` entity (green feasible, red infeasible)."""
    paths = np.asarray(plan.candidate_paths, dtype=float)
    if paths.ndim != 3:
        return []
    feas = np.asarray(plan.candidate_feasible, dtype=bool)
    idx = evenly(len(paths), max_candidates)
    green, red = _rgba(0.2, 0.8, 0.2, 0.5), _rgba(0.9, 0.2, 0.2, 0.25)
    if paths.shape[-1] != 2:  # not (C, S, 2): the general, per-candidate way
        return [_line(_compact_path(paths[i], CANDIDATE_PATH_STRIDE), green if feas[i] else red, 0.008) for i in idx]
    sel = paths if len(idx) == len(paths) else paths[idx]
    pts, keep = _compact_paths(sel, CANDIDATE_PATH_STRIDE)
    rows = xy_rows(pts, keep)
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

    if plan is not None and finite(plan.safe_radius) is not None and plan.safe_radius > 0:
        r = float(plan.safe_radius)
        disk = {
            "pose": {"position": {"x": float(pose.x), "y": float(pose.y), "z": -0.01}, "orientation": quat_yaw(0.0)},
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
        if finite(plan.line_angle) is not None:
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
        chosen = _chosen_rows_ if _chosen_rows_ is not None else chosen_path_rows(plan.chosen_path)[1]
        lines.append(_line_rows(chosen, _rgba(1.0, 0.55, 0.0, 1.0), 0.04))
        add(_entity(stamp, "plan", lines=lines))
    if (
        estimate is not None
        and finite(estimate.nearest_mean_x) is not None
        and finite(estimate.nearest_mean_y) is not None
    ):
        sph = {
            "pose": {
                "position": {
                    "x": round(float(estimate.nearest_mean_x), _ROUND),
                    "y": round(float(estimate.nearest_mean_y), _ROUND),
                    "z": 0.0,
                },
                "orientation": quat_yaw(0.0),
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
                "orientation": quat_yaw(0.0),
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


def fence_scene_message(t_ns: int, outlines: list[tuple[bool, Any]]) -> dict:
    """``scene/fence``: the fence's zones, [(inclusion, (n, 2) closed outline m)], as closed lines,
    inclusion zones green and exclusion zones red; no zone: the ``fence`` entity deleted."""
    stamp = T.foxglove_time(t_ns)
    if not outlines:
        return {"deletions": [{"timestamp": stamp, "type": 0, "id": "fence"}], "entities": []}
    lines = [
        _line(pts, _rgba(0.2, 0.8, 0.3, 0.9) if inclusion else _rgba(0.9, 0.2, 0.2, 0.9), 0.08, loop=True)
        for inclusion, pts in outlines
    ]
    return {"deletions": [], "entities": [_entity(stamp, "fence", lines=lines)]}
