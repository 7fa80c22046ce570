"""Network faults for a load test: packet loss and delay between the bots and the server.

Preferred: ``tc qdisc ... netem`` on the namespace's ``lo`` — but only inside a private
network namespace (never on the host's loopback, which other programs share). Where the
kernel lacks ``sch_netem`` (or outside a namespace), a relay in the load-test process does
the same in user space, the way tests/test_server_loss.py does: it forwards the control
traffic both ways and re-multicasts every server group to the same group on a mirror port,
dropping each datagram with the given probability and holding it for the delay. Bots talk
to the relay's control port and listen on the mirror port; the relay rewrites the port in
the Welcome's group plan, so the bots' cell memberships follow the mirror unchanged, and its
event source, so the bots take the relay's multicast as the server's (with a secret the
group trailers still verify: the relay forwards the bytes unchanged). Which groups to mirror
comes from that plan too (its grid and room pools, whatever the server was started with):
the first Welcome opens their mirrors before it is passed on, so no bot listens on a group
the relay does not mirror yet.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
import os
import random
import shutil
import subprocess
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any

from dve.client.errors import GroupPlanError
from dve.client.membership import pool_of, room_pool_of
from dve.protocol.codec import decode_datagram
from dve.protocol.errors import ProtocolError
from dve.protocol.extension import GroupPlan, WelcomePdu
from dve.protocol.transport import (
    Address,
    MulticastConfig,
    MulticastReceiver,
    MulticastSender,
    TransportError,
    UdpEndpoint,
    free_port,
)


def private_netns_name(registry: str = "/run/netns") -> str | None:
    """The name of the ``ip netns`` namespace this *thread* is in, None outside one (the
    host's namespace is never listed there, so netem is only ever applied inside)."""
    own = "/proc/thread-self/ns/net" if os.path.exists("/proc/thread-self/ns/net") \
        else "/proc/self/ns/net"
    try:
        mine = os.stat(own)
        entries = sorted(os.scandir(registry), key=lambda e: e.name)
    except OSError:
        return None
    for entry in entries:
        with contextlib.suppress(OSError):
            other = os.stat(entry.path)
            if (other.st_dev, other.st_ino) == (mine.st_dev, mine.st_ino):
                return entry.name
    return None


def netem_argv(loss_pct: float, delay_ms: float) -> list[str]:
    argv = ["tc", "qdisc", "replace", "dev", "lo", "root", "netem"]
    if loss_pct > 0:
        argv += ["loss", f"{loss_pct}%"]
    if delay_ms > 0:
        argv += ["delay", f"{delay_ms}ms"]
    return argv


def apply_netem(loss_pct: float, delay_ms: float) -> str | None:
    """Put netem on ``lo`` (private namespaces only); None when applied, else why not."""
    if private_netns_name() is None:
        return "not in an `ip netns` namespace (netem would hit the host's loopback)"
    if shutil.which("tc") is None:
        return "no `tc`"
    result = subprocess.run(netem_argv(loss_pct, delay_ms), capture_output=True, text=True,
                            timeout=10, check=False)
    if result.returncode != 0:
        return (result.stderr or result.stdout).strip() or f"tc exit {result.returncode}"
    return None


def clear_netem() -> None:
    subprocess.run(["tc", "qdisc", "del", "dev", "lo", "root"], capture_output=True,
                   timeout=10, check=False)


def rewrite_welcome(datagram: bytes, port: int, source: str) -> bytes:
    """The datagram with any Welcome's group-plan port set to ``port`` and its event source
    to ``source`` (``HOST:PORT``); anything else unchanged."""
    try:
        pdus = decode_datagram(datagram)
    except ProtocolError:
        return datagram
    if not any(isinstance(p, WelcomePdu) for p in pdus):
        return datagram
    out = [dataclasses.replace(p, group_plan=dataclasses.replace(p.group_plan, port=port),
                               event_source=source)
           if isinstance(p, WelcomePdu) else p for p in pdus]
    return b"".join(p.encode() for p in out)


def welcome_plan(datagram: bytes) -> GroupPlan | None:
    """The group plan of a Welcome in the datagram; None for anything else."""
    try:
        pdus = decode_datagram(datagram)
    except ProtocolError:
        return None
    return next((p.group_plan for p in pdus if isinstance(p, WelcomePdu)), None)


def plan_groups(plan: GroupPlan) -> list[str]:
    """Every group a plan's server publishes on: its grid pool, then its room pool."""
    return [str(a) for pool in (pool_of(plan), room_pool_of(plan))
            for a in ipaddress.IPv4Network(pool.network)]


class LossyRelay:
    """User-space loss and delay between bots and one server (see the module docstring)."""

    def __init__(self, server: Address, session_group: str, multicast_port: int,
                 loss_pct: float, delay_ms: float, seed: int = 6) -> None:
        self.server = server
        self.session_group = session_group
        self.multicast_port = multicast_port
        self.loss = loss_pct / 100.0
        self.delay = delay_ms / 1000.0
        self.random = random.Random(seed)
        #: Mirrored groups: the session group, then the pools of the first Welcome's plan.
        self.groups: list[str] = []
        self.dropped = self.passed = 0
        self.front_port = 0
        self.mirror_port = 0
        self.mirror_source = ""  # HOST:PORT the mirror multicasts from
        self._pending: set[asyncio.Task[Any]] = set()
        self._mirroring = asyncio.Lock()
        self._mirrored: set[str] = set()
        self._plans: set[GroupPlan] = set()
        self._receivers: list[MulticastReceiver] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._sender: MulticastSender | None = None
        self._listen: MulticastConfig | None = None

    def _keep(self) -> bool:
        if self.random.random() < self.loss:
            self.dropped += 1
            return False
        self.passed += 1
        return True

    def _forward(self, send: Callable[[], Coroutine[Any, Any, Any]]) -> None:
        """Send after the delay, unless the dice drop it."""
        if not self._keep():
            return

        async def later() -> None:
            if self.delay:
                await asyncio.sleep(self.delay)
            with contextlib.suppress(TransportError):
                await send()

        task = asyncio.get_running_loop().create_task(later())
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)

    async def _mirror(self, receiver: MulticastReceiver, sender: MulticastSender,
                      group: str) -> None:
        """One group (one socket each: a datagram does not say which group it came to)."""
        while True:
            data, _ = await receiver.recv()
            self._forward(lambda d=data: sender.send([d], group))

    async def _mirror_plan(self, plan: GroupPlan) -> None:
        """Mirror every group of ``plan`` (once per plan: every bot's Welcome has the same)."""
        if plan in self._plans:
            return
        with contextlib.suppress(GroupPlanError):  # the bot refuses such a plan itself
            await self._mirror_groups(plan_groups(plan))
        self._plans.add(plan)

    async def _mirror_groups(self, groups: list[str]) -> None:
        """Start mirroring each of ``groups`` not mirrored yet (one caller at a time: a
        Welcome waits until its plan's groups all are)."""
        assert self._sender is not None and self._listen is not None
        async with self._mirroring:
            for group in groups:
                if group in self._mirrored:
                    continue
                self._mirrored.add(group)
                self._receivers.append(await MulticastReceiver.open(self._listen, [group]))
                self.groups.append(group)
                self._tasks.append(asyncio.create_task(
                    self._mirror(self._receivers[-1], self._sender, group)))

    async def _upstream(self, front: UdpEndpoint, backs: dict[Address, UdpEndpoint]) -> None:
        """Bot -> server; each bot gets its own back socket, so answers find their way."""
        while True:
            data, bot = await front.recv()
            back = backs.get(bot)
            if back is None:
                back = backs[bot] = await UdpEndpoint.open(0, front.local_address[0])
                self._tasks.append(asyncio.create_task(self._downstream(front, back, bot)))
            self._forward(lambda d=data, b=back: b.send([d], self.server))

    async def _downstream(self, front: UdpEndpoint, back: UdpEndpoint, bot: Address) -> None:
        while True:
            data, _ = await back.recv()
            plan = welcome_plan(data)
            if plan is not None:
                await self._mirror_plan(plan)
            data = rewrite_welcome(data, self.mirror_port, self.mirror_source)
            self._forward(lambda d=data: front.send([d], bot))

    @contextlib.asynccontextmanager
    async def running(self, host: str = "127.0.0.1") -> AsyncIterator[LossyRelay]:
        """Relay while the body runs: ``front_port`` for control, ``mirror_port`` to listen."""
        front = await UdpEndpoint.open(0, host)
        self.front_port = front.local_address[1]
        self.mirror_port = free_port()
        self._sender = sender = await MulticastSender.open(
            MulticastConfig(interface=host, port=self.mirror_port))
        self.mirror_source = "{}:{}".format(*sender.local_address)
        self._listen = MulticastConfig(group=self.session_group, port=self.multicast_port,
                                       interface=host)
        backs: dict[Address, UdpEndpoint] = {}
        try:
            await self._mirror_groups([self.session_group])
            self._tasks.append(asyncio.create_task(self._upstream(front, backs)))
            yield self
        finally:
            for task in [*self._tasks, *self._pending]:
                task.cancel()
            await asyncio.gather(*self._tasks, *self._pending, return_exceptions=True)
            for endpoint in (front, sender, *self._receivers, *backs.values()):
                await endpoint.aclose()
