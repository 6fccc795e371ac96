"""The tick ring: FIFO order, wrap-around, never blocks, counts drops, threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.ring import TickRing


def _push(ring: TickRing, value: float) -> bool:
    i = ring.claim()
    if i < 0:
        return False
    ring.columns["tick"][i, 0] = value
    ring.columns["v"][i] = [value, -value]
    ring.commit()
    return True


def test_fifo_and_wraparound() -> None:
    ring = TickRing({"tick": 1, "v": 2}, capacity=4)
    assert ring.drain() is None
    for k in range(3):
        assert _push(ring, k)
    out = ring.drain()
    assert out["tick"][:, 0].tolist() == [0, 1, 2]
    for k in range(3, 7):  # wraps around the end of the storage
        assert _push(ring, k)
    out = ring.drain()
    assert out["tick"][:, 0].tolist() == [3, 4, 5, 6]
    assert out["v"][:, 1].tolist() == [-3, -4, -5, -6]
    assert ring.dropped == 0


def test_full_ring_drops_and_counts_instead_of_blocking() -> None:
    ring = TickRing({"tick": 1, "v": 2}, capacity=3)
    results = [_push(ring, k) for k in range(5)]
    assert results == [True, True, True, False, False]
    assert ring.dropped == 2 and ring.pushed == 3
    assert ring.drain()["tick"][:, 0].tolist() == [0, 1, 2]
    assert _push(ring, 9)


def test_drain_returns_copies() -> None:
    ring = TickRing({"tick": 1, "v": 2}, capacity=2)
    _push(ring, 1)
    out = ring.drain()
    _push(ring, 2)
    _push(ring, 3)
    assert out["tick"][0, 0] == 1


def test_drain_max_rows() -> None:
    ring = TickRing({"tick": 1, "v": 2}, capacity=8)
    for k in range(5):
        _push(ring, k)
    assert ring.drain(2)["tick"][:, 0].tolist() == [0, 1]
    assert ring.drain()["tick"][:, 0].tolist() == [2, 3, 4]


def test_producer_and_consumer_threads_lose_nothing_but_drops() -> None:
    ring = TickRing({"tick": 1, "v": 2}, capacity=64)
    n = 20_000
    got: list[np.ndarray] = []
    done = threading.Event()

    def consume() -> None:
        while not done.is_set() or len(ring):
            out = ring.drain()
            if out is not None:
                got.append(out["tick"][:, 0])

    t = threading.Thread(target=consume)
    t.start()
    pushed = [k for k in range(n) if _push(ring, k)]
    done.set()
    t.join()
    seen = np.concatenate(got)
    assert seen.tolist() == pushed  # order kept, nothing duplicated or torn
    assert len(pushed) + ring.dropped == n


def test_bad_sizes() -> None:
    with pytest.raises(ConfigError):
        TickRing({"tick": 1}, capacity=1)
    with pytest.raises(ConfigError):
        TickRing({}, capacity=8)
