"""The client side of event recovery after DWTP: gap detection per channel, Nack with
random back-off (its server side is :mod:`.nack`).

Sans-I/O: time is an argument and the caller sends the Nacks :meth:`EventRecovery.poll`
returns. Events are released strictly in sequence order, each exactly once; an event
after a gap is held until the gap is filled. A receiver that sees a gap waits a random
0-50 ms (so many receivers do not all ask at once), asks, and asks again with doubling
back-off up to five times; after that, or on a Gone answer, or when the hold buffer
overflows, the channel needs a snapshot re-sync (docs/SESSION_PROTOCOL.md).

Only sequences within ``window`` (the server's recovery window) above the last released
one are taken: anything further ahead cannot be a real event (the server would have
answered a gap that large with Gone), so it is counted and dropped and causes neither a
Nack nor a re-sync. A forged sequence far ahead once made a client hold every real event
behind a gap it could never fill. Only a run of ``BEHIND_RUN`` such events with nothing
released between them (the stream really moved on past the window while this client was
away: the server no longer keeps what it missed) asks for a re-sync.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Any

from dve.protocol.extension import NackPdu

DEFAULT_BACKOFF = 0.05  # s: the first wait is uniform in [0, this)
DEFAULT_RETRIES = 5
DEFAULT_HOLD_LIMIT = 4096
#: The server's default ``recovery_window``: how far ahead of the last released event a
#: sequence may lie.
DEFAULT_WINDOW = 4096
#: Out-of-window events in a row, none released between, that prove the client fell behind.
BEHIND_RUN = 32
_MAX_RANGES = 256  # NackPdu's list limit


@dataclass
class ChannelState:
    """One channel: the last sequence released, the held events, the Nack schedule."""

    released: int | None = None  # None until a snapshot says where the stream starts
    held: dict[int, Any] = field(default_factory=dict)
    nack_at: float | None = None
    attempts: int = 0
    duplicates: int = 0
    nacks_sent: int = 0
    out_of_window: int = 0  # dropped: beyond the window, or beyond the hold buffer
    beyond_run: int = 0  # out-of-window events since the last release

    def missing(self) -> list[tuple[int, int]]:
        """Inclusive ranges of sequences between the released one and the highest held."""
        if self.released is None or not self.held:
            return []
        ranges: list[tuple[int, int]] = []
        expect = self.released + 1
        for seq in sorted(self.held):
            if seq > expect:
                ranges.append((expect, seq - 1))
            expect = seq + 1
        return ranges


class EventRecovery:
    """All channels of one session; feed it events, poll it for Nacks and re-sync needs."""

    def __init__(self, rng: random.Random | None = None, backoff: float = DEFAULT_BACKOFF,
                 retries: int = DEFAULT_RETRIES, hold_limit: int = DEFAULT_HOLD_LIMIT,
                 window: int = DEFAULT_WINDOW) -> None:
        self.rng = rng or random.Random()
        self.backoff = backoff
        self.retries = retries
        self.hold_limit = hold_limit
        self.window = window
        self.channels: dict[int, ChannelState] = {}
        self.resync_needed = False

    def _channel(self, channel: int) -> ChannelState:
        return self.channels.setdefault(channel, ChannelState())

    def reset(self) -> None:
        """A new server session: every channel starts again, nothing held."""
        self.channels.clear()
        self.resync_needed = False

    def start(self, positions: dict[int, int]) -> list[tuple[int, Any]]:
        """A snapshot was applied: it covers each channel up to ``positions[channel]``.

        Held events at or below that are dropped (the snapshot holds their effect); the
        rest are released in order where no gap precedes them. Channels the snapshot does
        not name start from their lowest held event.
        """
        self.resync_needed = False
        out: list[tuple[int, Any]] = []
        for channel in set(positions) | set(self.channels):
            state = self._channel(channel)
            if channel in positions:
                state.released = positions[channel]
            elif state.held:
                state.released = min(state.held) - 1
            else:
                state.released = 0
            top = state.released + self.window
            state.out_of_window += sum(s > top for s in state.held)
            state.held = {s: e for s, e in state.held.items() if state.released < s <= top}
            state.nack_at, state.attempts, state.beyond_run = None, 0, 0
            out.extend((channel, e) for e in self._drain(state))
        return out

    def in_window(self, channel: int, sequence: int) -> bool:
        """Whether ``sequence`` is new and within the window (any, before the snapshot)."""
        released = self._channel(channel).released
        return released is None or released < sequence <= released + self.window

    def receive(self, channel: int, sequence: int, event: Any, now: float) -> list[Any]:
        """Take one sequenced event; returns the events now releasable, in order."""
        state = self._channel(channel)
        if (state.released is not None and sequence <= state.released) or sequence in state.held:
            state.duplicates += 1
            return []
        if state.released is None:  # waiting for the snapshot: buffer, up to the limit
            if len(state.held) >= self.hold_limit:
                state.out_of_window += 1  # the gap this leaves is Nacked after the snapshot
            else:
                state.held[sequence] = event
            return []
        if sequence > state.released + self.window:
            state.out_of_window += 1
            state.beyond_run += 1
            if state.beyond_run >= BEHIND_RUN:
                self.resync_needed = True
            return []
        state.held[sequence] = event
        released = self._drain(state)
        if released:
            state.beyond_run = 0
        if state.held and state.nack_at is None:
            state.nack_at = now + self.rng.uniform(0.0, self.backoff)
            state.attempts = 0
        if len(state.held) > self.hold_limit:
            self.resync_needed = True
        return released

    def _drain(self, state: ChannelState) -> list[Any]:
        out = []
        assert state.released is not None
        while state.released + 1 in state.held:
            state.released += 1
            out.append(state.held.pop(state.released))
        if not state.held:
            state.nack_at, state.attempts = None, 0
        return out

    def poll(self, now: float) -> list[NackPdu]:
        """Nacks due at ``now``; sets ``resync_needed`` once the retries are used up."""
        nacks: list[NackPdu] = []
        for channel, state in self.channels.items():
            if state.nack_at is None or now < state.nack_at:
                continue
            if state.attempts >= self.retries:
                self.resync_needed = True
                state.nack_at = None
                continue
            ranges = state.missing()[:_MAX_RANGES]
            nacks.append(NackPdu(channel=channel, ranges=tuple(ranges)))
            state.attempts += 1
            state.nacks_sent += 1
            state.nack_at = now + self.backoff * 2**state.attempts
        return nacks

    def gone(self, channel: int, first_available: int) -> None:
        """The server no longer keeps what we miss: only a snapshot can fill the gap."""
        state = self.channels.get(channel)
        if state is not None and state.released is not None and state.held:
            self.resync_needed = state.released + 1 < first_available or self.resync_needed

    def held(self) -> int:
        return sum(len(s.held) for s in self.channels.values())

    def duplicates(self) -> int:
        return sum(s.duplicates for s in self.channels.values())

    def nacks_sent(self) -> int:
        return sum(s.nacks_sent for s in self.channels.values())

    def out_of_window(self) -> int:
        return sum(s.out_of_window for s in self.channels.values())

    def begin_resync(self) -> None:
        """Hold everything from now on until :meth:`start` with the new snapshot."""
        for state in self.channels.values():
            state.released = None
            state.nack_at, state.attempts = None, 0

