"""The control loop's side of a telemetry worker: a bounded queue that the loop appends to in
constant time, and that drops the oldest item (live runs) or waits (lockstep runs) when full.
:class:`companion.telemetry.hub.TelemetryHub` (a thread) and
:class:`companion.telemetry.process.TelemetryProcess` (a child process) are its two workers."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any


class LoopQueue:
    """The control loop's side of a telemetry worker: :meth:`step`, :meth:`emit` and :meth:`frame`
    append to a bounded queue in constant time and wake the worker (a thread for
    :class:`companion.telemetry.hub.TelemetryHub`, a feeder to a child process for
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
