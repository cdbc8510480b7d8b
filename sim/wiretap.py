"""A SITL's UDP transport wrapped at the socket: what the demo, ``companion sim --json`` and the
tests use to time each reading's answer and to drop or rewrite frames (fault injection)."""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.mavlink.link import MSG_DISTANCE_SENSOR
from protocols.mavlink_frames import read_header

MSG_SET_POSITION_TARGET_LOCAL_NED = 84


def percentile(a, q) -> float:
    """The q-th percentile of the finite values of ``a`` (NaN when there are none)."""
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else math.nan


def _u32(payload: bytes) -> int:
    return struct.unpack_from("<I", payload.ljust(4, b"\0"))[0]


class WireTap:
    """Wraps a SITL's UDP transport (``sim.sitl.UdpTransport``) at the socket.

    Timestamps DISTANCE_SENSOR frames going out and setpoints coming in (pairs by time_boot_ms ->
    ``latencies_ms``), and can drop frames in either direction: ``drop_out`` / ``drop_in`` are
    sets of message ids to drop (fault injection for tests; mutable while running); ``mutate_out``
    (``f(frame) -> frame``) may rewrite an outgoing frame and ``observe_in`` (``f(frame)``) sees
    every incoming one. Everything else is delegated to the wrapped transport.
    """

    def __init__(self, inner: Any, clock: Callable[[], float] = time.monotonic):
        self.inner = inner
        self.clock = clock
        self.drop_out: set[int] = set()
        self.drop_in: set[int] = set()
        self.dropped: dict[int, int] = {}
        self.latencies_ms: list[float] = []
        self.mutate_out: Callable[[bytes], bytes] | None = None
        self.observe_in: Callable[[bytes], None] | None = None
        self._sent: dict[int, float] = {}
        self.sent_order: list[int] = []  # time_boot_ms of every reading sent, in order
        self.answer_ms: dict[int, float] = {}  # time_boot_ms -> latency of its setpoint
        self._lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:  # address, fixed, peers, send_errors, close, ...
        return getattr(self.inner, name)

    def send(self, packet: bytes, peer: Any) -> None:
        h = read_header(packet)
        if h is not None:
            msgid = h.msgid
            if msgid in self.drop_out:
                self.dropped[msgid] = self.dropped.get(msgid, 0) + 1
                return
            if msgid == MSG_DISTANCE_SENSOR:
                tbm = _u32(h.payload)
                with self._lock:
                    if tbm not in self._sent:
                        self.sent_order.append(tbm)
                    self._sent.setdefault(tbm, self.clock())
                    if len(self._sent) > 4096:
                        for k in sorted(self._sent)[:2048]:
                            del self._sent[k]
            if self.mutate_out is not None:
                packet = self.mutate_out(packet)
        self.inner.send(packet, peer)

    def recv_ready(self, timeout: float, now: float) -> list:
        got = self.inner.recv_ready(timeout, now)
        if not got:
            return got
        t = self.clock()
        out = []
        for data, addr in got:
            h = read_header(data)
            if self.observe_in is not None:
                self.observe_in(data)
            if h is not None:
                if h.msgid in self.drop_in:
                    self.dropped[h.msgid] = self.dropped.get(h.msgid, 0) + 1
                    continue
                if h.msgid == MSG_SET_POSITION_TARGET_LOCAL_NED:
                    tbm = _u32(h.payload)
                    with self._lock:
                        t0 = self._sent.pop(tbm, None)
                    if t0 is not None:
                        self.latencies_ms.append((t - t0) * 1e3)
                        self.answer_ms[tbm] = (t - t0) * 1e3
            out.append((data, addr))
        return out

    def answer_stats(self, period_s: float) -> dict[str, Any]:
        """Readings sent from the first answered one to the last answered one (the span the client
        was commanding): ``readings``, ``in_time`` (answered within one period ``period_s``),
        ``late`` (answered after it: the vehicle stepped on the previous command), ``unanswered``,
        ``missed`` = late + unanswered; and ``latency_ms_p50`` / ``_p99`` / ``_max``."""
        with self._lock:
            answers = dict(self.answer_ms)
            order = list(self.sent_order)
        lat = np.asarray(list(answers.values()), dtype=float)
        out: dict[str, Any] = {
            "readings": 0,
            "in_time": 0,
            "late": 0,
            "unanswered": 0,
            "missed": 0,
            "latency_ms_p50": percentile(lat, 50),
            "latency_ms_p99": percentile(lat, 99),
            "latency_ms_max": float(lat.max()) if lat.size else math.nan,
        }
        if not answers:
            return out
        first, last = min(answers), max(answers)
        span = [t for t in order if first <= t <= last]
        in_time = sum(1 for t in span if answers.get(t, math.inf) <= period_s * 1e3)
        late = sum(1 for t in span if t in answers and answers[t] > period_s * 1e3)
        out.update(
            readings=len(span),
            in_time=in_time,
            late=late,
            unanswered=len(span) - in_time - late,
            missed=len(span) - in_time,
        )
        return out
