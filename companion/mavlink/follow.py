"""One engagement's follow: how far it has gone (laps, time), when it is complete, and when it has
stopped at the fence. Pure bookkeeping over the poses and plans the service sees; no I/O.

Laps (:class:`LapCounter`): the service has no ground truth, so it counts the turns of the
vehicle's heading. Following a closed boundary once turns the heading by 2 pi (the tangent of a
simple closed curve turns once, and so does a path that keeps to one side of it at any distance),
so ``laps = |net heading change| / 2 pi`` since the engagement began. Turns in place and the
to-and-fro of a recovery cancel out in the net change; a travel direction that reverses counts
backwards.

Completion (:class:`Follow`): ``laps`` laps or ``duration_s`` seconds of following (the vehicle's
clock, while commanding: a pause, a hold or a stale sensor do not count), whichever comes first;
neither set: the follow never completes by itself.

Fence stop (:class:`FenceStop`): the planner reports ``fence_limited`` when the fence alone left no
feasible candidate (companion.core.planner); when that has held with the vehicle at rest (below
``rest_mps``) for ``stop_s`` seconds of the vehicle's clock, the follow has stopped at the fence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

TWO_PI = 2.0 * math.pi
ON_COMPLETE = ("hold", "rtl", "land", "continue")


def _wrap(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


class LapCounter:
    """Net heading change since :meth:`start` (rad) and the laps it makes."""

    def __init__(self) -> None:
        self._last: float | None = None
        self.winding = 0.0

    def start(self) -> None:
        self._last = None
        self.winding = 0.0

    def add(self, theta: float) -> None:
        if not math.isfinite(theta):
            return
        if self._last is not None:
            self.winding += _wrap(theta - self._last)
        self._last = theta

    @property
    def laps(self) -> float:
        return abs(self.winding) / TWO_PI


@dataclass
class FollowReport:
    """What happened at one step: a lap was completed (its number), the follow is complete."""

    lap_done: int = 0
    complete: str = ""  # "" or why ("2 laps", "60 s")


class Follow:
    """The follow of one engagement: laps and following time against the targets."""

    def __init__(self, laps: float | None = None, duration_s: float | None = None):
        self.laps_target = laps
        self.duration_s = duration_s
        self.counter = LapCounter()
        self.following_s = 0.0
        self.laps_reported = 0
        self.active = False
        self.done = ""
        self._last_t: float | None = None

    @property
    def laps(self) -> float:
        return self.counter.laps

    def start(self) -> None:
        """A new engagement (fresh estimator): count from here."""
        self.counter.start()
        self.following_s = 0.0
        self.laps_reported = 0
        self.active = True
        self.done = ""
        self._last_t = None

    def interrupt(self) -> None:
        """Not commanding for a while (pause, stale sensor, hold): the time between does not count."""
        self._last_t = None

    def step(self, t: float, theta: float) -> FollowReport:
        """One commanding step at vehicle time ``t`` (s) with heading ``theta`` (rad)."""
        rep = FollowReport()
        if not self.active:
            return rep
        if self._last_t is not None and t > self._last_t:
            self.following_s += min(t - self._last_t, 1.0)  # a gap longer than a second is not following
        self._last_t = t
        self.counter.add(theta)
        whole = int(math.floor(self.counter.laps + 1e-9))
        if whole > self.laps_reported:
            self.laps_reported = whole
            rep.lap_done = whole
        if not self.done:
            if self.laps_target is not None and self.counter.laps >= self.laps_target:
                self.done = f"{self.laps_target:g} lap{'s' if self.laps_target != 1 else ''}"
            elif self.duration_s is not None and self.following_s >= self.duration_s:
                self.done = f"{self.duration_s:g} s"
            rep.complete = self.done
        return rep

    def as_dict(self) -> dict:
        return {
            "laps": round(self.counter.laps, 4),
            "laps_target": self.laps_target,
            "following_s": round(self.following_s, 3),
            "duration_s": self.duration_s,
            "complete": self.done or None,
        }


class FenceStop:
    """Detects the stop at the fence (module docstring)."""

    def __init__(self, stop_s: float = 2.0, rest_mps: float = 0.05):
        self.stop_s = float(stop_s)
        self.rest_mps = float(rest_mps)
        self._since: float | None = None
        self.limited = False  # the last plan was limited by the fence

    def reset(self) -> None:
        self._since = None
        self.limited = False

    def step(self, t: float, speed: float, fence_limited: bool) -> bool:
        """One control step: True once the vehicle has stood at the fence for ``stop_s``."""
        self.limited = bool(fence_limited)
        if not fence_limited or speed > self.rest_mps:
            if not fence_limited:
                self._since = None
            return False
        if self._since is None:
            self._since = t
        return t - self._since >= self.stop_s
