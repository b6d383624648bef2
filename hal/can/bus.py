"""Opening python-can buses the python-can way.

`open_bus(interface, channel, bitrate)` passes only the arguments that are set to
`can.Bus`, so whatever is None comes from python-can's own configuration: the
environment (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE, CAN_CONFIG) and the config files
(~/.canrc, ~/.can, /etc/can.conf; section `context`). Failures become CanBusError with
what to do.
"""

from __future__ import annotations

from typing import Any

import can

from hal.can.errors import CanBusError


def open_bus(
    interface: str | None = None,
    channel: str | int | None = None,
    bitrate: int | None = None,
    context: str | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """A python-can bus; None arguments fall back to python-can's config (env vars, config file).

    Raises CanBusError naming the interface/channel and, for an unknown interface, the valid ones.
    """
    given: dict[str, Any] = {
        "interface": interface,
        "channel": channel,
        "bitrate": bitrate,
        "context": context,
    }
    given.update(kwargs)
    args = {k: v for k, v in given.items() if v is not None}
    try:
        return can.Bus(**args)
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
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        raise CanBusError(
            f"cannot open CAN channel {channel!r} on interface {interface!r}: {exc}. Check the channel "
            "name (e.g. can0 for socketcan; `ip link` lists them) and that the interface is up, or set "
            "CAN_INTERFACE/CAN_CHANNEL or a python-can config file"
        ) from None
