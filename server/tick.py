"""The fixed-rate tick on asyncio: drain the control inbox (bounded), then the tick's
pipeline (:mod:`.pipeline`: physics and the avatars answering intents, sent at once, then
the rest of the world's publication, sent).

Overruns cannot spiral: a late tick runs the missed physics steps (up to ``MAX_CATCHUP``)
inside one tick that publishes once, so the expensive part per wall-clock tick stays one
publication. If the server is further behind than that, the missing wall time is let go
(counted): simulated time then runs slower than the wall clock but never jumps, and dt
never grows.

Each stage of a tick (drain, then the pipeline's :data:`~dve.server.pipeline.STAGES`) is
timed with ``perf_counter``; when the tick rate stays below 90 % of its target for 5 s the
log says so, naming the stage that took the time (:mod:`.tick_watch`).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from dve.protocol.logs import EventLog
from dve.protocol.transport import ControlPort, MulticastSender, TransportError
from dve.server.app import Server
from dve.server.control import ControlHandler
from dve.server.outbound import Outbox
from dve.server.pipeline import TickTimings, tick_stages
from dve.server.tick_watch import TickWatch

MAX_CATCHUP = 4
HOUSEKEEPING_S = 1.0
#: Share of the tick period that inbound handling may use.
INBOUND_SHARE = 0.25
#: Datagrams read from the control socket's kernel buffer at the start of a drain (about
#: 2.5 µs each, so at most ~10 ms; 60 ticks a second read up to 245,000 a second).
PULL_PER_TICK = 4096
#: Datagrams one source may have handled per drain, at least (more when ``rate_pdus``
#: allows more per tick); the rest waits in its queue for the next drain.
MIN_TURNS = 16


@dataclass(frozen=True)
class Schedule:
    """What to do at wall time ``now`` given the next deadline: how many physics steps,
    the next deadline, and the ticks let go."""

    steps: int
    next_deadline: float
    dropped: int


def plan(now: float, deadline: float, period: float, max_catchup: int = MAX_CATCHUP
         ) -> Schedule:
    """The overrun policy as a pure function (tested on its own)."""
    behind = int((now - deadline) // period) if now > deadline else 0
    catchup = min(behind, max_catchup)
    dropped = behind - catchup
    next_deadline = deadline + (1 + catchup) * period
    if dropped:
        next_deadline = now + period
    return Schedule(1 + catchup, next_deadline, dropped)


class TickLoop:
    """Owns the server's sockets during operation and runs the tick until stopped."""

    def __init__(self, server: Server, control: ControlPort, sender: MulticastSender,
                 log: EventLog, handler: ControlHandler) -> None:
        self.server = server
        self.control = control
        self.sender = sender
        self.log = log
        self.handler = handler
        self.stopping = asyncio.Event()
        self._last_housekeeping = time.monotonic()
        self._socket_dropped = self._socket_errors = 0
        self.on_housekeeping: list[Callable[[float], None]] = []
        self.watch = TickWatch(server.settings.tick_hz)
        if server.group_keys is not None:  # rotation to the second is close enough
            self.on_housekeeping.append(server.group_keys.advance)

    def drain(self, now: float) -> int:
        """Handle queued datagrams: at most ``max_inbound_per_tick`` and at most
        ``INBOUND_SHARE`` of the tick period, so a flood delays input, never the tick. The
        inbox hands out one datagram per source in turn, and to each source at most what
        its session's rate limit allows per tick (at least ``MIN_TURNS``), so a flood
        delays only its sender's input and costs the tick little."""
        settings = self.server.settings
        limit = settings.max_inbound_per_tick
        stop_at = time.perf_counter() + INBOUND_SHARE * settings.tick_period
        handled = 0
        inbox = self.control.items
        self.control.pull(PULL_PER_TICK)  # out of the kernel's FIFO, into the fair queue
        inbox.new_drain(max(MIN_TURNS, math.ceil(settings.rate_pdus / settings.tick_hz)))
        while inbox.ready and handled < limit:
            data, address = inbox.popleft()
            self.handler.handle(data, address, now)
            handled += 1
            if not handled % 32 and time.perf_counter() > stop_at:
                break
        return handled

    async def send(self, outbox: Outbox) -> None:
        """Send an outbox; with a secret every multicast datagram is sealed here, last, so
        the counter rises in the order the datagrams leave (unicast copies stay unsealed:
        they come from the control port, which clients check by address)."""
        metrics = self.server.metrics
        keys = self.server.group_keys
        try:
            session_group = self.sender.config.group
            if outbox.events:
                events = outbox.events if keys is None else keys.seal(outbox.events)
                await self.sender.send(events, session_group)
                metrics.sent_bytes(sum(map(len, events)))
            for (address, _port), datagrams, n in outbox.multicast:
                if keys is not None:
                    datagrams = keys.seal(datagrams)
                await self.sender.send(datagrams, address)
                metrics.sent("EntityStatePdu", n)
                metrics.sent_bytes(sum(map(len, datagrams)))
            for address, datagrams in outbox.unicast:
                self.control.send(datagrams, address)
                metrics.sent_bytes(sum(map(len, datagrams)))
            for kind, n in outbox.kinds.items():
                metrics.sent(kind, n)
        except TransportError as exc:
            metrics.reject("send_error")
            self.log.warning("send_failed", error=str(exc))

    async def run(self) -> None:
        """Tick until :attr:`stopping` is set."""
        server = self.server
        metrics = server.metrics
        period = server.settings.tick_period
        deadline = time.monotonic()
        while not self.stopping.is_set():
            now = time.monotonic()
            if now < deadline:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.stopping.wait(), deadline - now)
                continue
            # a late tick still lets the loop run its callbacks (arriving datagrams, signals,
            # snapshot connections): without this an overloaded server would never yield
            await asyncio.sleep(0)
            if self.stopping.is_set():
                break
            schedule = plan(now, deadline, period)
            started = time.perf_counter()
            self.drain(now)
            drained = time.perf_counter()
            timings = TickTimings()
            # the same pipeline as run_tick's, with awaited sends: the answers to intents
            # leave before the rest of the world is published
            for part in tick_stages(server, schedule.steps, now, timings):
                with timings.stage("send"):
                    await self.send(part)
            ended = time.perf_counter()
            spent = ended - started
            stages = {"drain": drained - started, **timings.seconds}
            self._watch_tick(ended, stages)
            metrics.tick(spent, stages)
            if schedule.steps > 1:
                metrics.catchup_steps.inc(schedule.steps - 1)
            if spent > period:
                metrics.overruns.inc()
                metrics.totals["overruns"] += 1
            if schedule.dropped:
                metrics.lagged_seconds.inc(schedule.dropped * period)
            deadline = schedule.next_deadline
            if now - self._last_housekeeping >= HOUSEKEEPING_S:
                self._last_housekeeping = now
                self.housekeeping(now)

    def _watch_tick(self, ended: float, stages: dict[str, float]) -> None:
        """Warn (at most every ``REPEAT_S``) when the tick rate stays below its target."""
        behind = self.watch.record(ended, stages)
        if behind is not None:
            self.log.warning("tick_falling_behind", **behind.fields())

    def housekeeping(self, now: float) -> None:
        """Once a second: time-outs, rates, periodic jobs."""
        for session in self.server.clients.expire(now):
            if not session.pending:  # pending ones are counted only: a flood must not log
                self.log.info("client_timed_out", site=session.site, name=session.name)
        self.server.metrics.update_rates(now)
        dropped, errors = self.control.dropped, self.control.errors
        self.server.metrics.inbound_dropped.inc(dropped - self._socket_dropped)
        if errors > self._socket_errors:
            self.server.metrics.reject("socket_error", errors - self._socket_errors)
        self._socket_dropped, self._socket_errors = dropped, errors
        shed = self.control.items.take_drops_by_source()
        if shed:
            (host, port), most = shed.most_common(1)[0]
            self.handler.log.warning("inbound_dropped", now, dropped=shed.total(),
                                     sources=len(shed), heaviest=f"{host}:{port}",
                                     heaviest_dropped=most)
        for job in self.on_housekeeping:
            job(now)
