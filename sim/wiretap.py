"""A SITL's UDP transport wrapped at the socket: what the demo, ``companion sim --json`` and the
tests use to time each reading's answer and to drop or rewrite frames (fault injection)."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from typing import Any

from companion.mavlink.link import MSG_DISTANCE_SENSOR
from companion.telemetry.stats import LogHistogram
from protocols.mavlink_frames import read_header

MSG_SET_POSITION_TARGET_LOCAL_NED = 84


def _u32(payload: bytes) -> int:
    return struct.unpack_from("<I", payload.ljust(4, b"\0"))[0]


class WireTap:
    """Wraps a SITL's UDP transport (``sim.sitl.UdpTransport``) at the socket.

    Timestamps DISTANCE_SENSOR frames going out and setpoints coming in (pairs by time_boot_ms ->
    ``latencies_ms``, a fixed-size :class:`companion.telemetry.stats.LogHistogram`), and can drop
    frames in either direction: ``drop_out`` / ``drop_in`` are sets of message ids to drop (fault
    injection for tests; mutable while running); ``mutate_out`` (``f(frame) -> frame``) may rewrite
    an outgoing frame and ``observe_in`` (``f(frame)``) sees every incoming one. Everything else is
    delegated to the wrapped transport.

    ``period_s``: the control period an answer must come within to be in time (the SITL's sensor
    period; :meth:`answer_stats`). Answers are counted as they come, so the tap's memory does not
    grow with the run: readings are numbered in the order they are sent, and the span the client
    commanded runs from the earliest-sent answered reading to the latest-sent one.
    """

    def __init__(self, inner: Any, clock: Callable[[], float] = time.monotonic, period_s: float | None = None):
        self.inner = inner
        self.clock = clock
        self.period_s = period_s
        self.drop_out: set[int] = set()
        self.drop_in: set[int] = set()
        self.dropped: dict[int, int] = {}
        self.latencies_ms = LogHistogram()
        self.mutate_out: Callable[[bytes], bytes] | None = None
        self.observe_in: Callable[[bytes], None] | None = None
        self._sent: dict[int, tuple[float, int]] = {}  # time_boot_ms -> (send time, sequence number)
        self.readings_sent = 0  # distinct readings sent (their sequence numbers are 0, 1, ...)
        self._first_answered: int | None = None  # sequence numbers of the span's ends
        self._last_answered: int | None = None
        self._in_time = 0  # answers within period_s
        self._late = 0  # answers after it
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
                        self._sent[tbm] = (self.clock(), self.readings_sent)
                        self.readings_sent += 1
                    if len(self._sent) > 4096:  # never answered: forget the oldest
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
                        sent = self._sent.pop(tbm, None)
                        if sent is not None:
                            self._answered(sent[1], (t - sent[0]) * 1e3)
            out.append((data, addr))
        return out

    def _answered(self, seq: int, ms: float) -> None:
        self.latencies_ms.add(ms)
        if self._first_answered is None or seq < self._first_answered:
            self._first_answered = seq
        if self._last_answered is None or seq > self._last_answered:
            self._last_answered = seq
        if self.period_s is not None:
            if ms <= self.period_s * 1e3:
                self._in_time += 1
            else:
                self._late += 1

    def answer_stats(self, period_s: float | None = None) -> dict[str, Any]:
        """Readings sent from the first answered one to the last answered one (the span the client
        was commanding): ``readings``, ``in_time`` (answered within one period), ``late`` (answered
        after it: the vehicle stepped on the previous command), ``unanswered``, ``missed`` = late +
        unanswered; ``latency_ms_p50`` / ``_p99`` / ``_max`` and ``latency_samples``.

        The period is the tap's ``period_s``; a different ``period_s`` given here (or one given
        only here) splits the answers by the latency histogram instead, to its bins' resolution
        (1 %)."""
        with self._lock:
            lat = self.latencies_ms
            out: dict[str, Any] = {
                "readings": 0,
                "in_time": 0,
                "late": 0,
                "unanswered": 0,
                "missed": 0,
                **lat.summary("latency_ms"),
                "latency_samples": lat.count,
            }
            if self._first_answered is None or self._last_answered is None:
                return out
            readings = self._last_answered - self._first_answered + 1
            if period_s is None or period_s == self.period_s:
                if self.period_s is None:
                    raise ValueError(
                        "answer_stats needs a period: give WireTap(period_s=...) or answer_stats(period_s)"
                    )
                in_time, late = self._in_time, self._late
            else:
                in_time = lat.count_at_most(period_s * 1e3)
                late = lat.count - in_time
        out.update(
            readings=readings,
            in_time=in_time,
            late=late,
            unanswered=readings - in_time - late,
            missed=readings - in_time,
        )
        return out
