"""One Join until its Welcome: send, answer the server's challenge, retry, time out.

Shared by every process that joins (the client, the recorder): the receive loop that owns
the control socket hands each Welcome and JoinChallenge to :meth:`JoinAttempt.take`, and
:meth:`JoinAttempt.run` sends the Join (the challenge's answer at once when one came) until
a Welcome arrives or the time-out passes. See docs/SESSION_PROTOCOL.md, "Session".
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable

from dve.client.errors import ServerTimeout
from dve.client.session import Session
from dve.protocol.codec import AnyPdu
from dve.protocol.extension import JoinChallengePdu, WelcomePdu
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
        if isinstance(pdu, WelcomePdu):
            if not self.session.accept_welcome(pdu, now):
                return False
            if not self.welcomed.done():
                self.welcomed.set_result(pdu)
            return True
        if isinstance(pdu, JoinChallengePdu):
            answer = self.session.answer_challenge(pdu)
            if answer is None:
                return False
            self.datagram = answer
            self._answered.set()
            return True
        return False

    async def run(self, send: Callable[[bytes], Awaitable[None]], address: Address,
                  timeout: float | None, retry: float, clock: Callable[[], float],
                  backoff_max: float | None = None) -> WelcomePdu:
        """Send until welcomed; raises :class:`ServerTimeout` naming ``address`` after
        ``timeout`` (None: never). With ``backoff_max`` each unanswered send waits twice
        as long as the one before, up to ``backoff_max`` (a rejoin that may wait long for a
        restarted server, without hammering its port meanwhile)."""
        deadline = math.inf if timeout is None else clock() + timeout
        wait = retry
        while not self.welcomed.done():
            left = deadline - clock()
            if left <= 0:
                raise ServerTimeout("Welcome", address, timeout)
            self._answered.clear()
            with contextlib.suppress(TransportError):  # ICMP refusals while the server is away
                await send(self.datagram)
            answered = asyncio.ensure_future(self._answered.wait())
            try:
                await asyncio.wait((self.welcomed, answered), timeout=min(wait, left),
                                   return_when=asyncio.FIRST_COMPLETED)
            finally:
                answered.cancel()
            if backoff_max is not None and not self._answered.is_set():
                wait = min(backoff_max, 2 * wait)
        return self.welcomed.result()
