"""Opening python-can buses the python-can way.

`open_bus(interface, channel, bitrate)` passes only the arguments that are set to
`can.Bus`, so whatever is None comes from python-can's own configuration: the
environment (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE, CAN_CONFIG) and the config files
(~/.canrc, ~/.can, /etc/can.conf; section `context`). Failures become CanBusError with
what to do.

CAN FD: `fd=True` (and `data_bitrate`, the data-phase rate in bit/s) go to python-can as `fd` /
`data_bitrate`, the names of its FD-capable interfaces (socketcan takes its rates from
`ip link`); the virtual bus is opened with protocol CAN_FD. A bus that opens as classic CAN when
FD was asked is refused: FD frames on it would fail or be lost.

`udp_multicast` (a bus between processes, python-can's; channel 'GROUP[:PORT]') opens as
hal.can.udp.EchoFreeUdpMulticastBus: like every other interface, a bus never receives its own frames.
"""

from __future__ import annotations

from typing import Any

import can

from hal.can.errors import CanBusError, CanConfigError
from hal.can.udp import INTERFACE as UDP_INTERFACE
from hal.can.udp import EchoFreeUdpMulticastBus


def open_bus(
    interface: str | None = None,
    channel: str | int | None = None,
    bitrate: int | None = None,
    context: str | None = None,
    fd: bool = False,
    data_bitrate: int | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """A python-can bus; None arguments fall back to python-can's config (env vars, config file).

    fd: open it as a CAN FD bus (data_bitrate [bit/s]: the data phase's rate, where the interface takes it).
    Raises CanBusError naming the interface/channel and, for an unknown interface, the valid ones, and when
    an FD bus was asked but the interface opened a classic one.
    """
    given: dict[str, Any] = {
        "interface": interface,
        "channel": channel,
        "bitrate": bitrate,
        "context": context,
    }
    if fd:
        given.update(fd=True, data_bitrate=data_bitrate)
        if interface == "virtual":
            given["protocol"] = can.CanProtocol.CAN_FD
    given.update(kwargs)
    args = {k: v for k, v in given.items() if v is not None}
    try:
        bus = _open(args)
    except (NotImplementedError, can.CanInterfaceNotImplementedError) as exc:
        if interface is None:
            raise CanBusError(
                "no CAN interface given and none configured; pass one (e.g. interface='socketcan', "
                "channel='can0') or set CAN_INTERFACE/CAN_CHANNEL or a python-can config file "
                f"({exc})"
            ) from None
        raise CanBusError(
            f"CAN interface {interface!r} is not available: {exc}. Valid interfaces: "
            f"{', '.join(sorted(can.VALID_INTERFACES))} (install the driver for hardware interfaces)"
        ) from None
    except CanConfigError as exc:
        raise CanBusError(str(exc)) from None
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        raise CanBusError(
            f"cannot open CAN channel {channel!r} on interface {interface!r}: {exc}. Check the channel "
            "name (e.g. can0 for socketcan; `ip link` lists them) and that the interface is up, or set "
            "CAN_INTERFACE/CAN_CHANNEL or a python-can config file"
        ) from None
    if fd and bus.protocol is can.CanProtocol.CAN_20:
        bus.shutdown()
        raise CanBusError(
            f"CAN FD was asked (fd=True) but interface {interface!r} channel {channel!r} opened a classic CAN bus: "
            "the adapter or its python-can driver has no CAN FD, or the channel is configured classic (socketcan: "
            "`ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on`). Use an FD adapter, or drop fd"
        )
    return bus


def _open(args: dict[str, Any]) -> can.BusABC:
    """`can.Bus(**args)`, except that udp_multicast (given, or from python-can's configuration) opens without
    its own frames coming back."""
    context = args.pop("context", None)
    config = can.util.load_config(config=args, context=context)
    if config.get("interface") != UDP_INTERFACE:
        return can.Bus(**args, **({"context": context} if context is not None else {}))
    options = {k: v for k, v in config.items() if k not in ("interface", "bitrate")}
    return EchoFreeUdpMulticastBus(**options)
