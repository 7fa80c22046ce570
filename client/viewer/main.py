"""``dve view``: a thin client that shows the world in a browser.

It joins like any other client (an observer: Interest PDU, the cell groups around its
focus, dead reckoning and smoothing from ``sim``) and serves a page on localhost that draws
the world with three.js. Every tick it builds one binary frame of the smoothed entity states
(:mod:`.viewer_feed`) and offers it to every page's latest-frame slot (:mod:`.viewer_http`),
so many pages cost one frame build per tick, a slow page drops frames, and while every
page is still drawing no frame is built at all. With a recording
(``--replay``) a :class:`Replayer` runs in-process on loopback and the viewer joins it as it
would a live server; the page's timeline, play/pause and speed controls drive it.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from aiohttp import web

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.console.view import stats_line
from dve.client.errors import ClientError
from dve.client.viewer.feed import ViewerFeed
from dve.client.viewer.http import PageHub, ViewerCommandError, finite_number, viewer_app
from dve.client.viewer.interest import ViewMembership
from dve.client.viewer.origin import AllowedNameError, OriginPolicy
from dve.client.viewer.replay import ReplayControl


@dataclass
class ViewerOptions:
    """What ``dve view`` was asked to do."""

    config: ClientConfig
    http_host: str = "127.0.0.1"
    http_port: int = 8080
    frame_rate: float = 60.0
    focus: tuple[float, float, float] | None = None
    duration: float | None = None
    stats_interval: float = 5.0
    replay: str | None = None  # a recording (.dvr or pcap) to replay instead of a server
    #: Names besides 127.0.0.1/localhost/[::1] that pages may use (``--allow-origin``).
    allow_origins: tuple[str, ...] = ()


class ViewerError(ClientError):
    """Settings the viewer cannot work with."""


#: The farthest focus a page may ask for, metres from the world's origin in each axis.
MAX_FOCUS_M = 1e7


def observer_config(config: ClientConfig) -> ClientConfig:
    """The viewer needs multicast: the server relays Entity State only around an avatar,
    and the viewer has none, so ``auto`` (which may fall back to the relay) becomes ``on``."""
    if config.multicast == "off":
        raise ViewerError("the viewer needs multicast: the server relays no Entity State to "
                          "a client without an avatar (drop --relay / --multicast off)")
    return replace(config, multicast="on")


def _vector(command: dict[str, Any], key: str) -> tuple[float, float, float]:
    """Three finite coordinates within :data:`MAX_FOCUS_M` (a NaN focus would follow the
    client into its group memberships)."""
    value = command.get(key)
    numbers = [finite_number(v) for v in value] if isinstance(value, list) else []
    if len(numbers) != 3 or any(v is None or abs(v) > MAX_FOCUS_M for v in numbers):
        raise ViewerCommandError(f'"{key}" must be a list of three numbers within '
                                 f'{MAX_FOCUS_M:g} m')
    x, y, z = numbers
    return (x, y, z)


class Viewer:
    """One ``dve view`` process: the client, the feed, the web server."""

    def __init__(self, options: ViewerOptions, out: Callable[[str], None] = print) -> None:
        self.options = options
        self.out = out
        self.replay = (ReplayControl(options.replay, options.config.interface, out)
                       if options.replay else None)
        self.hub = PageHub()
        try:
            self.origins = OriginPolicy.of(options.allow_origins)
        except AllowedNameError as exc:
            raise ViewerError(str(exc)) from None
        self.url = ""
        self.stop = asyncio.Event()
        self._view: ViewMembership | None = None
        self._join(observer_config(options.config))

    def _join(self, config: ClientConfig) -> None:
        """The client (and its feed) for ``config``; a replay's server is known only once
        it runs, so replay mode makes them again then."""
        self.client = Client(config)
        self.feed = ViewerFeed(self.client, self.replay.play_state if self.replay else None)
        self.client.listeners.append(self.feed.on_pdu)

    async def command(self, command: dict[str, Any]) -> None:
        """A page's command (``next`` is handled by its socket)."""
        kind = command["type"]
        if kind == "focus":
            # interest follows the page's camera; with several pages the last one wins
            self.client.set_focus(_vector(command, "position"))
        elif self.replay is not None:
            await self.replay.command(command, self.client.clock())
        else:
            raise ViewerCommandError(f"{kind!r} needs a replay (dve view --replay FILE)")

    def _frame_time(self, now: float) -> float:
        if self.replay is None:
            return now
        updates = self.client.remote.table.last_update
        return self.replay.frame_time(now, float(updates.max()) if len(updates) else now)

    def _watch_membership(self) -> None:
        """After every (re)join, swap the avatar-style membership for the camera's."""
        client = self.client
        current = client.membership
        if current is None or isinstance(current, ViewMembership) or client.world is None:
            return
        client.membership = ViewMembership(current, client.world.building, self._view)
        self._view = client.membership

    async def run(self) -> dict[str, float]:
        """Join, serve, push frames until ``duration`` passes or :attr:`stop` is set."""
        try:
            if self.replay is not None:
                control = await self.replay.start()
                self._join(self.replay.client_config(observer_config(self.options.config),
                                                     control))
            return await self._serve()
        finally:
            if self.replay is not None:
                await self.replay.stop()

    async def _serve(self) -> dict[str, float]:
        runner = web.AppRunner(viewer_app(self.hub, self.command, origins=self.origins),
                               access_log=None)
        async with self.client:
            focus = self.options.focus
            self.client.set_focus(focus if focus is not None else self.feed.scene().centre())
            await runner.setup()
            try:
                site = web.TCPSite(runner, self.options.http_host, self.options.http_port)
                await site.start()
                host, port = runner.addresses[0][:2]
                self.url = f"http://{host}:{port}/"
                source = f"replay of {self.options.replay}" if self.replay else "live"
                self.out(f"viewer at {self.url} ({source}; {self.client.world.note})")
                await self._frames()
            finally:
                await runner.cleanup()
            return {**self.client.summary(), "pages": float(self.hub.pages_seen),
                    "frames_dropped": float(self.hub.dropped()),
                    "page_rejects": float(self.hub.rejects.total)}

    async def _frames(self) -> None:
        client = self.client
        period = 1.0 / self.options.frame_rate
        started = client.clock()
        next_stats = started + self.options.stats_interval
        deadline = None if self.options.duration is None else started + self.options.duration
        while not self.stop.is_set():
            failure = client.failure or (self.replay.failure() if self.replay else None)
            if failure is not None:
                raise failure
            now = client.clock()
            if deadline is not None and now >= deadline:
                return
            self._watch_membership()
            if self.hub.wanted():
                self.hub.broadcast(self.feed.build(self._frame_time(now)))
            if now >= next_stats:
                self.out(f"{stats_line(client.summary())} pages={len(self.hub)} "
                         f"frames_dropped={self.hub.dropped()}")
                next_stats = now + self.options.stats_interval
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(),
                                       max(0.0, period - (client.clock() - now)))


def run_viewer(options: ViewerOptions, out: Callable[[str], None] = print) -> dict[str, float]:
    """Run until ``duration``, Ctrl-C or SIGTERM; returns the final stats summary."""
    from dve.protocol.transport import new_event_loop

    async def main() -> dict[str, float]:
        viewer = Viewer(options, out)
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, viewer.stop.set)
        return await viewer.run()

    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(main())
