"""python-can's `udp_multicast` interface as a CAN bus between processes on one host (or a LAN).

`udp_multicast` carries CAN frames as UDP datagrams to a multicast group: every bus on the group gets every
frame, its own included (the interface cannot leave them out: `receive_own_messages` is unsupported). A
driver that sees its own command frames come back would take them for another master's, and a mock drive
would answer its own feedback. `EchoFreeUdpMulticastBus` therefore stamps each frame it sends with an origin
token of its own (the frame's `channel` field, which the interface carries) and drops the frames that come
back with it: the bus behaves as socketcan and the virtual bus do by default, where a bus never receives its
own frames but every other bus does (another process, or a second bus in the same one).

The channel is the multicast group, optionally with its UDP port: `239.74.163.2`, `239.74.163.2:43113`,
`[ff15::1]:43113` (default port: python-can's, 43113).
"""

from __future__ import annotations

import copy
import ipaddress
import os
import uuid
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus

from hal.can.errors import CanConfigError

INTERFACE = "udp_multicast"
DEFAULT_PORT = 43113


def parse_channel(channel: str | None) -> tuple[str, int]:
    """(multicast group, UDP port) of a udp_multicast channel 'GROUP', 'GROUP:PORT' or '[IPv6]:PORT'.

    None: python-can's default IPv4 group. Raises CanConfigError for an address that is not a multicast group
    or a port outside 1..65535.
    """
    if channel is None:
        return UdpMulticastBus.DEFAULT_GROUP_IPv4, DEFAULT_PORT
    text = str(channel).strip()
    group, port = text, str(DEFAULT_PORT)
    if text.startswith("["):
        group, _, rest = text[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else port
    elif text.count(":") == 1:
        group, port = text.split(":")
    try:
        address = ipaddress.ip_address(group)
    except ValueError:
        address = None
    if address is None or not address.is_multicast:
        raise CanConfigError(f"udp_multicast channel {channel!r}: {group!r} is not a multicast group; give an IPv4 "
                             "group in 224.0.0.0/4 (e.g. 239.74.163.2, optionally :PORT) or an IPv6 one in ff00::/8 "
                             "([ff15::1]:PORT)")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise CanConfigError(f"udp_multicast channel {channel!r}: the port must be 1..65535, got {port!r}")
    return group, int(port)


class EchoFreeUdpMulticastBus(UdpMulticastBus):
    """A udp_multicast bus that never receives the frames it sent itself (module docstring).

    channel: 'GROUP' or 'GROUP:PORT' (`parse_channel`); a `port` keyword overrides the channel's. Frames
    received keep the group as their `channel`. Raises CanConfigError for a bad channel, python-can's
    errors when the socket cannot be opened.
    """

    def __init__(self, channel: str | None = None, port: int | str | None = None, **kwargs: Any) -> None:
        group, channel_port = parse_channel(channel)
        super().__init__(channel=group, port=int(port) if port is not None else channel_port, **kwargs)
        self.group = group
        self.port = int(port) if port is not None else channel_port
        self.origin = f"reach-stack:{os.getpid()}:{uuid.uuid4().hex[:12]}"
        self.channel_info = f"udp_multicast {group}:{self.port}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send `msg` to the group. Raises can.CanOperationError naming the OS error (python-can's says only
        "failed to send via socket"), can.CanTimeoutError."""
        stamped = copy.copy(msg)
        stamped.channel = self.origin
        try:
            super().send(stamped, timeout)
        except can.CanTimeoutError:
            raise
        except can.CanOperationError as exc:
            cause = exc.__cause__
            if cause is None:
                raise
            raise can.CanOperationError(f"{exc}: {type(cause).__name__}: {cause}") from cause

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg, filtered = super()._recv_internal(timeout)
        if msg is None:
            return None, False
        if msg.channel == self.origin:
            return None, False  # our own frame: BusABC.recv waits on for the rest of its timeout
        msg.channel = self.group
        return msg, filtered
