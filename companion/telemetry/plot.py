"""PNG plots of a run, like the paper's Figs. 7 and 8: obstacle and path, speed and turn rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_run(
    path: str | Path,
    obstacle_xy: np.ndarray,
    t,
    x,
    y,
    v,
    yaw_rate,
    title: str = "",
    d0: float | None = None,
    fence: list[tuple[bool, np.ndarray]] | None = None,
) -> Path:
    """Write a three-panel PNG: top-down map (path coloured by speed), speed and turn rate vs time.
    ``fence``: the geofence's zones, [(inclusion, (n, 2) closed outline m)]
    (``companion.core.fence.FenceZones.outlines``), drawn green (inclusion) and red (exclusion)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, x, y, v, yaw_rate = (np.asarray(a, dtype=float) for a in (t, x, y, v, yaw_rate))
    fig = plt.figure(figsize=(11, 6.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, width_ratios=[1.15, 1])
    ax = fig.add_subplot(gs[:, 0])
    ring = np.vstack([obstacle_xy, obstacle_xy[:1]])
    ax.fill(ring[:, 0], ring[:, 1], color="0.75", zorder=1, label="obstacle")
    ax.plot(ring[:, 0], ring[:, 1], color="0.3", lw=1, zorder=2)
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
