"""Fail the install when pip resolved a package to another version than the one we pinned.

pip can silently pick an old rerun-sdk when something pins numpy<2; this catches that class of
surprise at install time instead of as an odd API error later.
"""

from __future__ import annotations

import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

PINNED = ["numpy", "scipy", "numba", "python-can", "cantools", "eclipse-zenoh", "rerun-sdk",
          "scikit-fuzzy", "matplotlib", "cryptography", "distributed", "pyarrow"]
#: the test-only extras (``make test``; ``--dev``)
PINNED_DEV = ["pytest", "pytest-timeout", "ruff", "mypy", "virtme-ng"]


def main() -> int:
    pinned = PINNED + (PINNED_DEV if "--dev" in sys.argv[1:] else [])
    lock = {}
    for line in (Path(__file__).resolve().parent.parent / "requirements.lock").read_text().splitlines():
        if "==" in line:
            name, ver = line.strip().split("==")
            lock[name.lower()] = ver
    bad = []
    for name in pinned:
        try:
            got = version(name)
        except PackageNotFoundError:
            bad.append(f"{name}: not installed")
            continue
        want = lock.get(name.lower())
        if want and got != want:
            bad.append(f"{name}: resolved {got}, pinned {want}")
    if bad:
        print("check_versions: " + "; ".join(bad), file=sys.stderr)
        return 1
    print("check_versions: " + ", ".join(f"{n} {version(n)}" for n in pinned))
    return 0


if __name__ == "__main__":
    sys.exit(main())
