"""A load-test worker process: its share of the bots on one uvloop loop.

Run by :mod:`.loadtest` as ``python -m dve.client.loadtest.worker PLAN.json``. Talks JSON
lines on stdout: ``ready`` once imported, then (after the parent writes ``go`` on stdin,
the common start of every worker's ramp) one ``tick`` a second with the running totals
and the latencies and probe DR samples measured since the last tick, and one ``final``
with a record per bot. Its log lines (its own and the bots' client library's) go to
stderr, which the parent keeps as ``workers/worker-N.log``. Everything is bounded by the
plan's stop time; bots leave before the process exits.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import resource
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dve.client.config import ClientConfig
from dve.client.errors import ClientError
from dve.client.loadtest.bot import BotRole, LoadBot, run_frames
from dve.client.loadtest.sampling import DR_TIME_SHARE
from dve.client.logs import client_logger, log_to_stderr
from dve.client.world import LocalWorld
from dve.protocol.logs import EventLog, RateLimitedLog

TICK_S = 1.0
CLOSE_TIMEOUT_S = 5.0
PROC_UDP = "/proc/net/udp"


@dataclass(frozen=True)
class WorkerPlan:
    """One worker's share of a load test (JSON-serialisable; times are seconds after go)."""

    worker: int
    clients: list[int]
    start_offsets: list[float]
    stop_offset: float
    behaviour: str = "wander"
    trackers: list[int] = field(default_factory=list)
    haptics: list[int] = field(default_factory=list)
    frame_hz: float = 10.0
    server_host: str = "127.0.0.1"
    control_port: int = 3001
    session_group: str = "239.255.0.1"
    session_port: int = 3000
    interface: str = "127.0.0.1"
    join_timeout: float = 20.0
    snapshot_timeout: float = 20.0
    dr_sample_s: float = 2.0
    intent_hz: float = 0.0  # measured intents per bot a second (:mod:`.loadtest_sampling`)
    seed: int = 6
    #: SHA-256 of the spawned server's generated world (it has no rooms): spares every
    #: bot matching the Welcome's world; None (a server we did not start): the first
    #: bot to join matches it and the others reuse that.
    world_hash: str | None = None

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self)))

    @classmethod
    def read(cls, path: str | Path) -> WorkerPlan:
        return cls(**json.loads(Path(path).read_text()))


def socket_drops(path: str = PROC_UDP) -> dict[int, int]:
    """Kernel receive drops per UDP socket inode (the last column of /proc/net/udp)."""
    drops: dict[int, int] = {}
    with contextlib.suppress(OSError), open(path) as handle:
        next(handle, None)
        for line in handle:
            parts = line.split()
            if len(parts) >= 13:
                drops[int(parts[9])] = int(parts[12])
    return drops


def bot_record(index: int, bot: LoadBot | None, error: str | None, now: float,
               drops: dict[int, int]) -> dict[str, Any]:
    """What the report needs of one bot (joined or not)."""
    if bot is None or bot.started_at is None:
        return {"client": index, "joined": False, "error": error}
    stats = bot.stats
    gaps, expected = bot.event_gaps()
    return {
        "client": index, "joined": True, "error": error or (repr(bot.failure)
                                                            if bot.failure else None),
        "join_s": bot.join_s, "welcome_s": stats.join_latency,
        "snapshot_s": stats.snapshot_latency, "active_s": now - bot.started_at,
        "rx_bytes": stats.bytes_total, "tx_bytes": bot.bytes_sent, "rx_pdus": stats.pdus_total,
        "rx_datagrams": bot.datagrams_received,
        "socket_drops": bot.kernel_drops(drops),
        "queue_drops": bot.queue_drops(), "event_gaps": gaps, "events_expected": expected,
        "latencies_ms": [round(x * 1e3, 3) for x in bot.intents.latencies],
        "backlogs_ms": [round(x * 1e3, 3) for x in bot.intents.backlogs],
        "intents": bot.intents.registered, "unanswered": bot.intents.unanswered,
        "force_feedback": bot.force_feedback, "nacks": bot.recovery.nacks_sent(),
        "rejoins": stats.rejoins, "tracker": bot.role.tracker, "haptic": bot.role.haptic,
        "probe": bot.role.probe,
    }


class Worker:
    """Joins the plan's bots on schedule, drives them, reports, leaves."""

    def __init__(self, plan: WorkerPlan, emit=print) -> None:
        self.plan = plan
        self.emit = emit
        self.bots: dict[int, LoadBot] = {}
        self.joined: list[LoadBot] = []
        self.errors: dict[int, str] = {}
        self.known_world: tuple[str, LocalWorld] | None = None
        if plan.world_hash is not None:
            self.known_world = (plan.world_hash,
                                LocalWorld(None, None, "the load test's world: no rooms"))
        self._latency_marks: dict[int, int] = {}
        self._dr: list[dict[str, float]] = []  # the probe's samples since the last tick
        self._dr_taken = 0
        self.log = EventLog(client_logger())
        self.limited = RateLimitedLog(self.log)

    def _config(self, index: int) -> ClientConfig:
        p = self.plan
        return ClientConfig(server_host=p.server_host, control_port=p.control_port,
                            session_group=p.session_group, session_port=p.session_port,
                            interface=p.interface, name=f"lt{index}", wants_avatar=True,
                            join_timeout=p.join_timeout, snapshot_timeout=p.snapshot_timeout)

    async def _join(self, index: int, at: float) -> None:
        await asyncio.sleep(max(0.0, at - time.monotonic()))
        p = self.plan
        role = BotRole(p.behaviour, index in p.trackers, index in p.haptics,
                       probe=index == p.clients[0], seed=p.seed * 100_003 + index,
                       intent_hz=p.intent_hz)
        bot = self.bots[index] = LoadBot(self._config(index), role)
        try:
            await bot.start_timed(self.known_world)
        except Exception as exc:  # one bot failing is a figure, not a crash
            self.errors[index] = f"{type(exc).__name__}: {exc}"
            self.log.warning("bot_join_failed", worker=p.worker, client=index,
                             error=self.errors[index])
            return
        if self.known_world is None and bot.world is not None:
            self.known_world = (bot._world_hash, bot.world)
        self.joined.append(bot)

    def _tick(self, t: float) -> dict[str, Any]:
        drops = socket_drops()
        latencies: list[float] = []
        rx = tx = datagrams = lost = 0
        for bot in self.joined:
            mark = self._latency_marks.get(id(bot), 0)
            latencies += bot.intents.latencies[mark:]
            self._latency_marks[id(bot)] = len(bot.intents.latencies)
            rx += bot.stats.bytes_total
            tx += bot.bytes_sent
            datagrams += bot.datagrams_received
            gaps, _ = bot.event_gaps()
            lost += bot.kernel_drops(drops) + bot.queue_drops() + gaps
        return {"type": "tick", "worker": self.plan.worker, "t": round(t, 3),
                "connected": sum(b.session.joined for b in self.joined),
                "failed": len(self.errors), "latencies_ms": [round(x * 1e3, 3) for x in latencies],
                "rx_bytes": rx, "tx_bytes": tx, "rx_datagrams": datagrams, "lost": lost,
                "dr": self._take_dr()}

    def _take_dr(self) -> list[dict[str, float]]:
        taken, self._dr = self._dr, []
        self._dr_taken += len(taken)
        return taken

    async def _report(self, go: float, stop: float) -> None:
        while (now := time.monotonic()) < stop:
            await asyncio.sleep(min(TICK_S, max(0.0, stop - now)))
            self.emit(json.dumps(self._tick(time.monotonic() - go)))

    async def _sample_dr(self, stop: float) -> None:
        """The probe's dead-reckoning error every ``dr_sample_s`` (a snapshot each), kept
        for the next tick; a failed fetch is logged (rate-limited) and skipped. A sample
        that took long (a busy machine) spaces the next out, so the samples never take
        more than :data:`DR_TIME_SHARE` of the time: the bots' joins and frames come first."""
        next_at = time.monotonic()
        while (now := time.monotonic()) < stop:
            probe = next((b for b in self.joined if b.role.probe), None)
            if probe is not None:
                try:
                    sample = await probe.sample_dr_error()
                except (ClientError, OSError, TimeoutError) as exc:
                    self.limited.warning("dr_sample_failed", now, worker=self.plan.worker,
                                         error=f"{type(exc).__name__}: {exc}")
                else:
                    if sample is not None:
                        self._dr.append(sample)
            done = time.monotonic()
            next_at = max(next_at + self.plan.dr_sample_s,
                          done + (done - now) * (1.0 / DR_TIME_SHARE - 1.0))
            await asyncio.sleep(max(0.0, min(next_at, stop) - time.monotonic()))

    async def run(self, go: float) -> None:
        p = self.plan
        stop = go + p.stop_offset
        joins = [asyncio.create_task(self._join(i, go + at))
                 for i, at in zip(p.clients, p.start_offsets, strict=True)]
        self.log.info("worker_started", worker=p.worker, clients=len(p.clients),
                      intent_hz=round(p.intent_hz, 2), dr_sample_s=round(p.dr_sample_s, 2))
        frames = asyncio.create_task(run_frames(self.joined, p.frame_hz, stop))
        sampling = asyncio.create_task(self._sample_dr(stop))
        await self._report(go, stop)
        await asyncio.gather(frames, sampling)
        for index, task in zip(p.clients, joins, strict=True):
            if not task.done():
                self.errors[index] = "still joining when the run ended"
            task.cancel()
        await asyncio.gather(*joins, return_exceptions=True)
        now, drops = time.monotonic(), socket_drops()
        records = [bot_record(i, self.bots.get(i), self.errors.get(i), now, drops)
                   for i in p.clients]
        closing = [asyncio.create_task(b.close("load test over")) for b in self.bots.values()]
        if closing:
            await asyncio.wait(closing, timeout=CLOSE_TIMEOUT_S)
        self.emit(json.dumps({"type": "final", "worker": p.worker, "clients": records}))
        joined_s = sum(now - b.started_at for b in self.joined)
        self.log.info("worker_done", worker=p.worker, joined=len(self.joined),
                      failed=len(self.errors),
                      intents=sum(b.intents.registered for b in self.joined),
                      latencies=sum(len(b.intents.latencies) for b in self.joined),
                      dr_samples=self._dr_taken,
                      frame_hz=round(sum(b.frames for b in self.joined) / joined_s, 2)
                      if joined_s > 0 else None)


#: The load generator yields the CPU to the server it measures (same machine): a tick
#: then waits for its core only behind other work, not behind the bots; the bots' own
#: delays are measured apart (the client backlog) and stay out of the latency.
WORKER_NICENESS = 10


def main(argv: list[str]) -> int:
    from dve.protocol.transport import new_event_loop

    plan = WorkerPlan.read(argv[1])
    log_to_stderr("info")  # stderr is the worker's log file (workers/worker-N.log)
    os.nice(WORKER_NICENESS)
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)  # a socket per group: ~27 a bot
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    print(json.dumps({"type": "ready", "worker": plan.worker}), flush=True)
    if sys.stdin.readline().strip() != "go":
        return 1
    go = time.monotonic()
    worker = Worker(plan, emit=lambda line: print(line, flush=True))
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        runner.run(worker.run(go))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
