"""Idle CPUs that poll instead of halting while a run lasts: the user-space form of ``idle=poll``.

An idle CPU halts; waking it for the loop's timer costs its exit latency. On a lab PC that is the C-state
exit, and the standard cure is a PM QoS request of 0 us on ``/dev/cpu_dma_latency`` (what cyclictest
holds) or the ``idle=poll`` boot option. On a virtual machine without a cpuidle driver (this one: KVM,
``cpuidle/current_driver`` = none) the request has nothing to restrict: an idle vCPU executes HLT, exits
to the host, and the timer that ends the loop's sleep waits until the host schedules the vCPU again.

So both are held for the run: the PM QoS request (where the kernel has idle states to restrict), and one
*poller* process per CPU the runtime may run on, pinned there at SCHED_IDLE. A SCHED_IDLE task runs only
when nothing else wants that CPU (weight 3 against a nice-0 task's 1024, and zero against SCHED_FIFO) and
any waking task preempts it at once, so the CPU never halts and the loop's wake-up is an interrupt into a
running vCPU: the wake-up no longer waits for the host, which on a busy host is what puts the loop's
lateness tail above a tick (``bench/bench_loop.py --idle-poll both`` measures both ways in one run, see
docs/BENCHMARKS.md). The cost is what ``idle=poll`` costs: those CPUs show 100 % busy while the run lasts.

A poller exits by itself within ~0.1 s of its parent's death (it watches ``getppid``), so a SIGKILLed
runtime leaves no spinning processes behind. Started as ``python -m runtime.idle_poll CPU PARENT_PID READY_FD``
(it writes one byte to READY_FD once it is pinned and SCHED_IDLE).
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from core.errors import PlatformError

QOS_DEVICE = "/dev/cpu_dma_latency"
CPUIDLE_DRIVER = "/sys/devices/system/cpu/cpuidle/current_driver"
#: the poller looks at its parent every this many loop turns (tens of ms: a dead parent is noticed quickly,
#: and the check costs nothing against the turns)
CHECK_EVERY = 1 << 20
START_TIMEOUT_S = 10.0


def cpuidle_driver() -> str:
    """The kernel's cpuidle driver ('none' on a VM without one: a PM QoS request then changes nothing)."""
    try:
        with open(CPUIDLE_DRIVER) as f:
            return f.read().strip() or "none"
    except OSError:
        return "none"


def _hold_latency_qos() -> tuple[int | None, str]:
    """Open /dev/cpu_dma_latency and ask for 0 us; the request lasts while the fd is open."""
    try:
        fd = os.open(QOS_DEVICE, os.O_WRONLY)
    except OSError as exc:
        return None, f"no PM QoS request ({QOS_DEVICE}: {exc.strerror})"
    try:
        os.write(fd, struct.pack("i", 0))
    except OSError as exc:
        os.close(fd)
        return None, f"no PM QoS request ({QOS_DEVICE} refused: {exc.strerror})"
    return fd, f"PM QoS 0 us held (cpuidle driver {cpuidle_driver()})"


def _start_pollers(cpus: list[int]) -> list[subprocess.Popen]:
    """One poller per CPU, started at normal priority (a --rt thread's policy is not inherited)."""
    from runtime.fixed_rate import children_at_normal_priority

    procs: list[subprocess.Popen] = []
    ready_r, ready_w = os.pipe()
    try:
        with children_at_normal_priority():
            for cpu in cpus:
                try:
                    procs.append(subprocess.Popen(
                        [sys.executable, "-m", "runtime.idle_poll", str(cpu), str(os.getpid()), str(ready_w)],
                        pass_fds=(ready_w,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))
                except OSError as exc:
                    raise PlatformError(f"idle pollers: could not start one ({sys.executable}): {exc}; "
                                        "run without --idle-poll") from exc
        os.close(ready_w)
        ready_w = -1
        _await_ready(ready_r, procs)
    except BaseException:
        _stop(procs)
        raise
    finally:
        if ready_w >= 0:
            os.close(ready_w)
        os.close(ready_r)
    return procs


def _await_ready(fd: int, procs: list[subprocess.Popen]) -> None:
    """Each poller writes one byte once it is pinned and SCHED_IDLE; an error if one dies or hangs."""
    import select

    got = 0
    deadline = time.monotonic() + START_TIMEOUT_S
    while got < len(procs):
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([fd], [], [], left)[0]:
            raise PlatformError(f"idle pollers: {got} of {len(procs)} ready after {START_TIMEOUT_S:g} s; "
                               "run without --idle-poll")
        data = os.read(fd, 64)
        if not data:  # every writer closed: a poller died before it was ready
            codes = [p.poll() for p in procs]
            raise PlatformError(f"idle pollers: one exited before it was ready (exit codes {codes}); "
                               "run without --idle-poll")
        got += len(data)


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait()


@contextmanager
def idle_polling(enabled: bool = True) -> Iterator[dict[str, object]]:
    """Hold idle polling for the block; yields a report (what was done, for the run summary)."""
    if not enabled:
        yield {"idle_poll": "off"}
        return
    cpus = sorted(os.sched_getaffinity(0))
    fd, qos = _hold_latency_qos()
    try:
        procs = _start_pollers(cpus)
        try:
            yield {"idle_poll": f"SCHED_IDLE poller on CPU {','.join(map(str, cpus))}; {qos}",
                   "poller_pids": [p.pid for p in procs]}
        finally:
            _stop(procs)
    finally:
        if fd is not None:
            os.close(fd)


# -- the poller process ---------------------------------------------------------------------------------
def _poll_forever(parent_pid: int) -> int:
    """Turn until the parent is gone. Plain bytecode: no syscalls, a few cache lines of working set."""
    n = 0
    getppid = os.getppid
    while True:
        n += 1
        if n == CHECK_EVERY:
            n = 0
            if getppid() != parent_pid:
                return 0


def main(argv: list[str]) -> int:
    cpu, parent_pid, ready_fd = (int(a) for a in argv)
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    os.write(ready_fd, b"r")
    os.close(ready_fd)
    if os.getppid() != parent_pid:
        return 0
    return _poll_forever(parent_pid)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
