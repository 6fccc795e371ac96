"""``quakeloop model``: the structure model of a config (modes, damping, masses, stiffness)."""

from __future__ import annotations

import json

import numpy as np

from core.cli_common import Parser, add_output_options
from sim_plant.plant import load_system
from sim_plant.structure import ShearBuilding


def model_summary(structure: ShearBuilding) -> dict:
    """The JSON contract: modes (Hz, ascending), modal damping ratios, masses, story stiffness."""
    w_rad_s, _ = structure.undamped_modes()
    return {"modes_hz": [float(v) for v in w_rad_s / (2 * np.pi)],
            "damping_ratios": [float(z) for z in structure.modal_damping_ratios()],
            "masses_kg": [float(m) for m in structure.masses_kg],
            "story_stiffness_N_per_m": [float(k) for k in structure.story_stiffness_N_per_m]}


def damping_line(structure: ShearBuilding) -> str:
    """How the config gives C: Rayleigh coefficients, or one ratio per mode."""
    if structure.damping_form == "modal":
        return ("modal damping C = M Phi diag(2 zeta_i w_i) Phi^T M: zeta = "
                + " / ".join(f"{z:g}" for z in structure.modal_damping_ratios()) + " in modes 1..n")
    alpha, beta = structure.rayleigh_coefficients()
    return (f"Rayleigh damping C = alpha M + beta K: alpha = {alpha:.5f} 1/s, beta = {beta:.3e} s "
            f"(zeta = {structure.damping_ratio} in modes {list(structure.rayleigh_modes)})")


def format_table(structure: ShearBuilding, dampers: list[tuple[str, int]]) -> str:
    s = model_summary(structure)
    _, phi = structure.undamped_modes()
    lines = [structure.name, "",
             f"{'mode':>4}  {'f (Hz)':>8}  {'zeta':>7}  shape (floors 1..n, top = 1)"]
    for i, (f, z) in enumerate(zip(s["modes_hz"], s["damping_ratios"], strict=True)):
        shape = phi[:, i] / phi[-1, i]
        lines.append(f"{i + 1:>4}  {f:8.3f}  {z:7.4f}  " + " ".join(f"{v:+.3f}" for v in shape))
    lines += ["", f"{'floor':>5}  {'mass (kg)':>10}  {'story k (kN/m)':>14}"]
    for i, (m, k) in enumerate(zip(s["masses_kg"], s["story_stiffness_N_per_m"], strict=True)):
        lines.append(f"{i + 1:>5}  {m:10.1f}  {k / 1e3:14.1f}")
    lines += ["", damping_line(structure)]
    if dampers:
        lines.append("dampers: " + ", ".join(f"{name} in story {story}" for name, story in dampers))
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = Parser(prog="quakeloop model", description=__doc__)
    parser.add_argument("--config", default="miso", help="system config: miso, mimo or a .toml path")
    parser.add_argument("--json", action="store_true", help="print the model as JSON")
    add_output_options(parser)
    args = parser.parse_args(argv)
    system = load_system(args.config)
    if args.json:
        print(json.dumps(model_summary(system.structure)))
    else:
        print(format_table(system.structure, [(d.name, d.story) for d in system.dampers]))
    return 0
