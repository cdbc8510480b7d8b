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
``rest_mps``) at every step for ``stop_s`` seconds of the vehicle's clock, the follow has stopped at
the fence. A step above ``rest_mps`` starts the count again: a vehicle that stood for a moment and then
rolled on, as ArduRover does when its speed controller overshoots into reverse and back, has not
stopped.

NotFollowing (:class:`NotFollowing`): the vehicle moves much faster than it was commanded for a second.
"""

from __future__ import annotations

import math
from collections import deque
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
            if self.laps_target is not None and self.counter.laps + 1e-9 >= self.laps_target:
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
        if not fence_limited or not speed <= self.rest_mps:
            self._since = None  # moving again (or free of the fence): standing starts over
            return False
        if self._since is None:
            self._since = t
        return t - self._since >= self.stop_s


class NotFollowing:
    """Detects a vehicle that does not do what it is commanded, measured over the last ``hold_s``
    seconds of the vehicle's clock (so one odometry glitch is spread over the window): a ground
    speed above the fastest setpoint of the last ``window_s`` by more than ``margin_mps`` (or above
    ``v_limit``, the planner's v_max, by as much), or a turn rate above the fastest commanded one by
    more than ``margin_rps``. What it catches: motor outputs mapped wrong, a speed controller tuned
    for another vehicle, a vehicle pushed along (ArduPilot's skid Rover without its SERVOn_FUNCTION
    mapping spins in place at several rad/s, or drives at 2.09 m/s against 0.52 commanded). The
    command window covers the autopilot's lag: braking from a higher command is not flagged while
    that command is in the window; for the same reason nothing is judged in the first ``window_s``
    of an engagement (the vehicle arrives at the speed another controller gave it: a mission's
    waypoint speed at a hand-over)."""

    def __init__(
        self,
        v_limit: float,
        hold_s: float = 1.0,
        window_s: float = 2.0,
        margin_mps: float = 0.5,
        margin_rps: float = 1.0,
    ):
        self.v_limit = float(v_limit)
        self.hold_s = float(hold_s)
        self.window_s = max(float(window_s), float(hold_s))
        self.margin_mps = float(margin_mps)
        self.margin_rps = float(margin_rps)
        # (t, x, y, unwrapped heading, |v| commanded, |yaw rate| commanded) over window_s
        self._hist: deque[tuple[float, float, float, float, float, float]] = deque(maxlen=512)
        self.speed = 0.0  # at the last step, over hold_s: measured ground speed, turn rate
        self.turn_rate = 0.0
        self.commanded = 0.0  # the fastest commanded in the window: speed, turn rate
        self.commanded_turn = 0.0
        self.what = ""  # "speed" | "turn" once flagged
        self._t0: float | None = None  # the engagement's first step

    def reset(self) -> None:
        self._hist.clear()
        self.what = ""
        self._t0 = None

    def step(self, t: float, x: float, y: float, theta: float, v_cmd: float, w_cmd: float) -> bool:
        """One commanding step: the pose at ``t`` and the setpoint (v, yaw rate) sent for it."""
        if not all(math.isfinite(a) for a in (t, x, y, theta, v_cmd, w_cmd)):
            return False
        h = self._hist
        if h and t <= h[-1][0]:
            return False
        heading = theta if not h else h[-1][3] + _wrap(theta - h[-1][3])
        h.append((t, x, y, heading, abs(v_cmd), abs(w_cmd)))
        while h[0][0] < t - self.window_s:
            h.popleft()
        if self._t0 is None:
            self._t0 = t
        if t - self._t0 < self.window_s:
            return False  # the commands of the window are not all ours yet
        old = next((p for p in reversed(h) if p[0] <= t - self.hold_s), None)
        if old is None:
            return False  # less than hold_s of history
        dt = t - old[0]
        self.speed = math.hypot(x - old[1], y - old[2]) / dt
        self.turn_rate = abs(heading - old[3]) / dt
        self.commanded = max(p[4] for p in h)
        self.commanded_turn = max(p[5] for p in h)
        if self.speed > min(self.commanded, self.v_limit) + self.margin_mps:
            self.what = "speed"
        elif self.turn_rate > self.commanded_turn + self.margin_rps:
            self.what = "turn"
        else:
            return False
        return True
