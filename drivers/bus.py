"""Opening the CAN bus: SocketCAN on rigs and vcan, python-can's virtual bus for in-process tests.

``open_bus('vcan0', rig)`` is what the runtime and the plant use; ``'virtual'`` / ``'virtual:NAME'``
is an in-process bus only (threads of one Python process: unit tests, hosts whose kernel has no
CAN). Never anything that leaves the machine (python-can's udp_multicast is deliberately refused).
"""

from __future__ import annotations

import socket
from collections.abc import Sequence
from pathlib import Path

import can

from drivers.rig_config import RigConfig
from runtime.errors import BusError, ConfigError

VIRTUAL_DEFAULT_CHANNEL = "quakeloop"
ARPHRD_CAN = 280
NET_DIR = Path("/sys/class/net")

_FIX_NO_IF = ("create it: sudo modprobe vcan && sudo ip link add dev {ch} type vcan && sudo ip link set up {ch}, "
              "or pass --bus virtual for an in-process bus")
_FIX_NO_CAN = ("SocketCAN needs a kernel with CONFIG_CAN (a lab machine); here run the vcan tests through "
               "scripts/run_vcan_tests.sh (it boots a VM), or pass --bus virtual for an in-process bus")


def is_virtual(spec: str) -> bool:
    return spec == "virtual" or spec.startswith("virtual:")


def kernel_has_can() -> bool:
    """Whether this kernel can open a raw CAN socket at all (CONFIG_CAN)."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def socketcan_available(channel: str) -> bool:
    """True when channel is an existing CAN interface (vcan or real) and raw CAN sockets work."""
    dev = NET_DIR / channel
    try:
        if int((dev / "type").read_text().strip()) != ARPHRD_CAN:
            return False
    except (OSError, ValueError):
        return False
    return kernel_has_can()


def rig_filters(rig: RigConfig | None, ids: Sequence[int] | None = None) -> list[dict] | None:
    """Kernel receive filters: exact ids if given, else the rig's whole id block (so unknown ids of the
    block still reach the reader and are counted, while foreign traffic never wakes us up)."""
    if ids is not None:
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    if rig is None:
        return None
    return [{"can_id": rig.id_base & rig.id_mask, "can_mask": rig.id_mask, "extended": False}]


def open_bus(spec: str, rig: RigConfig | None = None, *, ids: Sequence[int] | None = None,
             receive_own_messages: bool = False) -> can.BusABC:
    """A python-can bus for spec: an interface name (socketcan) or 'virtual[:NAME]' (in-process)."""
    filters = rig_filters(rig, ids)
    if not spec:
        raise ConfigError("empty bus spec; use an interface name (vcan0, can0) or 'virtual'")
    if spec.startswith("udp") or ":" in spec and not is_virtual(spec):
        raise ConfigError(f"bus {spec!r}: only socketcan interfaces and 'virtual[:NAME]' are supported "
                          "(network transports such as udp_multicast would leave this machine)")
    if is_virtual(spec):
        channel = spec.partition(":")[2] or VIRTUAL_DEFAULT_CHANNEL
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=receive_own_messages,
                       can_filters=filters)
    if not socketcan_available(spec):
        if not kernel_has_can():
            raise BusError(f"cannot open CAN bus {spec!r}: this kernel has no CAN support; {_FIX_NO_CAN}")
        raise BusError(f"cannot open CAN bus {spec!r}: no CAN interface of that name; {_FIX_NO_IF.format(ch=spec)}")
    try:
        return can.Bus(interface="socketcan", channel=spec, receive_own_messages=receive_own_messages,
                       can_filters=filters)
    except (OSError, can.CanError) as exc:
        raise BusError(f"cannot open CAN bus {spec!r}: {exc}; check `ip link show {spec}`") from exc


def interface_up(channel: str) -> bool | None:
    """Administrative + operational state of a network interface; None if it does not exist.

    vcan reports operstate 'unknown' while up, so the IFF_UP flag decides; a real CAN controller
    in bus-off loses its carrier (operstate 'down') with IFF_UP still set, which counts as down here.
    """
    dev = NET_DIR / channel
    try:
        flags = int((dev / "flags").read_text().strip(), 16)
        oper = (dev / "operstate").read_text().strip()
    except (OSError, ValueError):
        return None
    return bool(flags & 0x1) and oper in ("up", "unknown")
