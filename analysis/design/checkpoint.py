"""Checkpoint and resume of an NSGA-II CE run, so a day-long design survives a crash.

After every generation the parents (X, F), the generation counter, the objective history and the
random generator's state are written (to a temporary file, then renamed over the checkpoint: a crash
mid-write leaves the previous checkpoint intact). Resuming restores exactly that state; since every
evaluation is a deterministic function of the genes, the resumed run draws the same children,
gets the same objectives, and ends on the same final front as a run that was never interrupted.
The file is a NumPy ``.npz`` (arrays and a JSON string: no pickle, nothing executable on load).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from analysis.design.nsga2 import NSGA2CE, ranked
from core.errors import DataError

FORMAT = "quakeloop-nsga2ce-checkpoint-1"


def save(algo: NSGA2CE, path: Path, fingerprint: dict) -> None:
    """Write the state after the last tell() (atomic rename)."""
    if algo.pop is None:
        return
    meta = {"format": FORMAT, "generation": algo.generation, "rng": algo.rng.bit_generator.state,
            "fingerprint": fingerprint}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, X=algo.pop.X, F=algo.pop.F, history=np.stack(algo.history), meta=np.array(json.dumps(meta)))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_meta(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
    except FileNotFoundError:
        raise DataError(f"--resume {path}: no such checkpoint file") from None
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"--resume {path}: not a quakeloop design checkpoint ({exc})") from None
    if meta.get("format") != FORMAT:
        raise DataError(f"--resume {path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def restore(algo: NSGA2CE, path: Path, fingerprint: dict) -> None:
    """Put a fresh algo (same options) into the checkpointed state; refuses a checkpoint of another run."""
    meta = load_meta(path)
    if meta["fingerprint"] != fingerprint:
        diff = sorted(k for k in set(meta["fingerprint"]) | set(fingerprint)
                      if meta["fingerprint"].get(k) != fingerprint.get(k))
        raise DataError(f"--resume {path}: the checkpoint is of another design (differs in {', '.join(diff)}); "
                        "resume with the options it was started with")
    with np.load(path, allow_pickle=False) as data:
        X, F, history = data["X"], data["F"], data["history"]
    algo.pop = ranked(X.copy(), F.copy(), algo.normalize_crowding)
    algo.history = [h.copy() for h in history]
    algo.generation = int(meta["generation"])
    algo.rng.bit_generator.state = meta["rng"]
