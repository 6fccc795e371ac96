"""Where a GA's population is evaluated: this process, a pool of processes, or a Dask cluster.

Every individual's objectives depend on its genes only (each rig of a population is stepped on its
own; nothing mixes across members), so splitting a population into chunks and evaluating them
anywhere gives bit-identical objectives: the engine changes the wall time, never the run.

* ``serial``: ``problem.evaluate`` here; the member kernel spreads the members over every core (numba threads).
* ``processes``: a ``ProcessPoolExecutor`` with one chunk per worker; the problem is sent once per worker.
* ``dask``: Dask ``distributed``; an embedded ``LocalCluster`` on 127.0.0.1 (no dashboard) by default,
  or a lab's scheduler by address. The problem is scattered to the workers once, chunks are submitted.

The member kernel is itself parallel, so a worker runs it on as many numba threads as it has cores of its
own (cores / workers here, the worker's Dask threads on a cluster): workers x threads never exceeds the
cores, which would only add thread hand-off cost.
"""

from __future__ import annotations

import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Protocol

import numpy as np

from analysis.design.problem import Problem
from core.errors import UsageError

ENGINES = ("serial", "processes", "dask")


class Engine(Protocol):
    name: str
    n_workers: int

    def evaluate(self, problem: Problem, X: np.ndarray) -> np.ndarray: ...

    def close(self) -> None: ...


def default_workers() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _chunks(X: np.ndarray, n: int) -> list[np.ndarray]:
    return [c for c in np.array_split(X, max(1, min(n, len(X)))) if len(c)]


class SerialEngine:
    name = "serial"
    n_workers = 1

    def evaluate(self, problem: Problem, X: np.ndarray) -> np.ndarray:
        return problem.evaluate(X)

    def close(self) -> None:
        """Nothing to release."""


_WORKER_PROBLEM: Problem | None = None


def set_kernel_threads(n_threads: int) -> None:
    """numba threads for the member kernel's prange in this process (at least 1, at most numba's pool)."""
    import numba

    numba.set_num_threads(max(1, min(int(n_threads), numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]  # set at import


def _init_worker(blob: bytes, n_threads: int) -> None:
    global _WORKER_PROBLEM
    set_kernel_threads(n_threads)
    _WORKER_PROBLEM = pickle.loads(blob)


def _evaluate_in_worker(X: np.ndarray) -> np.ndarray:
    if _WORKER_PROBLEM is None:
        raise RuntimeError("worker started without a problem")
    return _WORKER_PROBLEM.evaluate(X)


class ProcessEngine:
    """One process per core; the pool is created for the first problem and kept for the run."""

    name = "processes"

    def __init__(self, n_workers: int | None = None) -> None:
        self.n_workers = n_workers or default_workers()
        self._pool: ProcessPoolExecutor | None = None
        self._problem_id: int | None = None

    def evaluate(self, problem: Problem, X: np.ndarray) -> np.ndarray:
        if self._pool is None or self._problem_id != id(problem):
            self.close()
            # spawn: a fresh interpreter per worker (no forked numba threads or open sockets)
            self._pool = ProcessPoolExecutor(self.n_workers, mp_context=get_context("spawn"),
                                             initializer=_init_worker,
                                             initargs=(pickle.dumps(problem), default_workers() // self.n_workers))
            self._problem_id = id(problem)
        parts = list(self._pool.map(_evaluate_in_worker, _chunks(X, self.n_workers)))
        return np.vstack(parts)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _evaluate_chunk(problem: Problem, X: np.ndarray, n_threads: int) -> np.ndarray:
    set_kernel_threads(n_threads)
    return problem.evaluate(X)


class DaskEngine:
    """Dask distributed: an embedded LocalCluster bound to 127.0.0.1, or an existing scheduler."""

    name = "dask"

    def __init__(self, n_workers: int | None = None, scheduler: str | None = None) -> None:
        from distributed import Client, LocalCluster  # only when a Dask run is asked for

        self._cluster = None
        if scheduler:
            self.client = Client(scheduler, timeout=30)
        else:
            self._cluster = LocalCluster(n_workers=n_workers or default_workers(), threads_per_worker=1,
                                         processes=True, host="127.0.0.1", dashboard_address=None,
                                         worker_dashboard_address=None, silence_logs=40)
            self.client = Client(self._cluster)
        workers = self.client.scheduler_info().get("workers", {})
        self.n_workers = max(1, len(workers))
        # one chunk per worker: it may use the threads Dask gives it (1 on the embedded cluster)
        self._threads = max(1, min((w.get("nthreads", 1) for w in workers.values()), default=1))
        self._scattered = None
        self._problem_id: int | None = None

    def evaluate(self, problem: Problem, X: np.ndarray) -> np.ndarray:
        if self._problem_id != id(problem):
            self._scattered = self.client.scatter(problem, broadcast=True)
            self._problem_id = id(problem)
        futures = [self.client.submit(_evaluate_chunk, self._scattered, c, self._threads, pure=False)
                   for c in _chunks(X, self.n_workers)]
        return np.vstack(self.client.gather(futures))

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_engine(name: str, n_workers: int | None = None, scheduler: str | None = None) -> Engine:
    """An engine by name; a scheduler address implies Dask."""
    if scheduler:
        name = "dask"
    if name not in ENGINES:
        raise UsageError(f"--engine {name!r}: choose one of {', '.join(ENGINES)}")
    if n_workers is not None and n_workers < 1:
        raise UsageError(f"--workers {n_workers}: need at least one worker")
    if name == "serial":
        return SerialEngine()
    if name == "processes":
        return ProcessEngine(n_workers)
    return DaskEngine(n_workers, scheduler)
