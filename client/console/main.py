"""``dve client``'s main loop: a :class:`Client`, a driver for the avatar, a view, a log.

Frames run at ``frame_rate``: take the smoothed world, steer the avatar (bot or keyboard)
and send AvatarControl, redraw the live view or print the periodic stats line, log.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO

import numpy as np

from dve.client.chat import ChatLog
from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.console.bots import Behaviour, make_bot
from dve.client.console.keyboard import Keyboard, QuitKeys, terminal_is_ours
from dve.client.console.session_log import SeenLog
from dve.client.console.view import map_columns, render, stats_line
from dve.client.stopping import stop_on_signals
from dve.protocol.codec import AnyPdu
from dve.protocol.pdus import SignalPdu


@dataclass
class RunOptions:
    """What ``dve client`` was asked to do."""

    config: ClientConfig
    bot: str | None = None
    keyboard: bool = False
    quiet: bool = False
    log_path: str | None = None
    duration: float | None = None
    stats_interval: float = 1.0
    log_interval: float = 1.0
    frame_rate: float = 20.0
    map_scale: float = 2.0
    say: list[str] = field(default_factory=list)


class ClientRun:
    """One run; :meth:`run` returns the final stats summary."""

    def __init__(self, options: RunOptions, out: Callable[[str], None] = print) -> None:
        self.options = options
        self.out = out
        self.client = Client(options.config)
        self.chat = ChatLog(aura=options.config.view_radius)
        self.driver: Behaviour | None = None
        if options.bot:
            self.driver = make_bot(options.bot)
        elif options.keyboard:
            self.driver = Keyboard()
        # q quits every client on a terminal: the keyboard's driver, or just that key
        self.keys = self.driver if isinstance(self.driver, Keyboard) else QuitKeys()
        self.log: SeenLog | None = None

    def _on_pdu(self, pdu: AnyPdu) -> None:
        now = self.client.clock()
        if isinstance(pdu, SignalPdu):
            line = self.chat.hear(pdu, self.client.frame(now), self.client.avatar_key)
            if line is not None and self.log is not None:
                self.log.chat(line)
            if line is not None and self.options.quiet:
                self.out(f"chat [{line.name or ':'.join(map(str, line.speaker))}] {line.text}")
        elif self.log is not None:
            self.log.event(now, pdu)

    async def run(self) -> dict[str, float]:
        with contextlib.ExitStack() as stack:
            if self.options.log_path:
                handle: IO[str] = stack.enter_context(open(self.options.log_path, "w"))
                self.log = SeenLog(handle)
            self.client.listeners.append(self._on_pdu)
            async with self.client:
                if self.log is not None:
                    self.log.note(self.client.clock(), f"joined {self.client.welcome.world_url}")
                for text in self.options.say:
                    await self.client.say(text)
                if terminal_is_ours():
                    stack.enter_context(self.keys.attached())
                stop = stack.enter_context(stop_on_signals())  # Ctrl-C ends as --duration
                await self._frames(stop)
            return self.client.summary()

    async def _frames(self, stop: asyncio.Event) -> None:
        options = self.options
        client = self.client
        period = 1.0 / options.frame_rate
        started = client.clock()
        next_stats = started + options.stats_interval
        next_log = started
        live = None
        if not options.quiet:
            from rich.live import Live

            live = Live(auto_refresh=False)
            live.start()
        try:
            while options.duration is None or client.clock() - started < options.duration:
                if client.failure is not None:
                    raise client.failure
                if self.keys.quit.is_set() or stop.is_set():
                    return
                now = client.clock()
                frame = client.frame(now)
                me = self._own_position(frame)
                if self.driver is not None and client.session.joined and me is not None:
                    velocity, yaw_rate = self.driver.steer(now, me, frame)
                    await client.control_avatar(velocity, yaw_rate)
                if live is not None:
                    centre = me if me is not None else client.focus
                    live.update(render(frame, centre, options.map_scale, client.avatar_key,
                                       client.summary(), self.chat.lines,
                                       map_columns(live.console.width)), refresh=True)
                elif now >= next_stats:
                    self.out(stats_line(client.summary()))
                    next_stats = now + options.stats_interval
                if self.log is not None and now >= next_log:
                    self.log.frame(frame, client.summary())
                    next_log = now + options.log_interval
                await asyncio.sleep(period)
        finally:
            if live is not None:
                live.stop()

    def _own_position(self, frame) -> np.ndarray | None:
        key = self.client.avatar_key
        row = frame.find(key) if key is not None else -1
        return frame.position[row] if row >= 0 else None


def run_client(options: RunOptions, out: Callable[[str], None] = print,
               focus: tuple[float, float, float] | None = None) -> dict[str, float]:
    """Run until ``duration`` passes (or Ctrl-C / q); returns the final stats summary."""
    from dve.protocol.transport import new_event_loop

    run = ClientRun(options, out)
    if focus is not None:
        run.client.set_focus(focus)
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(run.run())
