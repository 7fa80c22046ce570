"""Multicast memberships, one receive socket per (group, port), bound to its group.

A socket bound to the wildcard address hears unicast to its port from anywhere, and a
client that believed what came in on its group sockets believed that too (issue #24). A
socket bound to the group's address hears that group only. So each group gets its own
socket (SO_REUSEPORT lets them share the port with other receivers), which also keeps
Linux's cap on memberships per socket (``net.ipv4.igmp_max_memberships``) out of the way,
and tells the client which group each datagram came to (one anti-replay window a group).
"""

from __future__ import annotations

import contextlib
import resource
from collections.abc import Callable

from dve.protocol.transport import MulticastConfig, MulticastReceiver


class GroupSockets:
    """Joined (group, port) pairs and the receiver holding each."""

    def __init__(self, interface: str, on_open: Callable[[MulticastReceiver], None],
                 kernel_stamps: bool = False) -> None:
        self.interface = interface
        self.kernel_stamps = kernel_stamps
        self.on_open = on_open
        self.where: dict[tuple[str, int], MulticastReceiver] = {}
        #: Datagrams the queues of closed sockets had dropped (their loss still counts).
        self.retired_drops = 0

    @property
    def receivers(self) -> list[MulticastReceiver]:
        return list(self.where.values())

    async def join(self, group: str, port: int) -> None:
        if (group, port) in self.where:
            return
        config = MulticastConfig(group=group, port=port, interface=self.interface)
        receiver = await MulticastReceiver.open(config, kernel_stamps=self.kernel_stamps,
                                                bind_group=True)
        self.where[(group, port)] = receiver
        self.on_open(receiver)

    def leave(self, group: str, port: int) -> None:
        """Close the group's socket (the kernel drops its membership with it)."""
        receiver = self.where.pop((group, port), None)
        if receiver is not None:
            self.retired_drops += receiver.dropped
            receiver.close()

    @property
    def joined(self) -> frozenset[tuple[str, int]]:
        return frozenset(self.where)

    async def aclose(self) -> None:
        receivers, self.where = self.receivers, {}
        for receiver in receivers:
            await receiver.aclose()


#: Descriptors kept free for everything else a process opens (files, the control socket).
SPARE_FILES = 64


def raise_open_files_limit(sockets: int) -> None:
    """Raise the soft RLIMIT_NOFILE to the hard one when ``sockets`` more would not fit
    under it (a recorder holds every group of the plan: 513 sockets by default)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = sockets + SPARE_FILES
    if soft == resource.RLIM_INFINITY or need <= soft:
        return
    target = need if hard == resource.RLIM_INFINITY else hard
    with contextlib.suppress(ValueError, OSError):  # then opening says EMFILE, clearly
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
