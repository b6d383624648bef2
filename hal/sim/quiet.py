"""pybullet without its build-time banner, which it prints (C stdio) at the first connect.

The banner is noise in CLI output, so fds 1 and 2 are redirected around connect and disconnect.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

_libc = ctypes.CDLL(None)


@contextlib.contextmanager
def silenced_stdout_fd() -> Iterator[None]:
    """Redirect the process's fds 1 and 2 to /dev/null for the duration (C-level prints too)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in saved:
            os.dup2(devnull, fd)
        yield
    finally:
        _libc.fflush(None)  # C stdio buffers the banner: flush it into /dev/null, not the terminal
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


with silenced_stdout_fd():
    import pybullet  # noqa: E402

p = pybullet
_open_clients: set[int] = set()


def connect_direct() -> int:
    """A new DIRECT client id (tracked, so that exit can disconnect it quietly)."""
    with silenced_stdout_fd():  # the banner is printed (buffered) at the first connect
        client = p.connect(p.DIRECT)
    if client >= 0:
        _open_clients.add(client)
    return client


def disconnect(client: int) -> None:
    """Disconnect `client`; pybullet prints its banner on disconnect, so fd 1 is silenced."""
    with silenced_stdout_fd():
        p.disconnect(physicsClientId=client)
    _open_clients.discard(client)


@atexit.register
def _disconnect_all() -> None:
    for client in list(_open_clients):
        with contextlib.suppress(Exception):
            disconnect(client)


__all__ = ["p", "silenced_stdout_fd", "connect_direct", "disconnect"]
