"""UDP transport: the one place in ``dve.protocol`` that opens sockets.

DIS traffic is UDP multicast (port 3000 by convention); a receiver joins the groups
it is interested in, a sender writes bundled datagrams to a group. Unicast UDP is
here too, for the few replies that go to one host.

Both ends of a session also share the server's side of it here: the control port's fair,
bounded datagram reader (:class:`ControlPort`) and the late-join TCP stream's transport
(:class:`LateJoinService`), used by the server and by a replay's stand-in server alike.

Why plain ``loop.create_datagram_endpoint(sock=...)`` and not asyncio-dgram: multicast
needs socket options set *before* ``bind`` (SO_REUSEADDR/SO_REUSEPORT, SO_RCVBUF) and
membership changes on the live socket (IP_ADD/DROP_MEMBERSHIP), so we build the socket
ourselves either way. asyncio-dgram's stream then adds an unbounded receive queue (a
flood would grow memory without limit) and reports OS errors on a later, unrelated
call. A small protocol class of our own keeps a bounded queue that drops the *oldest*
datagram (for state updates the newest matters most), counts the drops, and turns
every OS error into :class:`TransportError` naming the address involved. It works the
same on asyncio's loop and on uvloop: both keep the socket object we pass (same fd), so
membership calls on it act on the live endpoint. uvloop is picked by the program's entry
point (:func:`new_event_loop` as ``asyncio.Runner(loop_factory=...)``), never installed
globally from here; this module keeps no global state.

Safety defaults: groups in the administratively scoped 239.255.0.0/16, interface
127.0.0.1, TTL 0 (a multicast datagram with TTL 0 never leaves the host) and multicast
loopback on, so local processes still hear each other. A TTL above 0 is refused unless
the configuration says ``allow_ttl=True``. (On the ``lo`` device itself Linux delivers
multicast back to local members whatever IP_MULTICAST_LOOP says, since the device loops
every packet; the option matters on real interfaces.)
"""

from __future__ import annotations

import asyncio
import collections
import fcntl
import functools
import ipaddress
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from dve.protocol.address import Address
from dve.protocol.fair_queue import FairQueue
from dve.protocol.frames import FRAME_LENGTH
from dve.protocol.late_join_request import SnapshotRequestError

Datagram = bytes | bytearray | memoryview

#: DIS's conventional UDP port.
DIS_PORT = 3000
#: Administratively scoped IPv4 multicast (RFC 2365 "local scope"); dve's groups live here.
LOCAL_SCOPE = ipaddress.IPv4Network("239.255.0.0/16")
DEFAULT_GROUP = "239.255.0.1"
DEFAULT_INTERFACE = "127.0.0.1"
#: Receive buffer asked of the kernel (it caps the request at net.core.rmem_max).
DEFAULT_RECV_BUFFER = 1 << 20
#: Datagrams held for a slow reader before the oldest is dropped.
DEFAULT_QUEUE_LIMIT = 4096
#: Linux's ioctl for the receive time of the last datagram read (a struct timeval).
_SIOCGSTAMP = 0x8906
_STAMP = bytes(struct.calcsize("@ll"))

_MULTICAST = ipaddress.IPv4Network("224.0.0.0/4")
# Linux delivers a multicast datagram to every socket bound to the port whose host has
# joined the group, unless IP_MULTICAST_ALL is 0 (Python's socket module lacks the name).
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)


class TransportError(OSError):
    """An OS-level socket failure, with the address it concerned in the message.

    A subclass of :class:`OSError`, so ``errno`` is kept and ``except OSError`` still
    catches it; ``address`` is the endpoint or group the operation was about.
    """

    def __init__(self, message: str, address: object = None, errno: int | None = None) -> None:
        if errno is None:
            super().__init__(message)
        else:
            super().__init__(errno, message)
        self.address = address


def _wrap(exc: OSError, what: str, address: object) -> TransportError:
    reason = exc.strerror or str(exc) or type(exc).__name__
    return TransportError(f"{what}: {reason}", address=address, errno=exc.errno)


@functools.lru_cache(maxsize=4096)
def check_group(group: str) -> str:
    """Return ``group`` in canonical form; raise ValueError unless it is IPv4 multicast.

    Memoized: the server checks the group of every send, a few hundred a tick, and a
    parse of the address costs more than the send's own Python work."""
    try:
        address = ipaddress.IPv4Address(group)
    except ValueError as exc:
        raise ValueError(f"multicast group {group!r} is not an IPv4 address") from exc
    if address not in _MULTICAST:
        raise ValueError(f"{group} is not an IPv4 multicast group (224.0.0.0/4)")
    return str(address)


def check_interface(interface: str) -> str:
    """Return an interface *address* in canonical form; multicast is not an interface."""
    try:
        address = ipaddress.IPv4Address(interface)
    except ValueError as exc:
        raise ValueError(f"interface {interface!r} is not an IPv4 address") from exc
    if address in _MULTICAST:
        raise ValueError(f"interface address {interface} is a multicast group")
    return str(address)


def _check_port(port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port {port!r} outside 0..65535")
    return port


@dataclass(frozen=True, slots=True)
class MulticastConfig:
    """Where and how dve multicasts; checked on construction, immutable afterwards.

    ``port`` 0 asks the kernel for a free port (tests, unicast); ``allow_ttl`` must be
    set to send with a TTL above 0, i.e. to let datagrams leave the host.
    """

    group: str = DEFAULT_GROUP
    port: int = DIS_PORT
    interface: str = DEFAULT_INTERFACE
    ttl: int = 0
    loopback: bool = True
    reuse_port: bool = True
    recv_buffer: int = DEFAULT_RECV_BUFFER
    allow_ttl: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "group", check_group(self.group))
        object.__setattr__(self, "interface", check_interface(self.interface))
        _check_port(self.port)
        if isinstance(self.ttl, bool) or not isinstance(self.ttl, int) or not 0 <= self.ttl <= 255:
            raise ValueError(f"TTL {self.ttl!r} outside 0..255")
        if self.ttl > 0 and not self.allow_ttl:
            raise ValueError(
                f"TTL {self.ttl} would let multicast leave the host; set allow_ttl=True to permit"
            )
        if isinstance(self.recv_buffer, bool) or not isinstance(self.recv_buffer, int):
            raise ValueError(f"receive buffer {self.recv_buffer!r} is not an integer")
        if self.recv_buffer <= 0:
            raise ValueError(f"receive buffer {self.recv_buffer} must be positive")


def new_event_loop() -> asyncio.AbstractEventLoop:
    """A fresh event loop, uvloop's where installed; use as ``Runner(loop_factory=...)``."""
    try:
        import uvloop
    except ImportError:
        return asyncio.new_event_loop()
    return uvloop.new_event_loop()


# --- plain sockets ------------------------------------------------------------------


def _ip_mreq(group: str, interface: str) -> bytes:
    return socket.inet_aton(group) + socket.inet_aton(interface)


def join_group(sock: socket.socket, group: str, interface: str = DEFAULT_INTERFACE) -> None:
    """IP_ADD_MEMBERSHIP of ``group`` on the interface with address ``interface``."""
    _membership(sock, socket.IP_ADD_MEMBERSHIP, "join", group, interface)


def leave_group(sock: socket.socket, group: str, interface: str = DEFAULT_INTERFACE) -> None:
    """IP_DROP_MEMBERSHIP of ``group`` on the interface with address ``interface``."""
    _membership(sock, socket.IP_DROP_MEMBERSHIP, "leave", group, interface)


def _membership(sock: socket.socket, option: int, verb: str, group: str, interface: str) -> None:
    group, interface = check_group(group), check_interface(interface)
    try:
        sock.setsockopt(socket.IPPROTO_IP, option, _ip_mreq(group, interface))
    except OSError as exc:
        raise _wrap(exc, f"cannot {verb} {group} on interface {interface}", group) from exc


def open_receive_socket(config: MulticastConfig, bind_group: bool = False) -> socket.socket:
    """A non-blocking UDP socket bound to ``("0.0.0.0", config.port)``, no groups joined;
    with ``bind_group`` bound to ``(config.group, config.port)`` instead.

    The wildcard address can hold many groups, since a multicast datagram's destination is
    the group, not an interface address; IP_MULTICAST_ALL=0 then limits it to the groups
    *this* socket joins. But unicast to the port from anywhere reaches it too. A socket
    bound to its group hears that group only, never unicast: what a client that trusts
    its groups needs (one socket per group). SO_REUSEADDR (and SO_REUSEPORT if
    configured) let several receivers share the DIS port; each of them gets every
    multicast datagram of its group.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    where = (config.group if bind_group else "0.0.0.0", config.port)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if config.reuse_port and hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, config.recv_buffer)
        if sys.platform == "linux":
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        sock.bind(where)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise _wrap(exc, f"cannot open multicast receiver on {where[0]}:{where[1]}", where) from exc
    return sock


def open_send_socket(config: MulticastConfig) -> socket.socket:
    """A non-blocking UDP socket bound to ``(config.interface, 0)`` that multicasts.

    IP_MULTICAST_IF picks the outgoing interface by address, IP_MULTICAST_TTL keeps
    datagrams on the host at TTL 0, IP_MULTICAST_LOOP lets local receivers hear them.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    where = (config.interface, 0)
    try:
        sock.setsockopt(
            socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(config.interface)
        )
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, config.ttl)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, int(config.loopback))
        sock.bind(where)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise _wrap(exc, f"cannot open multicast sender on {where[0]}", where) from exc
    return sock


def free_port(kind: int = socket.SOCK_DGRAM, host: str = "127.0.0.1") -> int:
    """A port the kernel has free right now (UDP or TCP), for a child process to bind:
    closed again before it is used, so another process could still take it first."""
    with socket.socket(socket.AF_INET, kind) as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def open_unicast_socket(
    port: int = 0, host: str = DEFAULT_INTERFACE, recv_buffer: int | None = None
) -> socket.socket:
    """A non-blocking UDP socket bound to ``(host, port)``; port 0 picks a free one."""
    _check_port(port)
    host = check_interface(host)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        if recv_buffer is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer)
        sock.bind((host, port))
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise _wrap(exc, f"cannot bind UDP socket to {host}:{port}", (host, port)) from exc
    return sock


# --- asyncio endpoints --------------------------------------------------------------


class _Inbox(asyncio.DatagramProtocol):
    """Bounded queue between the loop's callbacks and ``await recv()``; each datagram comes
    with the monotonic time it arrived (see :meth:`_Endpoint.recv_stamped`)."""

    def __init__(self, limit: int, kernel_stamps: bool = False) -> None:
        if limit <= 0:
            raise ValueError(f"queue limit {limit} must be positive")
        self.items: collections.deque[tuple[bytes, Address, float]] = collections.deque(
            maxlen=limit)
        self._kernel_stamps = kernel_stamps
        self._fd = -1
        self.dropped = 0
        self.error: OSError | None = None
        self.lost: asyncio.Future[None] | None = None
        self._waiters: set[asyncio.Future[None]] = set()
        self._writable = asyncio.Event()
        self._writable.set()

    def _wake(self) -> None:
        for waiter in self._waiters:
            if not waiter.done():
                waiter.set_result(None)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.lost = asyncio.get_running_loop().create_future()
        sock = transport.get_extra_info("socket")
        if self._kernel_stamps and sock is not None:
            self._fd = sock.fileno()

    def datagram_received(self, data: bytes, addr: Address) -> None:
        if len(self.items) == self.items.maxlen:
            self.dropped += 1
        self.items.append((data, (addr[0], addr[1]), self._arrival()))
        self._wake()

    def _arrival(self) -> float:
        """When the datagram just read reached the socket: the kernel's receive stamp
        (``SIOCGSTAMP``: the loop reads and hands over one datagram at a time) where
        asked for, else now. The stamp is wall-clock time, so it is taken as an age."""
        now = time.monotonic()
        if self._fd < 0:
            return now
        try:
            sec, usec = struct.unpack("@ll", fcntl.ioctl(self._fd, _SIOCGSTAMP, _STAMP))
        except OSError:
            return now  # no stamp yet (the first call turns stamping on)
        return now - max(0.0, time.time() - (sec + usec * 1e-6))

    def error_received(self, exc: Exception) -> None:
        if isinstance(exc, OSError):
            self.error = exc
        self._wake()

    def connection_lost(self, exc: Exception | None) -> None:
        if isinstance(exc, OSError):
            self.error = exc
        if self.lost is not None and not self.lost.done():
            self.lost.set_result(None)
        self._writable.set()
        self._wake()

    def pause_writing(self) -> None:
        self._writable.clear()

    def resume_writing(self) -> None:
        self._writable.set()

    def take_error(self) -> OSError | None:
        error, self.error = self.error, None
        return error

    async def wait(self) -> None:
        """Until something arrives or changes; any number of readers may wait."""
        waiter: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiters.add(waiter)
        try:
            await waiter
        finally:
            self._waiters.discard(waiter)

    async def writable(self) -> None:
        await self._writable.wait()


async def _attach(
    sock: socket.socket, queue_limit: int, kernel_stamps: bool = False
) -> tuple[asyncio.DatagramTransport, _Inbox]:
    """Hand ``sock`` to the running loop; the socket is closed if that fails."""
    try:
        return await asyncio.get_running_loop().create_datagram_endpoint(
            lambda: _Inbox(queue_limit, kernel_stamps), sock=sock
        )
    except BaseException:
        sock.close()
        raise


class _Endpoint:
    """A bound UDP socket on the running loop: send lists of datagrams, receive one."""

    def __init__(self, sock: socket.socket, transport: asyncio.DatagramTransport, inbox: _Inbox):
        self._sock = sock
        self._transport = transport
        self._inbox = inbox
        host, port = sock.getsockname()[:2]
        self._local: Address = (host, port)
        self._name = f"{host}:{port}"

    @property
    def local_address(self) -> Address:
        """The (address, port) the socket is bound to; the port is real even if 0 was asked."""
        return self._local

    @property
    def dropped(self) -> int:
        """Datagrams discarded because the reader fell more than the queue limit behind."""
        return self._inbox.dropped

    @property
    def closed(self) -> bool:
        return self._transport.is_closing()

    def _raise_pending(self, what: str, address: object) -> None:
        error = self._inbox.take_error()
        if error is not None:
            raise _wrap(error, what, address) from error

    async def _send_to(self, datagrams: Iterable[Datagram], address: Address) -> int:
        if isinstance(datagrams, bytes | bytearray | memoryview):
            raise TypeError("send takes a list of datagrams, not one bytes object")
        where = f"send from {self._name} to {address[0]}:{address[1]}"
        count = 0
        for datagram in datagrams:
            if self._transport.is_closing():
                raise TransportError(f"{where}: endpoint is closed", address=address)
            if not len(datagram):
                raise ValueError("an empty datagram cannot be sent")
            self._transport.sendto(datagram, address)
            self._raise_pending(where, address)
            count += 1
        await self._inbox.writable()
        self._raise_pending(where, address)
        return count

    async def recv(self) -> tuple[bytes, Address]:
        """The next datagram and its sender's (address, port); bound it with wait_for."""
        data, sender, _ = await self.recv_stamped()
        return data, sender

    async def recv_stamped(self) -> tuple[bytes, Address, float]:
        """The next datagram, its sender and the ``time.monotonic()`` it arrived: when the
        loop read it, or when the kernel received it on sockets opened with
        ``kernel_stamps`` (a busy reader's backlog then does not count)."""
        inbox = self._inbox
        while True:
            self._raise_pending(f"receive on {self._name}", self.local_address)
            if inbox.items:
                return inbox.items.popleft()
            if self._transport.is_closing():
                raise TransportError(f"receive on {self._name}: endpoint is closed")
            await inbox.wait()

    def close(self) -> None:
        """Close the socket (the loop finishes it on its next turn)."""
        self._transport.close()

    async def aclose(self) -> None:
        """Close and wait until the loop has released the socket."""
        self.close()
        if self._inbox.lost is not None:
            await asyncio.shield(self._inbox.lost)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()


class _MulticastEndpoint(_Endpoint):
    """An endpoint that knows its multicast configuration (port, interface, group)."""

    def __init__(
        self,
        sock: socket.socket,
        transport: asyncio.DatagramTransport,
        inbox: _Inbox,
        config: MulticastConfig,
    ) -> None:
        super().__init__(sock, transport, inbox)
        self.config = config


class MulticastReceiver(_MulticastEndpoint):
    """Receives datagrams for the groups it has joined, on ``config.port``.

    Memberships are tracked per (group, interface): joining twice and leaving a group
    never joined are no-ops, so callers can apply interest changes without bookkeeping.
    Opened with ``bind_group``, it is bound to ``config.group`` and holds that group only
    (unicast to the port never reaches it).
    """

    def __init__(
        self,
        sock: socket.socket,
        transport: asyncio.DatagramTransport,
        inbox: _Inbox,
        config: MulticastConfig,
    ) -> None:
        super().__init__(sock, transport, inbox, config)
        self._memberships: set[tuple[str, str]] = set()
        self.bound_group = sock.getsockname()[0] == config.group

    @classmethod
    async def open(
        cls,
        config: MulticastConfig | None = None,
        groups: Iterable[str] | None = None,
        *,
        queue_limit: int = DEFAULT_QUEUE_LIMIT,
        kernel_stamps: bool = False,
        bind_group: bool = False,
    ) -> MulticastReceiver:
        """Bind on the running loop and join ``groups`` (default: ``config.group``);
        ``kernel_stamps`` times arrivals by the kernel (one ``ioctl`` a datagram);
        ``bind_group`` binds the socket to ``config.group`` (see the class)."""
        config = config or MulticastConfig()
        sock = open_receive_socket(config, bind_group)
        transport, inbox = await _attach(sock, queue_limit, kernel_stamps)
        receiver = cls(sock, transport, inbox, config)
        try:
            for group in (config.group,) if groups is None else groups:
                receiver.join(group)
        except BaseException:
            await receiver.aclose()
            raise
        return receiver

    @property
    def memberships(self) -> frozenset[tuple[str, str]]:
        """The (group, interface address) pairs currently joined."""
        return frozenset(self._memberships)

    @property
    def groups(self) -> frozenset[str]:
        """The groups joined, on any interface."""
        return frozenset(group for group, _ in self._memberships)

    @property
    def recv_buffer_size(self) -> int:
        """The receive buffer the kernel granted (Linux reports twice the request)."""
        return self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def join(self, group: str, interface: str | None = None) -> bool:
        """Join ``group`` on ``interface`` (default ``config.interface``); False if already in."""
        key = (check_group(group), check_interface(interface or self.config.interface))
        if key in self._memberships:
            return False
        if self.bound_group and key[0] != self.config.group:
            raise ValueError(f"receiver bound to {self.config.group} cannot hear {key[0]}")
        if self.closed:
            raise TransportError(f"cannot join {key[0]}: receiver is closed", address=key[0])
        join_group(self._sock, *key)
        self._memberships.add(key)
        return True

    def leave(self, group: str, interface: str | None = None) -> bool:
        """Leave ``group`` on ``interface``; False if it was not joined."""
        key = (check_group(group), check_interface(interface or self.config.interface))
        if key not in self._memberships:
            return False
        self._memberships.discard(key)
        if not self.closed:
            leave_group(self._sock, *key)
        return True

    def close(self) -> None:
        """Close the socket; the kernel drops its memberships with it."""
        self._memberships.clear()
        super().close()


class MulticastSender(_MulticastEndpoint):
    """Sends datagrams to multicast groups on ``config.port``, via ``config.interface``."""

    @classmethod
    async def open(
        cls, config: MulticastConfig | None = None, *, queue_limit: int = DEFAULT_QUEUE_LIMIT
    ) -> MulticastSender:
        """Open on the running loop (unicast replies to it can be read with ``recv``)."""
        config = config or MulticastConfig()
        sock = open_send_socket(config)
        transport, inbox = await _attach(sock, queue_limit)
        return cls(sock, transport, inbox, config)

    async def send(self, datagrams: Iterable[Datagram], group: str | None = None) -> int:
        """Send each datagram to ``(group, config.port)``; returns how many were sent.

        Waits while the loop's write buffer is over its high-water mark, so a burst of
        bundles cannot pile up in memory.
        """
        target = check_group(group) if group is not None else self.config.group
        return await self._send_to(datagrams, (target, self.config.port))


class UdpEndpoint(_Endpoint):
    """A unicast UDP socket bound to a local address (127.0.0.1 by default)."""

    @classmethod
    async def open(
        cls,
        port: int = 0,
        host: str = DEFAULT_INTERFACE,
        *,
        recv_buffer: int | None = None,
        queue_limit: int = DEFAULT_QUEUE_LIMIT,
    ) -> UdpEndpoint:
        """Bind ``(host, port)`` on the running loop; port 0 picks a free port."""
        sock = open_unicast_socket(port, host, recv_buffer)
        transport, inbox = await _attach(sock, queue_limit)
        return cls(sock, transport, inbox)

    async def send(self, datagrams: Iterable[Datagram], address: Address) -> int:
        """Send each datagram to ``address`` (IPv4, port); returns how many were sent."""
        host, port = address
        return await self._send_to(datagrams, (check_interface(host), _check_port(port)))


# ------------------------------------------------------------------ the control port
# Datagrams go straight from the loop's callback into a bounded queue that the reader
# drains, with no coroutine switch per datagram. The queue is fair between sources
# (:class:`dve.protocol.fair_queue.FairQueue`): one flooding sender cannot delay the
# others' heartbeats. ``UdpEndpoint.recv`` costs one await per datagram, which under a
# flood of 30,000 datagrams a second is a third of a core spent before any datagram is
# even looked at. The kernel's socket buffer is a single FIFO too, and the loop reads
# only a few dozen datagrams from it per turn: behind a tick that runs late, a flood
# fills it (megabytes) and everyone's datagrams wait there, or are dropped, in arrival
# order. So before each drain the server's tick empties the buffer into the fair queue
# (:meth:`ControlPort.pull`). The server and a replay's stand-in server both serve on it.

#: Datagrams one source may have waiting (a quarter of the default inbox: a burst that
#: its session's rate limit refuses is still read and counted there), and sources with
#: datagrams waiting at once (well above ``max_clients`` plus joiners).
PER_SOURCE_LIMIT = 4096
MAX_SOURCES = 2048
#: Bytes read per datagram: anything larger is truncated and refused later as oversize.
_RECV_SIZE = 65535


class _ControlQueue(asyncio.DatagramProtocol):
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

    def __init__(self, transport: asyncio.DatagramTransport, queue: _ControlQueue,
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
            transport, queue = await loop.create_datagram_endpoint(
                lambda: _ControlQueue(limit), sock=sock)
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


# ------------------------------------------------------------------ the late-join stream
#: The request frame's largest length (a token, or a token, counter and mac).
MAX_REQUEST_FRAME = 256
#: Each read of the request and the whole write of the answer must finish within this.
REQUEST_TIMEOUT_S = 5.0


@dataclass
class LateJoinService:
    """The TCP late-join stream (docs/SESSION_PROTOCOL.md): per connection, read one
    length-prefixed request frame, hand it to ``build`` and write the frames it returns.

    This is only the stream's transport (the request read, the answer written, the
    time-outs); who may have a snapshot and what it holds is ``build``'s business, so the
    server and a replay's stand-in server share it. ``build`` answers None for an unknown
    token and raises :class:`SnapshotRequestError` for a request that does not
    authenticate; every refusal is counted through ``on_reject`` by reason.
    """

    build: Callable[[bytes], list[bytes] | None]
    on_reject: Callable[[str], None]

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """One connection (``asyncio.start_server``'s callback); it is closed after."""
        try:
            length = FRAME_LENGTH.unpack(await asyncio.wait_for(reader.readexactly(4),
                                                                REQUEST_TIMEOUT_S))[0]
            if length > MAX_REQUEST_FRAME:
                self.on_reject("snapshot_bad_request")
                return
            request = await asyncio.wait_for(reader.readexactly(length), REQUEST_TIMEOUT_S)
            try:
                frames = self.build(request)
            except SnapshotRequestError as exc:
                self.on_reject(exc.reason)
                return
            if frames is None:
                self.on_reject("snapshot_unknown_token")
                return
            writer.writelines(frames)
            await asyncio.wait_for(writer.drain(), REQUEST_TIMEOUT_S)
        except (TimeoutError, asyncio.IncompleteReadError, ConnectionError):
            self.on_reject("snapshot_connection")
        finally:
            writer.close()


__all__ = [
    "DEFAULT_GROUP",
    "DEFAULT_INTERFACE",
    "DEFAULT_QUEUE_LIMIT",
    "DEFAULT_RECV_BUFFER",
    "DIS_PORT",
    "LOCAL_SCOPE",
    "Address",
    "ControlPort",
    "Datagram",
    "LateJoinService",
    "MulticastConfig",
    "MulticastReceiver",
    "MulticastSender",
    "TransportError",
    "UdpEndpoint",
    "check_group",
    "check_interface",
    "join_group",
    "leave_group",
    "new_event_loop",
    "open_receive_socket",
    "open_send_socket",
    "open_unicast_socket",
]
