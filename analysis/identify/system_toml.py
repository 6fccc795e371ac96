"""The identified frame as a system config that ``sim``, ``diagnose`` and ``identify`` read as it is.

One self-contained file: the structure inline (a ``[structure]`` table) so it can be copied alone,
and the config's dampers (``[[dampers]]``, model paths relative to the file) only when the data
had damper columns; data of the bare frame give a bare frame.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from sim_plant.plant import DamperSlot, System
from sim_plant.structure import ShearBuilding


def _str(s: str) -> str:
    return json.dumps(s)  # a TOML basic string: JSON's escapes are TOML's


def _floats(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(f"{v:.8g}" for v in values) + "]"


def _damping_lines(structure: ShearBuilding) -> list[str]:
    """The structure's damping in its own form: one ratio per mode, or Rayleigh's zeta and modes."""
    if structure.damping_form == "modal":
        return [f"damping_ratios = {_floats(tuple(structure.modal_damping_ratios()))}"]
    return [f"damping_ratio = {structure.damping_ratio:.8g}",
            f"rayleigh_modes = [{structure.rayleigh_modes[0]}, {structure.rayleigh_modes[1]}]"]


def system_toml(name: str, structure: ShearBuilding, base: System, dampers: tuple[DamperSlot, ...],
                out_dir: Path, comment: str = "") -> str:
    """TOML text of a system: base's step and holds, the identified structure, the given dampers."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines += [f"name = {_str(name)}", f"dt_s = {base.dt_s:g}", f"ground_hold = {_str(base.ground_hold)}",
              f"command_delay_ticks = {base.command_delay_ticks}", "", "[structure]",
              f"name = {_str(structure.name)}",
              f"masses_kg = {_floats(structure.masses_kg)}",
              f"story_stiffness_N_per_m = {_floats(structure.story_stiffness_N_per_m)}",
              *_damping_lines(structure),
              f"story_height_m = {structure.story_height_m:g}"]
    for slot in dampers:
        model = Path(slot.source).resolve()
        try:
            ref = os.path.relpath(model, out_dir.resolve())
        except ValueError:  # another drive: keep it absolute
            ref = str(model)
        lines += ["", "[[dampers]]", f"name = {_str(slot.name)}", f"story = {slot.story}", f"model = {_str(ref)}"]
    return "\n".join(lines) + "\n"
