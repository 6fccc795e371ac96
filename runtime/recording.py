"""The durable recording of a run: every tick record, append-only, readable after a crash.

A recording is a directory::

    ticks.qlr      header (magic line + one JSON line: field names and widths, run facts), then chunks
    events.jsonl   one JSON object per event (safe-state entries, swaps, bus faults, errors)
    summary.json   written at the end of a clean run (counters, timing, J1-J4); absent after a crash

Each chunk is ``b"QLCK" | n_rows u32 | payload_len u32 | crc32 u32 | payload``, the payload being the
fields in header order, each ``(n_rows, width)`` float64 little-endian. The telemetry thread appends a
chunk every ``recording_flush_s`` and flushes it to the OS (and fsyncs), so a ``kill -9`` loses at
most the records of the last flush interval; the reader stops at the first truncated or corrupt
chunk and says so (``Recording.truncated_bytes``). ``export_csv`` writes the measured-data CSV
contract the diagnosis reads (``time_s``, ``ground_accel_mps2``, ``accel_1_mps2``.., ``disp_1_m``..,
``damper_A_force_N``, ``damper_A_cmd_V``).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import DataError

MAGIC = b"QLREC1\n"
CHUNK = struct.Struct("<4sIII")
CHUNK_MAGIC = b"QLCK"
TICKS_FILE = "ticks.qlr"
EVENTS_FILE = "events.jsonl"
SUMMARY_FILE = "summary.json"


class RecordingWriter:
    """Appends batches of tick records as checksummed chunks; used by the telemetry thread only."""

    def __init__(self, directory: str | Path, schema: dict[str, int], meta: dict, fsync: bool = True) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.schema = dict(schema)
        self.fsync = fsync
        self._f = open(self.dir / TICKS_FILE, "wb")  # noqa: SIM115 - kept open for the whole run
        self._events = open(self.dir / EVENTS_FILE, "w")  # noqa: SIM115
        header = {"fields": [[k, w] for k, w in self.schema.items()], "meta": meta}
        self._f.write(MAGIC + json.dumps(header).encode() + b"\n")
        self._pending: list[dict[str, np.ndarray]] = []
        self.rows_written = 0
        self.chunks_written = 0
        self._flush_os()

    def append(self, batch: dict[str, np.ndarray]) -> None:
        """Buffer a drained batch (written at the next flush)."""
        self._pending.append(batch)

    def append_events(self, events: list[tuple[int, str, str]]) -> None:
        for tick, kind, detail in events:
            self._events.write(json.dumps({"tick": int(tick), "kind": kind, "detail": detail}) + "\n")

    def flush(self) -> None:
        """Write the buffered batches as one chunk and push it to the OS (and the disk with fsync)."""
        if self._pending:
            batches, self._pending = self._pending, []
            parts = [np.ascontiguousarray(np.concatenate([b[k] for b in batches]), dtype="<f8")
                     for k in self.schema]
            n = parts[0].shape[0]
            payload = b"".join(p.tobytes() for p in parts)
            self._f.write(CHUNK.pack(CHUNK_MAGIC, n, len(payload), zlib.crc32(payload)) + payload)
            self.rows_written += n
            self.chunks_written += 1
        self._flush_os()

    def _flush_os(self) -> None:
        for f in (self._f, self._events):
            f.flush()
            if self.fsync:
                os.fsync(f.fileno())

    def close(self, summary: dict | None = None) -> None:
        self.flush()
        self._f.close()
        self._events.close()
        if summary is not None:
            write_summary(self.dir, summary)


def write_summary(directory: str | Path, summary: dict) -> None:
    """summary.json of a recording, atomically (its presence marks a run that ended cleanly)."""
    d = Path(directory)
    tmp = d / (SUMMARY_FILE + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    tmp.replace(d / SUMMARY_FILE)


@dataclass
class Recording:
    """A recording read back: one (N, width) array per field, plus run facts and events."""

    columns: dict[str, np.ndarray]
    meta: dict
    events: list[dict] = field(default_factory=list)
    summary: dict | None = None
    chunks: int = 0
    truncated_bytes: int = 0

    @property
    def n_ticks(self) -> int:
        return int(self.columns["tick"].shape[0]) if "tick" in self.columns else 0

    @property
    def complete(self) -> bool:
        """True for a run that ended cleanly (summary written, nothing truncated)."""
        return self.summary is not None and self.truncated_bytes == 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]


def read_recording(path: str | Path) -> Recording:
    """Read a recording directory (or its ticks.qlr), keeping every intact chunk."""
    p = Path(path)
    directory = p.parent if p.is_file() else p
    data = (directory / TICKS_FILE).read_bytes() if (directory / TICKS_FILE).exists() else b""
    if not data.startswith(MAGIC):
        raise DataError(f"{directory}: no {TICKS_FILE} with a quakeloop recording header; is this a --record-dir?")
    nl = data.index(b"\n", len(MAGIC))
    header = json.loads(data[len(MAGIC):nl])
    fields = [(str(k), int(w)) for k, w in header["fields"]]
    parts: dict[str, list[np.ndarray]] = {k: [] for k, _ in fields}
    pos, chunks, truncated = nl + 1, 0, 0
    while pos < len(data):
        if len(data) - pos < CHUNK.size:
            truncated = len(data) - pos
            break
        magic, n, size, crc = CHUNK.unpack_from(data, pos)
        payload = data[pos + CHUNK.size: pos + CHUNK.size + size]
        if magic != CHUNK_MAGIC or len(payload) < size or zlib.crc32(payload) != crc:
            truncated = len(data) - pos
            break
        off = 0
        for k, w in fields:
            nbytes = n * w * 8
            parts[k].append(np.frombuffer(payload, "<f8", n * w, off).reshape(n, w))
            off += nbytes
        pos += CHUNK.size + size
        chunks += 1
    columns = {k: (np.concatenate(v) if v else np.zeros((0, w))) for (k, w), v in zip(fields, parts.values(),
                                                                                       strict=True)}
    events = []
    if (directory / EVENTS_FILE).exists():
        for line in (directory / EVENTS_FILE).read_text().splitlines():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a crash: the rest is intact
                truncated += len(line)
    summary = None
    if (directory / SUMMARY_FILE).exists():
        summary = json.loads((directory / SUMMARY_FILE).read_text())
    return Recording(columns, header.get("meta", {}), events, summary, chunks, truncated)


def export_csv(rec: Recording | str | Path, path: str | Path) -> Path:
    """Write the measured-data CSV (the diagnosis's input contract) from a recording.

    Columns: time_s, ground_accel_mps2, accel_<i>_mps2 (what the runtime received), disp_<i>_m
    (plant truth, when simulated), damper_<X>_force_N (truth), damper_<X>_cmd_V (written command).
    Ticks without data (a silent sensor) are written as NaN rather than invented values.
    """
    if not isinstance(rec, Recording):
        rec = read_recording(rec)
    meta = rec.meta
    names = list(meta.get("damper_names") or [chr(ord("A") + j) for j in range(rec["cmd_V"].shape[1])])
    n_floors = rec["accel_mps2"].shape[1]
    cols: dict[str, np.ndarray] = {"time_s": rec["time_s"][:, 0],
                                   "ground_accel_mps2": rec["truth_ground_accel_mps2"][:, 0]}
    for i in range(n_floors):
        cols[f"accel_{i + 1}_mps2"] = rec["accel_mps2"][:, i]
    if np.isfinite(rec["truth_disp_m"]).any():
        for i in range(n_floors):
            cols[f"disp_{i + 1}_m"] = rec["truth_disp_m"][:, i]
    has_force = np.isfinite(rec["truth_force_N"]).any()
    for j, name in enumerate(names):
        if has_force:
            cols[f"damper_{name}_force_N"] = rec["truth_force_N"][:, j]
        cols[f"damper_{name}_cmd_V"] = rec["cmd_V"][:, j]
    cols, filled = _uniform(cols, rec["tick"][:, 0], float(meta.get("rate_hz") or 1000.0))
    comments = [f"quakeloop HIL recording, {rec.n_ticks} ticks",
                f"controller: {meta.get('controller', '')}", f"record: {meta.get('record', '')}",
                f"rate_hz: {meta.get('rate_hz', '')}; commands act from the tick after the one they were computed on"]
    if filled:
        comments.append(f"{filled} of {len(cols['time_s'])} rows linearly interpolated over ticks the loop skipped "
                        "(overruns)")
    return _write_measured_csv(Path(path), cols, comments)


def _uniform(cols: dict[str, np.ndarray], ticks: np.ndarray, rate_hz: float) -> tuple[dict[str, np.ndarray], int]:
    """The contract wants a uniform step: keep the span where the required channels are valid, and fill
    the slots a real-time run skipped (overruns) by linear interpolation, counting them."""
    required = ["ground_accel_mps2", *[k for k in cols if k.startswith("accel_")]]
    valid = np.all([np.isfinite(cols[k]) for k in required], axis=0)
    if not valid.any():
        return cols, 0
    first, last = np.flatnonzero(valid)[[0, -1]]
    keep = slice(first, last + 1)
    t_rec = ticks[keep]
    grid = np.arange(int(t_rec[0]), int(t_rec[-1]) + 1)
    if len(grid) == len(t_rec):
        return {k: v[keep] for k, v in cols.items()}, 0
    out = {"time_s": grid / rate_hz}
    for k, v in cols.items():
        if k == "time_s":
            continue
        x = v[keep]
        good = np.isfinite(x)
        out[k] = np.interp(grid, t_rec[good], x[good]) if good.any() else np.full(len(grid), np.nan)
    return out, len(grid) - len(t_rec)


def _write_measured_csv(path: Path, cols: dict[str, np.ndarray], comments: list[str]) -> Path:
    """The diagnosis's writer (analysis.measured_data): one contract, one implementation."""
    from analysis.measured_data import from_columns, write_measured_csv

    return write_measured_csv(path, from_columns(cols, comments=comments), comments=comments)


def main(argv: list[str] | None = None) -> int:
    """``python -m runtime.recording REC_DIR OUT.csv``: export a recording (also after a crash)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m runtime.recording", description=main.__doc__)
    p.add_argument("recording", help="a --record-dir of quakeloop run")
    p.add_argument("csv", help="measured-data CSV to write")
    args = p.parse_args(argv)
    rec = read_recording(args.recording)
    export_csv(rec, args.csv)
    state = "complete" if rec.complete else f"incomplete (no summary; {rec.truncated_bytes} bytes cut)"
    print(f"{args.csv}: {rec.n_ticks} ticks from {args.recording}, {state}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
