"""The durable recording of a run: every tick record, append-only, readable after a crash.

A recording is a directory of standard files::

    ticks.arrow    Arrow IPC stream: one record batch per flush; schema metadata carries the run facts
    events.jsonl   one JSON object per event (safe-state entries, swaps, bus faults, errors)
    summary.json   written at the end of a clean run (counters, timing, J1-J4); absent after a crash

Why an Arrow *stream* (not the Arrow file format): a stream needs no footer, so every batch that reached
the disk is readable whatever happened after it. The telemetry sink writes a batch every
``recording_flush_s`` and flushes and fsyncs it, so a ``kill -9`` loses at most the records of the last flush
interval; the reader keeps every complete batch and counts the bytes of a cut one
(``Recording.truncated_bytes``). Each batch carries the CRC-32 of its values in its custom metadata, because
Arrow itself has no checksum and a torn write must not be read as data.

A field of width w > 1 (``accel_mps2`` with one value per floor) is stored as w float64 columns
``accel_mps2_1`` .. ``accel_mps2_w`` (any Arrow reader sees plain columns: ``pyarrow.ipc.open_stream``,
``polars.read_ipc_stream``); ``tick`` is int64. Every run has a ``run_id`` in the schema metadata and in
``summary.json``: a summary counts only for the recording with the same id.

Exports (``export``): a measured-data CSV that ``pandas.read_csv(path)`` reads as is (its metadata in a
``.meta.json`` sidecar), Parquet, and MATLAB ``.mat``. Ticks the run did not record (skipped slots, dropped
telemetry) are rows of NaN with ``gap`` = 1, never interpolated. Recordings of the older ``ticks.qlr`` format
are still read.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import time
import uuid
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import DataError, UsageError

log = logging.getLogger("quakeloop.runtime")

TICKS_FILE = "ticks.arrow"
LEGACY_TICKS_FILE = "ticks.qlr"
EVENTS_FILE = "events.jsonl"
SUMMARY_FILE = "summary.json"
LATEST_LINK = "latest"
#: the exports' marker of rows the run did not record (1.0), NaN in every other column but time_s
GAP_COLUMN = "gap"
EXPORT_FORMATS = (".csv", ".parquet", ".mat")
_META_KEY, _FIELDS_KEY, _CRC_KEY = b"quakeloop.meta", b"quakeloop.fields", b"crc32"


# -- run directories -----------------------------------------------------------------------------------
def new_run_id() -> str:
    """UTC time to the second and a random suffix: sortable, and unique across runs started together."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + uuid.uuid4().hex[:6]


def new_run_dir(runs_root: str | Path, run_id: str) -> Path:
    """A fresh ``runs_root/<run_id>/`` and ``runs_root/latest`` pointing at it (a symlink, swapped atomically)."""
    root = Path(runs_root)
    if root.exists() and not root.is_dir():
        raise UsageError(f"{root}: not a directory; runs are recorded in a directory of run directories")
    directory = root / run_id
    directory.mkdir(parents=True, exist_ok=False)
    latest = root / LATEST_LINK
    if latest.exists() and not latest.is_symlink():
        log.warning("%s is a directory (an older layout): left as it is, not linked to %s", latest, directory)
        return directory
    tmp = root / f".{LATEST_LINK}-{run_id}"
    os.symlink(run_id, tmp)
    os.replace(tmp, latest)
    return directory


def holds_recording(directory: Path) -> bool:
    return any((directory / name).exists() for name in (TICKS_FILE, LEGACY_TICKS_FILE, SUMMARY_FILE))


# -- writing ---------------------------------------------------------------------------------------------
def _column_names(schema: dict[str, int]) -> list[str]:
    return [name if w == 1 else f"{name}_{i + 1}" for name, w in schema.items() for i in range(w)]


class RecordingWriter:
    """Appends batches of tick records as Arrow record batches; used by the telemetry sink only.

    Refuses a directory that already holds a recording: a recording is never overwritten.
    """

    def __init__(self, directory: str | Path, schema: dict[str, int], meta: dict, fsync: bool = True) -> None:
        import pyarrow as pa
        import pyarrow.ipc as ipc

        self.dir = Path(directory)
        if self.dir.exists() and not self.dir.is_dir():
            raise UsageError(f"--record-dir {self.dir}: not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        if holds_recording(self.dir):
            raise UsageError(f"--record-dir {self.dir} already holds a recording; recordings are never overwritten: "
                             "choose a new directory, or omit --record-dir (each run then gets runs/<run id>/)")
        self.schema = dict(schema)
        self.meta = {**meta, "run_id": meta.get("run_id") or new_run_id()}
        self.run_id = str(self.meta["run_id"])
        self.fsync = fsync
        self._pa = pa
        fields = [pa.field(n, pa.int64() if n == "tick" else pa.float64()) for n in _column_names(self.schema)]
        self._arrow_schema = pa.schema(fields, metadata={
            _META_KEY: json.dumps(self.meta, default=str),
            _FIELDS_KEY: json.dumps([[k, w] for k, w in self.schema.items()])})
        self._f = open(self.dir / TICKS_FILE, "xb")  # noqa: SIM115 - kept open for the whole run; x: never overwrite
        self._events = open(self.dir / EVENTS_FILE, "x")  # noqa: SIM115
        self._stream = ipc.new_stream(self._f, self._arrow_schema)
        self._pending: list[dict[str, np.ndarray]] = []
        self.rows_written = 0
        self.chunks_written = 0
        self._write({k: np.zeros((0, w)) for k, w in self.schema.items()})  # the schema reaches the disk now
        self._flush_os()

    def append(self, batch: dict[str, np.ndarray]) -> None:
        """Buffer a drained batch (written at the next flush)."""
        self._pending.append(batch)

    def append_events(self, events: list[tuple[int, str, str]]) -> None:
        for tick, kind, detail in events:
            self._events.write(json.dumps({"tick": int(tick), "kind": kind, "detail": detail}) + "\n")

    def flush(self) -> None:
        """Write the buffered batches as one record batch and push it to the OS (and the disk with fsync)."""
        if self._pending:
            batches, self._pending = self._pending, []
            merged = {k: np.concatenate([b[k] for b in batches]) for k in self.schema}
            self._write(merged)
            self.rows_written += len(merged["tick"])
            self.chunks_written += 1
        self._flush_os()

    def _write(self, merged: dict[str, np.ndarray]) -> None:
        pa = self._pa
        arrays = []
        for k, w in self.schema.items():
            block = np.asarray(merged[k], dtype=np.float64).reshape(-1, w)
            for i in range(w):
                col = np.ascontiguousarray(block[:, i])
                arrays.append(col.astype(np.int64) if k == "tick" else col)
        rb = pa.record_batch([pa.array(a) for a in arrays], schema=self._arrow_schema)
        self._stream.write_batch(rb, custom_metadata={_CRC_KEY: str(_crc(arrays))})

    def _flush_os(self) -> None:
        for f in (self._f, self._events):
            f.flush()
            if self.fsync:
                os.fsync(f.fileno())

    def close(self, summary: dict | None = None) -> None:
        self.flush()
        self._stream.close()  # the end-of-stream marker
        self._flush_os()
        self._f.close()
        self._events.close()
        if summary is not None:
            write_summary(self.dir, {**summary, "run_id": summary.get("run_id", self.run_id)})


def _crc(arrays: list[np.ndarray]) -> int:
    crc = 0
    for a in arrays:
        crc = zlib.crc32(np.ascontiguousarray(a).tobytes(), crc)
    return crc


def write_summary(directory: str | Path, summary: dict) -> None:
    """summary.json of a recording, atomically (its presence, with the recording's run id, marks a clean end)."""
    d = Path(directory)
    old = d / SUMMARY_FILE
    if old.exists():
        raise UsageError(f"{old} exists; a run's summary is never overwritten (run {summary.get('run_id')})")
    tmp = d / (SUMMARY_FILE + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    tmp.replace(old)


# -- reading ---------------------------------------------------------------------------------------------
@dataclass
class Recording:
    """A recording read back: one (N, width) array per field, plus run facts and events."""

    columns: dict[str, np.ndarray]
    meta: dict
    events: list[dict] = field(default_factory=list)
    summary: dict | None = None
    chunks: int = 0
    truncated_bytes: int = 0
    directory: Path | None = None

    @property
    def n_ticks(self) -> int:
        return int(self.columns["tick"].shape[0]) if "tick" in self.columns else 0

    @property
    def run_id(self) -> str:
        return str(self.meta.get("run_id", ""))

    @property
    def complete(self) -> bool:
        """True for a run that ended cleanly: its own summary (same run id) written, nothing truncated."""
        if self.summary is None or self.truncated_bytes:
            return False
        return self.summary.get("run_id") == self.meta.get("run_id")

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]


def read_recording(path: str | Path) -> Recording:
    """Read a recording directory (or its ticks file), keeping every intact batch."""
    p = Path(path)
    directory = p.parent if p.is_file() else p
    if (directory / TICKS_FILE).exists():
        columns, meta, chunks, truncated = _read_arrow(directory / TICKS_FILE)
    elif (directory / LEGACY_TICKS_FILE).exists():
        columns, meta, chunks, truncated = _read_qlr(directory / LEGACY_TICKS_FILE)
    else:
        raise DataError(f"{directory}: no {TICKS_FILE} (nor an older {LEGACY_TICKS_FILE}); is this a run's "
                        "recording directory (runs/<run id>/ or the --record-dir of the run)?")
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
    return Recording(columns, meta, events, summary, chunks, truncated, directory)


def _read_arrow(path: Path) -> tuple[dict[str, np.ndarray], dict, int, int]:
    import pyarrow as pa
    import pyarrow.ipc as ipc

    data = path.read_bytes()
    src = pa.BufferReader(pa.py_buffer(data))
    try:
        reader = ipc.open_stream(src)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"{path}: not a readable Arrow stream ({exc}); the run died before its first write?") from None
    md = reader.schema.metadata or {}
    if _FIELDS_KEY not in md:
        raise DataError(f"{path}: an Arrow stream without quakeloop's field list; not a quakeloop recording")
    fields = [(str(k), int(w)) for k, w in json.loads(md[_FIELDS_KEY])]
    meta = json.loads(md.get(_META_KEY, b"{}"))
    parts: list[list[np.ndarray]] = []
    pos, chunks = src.tell(), 0
    while True:
        try:
            rb, custom = reader.read_next_batch_with_custom_metadata()
        except StopIteration:
            break
        except (pa.ArrowInvalid, OSError):  # a batch cut by a crash
            break
        arrays = [col.to_numpy(zero_copy_only=False) for col in rb.columns]
        if custom is None or int(custom.get(_CRC_KEY, b"-1")) != _crc(arrays):
            break  # a torn or corrupt batch: everything before it is intact
        pos = src.tell()
        if rb.num_rows:
            parts.append(arrays)
            chunks += 1
    columns, i = {}, 0
    for name, w in fields:
        if parts:
            columns[name] = np.column_stack([np.concatenate([p[j] for p in parts]).astype(np.float64)
                                             for j in range(i, i + w)])
        else:
            columns[name] = np.zeros((0, w))
        i += w
    return columns, meta, chunks, _unread_bytes(data, pos)


def _unread_bytes(data: bytes, pos: int) -> int:
    """Bytes after the last intact batch, not counting a clean end-of-stream marker."""
    rest = data[pos:]
    return 0 if rest in (b"", b"\xff\xff\xff\xff\x00\x00\x00\x00", b"\x00\x00\x00\x00") else len(rest)


_QLR_MAGIC = b"QLREC1\n"
_QLR_CHUNK = struct.Struct("<4sIII")


def _read_qlr(path: Path) -> tuple[dict[str, np.ndarray], dict, int, int]:
    """The older format: magic line, JSON header line, then ``QLCK | n | size | crc32 | float64 payload``."""
    data = path.read_bytes()
    if not data.startswith(_QLR_MAGIC) or b"\n" not in data[len(_QLR_MAGIC):]:
        raise DataError(f"{path}: no quakeloop recording header")
    nl = data.index(b"\n", len(_QLR_MAGIC))
    header = json.loads(data[len(_QLR_MAGIC):nl])
    fields = [(str(k), int(w)) for k, w in header["fields"]]
    parts: dict[str, list[np.ndarray]] = {k: [] for k, _ in fields}
    pos, chunks, truncated = nl + 1, 0, 0
    while pos < len(data):
        if len(data) - pos < _QLR_CHUNK.size:
            truncated = len(data) - pos
            break
        magic, n, size, crc = _QLR_CHUNK.unpack_from(data, pos)
        payload = data[pos + _QLR_CHUNK.size: pos + _QLR_CHUNK.size + size]
        if magic != b"QLCK" or len(payload) < size or zlib.crc32(payload) != crc:
            truncated = len(data) - pos
            break
        off = 0
        for k, w in fields:
            parts[k].append(np.frombuffer(payload, "<f8", n * w, off).reshape(n, w))
            off += n * w * 8
        pos += _QLR_CHUNK.size + size
        chunks += 1
    columns = {k: (np.concatenate(parts[k]) if parts[k] else np.zeros((0, w))) for k, w in fields}
    return columns, header.get("meta", {}), chunks, truncated


# -- exports -----------------------------------------------------------------------------------------------
@dataclass
class ExportTable:
    """The measured-data columns on the run's uniform tick grid, gaps as NaN rows marked ``gap`` = 1."""

    columns: dict[str, np.ndarray]
    meta: dict

    @property
    def gap_rows(self) -> int:
        return int(self.columns[GAP_COLUMN].sum())


def export_table(rec: Recording) -> ExportTable:
    """The contract's columns (``time_s``, ``ground_accel_mps2``, ``accel_<i>_mps2``, ``disp_<i>_m`` (plant
    truth, when simulated), ``damper_<X>_force_N`` (the load cells'; the plant's truth when the run had none),
    ``damper_<X>_cmd_V`` (written command)) plus ``gap``, from the first to the last tick where the required
    channels are valid."""
    meta = rec.meta
    names = list(meta.get("damper_names") or [chr(ord("A") + j) for j in range(rec["cmd_V"].shape[1])])
    n_floors = rec["accel_mps2"].shape[1]
    cols: dict[str, np.ndarray] = {"ground_accel_mps2": rec["truth_ground_accel_mps2"][:, 0]}
    for i in range(n_floors):
        cols[f"accel_{i + 1}_mps2"] = rec["accel_mps2"][:, i]
    if np.isfinite(rec["truth_disp_m"]).any():
        for i in range(n_floors):
            cols[f"disp_{i + 1}_m"] = rec["truth_disp_m"][:, i]
    force = _force_column(rec)
    for j, name in enumerate(names):
        if force is not None:
            cols[f"damper_{name}_force_N"] = force[:, j]
        cols[f"damper_{name}_cmd_V"] = rec["cmd_V"][:, j]
    rate_hz = float(meta.get("rate_hz") or 1000.0)
    ticks = rec["tick"][:, 0].astype(np.int64)
    required = [cols[k] for k in cols if k == "ground_accel_mps2" or k.startswith("accel_")]
    valid = np.all([np.isfinite(c) for c in required], axis=0) if len(ticks) else np.zeros(0, bool)
    if not valid.any():
        raise DataError(f"{rec.directory}: no tick with every required channel (ground and floor accelerations) "
                        "recorded; nothing to export")
    first, last = np.flatnonzero(valid)[[0, -1]]
    ticks = ticks[first:last + 1]
    grid = np.arange(int(ticks[0]), int(ticks[-1]) + 1)
    slot = ticks - grid[0]
    out: dict[str, np.ndarray] = {"time_s": grid / rate_hz}
    for k, v in cols.items():
        filled = np.full(len(grid), np.nan)
        filled[slot] = v[first:last + 1]
        out[k] = filled
    gap = np.ones(len(grid), dtype=np.int8)
    gap[slot] = 0
    out[GAP_COLUMN] = gap
    return ExportTable(out, _export_meta(rec, out, rate_hz))


def _force_column(rec: Recording) -> np.ndarray | None:
    """The damper forces to export: the load cells' (measured, as on a rig) when the run had them, else the
    simulated plant's truth, else None."""
    for key in ("force_N", "truth_force_N"):
        if key in rec.columns and np.isfinite(rec[key]).any():
            return rec[key]
    return None


def _export_meta(rec: Recording, cols: dict[str, np.ndarray], rate_hz: float) -> dict:
    gap = cols[GAP_COLUMN]
    edges = np.diff(np.concatenate([[0], gap.astype(np.int64), [0]]))
    spans = list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))
    return {"source": "quakeloop HIL recording", "run_id": rec.run_id, "complete": rec.complete,
            "recording": str(rec.directory or ""), "rate_hz": rate_hz, "rows": len(gap),
            "gap_rows": int(gap.sum()), "gap_spans_s": [[float(cols["time_s"][a]), float(cols["time_s"][b - 1])]
                                                        for a, b in spans[:1000]],
            "controller": rec.meta.get("controller", ""), "record": rec.meta.get("record", ""),
            "run": rec.meta,
            "notes": ["gap = 1: the run recorded no tick there (a skipped slot or dropped telemetry); every channel "
                      "but time_s is NaN on that row, nothing is interpolated",
                      "damper_X_cmd_V is the command written at that tick; it acts from the next tick on"]}


def export(rec: Recording | str | Path, path: str | Path) -> Path:
    """Export a recording by the file's suffix: .csv (+ .meta.json sidecar), .parquet, .mat."""
    if not isinstance(rec, Recording):
        rec = read_recording(rec)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in EXPORT_FORMATS:
        raise UsageError(f"{path}: export to {', '.join(EXPORT_FORMATS)} (by the file's suffix)")
    if path.is_dir():
        raise UsageError(f"{path} is a directory; give a file name ending in {suffix}")
    table = export_table(rec)
    path.parent.mkdir(parents=True, exist_ok=True)
    {".csv": _write_csv, ".parquet": _write_parquet, ".mat": _write_mat}[suffix](path, table)
    return path


def export_csv(rec: Recording | str | Path, path: str | Path) -> Path:
    """The measured-data CSV (plain: header row, then rows; ``pandas.read_csv(path)`` reads it as is)."""
    if Path(path).suffix.lower() != ".csv":
        raise UsageError(f"{path}: a CSV export needs a file name ending in .csv")
    return export(rec, path)


def csv_sidecar(path: str | Path) -> Path:
    """Where a CSV export's metadata lives: run.csv -> run.meta.json."""
    return Path(path).with_suffix(".meta.json")


def _write_csv(path: Path, table: ExportTable) -> None:
    names = list(table.columns)
    data = np.column_stack([table.columns[n] for n in names])
    with open(path, "w", newline="") as f:
        f.write(",".join(names) + "\n")
        np.savetxt(f, data, fmt="%.9g", delimiter=",")
    csv_sidecar(path).write_text(json.dumps({**table.meta, "data": path.name}, indent=2, default=str))


def _write_parquet(path: Path, table: ExportTable) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pa.table(table.columns, metadata={b"quakeloop": json.dumps(table.meta, default=str)})
    pq.write_table(t, path)


def _write_mat(path: Path, table: ExportTable) -> None:
    """One variable per column (MATLAB names), plus ``meta_json`` (the sidecar's text) and ``gap_rows``."""
    from scipy.io import savemat

    variables: dict[str, np.ndarray | str] = {k: v.reshape(-1, 1) for k, v in table.columns.items()}
    variables["meta_json"] = json.dumps(table.meta, default=str)
    savemat(path, variables, do_compression=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m runtime.recording REC_DIR OUT.{csv,parquet,mat}``: export a recording (also after a crash)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m runtime.recording", description=main.__doc__)
    p.add_argument("recording", help="a run's recording directory (runs/<run id>/, runs/latest or --record-dir)")
    p.add_argument("out", nargs="+", help="files to write: .csv (with a .meta.json sidecar), .parquet, .mat")
    args = p.parse_args(argv)
    rec = read_recording(args.recording)
    state = "complete" if rec.complete else f"incomplete (no summary of this run; {rec.truncated_bytes} bytes cut)"
    for out in args.out:
        export(rec, out)
        print(f"{out}: {rec.n_ticks} ticks of run {rec.run_id or '?'} from {args.recording}, {state}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
