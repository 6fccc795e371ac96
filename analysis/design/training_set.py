"""The design's training set: seeded artificial quakes at the thesis's two PGAs, never an evaluation record.

A controller picked on the four evaluation records would be judged on its own training data; the
artificial quake (Kanai-Tajimi shaped noise, ``sim_plant.ground_motion.artificial_earthquake``) with
other seeds gives as many independent excitations as wanted. Records are named ``artificial-SEED``.
"""

from __future__ import annotations

from sim_plant.ground_motion import GroundMotion, artificial_earthquake, load_record

TRAINING_SEEDS = (2006, 2007, 2008)
TRAINING_PGAS_GAL = (100.0, 200.0)
PREFIX = "artificial-"


def training_records(seeds: tuple[int, ...] = TRAINING_SEEDS) -> tuple[str, ...]:
    return tuple(f"{PREFIX}{s}" for s in seeds)


def load_training_motion(record: str, dt_s: float, pga_gal: float) -> GroundMotion:
    """``artificial-SEED`` -> that seed's quake; anything else -> load_record (the built-in names)."""
    if record.startswith(PREFIX) and record[len(PREFIX):].isdigit():
        seed = int(record[len(PREFIX):])
        m = artificial_earthquake(dt_s=dt_s, seed=seed).scaled_to(pga_gal)
        return GroundMotion(record, m.dt_s, m.accel_mps2, m.source)
    return load_record(record, dt_s, pga_gal)
