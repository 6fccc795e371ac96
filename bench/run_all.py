"""Run the benchmarks (each in its own process) and write docs/BENCHMARKS.md from what they measured.

    python bench/run_all.py                 # every bench/bench_*.py (what `make bench` runs; long)
    python bench/run_all.py bench_codec     # only the named ones; the others keep their last results

A benchmark reports each figure with its same-run peer through ``bench.figures.figure`` (a ``FIGURE
{json}`` line); lines starting with ``SUMMARY`` or with its own name and a colon (``bench_x: ...``) are
kept as its summary (one that prints neither is summarized by its last line). Results are kept per
benchmark in docs/benchmarks.json with the date and the machine they were measured on, so running one
benchmark updates its section and leaves the others as they were; a benchmark never run in this checkout
is listed as not yet measured. Exit code 1 if any benchmark failed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
DOC = ROOT / "docs" / "BENCHMARKS.md"
RESULTS = ROOT / "docs" / "benchmarks.json"
FIGURE_PREFIX = "FIGURE "


def machine() -> dict:
    """What the figures were measured on: CPU model, cores, load, kernel, Python."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu, "cores": os.cpu_count(), "usable_cores": usable, "kernel": platform.release(),
            "python": platform.python_version(), "load_1_5_15": [round(x, 2) for x in os.getloadavg()]}


def parse_output(stem: str, lines: list[str]) -> tuple[list[dict], list[str]]:
    """(figures, summary lines) of one benchmark's output."""
    figures = []
    for line in lines:
        if line.startswith(FIGURE_PREFIX):
            try:
                figures.append(json.loads(line[len(FIGURE_PREFIX):]))
            except json.JSONDecodeError:
                continue
    summary = [line for line in lines if line.startswith(("SUMMARY", f"{stem}:"))]
    if not summary:
        last = next((ln for ln in reversed(lines) if ln.strip() and not ln.startswith(FIGURE_PREFIX)), "(no output)")
        summary = [last]
    return figures, summary


def run_one(path: Path) -> dict:
    """Stream one benchmark's output; its result entry for docs/benchmarks.json."""
    print(f"== {path.name}", flush=True)
    load_before = [round(x, 2) for x in os.getloadavg()]
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    lines: list[str] = []
    for line in proc.stdout or ():
        print(line, end="", flush=True)
        lines.append(line.rstrip("\n"))
    code = proc.wait()
    figures, summary = parse_output(path.stem, lines)
    info = machine()
    info["load_before_1_5_15"] = load_before
    return {"date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": info,
            "seconds": round(time.perf_counter() - t0, 1), "exit_code": code, "figures": figures,
            "summary": summary}


def _num(x: object) -> str:
    if not isinstance(x, int | float):
        return "" if x is None else str(x)
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def render(results: dict[str, dict], benches: list[str]) -> str:
    """docs/BENCHMARKS.md: one section per benchmark, each figure beside its peer and their ratio."""
    out = ["# Benchmarks", "",
           "Written by `make bench` (`bench/run_all.py`; `python bench/run_all.py bench_NAME` reruns one). Every",
           "figure is measured beside its peer **in the same run**, and the ratio (> 1: ours is better) is the",
           "number to read: the absolute times move with the machine and its load, shown with each section.", ""]
    for stem in benches:
        out.append(f"## {stem}")
        out.append("")
        entry = results.get(stem)
        if entry is None:
            out += ["Not yet measured in this checkout (`python bench/run_all.py " + stem + "`).", ""]
            continue
        m = entry["machine"]
        out.append(f"Measured {entry['date_utc']} on {m['cpu']}, {m['usable_cores']} of {m['cores']} cores usable, "
                   f"load {' / '.join(map(str, m.get('load_before_1_5_15', m['load_1_5_15'])))} (1/5/15 min) "
                   f"before the run; Linux {m['kernel']}, Python {m['python']}; {entry['seconds']:.0f} s"
                   + ("" if entry["exit_code"] == 0 else f"; **exited with code {entry['exit_code']}**") + ".")
        out.append("")
        if entry["figures"]:
            out += ["| figure | ours | peer (same run) | peer's | ratio | target |", "|---|---|---|---|---|---|"]
            for f in entry["figures"]:
                ratio = f"{f['ratio']:.2f}x" if isinstance(f.get("ratio"), int | float) else ""
                out.append(f"| {f['name']} | {_num(f['value'])} {f['unit']} | {f['peer']} | "
                           f"{_num(f['peer_value'])} {f['unit']} | {ratio} | {f.get('target', '')} |")
            out.append("")
        out += ["Summary as printed:", ""] + [f"    {line}" for line in entry["summary"]] + [""]
    return "\n".join(out).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help="benchmarks to run (bench_codec, ...); default: all")
    ap.add_argument("--no-write", action="store_true", help="print only; leave docs/BENCHMARKS.md as it is")
    args = ap.parse_args(argv)
    benches = sorted(p.stem for p in BENCH_DIR.glob("bench_*.py"))
    chosen = [n.removesuffix(".py") for n in args.names] or benches
    unknown = sorted(set(chosen) - set(benches))
    if unknown:
        print(f"run_all: no bench/{unknown[0]}.py; choose from {', '.join(benches)}", file=sys.stderr)
        return 2
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    fresh = {stem: run_one(BENCH_DIR / f"{stem}.py") for stem in chosen}
    print("\n== summary")
    for stem, entry in fresh.items():
        for line in entry["summary"]:
            print(line)
        print(f"  ({stem} took {entry['seconds']:.0f} s, exit code {entry['exit_code']})")
    if not args.no_write:
        results.update(fresh)
        results = {k: v for k, v in results.items() if k in benches}
        RESULTS.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
        DOC.write_text(render(results, benches))
        print(f"wrote {DOC.relative_to(ROOT)} and {RESULTS.relative_to(ROOT)}", file=sys.stderr)
    return 1 if any(e["exit_code"] != 0 for e in fresh.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
