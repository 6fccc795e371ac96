"""`--rt` on a real run: who runs at which priority, and that nothing is left real-time afterwards.

The tick thread SCHED_FIFO 50, the in-process plant thread 40, the runtime's other threads (telemetry relay)
30 by inheritance, the telemetry sinks' child process back at SCHED_OTHER; after the run the calling
thread is SCHED_OTHER again. Skipped where the kernel refuses SCHED_FIFO (not root, no rtprio limit).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from drivers.rig_config import CONFIG_DIR
from runtime.cli_run import LOOP_FIFO_PRIORITY, PLANT_FIFO_PRIORITY, RUNTIME_FIFO_PRIORITY, RunOptions, run_hil

pytestmark = pytest.mark.timeout(300)


def _fifo_permitted() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (OSError, AttributeError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def _children() -> list[Path]:
    """/proc entries of this process's children."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1]) == os.getpid():
                found.append(proc)
        except (OSError, ValueError, IndexError):
            continue
    return found


def _realtime_tasks_of_children() -> list[tuple[int, int, str]]:
    """(pid, tid, name) of every thread of this process's children that is SCHED_FIFO or SCHED_RR."""
    found = []
    for proc in _children():
        try:
            tasks = list((proc / "task").iterdir())
        except OSError:
            continue
        for task in tasks:
            try:
                if os.sched_getscheduler(int(task.name)) in (os.SCHED_FIFO, os.SCHED_RR):
                    found.append((int(proc.name), int(task.name), (task / "comm").read_text().strip()))
            except OSError:
                continue
    return found


def _pollers() -> list[tuple[int, int, int]]:
    """(pid, policy, cpu) of this process's idle-poller children (runtime/idle_poll.py)."""
    found = []
    for proc in _children():
        try:
            if b"runtime.idle_poll" not in (proc / "cmdline").read_bytes().split(b"\0"):
                continue
            pid = int(proc.name)
            found.append((pid, os.sched_getscheduler(pid), *os.sched_getaffinity(pid)))
        except OSError:
            continue
    return found


def _policy(tid: int) -> tuple[int, int]:
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO not permitted here")
def test_rt_priorities_by_role_and_restored_after_the_run(tmp_path: Path) -> None:
    seen: dict = {}

    def on_start(loop, plant) -> None:  # noqa: ANN001
        by_name = {t.name: t for t in threading.enumerate()}
        seen["relay"] = _policy(by_name["quakeloop-telemetry"].native_id)
        seen["plant_thread"] = plant.node._thread.native_id
        seen["telemetry_pid"] = holder["tel_pid"]()

    holder: dict = {}
    import runtime.cli_run as cli_run

    real_open = cli_run._open_telemetry

    def spy(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        tel = real_open(*args, **kwargs)
        holder["tel_pid"] = lambda: tel.process.pid if tel.process is not None else None
        return tel

    cli_run._open_telemetry = spy
    plant_policy: list = []
    loop_policy: list = []

    def tick_probe(tick: int) -> None:
        if tick == 1500:
            loop_policy.append(_policy(0))
            plant_policy.append(_policy(seen["plant_thread"]))

    try:
        opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=f"virtual:rt-{tmp_path.name}", controller="0.5",
                          duration_s=2.5, record_dir=str(tmp_path / "rec"), quiet=True, rt=True, telemetry="process",
                          idle_poll=True)

        def on_start_with_probe(loop, plant) -> None:  # noqa: ANN001
            on_start(loop, plant)
            loop._on_tick_done = tick_probe
            seen["child_policy"] = os.sched_getscheduler(seen["telemetry_pid"])
            seen["rt_child_threads"] = _realtime_tasks_of_children()
            seen["pollers"] = _pollers()

        result = run_hil(opts, out=lambda _line: None, on_start=on_start_with_probe)
    finally:
        cli_run._open_telemetry = real_open
    assert result.summary["realtime"]["sched"] == f"SCHED_FIFO priority {LOOP_FIFO_PRIORITY}"
    assert loop_policy == [(os.SCHED_FIFO, LOOP_FIFO_PRIORITY)]
    assert plant_policy == [(os.SCHED_FIFO, PLANT_FIFO_PRIORITY)]
    assert seen["relay"] == (os.SCHED_FIFO, RUNTIME_FIFO_PRIORITY)
    assert seen["child_policy"] == os.SCHED_OTHER  # the sinks' process reset itself
    # and no thread of any child (telemetry process, multiprocessing's resource tracker) is real-time: they are
    # forked at SCHED_OTHER, so threads their imports start before normal_scheduling() are not FIFO either
    assert seen["rt_child_threads"] == []
    assert _policy(0) == (os.SCHED_OTHER, 0)  # nothing left real-time in the caller
    assert result.summary["ticks"] > 2000 and result.summary["telemetry"]["where"] == "process"
    # --idle-poll (make run): one SCHED_IDLE poller pinned to each CPU during the loop, none left after it
    cpus = sorted(os.sched_getaffinity(0))
    assert sorted(cpu for _pid, _policy_, cpu in seen["pollers"]) == cpus
    assert {policy for _pid, policy, _cpu in seen["pollers"]} == {os.SCHED_IDLE}
    assert "SCHED_IDLE poller on CPU" in result.summary["idle_poll"]
    assert _pollers() == []
