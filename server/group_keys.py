"""The multicast group-key schedule (with a shared secret): which key seals, which comes next.

The group-key model of multicast security (RFC 3740, GDOI): one key for everyone on the
groups, handed to each session wrapped in its Welcome, rotated every
``group_key_rotation`` seconds. A rotation announces the next key first: a client's
Heartbeat names the newest key id it holds, and a stale one is answered with GroupKey PDUs
beside the echo; sealing switches to the next key :data:`GROUP_KEY_LEAD_S` after it was
made, by when every live client heartbeating once a second holds it. Clients keep the key
before it too, so datagrams sealed just before the switch still verify.

Sans-I/O: the tick loop passes the clock in (:meth:`GroupKeySchedule.advance`).
"""

from __future__ import annotations

import secrets
from collections.abc import Callable

from dve.protocol.extension import GroupKeyPdu
from dve.protocol.group_auth import GROUP_KEY_SIZE, GroupKey, GroupSealer, wrap_key

#: Seconds between announcing the next key and sealing with it.
GROUP_KEY_LEAD_S = 3.0
_KEY_IDS = 2**32


class GroupKeySchedule:
    """The sealing key, the announced next one, and the multicast counter."""

    def __init__(self, secret: bytes, rotation: float,
                 random_bytes: Callable[[int], bytes] = secrets.token_bytes) -> None:
        self.secret = secret
        self.rotation = rotation
        self._random = random_bytes
        self.current = GroupKey(1, random_bytes(GROUP_KEY_SIZE))
        self.next: GroupKey | None = None
        self._sealer = GroupSealer(self.current)
        #: The last counter used: one for all groups, strictly increasing.
        self.counter = 0
        self._rotate_at: float | None = None  # set by the first advance
        self._switch_at = 0.0

    def advance(self, now: float) -> None:
        """Announce the next key once ``rotation`` has passed since the current one was
        made; seal with it :data:`GROUP_KEY_LEAD_S` after that."""
        if self._rotate_at is None:
            self._rotate_at = now + self.rotation
        if self.next is None and now >= self._rotate_at:
            self.next = GroupKey(self.current.key_id % (_KEY_IDS - 1) + 1,
                                 self._random(GROUP_KEY_SIZE))
            self._switch_at = now + GROUP_KEY_LEAD_S
            self._rotate_at = now + self.rotation
        elif self.next is not None and now >= self._switch_at:
            self.current, self.next = self.next, None
            self._sealer = GroupSealer(self.current)

    def seal(self, datagrams: list[bytes]) -> list[bytes]:
        """Each datagram with its trailer under the current key and the next counters."""
        sealer, counter = self._sealer, self.counter
        sealed = [sealer.seal(d, counter + i) for i, d in enumerate(datagrams, 1)]
        self.counter = counter + len(datagrams)
        return sealed

    def wrapped(self, token: bytes, key: GroupKey | None = None) -> GroupKeyPdu:
        """``key`` (default: the current one) wrapped for the session ``token``."""
        key = key or self.current
        return GroupKeyPdu(group_key_id=key.key_id,
                           group_key=wrap_key(self.secret, token, key.key_id, key.key))

    def updates(self, token: bytes, held: int) -> list[GroupKeyPdu]:
        """What a client naming ``held`` as its newest key is missing: nothing when it holds
        the newest; the next key when it holds the current one; else both."""
        keys = [self.current] if self.next is None else [self.current, self.next]
        if held == keys[-1].key_id:
            return []
        if held == self.current.key_id:
            keys = keys[1:]
        return [self.wrapped(token, key) for key in keys]
