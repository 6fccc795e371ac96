"""``quakeloop plant``: the software plant alone on a CAN bus, looking like the rig.

    quakeloop plant --rig configs/rig.toml --bus vcan0 --lockstep --record el_centro --pga-gal 100

Real time by default (absolute 1 kHz deadlines); ``--lockstep`` waits for the runtime's first
heartbeat and then for every command, so the run is deterministic (see sim_plant/can_node.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import logging
import sys
from typing import TYPE_CHECKING

import can

from core.cli_common import Parser, add_output_options, seed_int
from core.errors import UsageError
from drivers.bus import open_bus
from drivers.rig_config import DEFAULT_RIG, RigConfig, load_rig
from sim_plant.record_args import add_record_arguments

if TYPE_CHECKING:
    from sim_plant.can_node import PlantRunResult
    from sim_plant.effects import EffectSet


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="quakeloop plant", description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", default=str(DEFAULT_RIG), help="rig config (default configs/rig.toml)")
    p.add_argument("--bus", default=None, help="CAN interface (vcan0, can0) or virtual[:NAME]; default: the rig's")
    p.add_argument("--lockstep", action="store_true", help="wait for the runtime's command every tick")
    p.add_argument("--wait-start", action="store_true", help="real time: start on the runtime's first heartbeat")
    add_record_arguments(p, default="el_centro")
    p.add_argument("--seed", type=seed_int, default=2006, help="seed of the artificial earthquake")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="play only the first S seconds")
    p.add_argument("--effect", action="append", default=[], metavar="SPEC",
                   help="hidden effect kind:key=value,... (sim_plant.effects); repeatable")
    p.add_argument("--lockstep-timeout-s", type=float, default=2.0, help="wait per command in lockstep (s)")
    p.add_argument("--start-timeout-s", type=float, default=60.0, help="wait for the first heartbeat (s)")
    p.add_argument("--quiet", action="store_true", help="only errors")
    add_output_options(p, json_help="print the plant's run result as one JSON object")
    return p


def _effects(specs: list[str]) -> EffectSet | None:
    if not specs:
        return None
    if importlib.util.find_spec("sim_plant.effects") is None:
        raise UsageError("--effect needs sim_plant.effects (parse_effects), which is not installed in this checkout")
    from sim_plant.effects import parse_effects

    return parse_effects(list(specs))


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    level = logging.ERROR if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(name)s: %(message)s")
    if args.duration is not None and args.duration <= 0:
        raise UsageError(f"--duration {args.duration}: must be > 0 s")
    rig = load_rig(args.rig)
    effects = _effects(args.effect)
    bus = open_bus(args.bus or rig.can_channel, rig)  # before the heavy imports: a missing interface fails fast
    try:
        result = _run(args, rig, effects, bus)
    finally:
        bus.shutdown()
    if args.json:
        print(json.dumps(dataclasses.asdict(result), default=str), flush=True)
    else:
        print(result.summary(), flush=True)
    return 0 if result.state in ("done", "stopped") else 1


def _run(args: argparse.Namespace, rig: RigConfig, effects: EffectSet | None, bus: can.BusABC) -> PlantRunResult:
    # numba kernels are imported only once the arguments and the bus are known to be good
    from runtime.gc_pauses import frozen_heap
    from sim_plant.can_node import PlantNode
    from sim_plant.plant import load_system
    from sim_plant.record_args import motion_from_args

    system = load_system(rig.system_path)
    motion = motion_from_args(args, system.dt_s, seed=args.seed)
    node = PlantNode(rig, bus, system, motion, lockstep=args.lockstep, effects=effects,
                     lockstep_timeout_s=args.lockstep_timeout_s, start_timeout_s=args.start_timeout_s,
                     wait_start=args.lockstep or args.wait_start, duration_s=args.duration)
    if not args.quiet:
        mode = "lockstep" if args.lockstep else "real time"
        print(f"plant: {system.name} on {args.bus or rig.can_channel}, {motion.name} {args.pga_gal:g} gal, "
              f"{node.n_samples} samples, {mode}", file=sys.stderr, flush=True)
    with frozen_heap():  # as the runtime does: collections during the run scan only what the run allocates
        return node.run()
