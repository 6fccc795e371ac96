"""``python -m drivers.cli_bus_load [RIG.toml ...]``: each rig config's worst-case CAN load, frame by frame.

A command-line module of its own, so the library (``drivers.bus_load``, which ``drivers.rig_config`` calls
on every load) never imports the rig loader back.
"""

from __future__ import annotations

import sys

from drivers.bus_load import rig_bus_load
from drivers.rig_config import load_rig


def main(argv: list[str]) -> int:
    for path in argv or ["configs/rig.toml"]:
        rig = load_rig(path)
        print(f"{path}: limit {rig.max_load_percent:g} %")
        print(rig_bus_load(rig, path).table())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
