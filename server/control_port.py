"""The control port's socket: datagrams go straight from the loop's callback into a bounded
queue that the tick drains, with no coroutine switch per datagram.

``UdpEndpoint.recv`` costs one await per datagram, which under a flood of 30,000 datagrams a
second is a third of a core spent before any datagram is even looked at. The socket itself
still comes from :func:`dve.protocol.transport.open_unicast_socket`.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Iterable

from dve.protocol.transport import Address, open_unicast_socket


class _Queue(asyncio.DatagramProtocol):
    def __init__(self, limit: int) -> None:
        self.items: collections.deque[tuple[bytes, Address]] = collections.deque(maxlen=limit)
        self.dropped = 0
        self.errors = 0
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(self.items) == self.items.maxlen:
            self.dropped += 1
        self.items.append((data, addr))

    def error_received(self, exc: Exception) -> None:
        self.errors += 1  # e.g. ICMP port unreachable after a reply to a vanished client

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)


class ControlPort:
    """Bound UDP socket: ``items`` holds what arrived, oldest first; the oldest is dropped
    (counted in ``dropped``) when more than ``limit`` wait."""

    def __init__(self, transport: asyncio.DatagramTransport, queue: _Queue) -> None:
        self._transport = transport
        self._queue = queue
        self.items = queue.items
        host, port = transport.get_extra_info("sockname")[:2]
        self.local_address: Address = (host, port)

    @classmethod
    async def open(cls, port: int, host: str, recv_buffer: int, limit: int) -> ControlPort:
        sock = open_unicast_socket(port, host, recv_buffer)
        loop = asyncio.get_running_loop()
        try:
            transport, queue = await loop.create_datagram_endpoint(lambda: _Queue(limit),
                                                                   sock=sock)
        except BaseException:
            sock.close()
            raise
        return cls(transport, queue)

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    @property
    def errors(self) -> int:
        return self._queue.errors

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
