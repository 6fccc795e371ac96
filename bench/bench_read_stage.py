"""The loop's read stage with the load cells on the bus, against the same rig without them, in the same run.

``SensorReader.read`` (every tick) takes a tick's frames from the in-process bus's record ring and decodes them
in compiled code (``drivers.frame_kernel.read_records``). The MIMO rig's traffic is five frames a tick without
load cells (three accelerometers, two truth frames; the plant's) and seven with them (two ``DAMPER_FORCE``
frames). The peer is the same reader on the same rig config with the ``force_*`` keys removed, interleaved with
ours; times are the best of several passes of this thread's CPU time (the machine is shared). A ratio near
7 / 5 says the load cells cost what any frame costs and nothing per tick besides.

    python bench/bench_read_stage.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.figures import figure  # noqa: E402
from drivers.bus import open_bus  # noqa: E402
from drivers.codec import RigCodec  # noqa: E402
from drivers.rig_config import CONFIG_DIR, RigConfig, load_rig  # noqa: E402
from drivers.sensors import SensorReader  # noqa: E402

TICKS = 2000
PASSES = 5
ROUNDS = 3


def without_load_cells(directory: Path) -> RigConfig:
    """configs/rig_mimo.toml with its load cells removed (the dampers' force_* keys)."""
    lines = (CONFIG_DIR / "rig_mimo.toml").read_text().splitlines()
    lines = [ln for ln in lines if not ln.startswith(("force_can_id", "force_scale_N_per_lsb", "force_range_N"))]
    text = "\n".join(lines).replace('system = "mimo"', f'system = "{CONFIG_DIR / "systems" / "mimo.toml"}"')
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIG_DIR / "quakeloop.dbc"}"')
    path = directory / "rig_mimo_no_load_cells.toml"
    path.write_text(text + "\n")
    return load_rig(path)


class Bench:
    """A reader and a sending node on one in-process channel, the plant's frames of each tick."""

    def __init__(self, rig: RigConfig, name: str) -> None:
        self.codec = RigCodec(rig)
        self.rig = rig
        self.reader = SensorReader(open_bus(f"virtual:{name}", rig), self.codec, rig)
        self.node = open_bus(f"virtual:{name}")
        self.tick = 0

    def frames(self, tick: int) -> list:
        c = self.codec
        out = list(c.encode_truth(tick, [1e-3] * self.rig.n_floors, [10.0] * self.rig.n_dampers, 0.2))
        out += [c.encode_force(d, 100.0 + d, tick) for d, _ in enumerate(self.rig.load_cells)]
        return out + [c.encode_accel(i, 0.1 * (i + 1), tick) for i in range(self.rig.n_floors)]

    def per_tick_us(self) -> float:
        best = float("inf")
        send: Callable = self.node.send
        for _ in range(PASSES):
            total = 0
            for _ in range(TICKS):
                self.tick += 1
                for msg in self.frames(self.tick):
                    send(msg)
                t0 = time.thread_time_ns()
                self.reader.read(self.tick)
                total += time.thread_time_ns() - t0
            best = min(best, total / TICKS / 1e3)
        if self.reader.rejected_total:
            raise RuntimeError(f"bench_read_stage: {self.reader.rejected} frames refused: the bench is broken")
        return best


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        ours = Bench(load_rig(CONFIG_DIR / "rig_mimo.toml"), "bench-read-cells")
        peer = Bench(without_load_cells(Path(tmp)), "bench-read-no-cells")
        a, b = [], []
        for _ in range(ROUNDS):
            a.append(ours.per_tick_us())
            b.append(peer.per_tick_us())
    with_cells, without = min(a), min(b)
    n_with, n_without = len(ours.frames(0)), len(peer.frames(0))
    print(f"bench_read_stage: read stage (receive + compiled decode) per tick, MIMO: {with_cells:.2f} us with the "
          f"load cells ({n_with} frames), {without:.2f} us without ({n_without} frames): "
          f"{with_cells / without:.2f}x for {n_with / n_without:.2f}x the frames")
    figure(f"read stage per tick with 2 load cells ({n_with} frames)", round(with_cells, 3), "us",
           f"the same rig without load cells ({n_without} frames)", round(without, 3),
           note="ratio below 1: the extra frames' cost; near the frame ratio means no other per-tick cost")
    return 0


if __name__ == "__main__":
    sys.exit(main())
