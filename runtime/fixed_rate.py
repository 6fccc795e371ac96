"""Fixed-rate scheduling on absolute deadlines, with overrun accounting and timing statistics.

Tick k is due at ``t0 + k * period`` (CLOCK_MONOTONIC, nanoseconds). The loop thread *sleeps* to
each deadline (``clock_nanosleep(TIMER_ABSTIME)`` through ctypes, which releases the GIL, or
``time.sleep`` where that is missing): a spin would hold the GIL and starve the telemetry and Zenoh
threads. Absolute deadlines do not drift however long a tick takes. A tick that *starts* more than one
period late is an overrun (as in ros2_control's controller manager): it is counted, the slots whose
deadline has already passed are skipped (counted too; tick numbers stay equal to wall time / period,
which the plant's clock also follows), and a warning is logged at most every few seconds with the
number of overruns since the last one.

The clock is injected (``now_ns`` / ``sleep_until_ns``) so the logic is tested with a fake clock.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from core.interfaces import Clock

log = logging.getLogger("quakeloop.runtime")

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


class MonotonicClock:
    """time.monotonic_ns plus an absolute sleep on the same clock (CLOCK_MONOTONIC)."""

    def __init__(self) -> None:
        libc = _libc()
        self._nanosleep = getattr(libc, "clock_nanosleep", None) if libc is not None else None
        self._ts = _Timespec()  # reused: no allocation per sleep
        self._ts_ref = ctypes.byref(self._ts)
        self.absolute_sleep = self._nanosleep is not None

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Sleep until deadline_ns; returns at once when it has passed. Interrupted sleeps resume."""
        if self._nanosleep is None:
            delay = deadline_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            return
        self._ts.tv_sec, self._ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while self._nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ts_ref, None) == 4:  # EINTR
            pass


class Histogram:
    """Counts of a non-negative quantity in 1 us bins up to ``span_us``, plus one overflow bin."""

    def __init__(self, span_us: int = 20_000) -> None:
        self.span_us = span_us
        self.counts = np.zeros(span_us + 1, dtype=np.int64)
        # the same int64 bins as Python ints: add() runs up to three times a tick, and a NumPy scalar
        # read-modify-write boxes a NumPy scalar each way where a memoryview reads and writes Python ints
        self._bins = self.counts.data
        self.n = 0
        self.max_ns = 0
        self.sum_ns = 0

    def add(self, value_ns: int) -> None:
        v = value_ns if value_ns > 0 else 0
        b = v // 1000
        self._bins[b if b < self.span_us else self.span_us] += 1
        self.n += 1
        self.sum_ns += v
        if v > self.max_ns:
            self.max_ns = v

    def percentile_us(self, q: float) -> float:
        """Upper edge of the bin holding the q-th percentile (conservative), in microseconds."""
        if self.n == 0:
            return float("nan")
        rank = max(1, int(np.ceil(q / 100.0 * self.n)))
        b = int(np.searchsorted(np.cumsum(self.counts), rank))
        return self.max_ns / 1000.0 if b >= self.span_us else float(min(b + 1, self.max_ns / 1000.0))

    def summary_us(self) -> dict[str, float]:
        if self.n == 0:
            return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "mean": float("nan")}
        return {"p50": self.percentile_us(50), "p99": self.percentile_us(99), "max": self.max_ns / 1000.0,
                "mean": self.sum_ns / self.n / 1000.0}


@dataclass
class TickTiming:
    """What the scheduler knows about the tick that just started."""

    tick: int = -1
    deadline_ns: int = 0
    start_ns: int = 0
    lateness_ns: int = 0
    overrun: bool = False
    #: deadlines passed without a tick before this one (0 on time; a stopped process: its whole pause)
    missed_slots: int = 0


@dataclass
class FixedRateScheduler:
    """Absolute-deadline pacing at ``period_ns``; counts overruns and skipped slots."""

    period_ns: int
    clock: Clock = field(default_factory=MonotonicClock)
    warn_every_s: float = 5.0
    overruns: int = 0
    skipped_slots: int = 0
    overrun_streak: int = 0
    max_overrun_streak: int = 0
    ticks: int = 0

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ValueError(f"period {self.period_ns} ns must be positive")
        self.lateness = Histogram()
        self.current = TickTiming()
        self._t0_ns = 0
        self._slot = 0
        self._last_warn_ns = 0
        self._overruns_at_warn = 0

    def start(self, t0_ns: int | None = None) -> None:
        """Tick 0 is due at t0_ns (default: one period from now)."""
        self._t0_ns = self.clock.now_ns() + self.period_ns if t0_ns is None else int(t0_ns)
        self._slot = 0
        self._last_warn_ns = self._t0_ns

    @property
    def t0_ns(self) -> int:
        return self._t0_ns

    def wait_next(self) -> TickTiming:
        """Sleep to the next deadline and describe the tick that starts now."""
        deadline = self._t0_ns + self._slot * self.period_ns
        self.clock.sleep_until_ns(deadline)
        now = self.clock.now_ns()
        late = now - deadline
        cur = self.current
        cur.lateness_ns = late
        cur.start_ns = now
        if late > self.period_ns:
            missed = late // self.period_ns
            self.skipped_slots += missed
            self._slot += missed
            deadline += missed * self.period_ns
            self.overruns += 1
            self.overrun_streak += 1
            self.max_overrun_streak = max(self.max_overrun_streak, self.overrun_streak)
            cur.overrun = True
            cur.missed_slots = missed
            self._maybe_warn(now)
        else:
            self.overrun_streak = 0
            cur.overrun = False
            cur.missed_slots = 0
        cur.tick = self._slot
        cur.deadline_ns = deadline
        self.lateness.add(late)
        self._slot += 1
        self.ticks += 1
        return cur

    def _maybe_warn(self, now_ns: int) -> None:
        """At most one warning per warn_every_s, with the count since the previous one."""
        if now_ns - self._last_warn_ns < self.warn_every_s * 1e9 and self._overruns_at_warn > 0:
            return
        new = self.overruns - self._overruns_at_warn
        log.warning("fixed-rate loop: %d overrun(s) in the last %.1f s (total %d, skipped %d slots, "
                    "last %.0f us late)", new, (now_ns - self._last_warn_ns) / 1e9, self.overruns,
                    self.skipped_slots, self.current.lateness_ns / 1e3)
        self._last_warn_ns = now_ns
        self._overruns_at_warn = self.overruns

    def stats(self) -> dict:
        return {"ticks": self.ticks, "overruns": self.overruns, "skipped_slots": self.skipped_slots,
                "max_overrun_streak": self.max_overrun_streak, "lateness_us": self.lateness.summary_us()}


def set_timer_slack_ns(slack_ns: int = 1) -> bool:
    """PR_SET_TIMERSLACK for the calling thread (default slack is 50 us: every sleep would end late)."""
    libc = _libc()
    if libc is None or not hasattr(libc, "prctl"):
        return False
    return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0


@contextmanager
def children_at_normal_priority() -> Iterator[None]:
    """Processes started inside this block begin at SCHED_OTHER, and so does every thread they create.

    A child inherits its policy from the thread that forks it. Under ``--rt`` that is a SCHED_FIFO 30 runtime
    thread, and ``normal_scheduling()`` in the child comes too late for the threads its imports start
    (seen: a FIFO thread in the verifier and in the telemetry process, and multiprocessing's resource tracker
    running whole at FIFO 30). So the forking thread drops to SCHED_OTHER for the fork and returns to its
    policy after it. Does nothing for a thread that is not real-time or where the kernel refuses.
    """
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (OSError, AttributeError):
        policy, param = None, None
    changed = False
    if policy is not None and policy != os.SCHED_OTHER:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            changed = True
        except OSError:
            changed = False
    try:
        yield
    finally:
        if changed and policy is not None and param is not None:  # changed: both were read
            os.sched_setscheduler(0, policy, param)


def normal_scheduling() -> bool:
    """Put the calling thread back to SCHED_OTHER if it inherited a real-time policy; True if it changed.

    Children started by a SCHED_FIFO runtime thread inherit its policy: the telemetry process and the
    deploy verifier call this first, so that their (long, GIL-free but CPU-heavy) work never competes with
    the loop at real-time priority.
    """
    try:
        if os.sched_getscheduler(0) == os.SCHED_OTHER:
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (OSError, AttributeError):
        return False


def configure_realtime(fifo_priority: int | None = None, lock_memory: bool = False) -> dict[str, str]:
    """Best-effort real-time setup of the calling thread; returns what happened, item by item.

    SCHED_FIFO and mlockall are opt-in: on a shared machine a FIFO thread that misbehaves can hold a
    core, so they are asked for explicitly (``quakeloop run --rt``); timer slack is always set.
    """
    report = {"timer_slack": "1 ns" if set_timer_slack_ns(1) else "unchanged (prctl unavailable)"}
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            report["sched"] = f"SCHED_FIFO priority {fifo_priority}"
        except (OSError, AttributeError) as exc:
            report["sched"] = f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    else:
        report["sched"] = "SCHED_OTHER (not requested)"
    if lock_memory:
        libc = _libc()
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE) if libc is not None else -1
        report["mlockall"] = "locked" if rc == 0 else f"refused (errno {ctypes.get_errno()})"
    else:
        report["mlockall"] = "not requested"
    return report
