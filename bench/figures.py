"""How a benchmark reports one figure so that ``bench/run_all.py`` can put it in docs/BENCHMARKS.md.

A figure is always measured beside its peer in the same run (the machine is shared and its speed drifts
from run to run, so only a same-run ratio means anything). ``figure(...)`` prints one line
``FIGURE {json}`` with the figure, its peer and their ratio; a benchmark prints its human-readable
lines as before.
"""

from __future__ import annotations

import json


def figure(name: str, value: float, unit: str, peer: str, peer_value: float, *, better: str = "lower",
           target: str = "", note: str = "") -> dict:
    """Print and return one figure; ratio > 1 means ours is better than the peer (either direction)."""
    if better not in ("lower", "higher"):
        raise ValueError(f"better={better!r}: 'lower' or 'higher'")
    if value > 0 and peer_value > 0:
        ratio = peer_value / value if better == "lower" else value / peer_value
    else:
        ratio = None
    row = {"name": name, "value": value, "unit": unit, "peer": peer, "peer_value": peer_value,
           "better": better, "ratio": ratio, "target": target, "note": note}
    print("FIGURE " + json.dumps(row), flush=True)
    return row
