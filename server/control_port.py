"""The control port's socket: datagrams go straight from the loop's callback into a bounded
queue that the tick drains, with no coroutine switch per datagram. The queue is fair between
sources (:class:`dve.server.fair_queue.FairQueue`): one flooding sender cannot delay the
others' heartbeats.

``UdpEndpoint.recv`` costs one await per datagram, which under a flood of 30,000 datagrams a
second is a third of a core spent before any datagram is even looked at. The socket itself
still comes from :func:`dve.protocol.transport.open_unicast_socket`.

The kernel's socket buffer is a single FIFO too, and the loop reads only a few dozen
datagrams from it per turn: behind a tick that runs late, a flood fills it (megabytes)
and everyone's datagrams wait there, or are dropped, in arrival order. So before each
drain the tick empties the buffer into the fair queue (:meth:`ControlPort.pull`).
"""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Iterable

from dve.protocol.transport import Address, open_unicast_socket
from dve.server.fair_queue import FairQueue

#: Datagrams one source may have waiting (a quarter of the default inbox: a burst that
#: its session's rate limit refuses is still read and counted there), and sources with
#: datagrams waiting at once (well above ``max_clients`` plus joiners).
PER_SOURCE_LIMIT = 4096
MAX_SOURCES = 2048
#: Bytes read per datagram: anything larger is truncated and refused later as oversize.
_RECV_SIZE = 65535


class _Queue(asyncio.DatagramProtocol):
    def __init__(self, limit: int) -> None:
        self.items = FairQueue(limit, min(limit, PER_SOURCE_LIMIT), MAX_SOURCES)
        self.errors = 0
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.items.append((data, addr))

    def error_received(self, exc: Exception) -> None:
        self.errors += 1  # e.g. ICMP port unreachable after a reply to a vanished client

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)


class ControlPort:
    """Bound UDP socket: ``items`` holds what arrived, ``popleft`` taking one datagram per
    source in turn; at most ``limit`` wait, the heaviest sender's oldest is dropped
    (counted in ``dropped``, by reason in ``items.drops``)."""

    def __init__(self, transport: asyncio.DatagramTransport, queue: _Queue,
                 sock: socket.socket) -> None:
        self._transport = transport
        self._queue = queue
        self._sock = sock
        self.items = queue.items
        host, port = transport.get_extra_info("sockname")[:2]
        self.local_address: Address = (host, port)

    @classmethod
    async def open(cls, port: int, host: str, recv_buffer: int, limit: int) -> ControlPort:
        return await cls.on(open_unicast_socket(port, host, recv_buffer), limit)

    @classmethod
    async def on(cls, sock: socket.socket, limit: int) -> ControlPort:
        """Serve on a UDP socket bound already (the server binds before it loads the
        world); the port owns it from here, closed with it or on a failure."""
        loop = asyncio.get_running_loop()
        try:
            transport, queue = await loop.create_datagram_endpoint(lambda: _Queue(limit),
                                                                   sock=sock)
        except BaseException:
            sock.close()
            raise
        return cls(transport, queue, sock)

    @property
    def dropped(self) -> int:
        return self._queue.items.dropped

    @property
    def errors(self) -> int:
        return self._queue.errors

    def pull(self, limit: int) -> int:
        """Move up to ``limit`` datagrams from the kernel's buffer into :attr:`items` (the
        loop's own reader shares the socket: whoever reads first gets a datagram)."""
        recv, append = self._sock.recvfrom, self.items.append
        for pulled in range(limit):
            try:
                data, addr = recv(_RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return pulled
            except OSError:
                self._queue.errors += 1  # a pending ICMP error, as error_received counts
                return pulled
            append((data, addr[:2]))
        return limit

    def send(self, datagrams: Iterable[bytes], address: Address) -> int:
        """Queue datagrams to ``address`` (the loop writes them; never blocks the tick)."""
        count = 0
        for datagram in datagrams:
            self._transport.sendto(datagram, address)
            count += 1
        return count

    async def aclose(self) -> None:
        self._transport.close()
        await self._queue.closed
