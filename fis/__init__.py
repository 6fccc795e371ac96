"""Fuzzy inference: the FIS data model, its files (native JSON, MATLAB .fis) and the compiled evaluator.

``load(path)`` / ``save(fis, path)`` pick the format from the extension (``.json`` or ``.fis``);
``CompiledFIS`` evaluates one input, a batch (a time history) or a population (one FIS per row).
"""

from __future__ import annotations

from pathlib import Path

from core.errors import FISFileError
from fis.model import FIS, MF, Rule, Variable

__all__ = ["FIS", "MF", "Rule", "Variable", "load", "save"]


def load(path: str | Path) -> FIS:
    """Read a .json (quakeloop-fis) or MATLAB .fis file and validate it."""
    suffix = Path(path).suffix.lower()
    if suffix == ".json":
        from fis.json_format import load_json

        return load_json(path)
    if suffix == ".fis":
        from fis.matlab_fis import load_fis

        return load_fis(path)
    raise FISFileError(f"{path}: unknown FIS file extension {suffix!r}; use .json or .fis")


def save(fis: FIS, path: str | Path) -> None:
    """Write ``fis`` as .json or MATLAB .fis, chosen by the extension."""
    suffix = Path(path).suffix.lower()
    if suffix == ".json":
        from fis.json_format import save_json

        save_json(fis, path)
    elif suffix == ".fis":
        from fis.matlab_fis import save_fis

        save_fis(fis, path)
    else:
        raise FISFileError(f"{path}: unknown FIS file extension {suffix!r}; use .json or .fis")
