"""Write the Lyapunov and clipped-optimal laws as FIS files (configs/controllers/<system>_<law>.fis.json).

    .venv/bin/python scripts/make_law_fis.py [--system miso] [--out-dir configs/controllers]

The coefficients come from the frame's model (control.law_fis), so rerun this after a structure or
damper-placement change; tests/unit/test_fis_observer.py checks the shipped files command for command
against control/lyapunov.py and control/clipped_optimal.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from control.law_fis import clipped_optimal_fis, lyapunov_fis  # noqa: E402
from control.registry import build_controller  # noqa: E402
from fis.json_format import save_json  # noqa: E402
from sim_plant.plant import load_system  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--system", default="miso", help="system config: miso, mimo or a .toml path")
    parser.add_argument("--out-dir", default=str(ROOT / "configs" / "controllers"))
    args = parser.parse_args()
    system = load_system(args.system)
    out = Path(args.out_dir)
    lyap = build_controller("lyapunov", system)
    clipped = build_controller("clipped-optimal", system)
    for law, fis, ctrl in (("lyapunov", lyapunov_fis(system, lyap.v_max_V), lyap),  # type: ignore[attr-defined]
                           ("clipped_optimal", clipped_optimal_fis(system, clipped.weights,  # type: ignore[attr-defined]
                                                                   clipped.v_max_V), clipped)):  # type: ignore[attr-defined]
        fis.observer = dataclasses.asdict(ctrl.observer_config)  # type: ignore[attr-defined]
        path = out / f"{system.name}_{law}.fis.json"
        save_json(fis, path)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
