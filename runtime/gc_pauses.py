"""Python's cyclic garbage collector during a real-time run: freeze the heap, count every pause.

A collection holds the GIL for as long as it scans, and it runs in whichever thread happens to allocate
past the threshold: often the tick thread. Without a freeze a HIL run's collections scan the ~10^5 objects
that the imports (numba, scipy, Zenoh), the compiled kernels and the plant leave alive: each
generation-1 collection then costs about a tick and a generation-2 one tens of ticks, all inside the loop
(the run's summary counts them: ``gc``). None of those objects will ever be garbage. ``gc.freeze()`` moves
them to a permanent generation that no collection scans, so the pauses shrink to what the run itself
allocates. Automatic collection stays on (the tick path creates no cycles, but a deploy, an exception's
traceback or a Zenoh callback may).

``frozen_heap()`` wraps the loop: one full collection and a freeze before it (while nothing is ticking),
unfreeze after, and ``GCPauses`` counts the collections of the run by generation with the longest pause,
reported in the run summary so a lab can see whether a late tick was a collection.
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field


@dataclass
class GCPauses:
    """Collections during the run: count, total and longest pause (us) per generation, and where."""

    frozen_objects: int = 0
    freeze_ms: float = 0.0
    count: list[int] = field(default_factory=lambda: [0, 0, 0])
    total_us: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    max_us: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    max_thread: str = ""
    _started: dict[int, int] = field(default_factory=dict, repr=False)

    def callback(self, phase: str, info: dict) -> None:
        """gc.callbacks hook: called by the collecting thread, under the GIL, around each collection."""
        tid = threading.get_ident()
        if phase == "start":
            self._started[tid] = time.perf_counter_ns()
            return
        t0 = self._started.pop(tid, None)
        if t0 is None:
            return
        gen = min(int(info.get("generation", 0)), 2)
        us = (time.perf_counter_ns() - t0) / 1e3
        self.count[gen] += 1
        self.total_us[gen] += us
        if us > max(self.max_us):
            self.max_thread = threading.current_thread().name
        self.max_us[gen] = max(self.max_us[gen], us)

    def summary(self) -> dict:
        return {"frozen_objects": self.frozen_objects, "freeze_ms": round(self.freeze_ms, 2),
                "collections": list(self.count), "total_ms": [round(t / 1e3, 3) for t in self.total_us],
                "max_us": [round(m, 1) for m in self.max_us], "longest_in_thread": self.max_thread}


@contextmanager
def frozen_heap() -> Iterator[GCPauses]:
    """Collect and freeze everything alive now; count the run's collections; unfreeze on exit."""
    pauses = GCPauses()
    t0 = time.perf_counter()
    gc.collect()
    gc.freeze()
    pauses.freeze_ms = (time.perf_counter() - t0) * 1e3
    pauses.frozen_objects = gc.get_freeze_count()
    gc.callbacks.append(pauses.callback)
    try:
        yield pauses
    finally:
        gc.callbacks.remove(pauses.callback)
        gc.unfreeze()
