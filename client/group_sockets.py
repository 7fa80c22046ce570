"""Multicast memberships spread over as many receive sockets as the kernel needs.

Linux caps the groups one socket may join (``net.ipv4.igmp_max_memberships``, 20 by
default), and a 5×5 cell neighbourhood plus the session group is already 26. So groups
are packed onto receivers bound to the same port (SO_REUSEPORT; with IP_MULTICAST_ALL off
each socket hears only its own groups), opening another when all are full.
"""

from __future__ import annotations

from collections.abc import Callable

from dve.protocol.transport import MulticastConfig, MulticastReceiver

_LIMIT_FILE = "/proc/sys/net/ipv4/igmp_max_memberships"
DEFAULT_LIMIT = 20


def membership_limit(path: str = _LIMIT_FILE) -> int:
    """Groups per socket this host allows (the Linux default where it cannot be read)."""
    try:
        with open(path) as handle:
            return max(1, int(handle.read().strip()))
    except (OSError, ValueError):
        return DEFAULT_LIMIT


class GroupSockets:
    """Joined (group, port) pairs and the receivers holding them."""

    def __init__(self, interface: str, on_open: Callable[[MulticastReceiver], None],
                 limit: int | None = None, kernel_stamps: bool = False) -> None:
        self.interface = interface
        self.kernel_stamps = kernel_stamps
        self.on_open = on_open
        self.limit = limit or membership_limit()
        self.receivers: list[MulticastReceiver] = []
        self.where: dict[tuple[str, int], MulticastReceiver] = {}

    async def join(self, group: str, port: int) -> None:
        if (group, port) in self.where:
            return
        receiver = next((r for r in self.receivers
                         if r.config.port == port and len(r.groups) < self.limit), None)
        if receiver is None:
            config = MulticastConfig(group=group, port=port, interface=self.interface)
            receiver = await MulticastReceiver.open(config, groups=(),
                                                    kernel_stamps=self.kernel_stamps)
            self.receivers.append(receiver)
            self.on_open(receiver)
        receiver.join(group)
        self.where[(group, port)] = receiver

    def leave(self, group: str, port: int) -> None:
        receiver = self.where.pop((group, port), None)
        if receiver is not None:
            receiver.leave(group)

    @property
    def joined(self) -> frozenset[tuple[str, int]]:
        return frozenset(self.where)

    async def aclose(self) -> None:
        for receiver in self.receivers:
            await receiver.aclose()
        self.receivers.clear()
        self.where.clear()
