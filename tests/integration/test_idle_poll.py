"""Idle pollers (runtime/idle_poll.py): one per CPU, SCHED_IDLE and pinned, gone after the block and after
their parent's death (a SIGKILLed runtime must not leave processes spinning on the lab's machine)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from runtime.idle_poll import idle_polling

pytestmark = pytest.mark.timeout(120)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_one_sched_idle_poller_per_cpu_gone_after_the_block() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    with idle_polling(True) as report:
        pids = report["poller_pids"]
        assert len(pids) == len(cpus)
        assert [os.sched_getscheduler(pid) for pid in pids] == [os.SCHED_IDLE] * len(cpus)
        assert sorted(next(iter(os.sched_getaffinity(pid))) for pid in pids) == cpus
        assert all(len(os.sched_getaffinity(pid)) == 1 for pid in pids)
        assert report["idle_poll"].startswith("SCHED_IDLE poller on CPU")
    assert not any(_alive(pid) for pid in pids)


def test_off_starts_nothing() -> None:
    with idle_polling(False) as report:
        assert report == {"idle_poll": "off"}


def test_pollers_exit_when_their_parent_is_killed() -> None:
    code = ("import sys, time; from runtime.idle_poll import idle_polling\n"
            "with idle_polling(True) as r:\n"
            "    print(' '.join(map(str, r['poller_pids'])), flush=True); time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert pids and all(_alive(pid) for pid in pids)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 20.0
        while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(pid) for pid in pids), "pollers outlived their parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_poller_that_cannot_start_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from core.errors import PlatformError

    monkeypatch.setattr(sys, "executable", "/nonexistent/python3")
    with pytest.raises(PlatformError, match="idle pollers: could not start one .*run without --idle-poll"):
        with idle_polling(True):
            pass
