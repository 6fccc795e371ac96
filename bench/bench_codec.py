"""The rig codec on the tick path against cantools, in the same run (both encode and decode the same frames).

``drivers.codec.RigCodec`` precomputes each DBC message's shifts, masks and scales and checks the crc itself;
the peer is cantools' ``encode_message`` / ``decode_message`` on the same DBC (no crc check, so it does less).
Per tick the runtime decodes five frames (three accelerometers, two truth frames in simulation) and encodes
one command per damper plus a heartbeat every tenth tick. Times are the best of several runs of this
thread's CPU time (the machine is shared).

    python bench/bench_codec.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.figures import figure  # noqa: E402
from core.paths import config_path  # noqa: E402
from drivers.codec import RigCodec  # noqa: E402
from drivers.dbc import load_dbc  # noqa: E402
from drivers.rig_config import load_rig  # noqa: E402

CALLS = 5000
REPEATS = 5


def per_call_us(fn) -> float:
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.thread_time()
        for _ in range(CALLS):
            fn()
        best = min(best, time.thread_time() - t0)
    return best / CALLS * 1e6


def main() -> int:
    rig = load_rig(config_path("rig.toml"))
    codec = RigCodec(rig)
    db = load_dbc(rig.dbc_path)
    accel = codec.encode_accel(1, 0.5, 3)
    cmd = codec.encode_command(0, 0.5, 3)
    accel_id, cmd_id = accel.arbitration_id, cmd.arbitration_id
    accel_data, cmd_data = bytes(accel.data), bytes(cmd.data)
    accel_signals = db.decode_message(accel_id, accel_data)
    cmd_signals = db.decode_message(cmd_id, cmd_data)
    rows = {
        "decode accel": (lambda: codec.decode(accel), lambda: db.decode_message(accel_id, accel_data)),
        "encode accel": (lambda: codec.encode_accel(1, 0.5, 3), lambda: db.encode_message(accel_id, accel_signals)),
        "decode command": (lambda: codec.decode(cmd), lambda: db.decode_message(cmd_id, cmd_data)),
        "encode command": (lambda: codec.encode_command(0, 0.5, 3), lambda: db.encode_message(cmd_id, cmd_signals)),
    }
    ratios = []
    for name, (ours, peer) in rows.items():
        a, b = per_call_us(ours), per_call_us(peer)
        ratios.append(b / a)
        what = "crc checked, a frame tuple" if name.startswith("decode") else "crc added, a can.Message"
        print(f"{name:16s} codec {a:6.2f} us ({what}), cantools {b:6.2f} us: {b / a:.1f}x")
        figure(f"{name} (RigCodec, {what})", round(a, 3), "us", "cantools on the same frame", round(b, 3))
    print(f"bench_codec: RigCodec vs cantools on the same frames, {min(ratios):.1f}-{max(ratios):.1f}x faster")
    return 0


if __name__ == "__main__":
    sys.exit(main())
