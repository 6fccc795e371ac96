"""A bounded single-producer / single-consumer ring of tick records that never blocks the producer.

The tick thread *claims* a row, fills it in place and *commits* it; the telemetry thread *drains*
committed rows as copies. Storage is one preallocated float64 block (``capacity`` rows; each field a
fixed column range), sized from a schema fixed at deploy time, so a tick writes into memory that
already exists: no allocation, no lock, no wait. When the consumer falls behind and the ring is full
the record is dropped and counted (``dropped``), because a late tick is worse than a lost sample.

Correctness without a lock: only the producer writes ``head`` and only the consumer writes ``tail``;
the producer writes the row before it publishes ``head``, the consumer copies rows before it
publishes ``tail``. Python does not reorder those statements, and x86-64 keeps stores in program
order, so the same holds when the ring lives in shared memory (``shared=``) and the consumer is another
process (``runtime.telemetry_process``): then the tick thread shares no lock and no GIL with the sinks.
"""

from __future__ import annotations

from collections.abc import Mapping
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from core.errors import ConfigError

#: int64 counters before the rows: head, tail, dropped, pushed
_HEAD, _TAIL, _DROPPED, _PUSHED = range(4)
_N_COUNTERS = 4


def shared_size_bytes(schema: Mapping[str, int], capacity: int) -> int:
    """Bytes of shared memory a ring of this schema and capacity needs (counters, then rows)."""
    return 8 * (_N_COUNTERS + int(capacity) * sum(int(w) for w in schema.values()))


class TickRing:
    """Fixed-capacity ring of records with named float64 fields of fixed width.

    ``shared``: a SharedMemory block of ``shared_size_bytes`` to keep counters and rows in, so that a
    consumer in another process (attaching the same block with the same schema) drains it; the creator
    passes ``fresh=True`` to initialise it.
    """

    def __init__(self, schema: Mapping[str, int], capacity: int, shared: SharedMemory | None = None,
                 fresh: bool = True) -> None:
        if capacity < 2:
            raise ConfigError(f"telemetry ring capacity {capacity} must be at least 2 records")
        if not schema:
            raise ConfigError("telemetry ring needs at least one field")
        self.capacity = int(capacity)
        self.schema = {name: int(width) for name, width in schema.items()}
        #: one (capacity, total width) block; each field is a column range of it (``offsets``) and
        #: ``columns[name]`` a view, so a tick writes one row with plain index arithmetic
        self.offsets: dict[str, tuple[int, int]] = {}
        start = 0
        for name, width in self.schema.items():
            self.offsets[name] = (start, start + width)
            start += width
        self.width = start
        if shared is None:
            self._ctr = np.zeros(_N_COUNTERS, dtype=np.int64)
            self.buffer = np.full((self.capacity, self.width), np.nan)
        else:
            need = shared_size_bytes(self.schema, self.capacity)
            if shared.size < need:
                raise ConfigError(f"shared telemetry ring: block {shared.name} has {shared.size} bytes, "
                                  f"the schema needs {need}")
            self._ctr = np.ndarray((_N_COUNTERS,), dtype=np.int64, buffer=shared.buf)
            self.buffer = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=shared.buf,
                                     offset=8 * _N_COUNTERS)
            if fresh:
                self._ctr[:] = 0
                self.buffer[:] = np.nan
        self.columns: dict[str, np.ndarray] = {name: self.buffer[:, a:b] for name, (a, b) in self.offsets.items()}
        # the counters through a memoryview: the same int64 words, read and written as Python ints (a NumPy
        # scalar read-modify-write boxes NumPy scalars, four of them a tick); replaced with the views (release())
        self._ctr_view = self._ctr.data
        # head: next row the producer writes (monotonic; index = head % capacity); tail: next row to drain
        self._claimed = -1

    @property
    def head(self) -> int:
        return int(self._ctr[_HEAD])

    @property
    def tail(self) -> int:
        return int(self._ctr[_TAIL])

    @property
    def dropped(self) -> int:
        """Records the producer dropped because the ring was full (the consumer fell behind)."""
        return int(self._ctr[_DROPPED])

    @property
    def pushed(self) -> int:
        return int(self._ctr[_PUSHED])

    def release(self) -> None:
        """Drop the views into shared memory (before the block is closed)."""
        self.columns = {}
        self.buffer = np.empty((0, self.width))
        self._ctr = self._ctr.copy()
        self._ctr_view = self._ctr.data  # the old view goes with its last reference, as the old array did

    # -- producer (tick thread) -------------------------------------------------------------------
    def claim(self) -> int:
        """Row index to fill, or -1 when the ring is full (the record is then dropped and counted)."""
        ctr = self._ctr_view
        head = ctr[_HEAD]
        if head - ctr[_TAIL] >= self.capacity:
            ctr[_DROPPED] += 1
            return -1
        self._claimed = head % self.capacity
        return self._claimed

    def next_index(self) -> int:
        """The row claim() would give now, or -1 when the ring is full; nothing is claimed or counted."""
        ctr = self._ctr_view
        head = ctr[_HEAD]
        return -1 if head - ctr[_TAIL] >= self.capacity else head % self.capacity

    def commit(self) -> None:
        """Publish the claimed row to the consumer."""
        if self._claimed < 0:
            return
        self._claimed = -1
        ctr = self._ctr_view
        ctr[_PUSHED] += 1
        ctr[_HEAD] += 1  # last: publishes the row

    # -- consumer (telemetry thread) --------------------------------------------------------------
    def __len__(self) -> int:
        return self.head - self.tail

    def drain(self, max_rows: int | None = None) -> dict[str, np.ndarray] | None:
        """Copies of every committed row not drained yet (oldest first), or None when empty."""
        tail = self.tail
        n = self.head - tail
        if n <= 0:
            return None
        if max_rows is not None:
            n = min(n, max_rows)
        out = self._copy_rows(tail, n)
        self._ctr[_TAIL] = tail + n  # after the copy: frees the rows for the producer
        return out

    def peek_since(self, start: int, max_rows: int) -> tuple[int, dict[str, np.ndarray] | None]:
        """A second reader that does not consume (the in-process taps while another process drains):
        copies of the committed rows from ``start`` (monotonic index) on, at most the newest ``max_rows``,
        and the index to pass next time. Rows the producer may already be reusing are never returned."""
        head = self.head
        start = max(start, head - min(max_rows, self.capacity // 2))
        n = head - start
        if n <= 0:
            return head, None
        return head, self._copy_rows(start, n)

    def _copy_rows(self, start: int, n: int) -> dict[str, np.ndarray]:
        idx = (start % self.capacity + np.arange(n)) % self.capacity
        block = self.buffer[idx]  # fancy indexing copies
        return {name: block[:, a:b] for name, (a, b) in self.offsets.items()}
