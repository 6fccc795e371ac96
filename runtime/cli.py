"""The ``quakeloop`` command: a thin dispatcher.

Each subcommand lives in the module of the part it belongs to and parses its own arguments, so
``quakeloop fis eval`` never imports Rerun or Zenoh, and parts can grow their commands
independently. A module named here exposes ``main(argv: list[str]) -> int``.
"""

from __future__ import annotations

import importlib
import sys

from core.errors import QuakeloopError

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "model": ("analysis.cli_model", "print the structure model (modes, damping, masses, stiffness)"),
    "sim": ("analysis.cli_sim", "simulate a controller on a record offline; J1-J4 table, plots"),
    "evaluate": ("analysis.cli_evaluate", "Table 8/10: a controller vs both passive cases, 4 records x 2 PGAs"),
    "sweep": ("analysis.cli_sweep", "passive-voltage sweep 0-1.2 V: best voltage for drift and accel"),
    "fis": ("fis.cli", "evaluate or convert a FIS file (.json / MATLAB .fis)"),
    "characterize": ("analysis.cli_characterize", "damper tests RD1/RD2 -> ANFIS damper model, Table 7"),
    "run": ("runtime.cli_run", "HIL run: fixed-rate loop over CAN against the rig or the software plant"),
    "plant": ("sim_plant.cli_plant", "run the software plant alone on a CAN bus"),
    "diagnose": ("analysis.cli_diagnose", "diagnose measured data: what the simulation gets wrong and why"),
    "deploy": ("runtime.cli_deploy", "validate a controller and deploy it to a running rig over Zenoh"),
    "rollback": ("runtime.cli_deploy", "restore the rig's previous controller"),
    "status": ("runtime.cli_deploy", "show a running rig's controller, faults and timing"),
    "tune": ("analysis.cli_tune", "design a FIS controller with NSGA-II CE on J1-J4; write it as FIS JSON"),
    "identify": ("analysis.cli_identify", "GA system identification of k1..k3 and zeta from measured data"),
}


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: quakeloop COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "`quakeloop COMMAND --help` shows a command's options."]
    return "\n".join(lines)


def dispatch(argv: list[str]) -> int:
    """Run one subcommand; QuakeloopError becomes a one-line message and exit code 2."""
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"quakeloop: error: unknown command {name!r}; choose one of: {', '.join(COMMANDS)}",
              file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    try:
        if name in ("rollback", "status", "deploy"):
            return int(module.main([name, *rest]))
        return int(module.main(rest))
    except QuakeloopError as exc:
        print(f"quakeloop {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"quakeloop {name}: interrupted", file=sys.stderr)
        return 130


def main() -> None:
    sys.exit(dispatch(sys.argv[1:]))


def deploy_to_rig() -> None:
    """The ``deploy-to-rig`` console script: ``quakeloop deploy`` under its lab name."""
    sys.exit(dispatch(["deploy", *sys.argv[1:]]))
