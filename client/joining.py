"""One Join until its Welcome: send, answer the server's challenge, retry, time out.

Shared by every process that joins (the client, the recorder): the receive loop that owns
the control socket hands each Welcome and JoinChallenge to :meth:`JoinAttempt.take`, and
:meth:`JoinAttempt.run` sends the Join (the challenge's answer at once when one came) until
a Welcome arrives or the time-out passes. The rules (which answer counts, when to resend,
when to give up) are the protocol's session machine's
(:class:`~dve.protocol.session.client.ClientSession`,
:class:`~dve.protocol.session.client.JoinRetry`); this module only waits on the socket's
answers. See docs/SESSION_PROTOCOL.md, "Session".
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable

from dve.client.errors import ServerTimeout
from dve.client.session import Session
from dve.protocol.codec import AnyPdu
from dve.protocol.extension import JoinChallengePdu, WelcomePdu
from dve.protocol.session.client import JoinRetry, SendJoin, Welcomed
from dve.protocol.transport import Address, TransportError


class JoinAttempt:
    """A Join in flight for ``session``: the bytes to (re)send and the Welcome awaited."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self.datagram = session.join_datagram()
        self.welcomed: asyncio.Future[WelcomePdu] = asyncio.get_running_loop().create_future()
        self._answered = asyncio.Event()

    def take(self, pdu: AnyPdu, now: float) -> bool:
        """Digest a control PDU: True if it was this Join's Welcome or challenge."""
        if not isinstance(pdu, WelcomePdu | JoinChallengePdu):
            return False
        event = self.session.receive(pdu, now)
        if isinstance(event, Welcomed):
            if not self.welcomed.done():
                self.welcomed.set_result(event.welcome)
            return True
        if isinstance(event, SendJoin):
            self.datagram = event.datagram
            self._answered.set()
            return True
        return False

    async def run(self, send: Callable[[bytes], Awaitable[None]], address: Address,
                  timeout: float | None, retry: float, clock: Callable[[], float],
                  backoff_max: float | None = None) -> WelcomePdu:
        """Send until welcomed; raises :class:`ServerTimeout` naming ``address`` after
        ``timeout`` (None: never), retrying as :class:`JoinRetry` says."""
        schedule = JoinRetry(clock(), timeout, retry, backoff_max)
        while not self.welcomed.done():
            now = clock()
            if schedule.expired(now):
                raise ServerTimeout("Welcome", address, timeout)
            if schedule.due(now):
                schedule.sent(now)
                self._answered.clear()
                with contextlib.suppress(TransportError):  # ICMP refusals, server away
                    await send(self.datagram)
            answered = asyncio.ensure_future(self._answered.wait())
            try:
                await asyncio.wait((self.welcomed, answered),
                                   timeout=max(0.0, schedule.wake_at() - clock()),
                                   return_when=asyncio.FIRST_COMPLETED)
            finally:
                answered.cancel()
            if self._answered.is_set():
                schedule.answered(clock())
        return self.welcomed.result()
