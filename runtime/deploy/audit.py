"""The deploy audit trail: one JSON line per deploy, rejection and rollback, and the same event
forwarded to the runtime's recording (its ``audit(event)`` callback), so a recording explains by
itself why the commands changed at a tick.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path


class AuditLog:
    """Append-only JSON lines file (fsynced: a deploy record must survive a crash) plus a forwarder."""

    def __init__(self, path: str | Path | None, rig: str, forward: Callable[[dict], None] | None = None) -> None:
        self.path = Path(path) if path else None
        self.rig = rig
        self.forward = forward
        self._lock = threading.Lock()
        if self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)

    def record(self, event: dict) -> dict:
        """Stamp event with time and rig, append it, forward it; returns the stamped event."""
        stamped = {"ts": dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds"), "rig": self.rig, **event}
        line = json.dumps(stamped, sort_keys=True, default=str)
        with self._lock:
            if self.path:
                with self.path.open("a", encoding="utf-8") as fh:
                    fh.write(line + "\n")
                    fh.flush()
                    os.fsync(fh.fileno())
        if self.forward is not None:
            try:
                self.forward(stamped)
            except Exception as exc:  # noqa: BLE001 - the recording hook must never break a deploy reply
                print(f"quakeloop deploy: audit forward to the recording failed: {exc!r}", file=sys.stderr)
        return stamped


def read_audit(path: str | Path) -> list[dict]:
    p = Path(path)
    if not p.exists():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
