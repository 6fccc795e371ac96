"""A bounded single-producer / single-consumer ring of tick records that never blocks the producer.

The tick thread *claims* a row, fills it in place and *commits* it; the telemetry thread *drains*
committed rows as copies. Storage is one preallocated float64 block (``capacity`` rows; each field a
fixed column range), sized from a schema fixed at deploy time, so a tick writes into memory that
already exists: no allocation, no lock, no wait. When the consumer falls behind and the ring is full
the record is dropped and counted (``dropped``), because a late tick is worse than a lost sample.

Correctness under the GIL: only the producer writes ``_head`` and only the consumer writes ``_tail``;
the producer writes the row before it publishes ``_head``, the consumer copies rows before it
publishes ``_tail``. Python does not reorder those statements, so no lock is needed.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from runtime.errors import ConfigError


class TickRing:
    """Fixed-capacity ring of records with named float64 fields of fixed width."""

    def __init__(self, schema: Mapping[str, int], capacity: int) -> None:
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
        self.buffer = np.full((self.capacity, self.width), np.nan)
        self.columns: dict[str, np.ndarray] = {name: self.buffer[:, a:b] for name, (a, b) in self.offsets.items()}
        self._head = 0  # next row the producer writes (monotonic; index = head % capacity)
        self._tail = 0  # next row the consumer reads (monotonic)
        self._claimed = -1
        self.dropped = 0
        self.pushed = 0

    # -- producer (tick thread) -------------------------------------------------------------------
    def claim(self) -> int:
        """Row index to fill, or -1 when the ring is full (the record is then dropped and counted)."""
        if self._head - self._tail >= self.capacity:
            self.dropped += 1
            return -1
        self._claimed = self._head % self.capacity
        return self._claimed

    def commit(self) -> None:
        """Publish the claimed row to the consumer."""
        if self._claimed < 0:
            return
        self._claimed = -1
        self._head += 1
        self.pushed += 1

    # -- consumer (telemetry thread) --------------------------------------------------------------
    def __len__(self) -> int:
        return self._head - self._tail

    def drain(self, max_rows: int | None = None) -> dict[str, np.ndarray] | None:
        """Copies of every committed row not drained yet (oldest first), or None when empty."""
        head = self._head
        n = head - self._tail
        if n <= 0:
            return None
        if max_rows is not None:
            n = min(n, max_rows)
        start = self._tail % self.capacity
        idx = (start + np.arange(n)) % self.capacity
        block = self.buffer[idx]  # fancy indexing copies
        out = {name: block[:, a:b] for name, (a, b) in self.offsets.items()}
        self._tail += n
        return out
