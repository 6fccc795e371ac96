"""What ``quakeloop run`` tells the engineer: setup stages, a live status line, a summary that leads with the verdict.

Kept apart from the run itself (runtime/cli_run.py) so the run's library code and its words change
independently. Everything here writes through a ``notice`` callable (stderr in the CLI); the summary text
is a result (stdout). ``summary_json`` is the whole summary as strict JSON (``run --json``).
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

#: The loop's timing budget: a tick may start late, but rarely and by little. Overruns (ticks that started
#: more than one period late) at most this fraction of the ticks, and the 99th-percentile lateness at most
#: this fraction of the period (100 us at 1 kHz).
MAX_OVERRUN_FRACTION = 1e-3
MAX_P99_LATENESS_OF_PERIOD = 0.1
#: seconds between live status updates: often enough to watch, rare enough to cost the loop nothing
STATUS_PERIOD_S = 0.5

#: J1-J4 for a person: what each measures (thesis eqs. 16-19, each the run's value over passive-off's)
J_MEANING = {
    "J1": "peak interstory drift",
    "J2": "peak floor acceleration",
    "J3": "RMS interstory drift",
    "J4": "RMS floor acceleration",
}


class RunTalk:
    """Named setup stages with their time, "loop started", and a live status line while the loop runs."""

    def __init__(self, notice: Callable[[str], None], live: bool = False, stream: TextIO | None = None) -> None:
        self.notice = notice
        self.live = live
        self.stream = stream if stream is not None else sys.stderr
        self.stages_s: dict[str, float] = {}
        self._mark = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def stage(self, name: str) -> None:
        """The stage that ended now (it began at the previous mark)."""
        now = time.monotonic()
        took_s, self._mark = now - self._mark, now
        self.stages_s[name] = round(took_s, 2)
        self.notice(f"setup: {name:<58} {took_s:6.1f} s")

    def loop_started(self, loop: Any, n_ticks: int, rate_hz: int) -> None:
        """Said once, just before the first tick; starts the live line on a terminal."""
        self.notice(f"loop started: {n_ticks} ticks at {rate_hz} Hz ({n_ticks / rate_hz:.1f} s of record)")
        if self.live:
            self._thread = threading.Thread(target=self._status_loop, args=(loop, n_ticks / rate_hz, rate_hz),
                                            daemon=True, name="quakeloop-status")
            self._thread.start()

    def loop_ended(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2 * STATUS_PERIOD_S)
        self._thread = None
        self.stream.write("\r\x1b[2K")  # clear the status line: the summary follows
        self.stream.flush()

    def _status_loop(self, loop: Any, duration_s: float, rate_hz: int) -> None:
        with_normal_scheduling()  # it inherits --rt's SCHED_FIFO from the runtime thread that started it
        while not self._stop.wait(STATUS_PERIOD_S):
            self.stream.write("\r\x1b[2K" + status_line(loop, duration_s, rate_hz))
            self.stream.flush()


def with_normal_scheduling() -> None:
    """Put the calling thread back to SCHED_OTHER (best effort: not every platform has it)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        return


def status_line(loop: Any, duration_s: float, rate_hz: int) -> str:
    """One line: elapsed / duration (record time), overruns, safe state. Reads plain attributes only."""
    elapsed_s = max(loop.tick + 1, 0) / rate_hz
    guard = loop.guard
    safe = f"SAFE ({guard.cfg.safe_state})" if guard.safe else "off"
    return (f"  {elapsed_s:6.1f} / {duration_s:.1f} s   overruns {loop.sched.overruns}   "
            f"safe state {safe} (entries {guard.entries})")


# -- the summary -------------------------------------------------------------------------------------------
def timing_verdict(s: dict, rate_hz: int) -> tuple[bool | None, str]:
    """(met, sentence): the timing budget against this run's overruns and lateness; None in lockstep."""
    if s.get("lockstep"):
        return None, "timing budget: not applicable (lockstep: the plant's frames pace the loop, not a clock)"
    ticks = max(int(s.get("ticks") or 0), 1)
    overruns = int(s.get("overruns") or 0)
    p99 = (s.get("lateness_us") or {}).get("p99")
    limit_us = MAX_P99_LATENESS_OF_PERIOD * 1e6 / rate_hz
    over_ok = overruns <= MAX_OVERRUN_FRACTION * ticks
    late_ok = p99 is not None and math.isfinite(p99) and p99 <= limit_us
    met = over_ok and late_ok
    p99_text = "n/a" if p99 is None else f"{p99:.0f} us"
    return met, (f"timing budget {'MET' if met else 'MISSED'}: overruns {overruns} of {ticks} ticks "
                 f"({100 * overruns / ticks:.2f} %, budget {100 * MAX_OVERRUN_FRACTION:.1f} %), lateness p99 "
                 f"{p99_text} (budget {limit_us:.0f} us)")


def verdict_lines(s: dict, rate_hz: int) -> list[str]:
    """What an engineer reads first: did the run hold, how well did the controller do, what the OS granted."""
    met, timing = timing_verdict(s, rate_hz)
    entries = s.get("safe_state_entries", 0)
    reasons = s.get("safe_state_entries_by_reason") or {}
    faults = "no safe-state entries" if not entries else (
        f"{entries} safe-state entr{'y' if entries == 1 else 'ies'} ("
        + ", ".join(f"{k} {v}" for k, v in reasons.items()) + ")")
    ok = met is not False and not entries and s.get("J1") is not None
    head = "OK" if ok else "CHECK"
    lines = [f"verdict: {head} - {s.get('ticks')} ticks, stop: {s.get('stop_reason')}; {faults}; "
             f"controller {s.get('controller')}", f"  {timing}"]
    if s.get("J1") is None:
        lines.append("  J1-J4: not scored (no recording, or no truth frames from the plant)")
    else:
        lines.append("  performance vs passive-off (below 1 is better):")
        for key, meaning in J_MEANING.items():
            lines.append(f"    {key} {s[key]:6.3f}  {meaning}{_peak_where(s, key)}")
    lines.append(f"  real time granted: {realtime_text(s)}")
    return lines


def _peak_where(s: dict, key: str) -> str:
    if key == "J1" and s.get("peak_drift_mm") is not None:
        story = s.get("peak_drift_story")
        return f" (peak {s['peak_drift_mm']:.2f} mm" + (f", story {story})" if story else ")")
    if key == "J2" and s.get("peak_accel_mps2") is not None:
        floor = s.get("peak_accel_floor")
        return f" (peak {s['peak_accel_mps2']:.3f} m/s^2" + (f", floor {floor})" if floor else ")")
    return ""


def realtime_text(s: dict) -> str:
    rt = s.get("realtime") or {}
    parts = [f"loop {rt.get('sched', 'SCHED_OTHER (not requested)')}", f"mlockall {rt.get('mlockall', 'n/a')}",
             f"timer slack {rt.get('timer_slack', 'n/a')}"]
    if s.get("idle_poll") and s.get("idle_poll") != "off":
        parts.append(f"idle poll {s['idle_poll']}")
    return "; ".join(parts)


def detail_lines(s: dict) -> list[str]:
    """Developer detail (``--verbose``): percentiles, the compiled path, gc, faults by reason, telemetry."""
    late, tick, ctl = s.get("lateness_us", {}), s.get("tick_us", {}), s.get("controller_us", {})
    w = s.get("wall_s", {})
    lines = [f"detail: wall setup {w.get('setup_s')} s, loop {w.get('loop_s')} s, total {w.get('total_s')} s; "
             f"setup stages {s.get('setup_stages_s', {})}",
             f"  lateness p50 {late.get('p50')} p99 {late.get('p99')} max {late.get('max')} us; tick work p50 "
             f"{tick.get('p50')} p99 {tick.get('p99')} max {tick.get('max')} us; controller p50 {ctl.get('p50')} "
             f"p99 {ctl.get('p99')} us; {s.get('compiled_ticks')} ticks on the compiled path; skipped slots "
             f"{s.get('skipped_slots')}"]
    gc = s.get("gc")
    if gc:
        lines.append(f"  gc: {gc['frozen_objects']} objects frozen before the loop; collections during it "
                     f"(gen 0/1/2) {'/'.join(map(str, gc['collections']))}, longest {max(gc['max_us'])} us")
    lines.append(f"  faults: frames rejected {s.get('frames_rejected')} {s.get('frames_rejected_by_reason')}, "
                 f"controller errors {s.get('controller_errors')}, write errors {s.get('write_errors')}, lockstep "
                 f"timeouts {s.get('lockstep_timeouts')}, NaN commands {s.get('nan_commands')}")
    lines.append(f"  telemetry: dropped {s.get('telemetry_dropped')}; {s.get('telemetry')}")
    for note in s.get("notices", []):
        lines.append(f"  notice: {note}")
    return lines


def summary_text(s: dict, rate_hz: int, verbose: bool = False) -> str:
    return "\n".join(verdict_lines(s, rate_hz) + (detail_lines(s) if verbose else []))


def strict_json(value: object) -> object:
    """NaN / inf as null, tuples as lists, anything else JSON cannot hold as its str (strict JSON, one line)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if value is None or isinstance(value, bool | int | str):
        return value
    return str(value)


def summary_json(s: dict) -> str:
    """The whole summary (what summary.json holds) as one JSON line."""
    return json.dumps(strict_json(s), allow_nan=False)
