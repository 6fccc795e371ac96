"""Shared fixtures: the rig configs and real SocketCAN vcan buses.

Tests marked ``@pytest.mark.vcan`` need a real vcan interface (``vcan0``, or $QUAKELOOP_VCAN). Where
there is none they are skipped with the reason -- except under ``scripts/run_vcan_tests.sh``, which
guarantees the interface and sets QUAKELOOP_REQUIRE_VCAN=1: there a missing interface is a failure,
so a broken harness cannot pass by skipping everything.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from drivers.bus import kernel_has_can, open_bus, socketcan_available
from drivers.rig_config import CONFIG_DIR, RigConfig, load_rig

REPO = Path(__file__).resolve().parent.parent
VCAN_CHANNEL = os.environ.get("QUAKELOOP_VCAN", "vcan0")


def _require_vcan() -> bool:
    return os.environ.get("QUAKELOOP_REQUIRE_VCAN", "") not in ("", "0")


def vcan_missing_reason() -> str | None:
    """None when the vcan interface is usable, else why not (and how to get it)."""
    if socketcan_available(VCAN_CHANNEL):
        return None
    if not kernel_has_can():
        return (f"this kernel has no SocketCAN (CONFIG_CAN); run `make test-vcan` "
                f"(scripts/run_vcan_tests.sh boots a VM with vcan) for the {VCAN_CHANNEL} tests")
    return (f"no CAN interface {VCAN_CHANNEL}; create it (modprobe vcan; ip link add dev {VCAN_CHANNEL} type vcan; "
            f"ip link set {VCAN_CHANNEL} mtu 72; ip link set up {VCAN_CHANNEL}) or run `make test-vcan`")


def _need_vcan() -> None:
    reason = vcan_missing_reason()
    if reason is None:
        return
    if _require_vcan():
        pytest.fail(f"QUAKELOOP_REQUIRE_VCAN=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Every vcan-marked test (also those without the fixtures) needs the interface."""
    if item.get_closest_marker("vcan") is not None:
        _need_vcan()


@pytest.fixture(scope="session")
def rig() -> RigConfig:
    return load_rig(CONFIG_DIR / "rig.toml")


@pytest.fixture(scope="session")
def rig_mimo() -> RigConfig:
    return load_rig(CONFIG_DIR / "rig_mimo.toml")


@pytest.fixture
def vcan_channel() -> str:
    _need_vcan()
    return VCAN_CHANNEL


@pytest.fixture
def vcan_bus_factory(rig: RigConfig) -> Iterator[Callable[..., can.BusABC]]:
    """Open as many socketcan buses on the vcan interface as a test needs; all closed afterwards."""
    _need_vcan()
    opened: list[can.BusABC] = []

    def make(rig_config: RigConfig | None = None, **kwargs: object) -> can.BusABC:
        bus = open_bus(VCAN_CHANNEL, rig_config or rig, **kwargs)  # type: ignore[arg-type]
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.shutdown()


@pytest.fixture
def vcan_bus(vcan_bus_factory: Callable[..., can.BusABC]) -> can.BusABC:
    """One socketcan bus on vcan0 with the rig's receive filter (skips/fails without vcan, see above)."""
    return vcan_bus_factory()
