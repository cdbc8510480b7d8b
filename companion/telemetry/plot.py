"""PNG plots of a run, like the paper's Figs. 7 and 8: obstacle and path, speed and turn rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_run(
    path: str | Path,
    obstacle_xy: np.ndarray | None,
    t,
    x,
    y,
    v,
    yaw_rate,
    title: str = "",
    d0: float | None = None,
    fence: list[tuple[bool, np.ndarray]] | None = None,
    estimated_xy: np.ndarray | None = None,
) -> Path:
    """Write a three-panel PNG: top-down map (path coloured by speed), speed and turn rate vs time.
    ``obstacle_xy`` None: the obstacle is not known (a live run's log). ``fence``: the geofence's
    zones, [(inclusion, (n, 2) closed outline m)] (``companion.core.fence.FenceZones.outlines``),
    drawn green (inclusion) and red (exclusion). ``estimated_xy`` (n, 2): the filter's estimated
    nearest points, drawn as grey dots (the boundary as the vehicle saw it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, x, y, v, yaw_rate = (np.asarray(a, dtype=float) for a in (t, x, y, v, yaw_rate))
    fig = plt.figure(figsize=(11, 6.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, width_ratios=[1.15, 1])
    ax = fig.add_subplot(gs[:, 0])
    if obstacle_xy is not None:
        ring = np.vstack([obstacle_xy, obstacle_xy[:1]])
        ax.fill(ring[:, 0], ring[:, 1], color="0.75", zorder=1, label="obstacle")
        ax.plot(ring[:, 0], ring[:, 1], color="0.3", lw=1, zorder=2)
    if estimated_xy is not None and len(estimated_xy):
        est = np.asarray(estimated_xy, dtype=float)
        ax.scatter(est[:, 0], est[:, 1], s=2, color="0.45", zorder=2, label="estimated nearest point")
    for k, (inclusion, pts) in enumerate(fence or []):
        loop = np.vstack([pts, pts[:1]])
        label = ("fence (inclusion)" if inclusion else "fence (exclusion)") if k < 2 else None
        ax.plot(
            loop[:, 0], loop[:, 1], "--", color="tab:green" if inclusion else "tab:red", lw=1.5, zorder=2, label=label
        )
    sc = ax.scatter(x, y, c=v, s=4, cmap="viridis", vmin=0, vmax=max(float(v.max(initial=0.0)), 1e-3), zorder=3)
    if len(x):
        ax.plot(x[0], y[0], "o", color="tab:green", ms=7, zorder=4, label="start")
        ax.plot(x[-1], y[-1], "s", color="tab:red", ms=6, zorder=4, label="end")
    fig.colorbar(sc, ax=ax, label="speed (m/s)", shrink=0.7)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "path")
    ax.grid(alpha=0.3)
    a1 = fig.add_subplot(gs[0, 1])
    a1.plot(t, v, color="tab:blue", lw=1)
    a1.set_ylabel("Vel (m/s)")
    a1.grid(alpha=0.3)
    a2 = fig.add_subplot(gs[1, 1], sharex=a1)
    a2.plot(t, yaw_rate, color="tab:orange", lw=1)
    a2.set_ylabel("Rot (rad/s)")
    a2.set_xlabel("time (s)")
    a2.grid(alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _first_step(t: np.ndarray, u: np.ndarray) -> float | None:
    """The time of the first change of ``u`` away from 0 (None if it never leaves 0)."""
    moved = np.flatnonzero(np.abs(u) > 1e-6)
    return float(t[moved[0]]) if len(moved) else None


def plot_response_comparison(path: str | Path, sides: list[dict], title: str = "") -> Path:
    """Write a PNG of one command sequence flown by several vehicles: speed and yaw rate against
    time (the command of the first side, the measured response of each), and below them the first
    speed step and the first yaw-rate step while moving, close up. ``sides``: dicts with ``label``
    and the arrays ``t`` (s since the first setpoint), ``u_v``, ``y_v``, ``u_w``, ``y_w``, and
    optionally ``note`` (shown in the legend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not sides:
        raise ValueError("no responses to draw")
    arrays = [{k: np.asarray(s[k], dtype=float) for k in ("t", "u_v", "y_v", "u_w", "y_w")} for s in sides]
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
    fig = plt.figure(figsize=(13, 9.5), constrained_layout=True)
    gs = fig.add_gridspec(3, 2, height_ratios=[1, 1, 1.1])
    ax_v = fig.add_subplot(gs[0, :])
    ax_w = fig.add_subplot(gs[1, :], sharex=ax_v)
    zoom_v = fig.add_subplot(gs[2, 0])
    zoom_w = fig.add_subplot(gs[2, 1])
    ref = arrays[0]
    # the close-ups: the first speed step from rest, and the first yaw-rate step while moving
    t_v = _first_step(ref["t"], ref["u_v"])
    moving_turn = np.abs(ref["u_v"]) > 1e-6
    t_w = _first_step(ref["t"], np.where(moving_turn, ref["u_w"], 0.0))
    for axes, key_u, key_y in ((ax_v, "u_v", "y_v"), (ax_w, "u_w", "y_w")):
        axes.plot(ref["t"], ref[key_u], color="0.35", lw=1.0, drawstyle="steps-post", label="command")
        for k, (a, s) in enumerate(zip(arrays, sides)):
            label = "measured, " + s["label"] + (f" ({s['note']})" if s.get("note") else "")
            axes.plot(a["t"], a[key_y], color=colors[k % len(colors)], lw=0.9, alpha=0.85, label=label)
        axes.grid(alpha=0.3)
    ax_v.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=1, fontsize=8, frameon=False)
    ax_v.set_ylabel("speed along the heading (m/s)")
    ax_w.set_ylabel("yaw rate, CCW (rad/s)")
    ax_w.set_xlabel("s since the first setpoint")
    for axes, t0, key_u, key_y, what, unit in (
        (zoom_v, t_v, "u_v", "y_v", "the first speed step", "m/s"),
        (zoom_w, t_w, "u_w", "y_w", "the first yaw-rate step while moving", "rad/s"),
    ):
        if t0 is None:
            axes.set_visible(False)
            continue
        lo, hi = t0 - 0.5, t0 + 3.0
        sel = (ref["t"] >= lo) & (ref["t"] <= hi)
        axes.plot(ref["t"][sel], ref[key_u][sel], color="0.35", lw=1.2, drawstyle="steps-post", label="command")
        for k, (a, s) in enumerate(zip(arrays, sides)):
            m = (a["t"] >= lo) & (a["t"] <= hi)
            axes.plot(a["t"][m], a[key_y][m], ".-", color=colors[k % len(colors)], lw=1.0, ms=3, label=s["label"])
        axes.set_title(f"close-up: {what} (t = {t0:.1f} s)", fontsize=10)
        axes.set_xlabel("s since the first setpoint")
        axes.set_ylabel(unit)
        axes.grid(alpha=0.3)
        axes.legend(loc="lower right", fontsize=8)
    fig.suptitle(title or "response to the same command sequence", fontsize=11)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
