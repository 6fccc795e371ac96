"""Run every bench/bench_*.py in turn (its own process), then print all their summary lines.

A benchmark reports through lines starting with ``SUMMARY`` or with its own name and a colon
(``bench_x: ...``); one that prints neither is summarized by its last output line. Each runs with
this interpreter from the repository root, with its default options. Exit code 1 if any failed.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent


def run_one(path: Path) -> tuple[int, list[str], float]:
    """Stream one benchmark's output and return (exit code, summary lines, seconds)."""
    print(f"== {path.name}", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    lines: list[str] = []
    for line in proc.stdout or ():
        print(line, end="", flush=True)
        lines.append(line.rstrip("\n"))
    code = proc.wait()
    summary = [line for line in lines if line.startswith(("SUMMARY", f"{path.stem}:"))]
    if not summary:
        last = next((line for line in reversed(lines) if line.strip()), "(no output)")
        summary = [f"SUMMARY {path.stem}: {last}"]
    if code != 0:
        summary.append(f"SUMMARY {path.stem}: exited with code {code}")
    return code, summary, time.perf_counter() - t0


def main() -> int:
    benches = sorted(BENCH_DIR.glob("bench_*.py"))
    if not benches:
        print("no bench/bench_*.py found")
        return 1
    results = [run_one(path) for path in benches]
    print("\n== summary")
    for path, (_, summary, seconds) in zip(benches, results, strict=True):
        for line in summary:
            print(line)
        print(f"  ({path.name} took {seconds:.0f} s)")
    return 1 if any(code != 0 for code, _, _ in results) else 0


if __name__ == "__main__":
    sys.exit(main())
