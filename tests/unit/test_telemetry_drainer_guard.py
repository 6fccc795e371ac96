"""The telemetry child's drain loop counts a broken sink and goes on: the method lookup is guarded too."""

from __future__ import annotations

import os

import numpy as np

from runtime.telemetry_process import SinkConfig, _Drainer


class _Ring:
    def __init__(self) -> None:
        self.batches = [{"tick": np.arange(3)}]

    def drain(self) -> dict | None:
        return self.batches.pop() if self.batches else None


class _Conn:
    def __init__(self, messages: list) -> None:
        self.messages = messages

    def poll(self, timeout: float) -> bool:
        return bool(self.messages)

    def recv(self) -> tuple:
        return self.messages.pop(0)


class _SinkWithoutMethods:
    """A sink that has neither ``send`` nor ``log_events`` (an older or a foreign sink)."""


def test_a_sink_without_methods_is_counted_and_the_loop_reaches_stop() -> None:
    drainer = _Drainer(_Ring(), SinkConfig())
    drainer.sink = _SinkWithoutMethods()
    conn = _Conn([("events", [(1, "armed", "healthy")]), ("stop", None)])
    assert drainer.serve(conn, os.getppid()) == "stop"
    assert drainer.sink_errors["rerun"] == 2  # the events call and the batch's send
    assert drainer.rows == 3
    assert "AttributeError" in drainer.last_error
