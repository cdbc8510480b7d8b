"""``replay --plot FILE.png``: the figure ``simulate --plot`` draws, from a recording: the obstacle,
the geofence (the last ``fence`` recorded), the path coloured by speed, the speed and the
commanded turn rate against time."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion.commands.replay.recording import recorded_meta
from companion.telemetry import logreader
from protocols.errors import FieldError


def obstacle_polyline(path: str | Path, meta: Mapping[str, Any] | None = None, vehicle: str | None = None):
    """(M, 2) obstacle boundary: from the recorded obstacle file (metadata ``obstacle``) or else
    from the first ``scene/obstacle`` message; None when the log has neither."""
    import numpy as np

    meta = meta if meta is not None else recorded_meta(path)
    obstacle = meta.get("obstacle")
    if isinstance(obstacle, Mapping):
        from sim.obstacles import parse_obstacle

        return parse_obstacle(dict(obstacle), source=f"{path}: metadata.run.obstacle").obstacle.polyline(0.05)
    for m in logreader.iter_messages(path, ["scene/obstacle"]):
        if vehicle is not None and m.vehicle != vehicle:
            continue
        for e in m.decode().get("entities", []):
            for line in e.get("lines", []):
                pts = [(p["x"], p["y"]) for p in line.get("points", [])]
                if len(pts) >= 3:
                    return np.array(pts, dtype=float)
    return None


def plot_log(path: str | Path, out_png: str | Path, *, vehicle: str | None = None) -> dict[str, Any]:
    """Draw the run with companion.telemetry.plot.plot_run: the obstacle, the path (truth when recorded,
    else the odometry pose) coloured by speed, the speed (pose ``v``) and the commanded yaw rate
    (setpoint) against time. One row per recorded pose."""
    import numpy as np

    from companion.telemetry.plot import plot_run

    path = Path(path)
    meta = recorded_meta(path)
    vehicle = vehicle or meta.get("vehicle")
    rows: dict[int, dict[str, float]] = {}
    truth: dict[int, tuple[float, float]] = {}
    yaw: dict[int, float] = {}
    nearest: list[tuple[float, float]] = []
    fence = None
    for m in logreader.iter_messages(path, ["pose", "truth", "setpoint", "fence", "estimate"]):
        if vehicle is not None and m.vehicle != vehicle:
            continue
        d = m.decode()
        t_ns = int(d["t_ns"])
        if m.topic == "fence":
            from companion.telemetry.messages import fence_from_message

            zones, _ = fence_from_message(d)
            fence = zones.outlines() if zones is not None else None  # the last one recorded
        elif m.topic == "pose":
            rows[t_ns] = {"t": float(d["t"]), "x": float(d["x"]), "y": float(d["y"]), "v": float(d["v"])}
        elif m.topic == "truth":
            truth[t_ns] = (float(d["x"]), float(d["y"]))
        elif m.topic == "estimate":
            nx, ny = d.get("nearest_mean_x"), d.get("nearest_mean_y")
            if nx is not None and ny is not None and math.isfinite(nx) and math.isfinite(ny):
                nearest.append((float(nx), float(ny)))
        else:
            yaw[t_ns] = float(d["yaw_rate"])
    if not rows:
        raise FieldError(str(path), "no pose messages to plot")
    # a live run's log has no obstacle (the service never knows it): the path and the filter's
    # estimated nearest points alone
    poly = obstacle_polyline(path, meta, vehicle)
    keys = sorted(rows)
    use_truth = bool(truth)
    t = [rows[k]["t"] for k in keys]
    x = [truth[k][0] if use_truth and k in truth else rows[k]["x"] for k in keys]
    y = [truth[k][1] if use_truth and k in truth else rows[k]["y"] for k in keys]
    v = [rows[k]["v"] for k in keys]
    w = [yaw.get(k, math.nan) for k in keys]
    obstacle: Mapping[str, Any] = meta["obstacle"] if isinstance(meta.get("obstacle"), Mapping) else {}
    title = (
        f"{obstacle.get('name', Path(path).stem)} ({meta.get('controller', '?')}, seed {meta.get('seed', '?')}) replay"
    )
    if poly is None:  # a live run: its file name says which
        who = f"{meta.get('vehicle', '?')} ({meta.get('controller', '?')}, seed {meta.get('seed', '?')})"
        title = f"{who}, obstacle not recorded"
    est = np.asarray(nearest) if nearest else None
    plot_run(
        out_png, None if poly is None else np.asarray(poly), t, x, y, v, w, title=title, fence=fence, estimated_xy=est
    )
    return {
        "plot_path": str(out_png),
        "steps": len(keys),
        "path_from": "truth" if use_truth else "pose",
        "fence_zones": len(fence or []),
        "obstacle": poly is not None,
        "estimated_points": len(nearest),
    }
