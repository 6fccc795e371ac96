"""The ``quakeloop`` command: a thin dispatcher.

Each subcommand lives in the module of the part it belongs to and parses its own arguments, so
``quakeloop fis eval`` never imports Rerun or Zenoh, and parts can grow their commands
independently. A module named here exposes ``main(argv: list[str]) -> int``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import logging
import sys

from core.cli_common import error_json, os_error_message
from core.errors import QuakeloopError

#: longest error line: a message that quotes a user's huge value is cut in the middle
MAX_ERROR_CHARS = 400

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
    lines = ["usage: quakeloop [--version] COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "`quakeloop COMMAND --help` shows a command's options. Every command takes --json (results,",
              "and errors as {\"error\", \"hint\"}, as JSON on stdout), --no-progress, --quiet and --verbose."]
    return "\n".join(lines)


def version() -> str:
    """The installed package's version (pyproject.toml), or the source tree's when not installed."""
    try:
        return importlib.metadata.version("quakeloop")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed; run `make install`)"


def one_line(message: str, limit: int = MAX_ERROR_CHARS) -> str:
    """A message as one line of bounded length: its start (what is wrong) and its end (the fix) kept."""
    text = " ".join(message.split())
    if len(text) <= limit:
        return text
    return f"{text[:limit * 2 // 3]} ... {text[-(limit // 3):]}"


def _fail(name: str, message: str, as_json: bool) -> int:
    """The one-line error on stderr and, with --json, the error object on stdout (where a script reads); exit 2."""
    message = one_line(message)
    if as_json:
        print(error_json(message, name), flush=True)
    print(f"{' '.join(('quakeloop', name)).strip()}: error: {message}", file=sys.stderr, flush=True)
    return 2


def dispatch(argv: list[str]) -> int:
    """Run one subcommand; bad input becomes a one-line message (or JSON with --json) and exit code 2."""
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        print(f"quakeloop {version()}")
        return 0
    name, rest = argv[0], argv[1:]
    as_json = "--json" in rest
    if name not in COMMANDS:
        return _fail("", f"unknown command {name!r}; choose one of: {', '.join(COMMANDS)}", as_json)
    if "--verbose" in rest or "-v" in rest:  # every command: the libraries' INFO logs on stderr
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    module = importlib.import_module(COMMANDS[name][0])
    try:
        if name in ("rollback", "status", "deploy"):
            return int(module.main([name, *rest]))
        return int(module.main(rest))
    except QuakeloopError as exc:
        return _fail(name, str(exc), as_json)
    except OSError as exc:  # a path the command was given (a directory, no permission) failed where it was used
        if exc.filename is None:
            raise
        return _fail(name, os_error_message(exc), as_json)
    except KeyboardInterrupt:
        print(f"quakeloop {name}: interrupted", file=sys.stderr)
        return 130


def main() -> None:
    sys.exit(dispatch(sys.argv[1:]))


def deploy_to_rig() -> None:
    """The ``deploy-to-rig`` console script: ``quakeloop deploy`` under its lab name."""
    sys.exit(dispatch(["deploy", *sys.argv[1:]]))
