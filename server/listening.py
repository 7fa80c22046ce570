"""The server's listening ports, bound before anything slow happens.

``dve server`` binds its control (UDP), snapshot (TCP) and metrics (TCP) ports first, before
it loads the world, so a port that another process holds fails the start at once, with a
message that names the port, what it is for and the flag that moves it (as ``dve demo``
says it for the viewer's port), instead of a bare ``[Errno 98]`` after the world loaded.
"""

from __future__ import annotations

import errno
import socket
from collections.abc import Callable
from dataclasses import dataclass

from dve.protocol.transport import check_interface, open_unicast_socket

#: The listen backlog asyncio's own servers use.
BACKLOG = 100
#: Kernel receive buffer for the control port: absorbs bursts while a tick computes
#: (the kernel caps it at net.core.rmem_max).
CONTROL_RECV_BUFFER = 4 << 20


class PortUnavailable(RuntimeError):
    """A port the server must listen on cannot be bound (in use, not permitted, ...)."""


def _bind(what: str, flag: str, port: int, host: str,
          make: Callable[[], socket.socket]) -> socket.socket:
    """``make()``'s socket, or :class:`PortUnavailable` naming the port and its flag."""
    try:
        return make()
    except OSError as exc:  # TransportError too: it keeps the errno
        if exc.errno == errno.EADDRINUSE:
            problem = "is in use (another dve server?)"
        elif exc.errno == errno.EACCES:
            problem = "is not permitted to this user"
        else:
            problem = f"cannot be bound ({exc.strerror or exc})"
        raise PortUnavailable(f"the {what} port {host}:{port} {problem}: give {flag} N"
                              ) from exc


def _tcp_listener(host: str, port: int) -> socket.socket:
    sock = socket.create_server((check_interface(host), port), backlog=BACKLOG)
    sock.setblocking(False)
    return sock


@dataclass
class ListeningSockets:
    """The bound sockets :class:`dve.server.daemon.Daemon` serves on."""

    control: socket.socket
    snapshots: socket.socket
    metrics: socket.socket | None

    @classmethod
    def bind(cls, host: str, control_port: int, snapshot_port: int, metrics_port: int,
             control_recv_buffer: int = CONTROL_RECV_BUFFER) -> ListeningSockets:
        """Bind all of them (``metrics_port`` 0: no metrics); on a failure none stays open."""
        opened: list[socket.socket] = []
        try:
            opened.append(_bind("control", "--control-port", control_port, host,
                                lambda: open_unicast_socket(control_port, host,
                                                            control_recv_buffer)))
            opened.append(_bind("snapshot", "--snapshot-port", snapshot_port, host,
                                lambda: _tcp_listener(host, snapshot_port)))
            if metrics_port:
                opened.append(_bind("metrics", "--metrics-port", metrics_port, host,
                                    lambda: _tcp_listener(host, metrics_port)))
        except BaseException:
            for sock in opened:
                sock.close()
            raise
        return cls(opened[0], opened[1], opened[2] if metrics_port else None)

    def close(self) -> None:
        """Close what nobody took over (a start that failed after binding)."""
        for sock in (self.control, self.snapshots, self.metrics):
            if sock is not None:
                sock.close()
