"""The ``--record`` arguments every command shares: a built-in name or a record file, its unit, step and PGA.

``add_record_arguments(parser)`` adds ``--record NAME|FILE``, ``--pga-gal``, ``--record-units`` and
``--record-dt-s``; ``record_spec(args)`` reads them back as a ``RecordSpec``; ``spec.load(dt_s)`` gives the
``GroundMotion`` (warnings about an assumed unit on stderr) and ``spec.argv()`` the same arguments again
for a child process (the plant of ``quakeloop run``), so both sides play the same samples.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sim_plant.ground_motion import RECORD_NAMES, GroundMotion, is_record_name, load_record
from sim_plant.record_files import UNITS

#: the PGA a built-in record is scaled to when --pga-gal is not given (the thesis's lower level)
DEFAULT_PGA_GAL = 100.0


@dataclass(frozen=True)
class RecordSpec:
    """What the user asked to play: ``name`` is a built-in record or a file path."""

    name: str
    pga_gal: float | None = None
    units: str | None = None
    record_dt_s: float | None = None
    seed: int = 2006

    @property
    def is_file(self) -> bool:
        return not is_record_name(self.name)

    def load(self, dt_s: float | None, warn: Callable[[str], None] | None = None) -> GroundMotion:
        """The motion on the step dt_s; its warnings go to warn (default: stderr)."""
        motion = load_record(self.name, dt_s, self.pga_gal, seed=self.seed, units=self.units,
                             record_dt_s=self.record_dt_s)
        for line in motion.warnings:
            (warn or _stderr)(f"warning: {line}")
        return motion

    def argv(self) -> list[str]:
        """The same record as command-line arguments (file paths made absolute for another working dir)."""
        name = str(Path(self.name).resolve()) if self.is_file else self.name
        out = ["--record", name]
        if self.pga_gal is not None:
            out += ["--pga-gal", repr(float(self.pga_gal))]
        if self.units is not None:
            out += ["--record-units", self.units]
        if self.record_dt_s is not None:
            out += ["--record-dt-s", repr(float(self.record_dt_s))]
        return out

    def describe(self) -> str:
        """``el_centro at 100 gal`` / ``my.AT2 as recorded``: for titles and summaries."""
        label = Path(self.name).name if self.is_file else self.name
        return f"{label} at {self.pga_gal:g} gal" if self.pga_gal is not None else f"{label} as recorded"


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def add_record_arguments(parser: argparse.ArgumentParser, default: str = "artificial",
                         what: str = "ground motion") -> None:
    """--record, --pga-gal, --record-units, --record-dt-s, with one meaning in every command."""
    parser.add_argument("--record", default=default, metavar="NAME|FILE",
                        help=f"{what}: {', '.join(RECORD_NAMES)}, or a record file (PEER .AT2, time/accel "
                             f"text or CSV, one column with --record-dt-s, a measured-data CSV); default {default}")
    parser.add_argument("--pga-gal", type=float, default=None,
                        help=f"scale the record to this peak ground acceleration (gal); default {DEFAULT_PGA_GAL:g} "
                             "for a built-in name, a file plays as recorded")
    parser.add_argument("--record-units", choices=UNITS, default=None,
                        help="unit of a record file's accelerations (default: what its header says, else g "
                             "with a warning)")
    parser.add_argument("--record-dt-s", type=float, default=None,
                        help="time step (s) of a one-column record file")


def record_spec(args: argparse.Namespace, seed: int = 2006) -> RecordSpec:
    """The RecordSpec of parsed arguments; a built-in name without --pga-gal gets DEFAULT_PGA_GAL."""
    pga = args.pga_gal
    if pga is None and is_record_name(args.record):
        pga = DEFAULT_PGA_GAL
    return RecordSpec(args.record, pga, args.record_units, args.record_dt_s, seed)


def motion_from_args(args: argparse.Namespace, dt_s: float | None, seed: int = 2006,
                     warn: Callable[[str], None] | None = None) -> GroundMotion:
    """The motion the arguments ask for, on the step dt_s.

    Sets ``args.pga_gal`` to the PGA actually played (a file without --pga-gal plays at its own peak),
    so a command's title and summary always print a number.
    """
    spec = record_spec(args, seed)
    motion = spec.load(dt_s, warn)
    args.pga_gal = motion.pga_gal if spec.pga_gal is None else spec.pga_gal
    return motion
