"""The fixed-size timing statistics (companion.telemetry.stats.LogHistogram) against numpy's
percentiles, and the memory of the per-update statistics of the service, the wire tap and the
engagement history: the same size after many updates as after a few (the structures' own size,
not the process's RSS)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.mavlink.engagement import HISTORY, Engagement, Event
from companion.mavlink.service import ServiceStats
from companion.telemetry.stats import HIGH_MS, LOW_MS, LogHistogram, rss_mb
from sim.wiretap import MSG_SET_POSITION_TARGET_LOCAL_NED, WireTap

QS = [0, 0.1, 1, 5, 25, 50, 75, 90, 95, 99, 99.9, 100]
EPS = math.sqrt(1.01) - 1 + 1e-12  # the documented bound: half a bin, relative


def _check_against_numpy(x: np.ndarray) -> None:
    h = LogHistogram()
    h.extend(x)
    got = h.percentiles(QS)
    want = np.percentile(x, QS)
    for q, g, w in zip(QS, got, want, strict=True):
        assert abs(g - w) <= EPS * w + 1e-12, (q, g, w)
    assert h.count == x.size and h.max == x.max() and h.min == x.min()
    assert h.percentile(0) == x.min() and h.percentile(100) == x.max()
    assert h.mean == pytest.approx(x.mean(), rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_match_numpy_within_half_a_bin(seed):
    rng = np.random.default_rng(seed)
    _check_against_numpy(rng.lognormal(mean=1.0, sigma=1.2, size=20_001))  # update times in ms, heavy tail
    _check_against_numpy(rng.uniform(2.0, 3.0, size=777))  # narrow: many samples per bin
    _check_against_numpy(np.concatenate([rng.normal(4.0, 0.2, 5000).clip(0.5), rng.uniform(30, 90, 50)]))  # spikes


def test_few_samples_and_repeated_values_are_exact():
    for x in ([3.0], [3.0, 5.0], [7.25] * 10, [1.0, 1.0, 2.0, 9.0]):
        h = LogHistogram()
        h.extend(x)
        assert h.percentiles([0, 50, 99, 100]) == pytest.approx(list(np.percentile(x, [0, 50, 99, 100])), rel=EPS)
        assert h.percentile(100) == max(x) and h.percentile(0) == min(x)


def test_outside_the_range_and_bad_values():
    h = LogHistogram()
    assert math.isnan(h.percentile(50)) and h.summary("x")["x_max"] != h.summary("x")["x_max"]  # NaN when empty
    for v in (math.nan, math.inf, -1.0):
        h.add(v)
    assert h.count == 0 and h.rejected == 3
    tiny = [LOW_MS / 10, LOW_MS / 3, LOW_MS / 2]
    h.extend(tiny)
    assert abs(h.percentile(50) - np.percentile(tiny, 50)) < LOW_MS  # below the range: absolute error < low
    h.clear()
    huge = [2 * HIGH_MS, 3 * HIGH_MS]
    h.extend(huge)
    assert h.percentile(100) == 3 * HIGH_MS and h.max == 3 * HIGH_MS
    with pytest.raises(ValueError):
        h.percentile(101)
    with pytest.raises(ValueError):
        LogHistogram(low=1.0, high=0.5)


def test_count_at_most():
    rng = np.random.default_rng(5)
    x = rng.lognormal(3.0, 1.0, 5000)
    h = LogHistogram()
    h.extend(x)
    for t in (1.0, 10.0, 20.0, 50.0, 100.0, 1000.0):
        exact = int((x <= t).sum())
        near = int((x <= t * 1.01).sum()) - int((x <= t / 1.01).sum())  # samples within a bin of t
        assert abs(h.count_at_most(t) - exact) <= near, t
    assert h.count_at_most(x.min() / 2) == 0 and h.count_at_most(x.max()) == x.size


def test_histogram_size_does_not_grow_with_samples():
    h = LogHistogram()
    size0, bins0 = h.nbytes, len(h.counts)
    rng = np.random.default_rng(0)
    h.extend(rng.lognormal(1.0, 2.0, 200_000))
    assert h.nbytes == size0 and len(h.counts) == bins0 and h.count == 200_000
    assert size0 < 20_000  # a fixed ~11 kB, whatever the run's length


def test_service_stats_are_fixed_size():
    st = ServiceStats()
    assert isinstance(st.update_ms, LogHistogram) and isinstance(st.service_latency_ms, LogHistogram)
    before = (st.update_ms.nbytes, st.service_latency_ms.nbytes)
    for k in range(50_000):
        st.update_ms.add(1.0 + (k % 97) * 0.05)
        st.service_latency_ms.add(2.0 + (k % 89) * 0.1)
    assert (st.update_ms.nbytes, st.service_latency_ms.nbytes) == before
    assert st.update_ms.count == 50_000 and st.service_latency_ms.last == pytest.approx(2.0 + (49_999 % 89) * 0.1)


def test_rss_is_reported():
    r = rss_mb()
    assert math.isnan(r) or r > 1.0


# --- the wire tap ---------------------------------------------------------------------------------


class _FakeUdp:
    """Stands in for sim.sitl.UdpTransport: records what is sent, returns queued frames."""

    def __init__(self) -> None:
        self.inbox: list = []

    def send(self, packet, peer) -> None:
        pass

    def recv_ready(self, timeout, now):
        got, self.inbox = self.inbox, []
        return got


def _frame(msgid: int, tbm: int) -> bytes:
    """A MAVLink 2 frame with ``tbm`` as the payload's first uint32 (DISTANCE_SENSOR and
    SET_POSITION_TARGET_LOCAL_NED both start with time_boot_ms)."""
    from pymavlink.dialects.v20 import common as m2

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    if msgid == m2.MAVLINK_MSG_ID_DISTANCE_SENSOR:
        msg = m2.MAVLink_distance_sensor_message(tbm, 5, 2000, 150, 0, 0, 0, 0)
    else:
        msg = m2.MAVLink_set_position_target_local_ned_message(tbm, 1, 1, 1, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def _drive_tap(tap: WireTap, inner: _FakeUdp, clock: list, n: int, answer) -> None:
    from pymavlink.dialects.v20 import common as m2

    for k in range(n):
        tbm = 100 * (k + 1)
        tap.send(_frame(m2.MAVLINK_MSG_ID_DISTANCE_SENSOR, tbm), None)
        delay = answer(k)
        if delay is not None:
            clock[0] += delay
            inner.inbox.append((_frame(MSG_SET_POSITION_TARGET_LOCAL_NED, tbm), None))
            tap.recv_ready(0.0, clock[0])
        clock[0] += 0.1


def test_wiretap_counts_the_answers_as_before():
    # answers: in time, late (0.15 s > the 0.1 s period), none; the first and the last two unanswered
    def answer(k):
        if k == 0 or k >= 8:
            return None
        return {3: 0.15, 5: None}.get(k, 0.004)

    inner, clock = _FakeUdp(), [0.0]
    tap = WireTap(inner, clock=lambda: clock[0], period_s=0.1)
    _drive_tap(tap, inner, clock, 10, answer)
    a = tap.answer_stats()
    # span: readings 1..7 (the first and last answered), 5 in time, 1 late, 1 unanswered
    assert (a["readings"], a["in_time"], a["late"], a["unanswered"], a["missed"]) == (7, 5, 1, 1, 2)
    assert a["latency_samples"] == 6 and a["latency_ms_max"] == pytest.approx(150.0)
    assert a["latency_ms_p50"] == pytest.approx(4.0, rel=0.01)
    # another period than the tap's: split by the histogram
    b = tap.answer_stats(0.2)
    assert (b["in_time"], b["late"], b["unanswered"]) == (6, 0, 1)


def test_wiretap_memory_does_not_grow_with_readings():
    inner, clock = _FakeUdp(), [0.0]
    tap = WireTap(inner, clock=lambda: clock[0], period_s=0.1)

    def sizes() -> int:
        return sum(len(v) for k, v in vars(tap).items() if isinstance(v, (list, dict, set)) and k != "inner")

    _drive_tap(tap, inner, clock, 200, lambda k: 0.003 if k % 2 else None)
    small = sizes()
    _drive_tap(tap, inner, clock, 20_000, lambda k: 0.003 if k % 2 else None)  # 10,000 never answered
    assert sizes() <= small + 4096  # those wait in a table of at most 4096 (then the oldest go)
    assert tap.latencies_ms.nbytes == LogHistogram().nbytes
    assert tap.answer_stats()["readings"] > 20_000


def test_engagement_history_is_bounded_and_counted():
    e = Engagement(engage=True)
    e.handle(Event.VEHICLE_READY)
    n = 0
    for _ in range(3 * HISTORY):
        for ev in (Event.SENSOR_FRESH, Event.SENSOR_STALE):
            if e.handle(ev) is not None:
                n += 1
    assert n > HISTORY
    assert len(e.history) == HISTORY and e.transitions == n + 1
    assert sum(e.entered.values()) == e.transitions
