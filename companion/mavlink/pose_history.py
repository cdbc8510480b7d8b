"""The vehicle's recent poses by its own clock: position and velocity (LOCAL_POSITION_NED or
ODOMETRY) and heading (ATTITUDE or ODOMETRY), each kept in a short history by time_boot_ms, so a
rangefinder reading is paired with the pose of the same time_boot_ms, or else the latest one not
newer. Map frame (x east, y north, heading counter-clockwise from east), SI units."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from companion.core.types import Pose

HISTORY = 64  # pose samples kept per stream (6.4 s at 10 Hz)


def _latest_not_newer(samples: deque, tbm: int):
    best = None
    for s in samples:  # short deque, in arrival order (monotone except after reboots)
        if s[0] <= tbm and (best is None or s[0] >= best[0]):
            best = s
    return best


@dataclass
class PoseHistory:
    lpn: deque = field(default_factory=lambda: deque(maxlen=HISTORY))  # (tbm, x, y, vx, vy) map frame
    att: deque = field(default_factory=lambda: deque(maxlen=HISTORY))  # (tbm, theta)

    def clear(self) -> None:
        self.lpn.clear()
        self.att.clear()

    def add_position(self, tbm: int, x: float, y: float, vx: float, vy: float) -> None:
        self.lpn.append((tbm, x, y, vx, vy))

    def add_heading(self, tbm: int, theta: float) -> None:
        self.att.append((tbm, theta))

    def complete(self, time_boot_ms: int) -> bool:
        """Both streams have reached ``time_boot_ms`` (nothing closer can still come)."""
        return bool(self.lpn and self.att and self.lpn[-1][0] >= time_boot_ms and self.att[-1][0] >= time_boot_ms)

    def pose_at(self, time_boot_ms: int) -> Pose | None:
        """Pose of the same time_boot_ms, or the latest not newer; None if none yet. Speed is the
        horizontal velocity projected on the heading (negative backing up)."""
        p = _latest_not_newer(self.lpn, time_boot_ms)
        a = _latest_not_newer(self.att, time_boot_ms)
        if p is None or a is None:
            return None
        tbm, x, y, vx, vy = p
        theta = a[1]
        v = vx * math.cos(theta) + vy * math.sin(theta)  # along the heading: negative backing up
        return Pose(tbm / 1000.0, x, y, theta, v)
