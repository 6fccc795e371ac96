"""The fixed-rate scheduler's logic against a fake clock (no real sleeping), and the real clock briefly."""

from __future__ import annotations

import time

from runtime.fixed_rate import FixedRateScheduler, Histogram, MonotonicClock, set_timer_slack_ns

PERIOD = 1_000_000  # 1 ms


class FakeClock:
    """Sleeps jump the time to the deadline plus a scripted wake-up latency; work advances it too."""

    def __init__(self, latencies_ns: list[int] | None = None) -> None:
        self.t = 0
        self.latencies = list(latencies_ns or [])
        self.sleeps: list[int] = []

    def now_ns(self) -> int:
        return self.t

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.sleeps.append(deadline_ns)
        if deadline_ns > self.t:
            self.t = deadline_ns
        self.t += self.latencies.pop(0) if self.latencies else 0


def test_absolute_deadlines_do_not_drift_with_work() -> None:
    clock = FakeClock()
    s = FixedRateScheduler(PERIOD, clock)
    s.start(t0_ns=10 * PERIOD)
    for k in range(100):
        timing = s.wait_next()
        assert timing.tick == k
        assert timing.deadline_ns == (10 + k) * PERIOD
        clock.t += 300_000  # 0.3 ms of work per tick: deadlines stay on the grid
    assert s.overruns == 0 and s.skipped_slots == 0
    assert clock.sleeps == [(10 + k) * PERIOD for k in range(100)]


def test_lateness_within_a_period_is_not_an_overrun() -> None:
    clock = FakeClock([50_000, 999_000, 20_000])
    s = FixedRateScheduler(PERIOD, clock)
    s.start(t0_ns=0)
    late = [s.wait_next().lateness_ns for _ in range(3)]
    assert late == [50_000, 999_000, 20_000]
    assert s.overruns == 0
    assert s.lateness.max_ns == 999_000


def test_overrun_counts_skips_missed_slots_and_streaks() -> None:
    clock = FakeClock()
    s = FixedRateScheduler(PERIOD, clock)
    s.start(t0_ns=0)
    assert s.wait_next().tick == 0
    clock.t += 3_500_000  # a 3.5 ms stall in tick 0: the deadlines of ticks 1..3 have passed
    timing = s.wait_next()
    assert timing.overrun and s.overruns == 1 and s.overrun_streak == 1
    assert timing.lateness_ns == 2_500_000  # late against tick 1's deadline
    # ticks 1 and 2 are skipped; tick 3 (due 0.5 ms ago, the latest due slot) runs now
    assert timing.tick == 3 and s.skipped_slots == 2
    assert timing.deadline_ns == 3 * PERIOD
    timing = s.wait_next()
    assert not timing.overrun and timing.tick == 4 and s.overrun_streak == 0
    assert timing.lateness_ns == 0


def test_consecutive_overruns_make_a_streak() -> None:
    clock = FakeClock()
    s = FixedRateScheduler(PERIOD, clock)
    s.start(t0_ns=0)
    s.wait_next()
    for _ in range(4):
        clock.t += 2_200_000
        s.wait_next()
    assert s.overrun_streak == 4 and s.max_overrun_streak == 4 and s.overruns == 4


def test_overrun_warnings_are_throttled(caplog) -> None:
    clock = FakeClock()
    s = FixedRateScheduler(PERIOD, clock, warn_every_s=1.0)
    s.start(t0_ns=0)
    s.wait_next()
    with caplog.at_level("WARNING", logger="quakeloop.runtime"):
        for _ in range(200):  # 200 overruns within ~0.5 s of fake time
            clock.t += 2_100_000
            s.wait_next()
    assert s.overruns == 200
    assert 1 <= len(caplog.records) <= 2


def test_histogram_percentiles() -> None:
    h = Histogram(span_us=1000)
    for v_us in range(1, 101):  # 1..100 us
        h.add(v_us * 1000)
    assert h.percentile_us(50) in (50.0, 51.0)
    assert h.percentile_us(99) in (99.0, 100.0)
    assert h.summary_us()["max"] == 100.0
    h.add(5_000_000)  # beyond the span: overflow bin, reported via max
    assert h.summary_us()["max"] == 5000.0
    assert h.percentile_us(100) == 5000.0


def test_real_clock_sleeps_to_absolute_deadline() -> None:
    set_timer_slack_ns(1)
    clock = MonotonicClock()
    s = FixedRateScheduler(PERIOD, clock)
    s.start()
    t0 = time.monotonic_ns()
    for _ in range(50):
        s.wait_next()
    elapsed = time.monotonic_ns() - t0
    assert elapsed >= 49 * PERIOD  # really slept (no early return)
    assert s.ticks == 50
