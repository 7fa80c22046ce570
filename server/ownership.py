"""Object ownership: the Mu3D-style lock of seed §10.2.6 — one owner at a time.

The world's ``owner`` column holds the owning client's site (-1 = the server). Only dynamic,
server-owned objects can be granted; avatars belong to their clients' sessions already and
statics never move.
"""

from __future__ import annotations

from dataclasses import dataclass

from dve.sim import BodyKind, World

SERVER_OWNER = -1


@dataclass(frozen=True)
class Grant:
    """The outcome of a request: granted or not, and why not."""

    granted: bool
    reason: str = ""


class Ownership:
    """Grants and releases on the world's owner column."""

    def __init__(self, world: World) -> None:
        self.world = world

    def request(self, body: int, site: int) -> Grant:
        row = self.world.row(body)
        if self.world.kind[row] != BodyKind.DYNAMIC:
            return Grant(False, "not_transferable")
        owner = int(self.world.owner[row])
        if owner == site:
            return Grant(True)
        if owner != SERVER_OWNER:
            return Grant(False, "owned")
        self.world.owner[row] = site
        return Grant(True)

    def release(self, body: int, site: int) -> bool:
        """Give ``body`` back to the server if ``site`` owns it."""
        if body not in self.world:
            return False
        row = self.world.row(body)
        if int(self.world.owner[row]) != site:
            return False
        self.world.owner[row] = SERVER_OWNER
        self.world.wake(body)
        return True
