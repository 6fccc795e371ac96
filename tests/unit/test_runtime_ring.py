"""The tick ring: FIFO order, wrap-around, never blocks, counts drops, threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from core.errors import ConfigError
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


def test_shared_ring_is_one_ring_seen_from_two_attachments_and_peek_consumes_nothing() -> None:
    """The telemetry process attaches the same block: rows and counters written on one side are read on
    the other; a peeking reader (the in-process taps) sees rows without taking them from the drainer."""
    from multiprocessing.shared_memory import SharedMemory

    from runtime.ring import shared_size_bytes

    schema = {"tick": 1, "v": 2}
    shm = SharedMemory(create=True, size=shared_size_bytes(schema, 8))
    try:
        producer = TickRing(schema, 8, shared=shm, fresh=True)
        consumer = TickRing(schema, 8, shared=shm, fresh=False)
        for k in range(5):
            assert _push(producer, k)
        nxt, peeked = consumer.peek_since(3, 100)
        assert nxt == 5 and peeked["tick"][:, 0].tolist() == [3, 4]
        assert consumer.peek_since(nxt, 100) == (5, None)
        out = consumer.drain()
        assert out["tick"][:, 0].tolist() == [0, 1, 2, 3, 4] and out["v"][:, 1].tolist() == [0, -1, -2, -3, -4]
        assert producer.tail == 5 and len(producer) == 0  # the drain freed the rows for the producer
        for k in range(5, 13):  # 8 more fill it (wrapping); the 9th is dropped and counted on both sides
            assert _push(producer, k)
        assert not _push(producer, 13)
        assert consumer.dropped == producer.dropped == 1 and consumer.pushed == 13
        # a peek never returns rows the producer may be reusing: at most half the capacity, the newest
        _, peeked = consumer.peek_since(0, 100)
        assert peeked["tick"][:, 0].tolist() == [9, 10, 11, 12]
        assert consumer.drain()["tick"][:, 0].tolist() == list(range(5, 13))
        producer.release()
        consumer.release()
    finally:
        shm.close()
        shm.unlink()


def test_shared_block_too_small_is_refused() -> None:
    from multiprocessing.shared_memory import SharedMemory

    shm = SharedMemory(create=True, size=64)
    try:
        with pytest.raises(ConfigError, match="needs"):
            TickRing({"tick": 1, "v": 2}, 8, shared=shm)
    finally:
        shm.close()
        shm.unlink()
