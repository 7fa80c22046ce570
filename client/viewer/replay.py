"""``dve view --replay``: a :class:`Replayer` in-process on loopback, driven by the page.

The replayer stands in for the server (Join, snapshots) on ports the kernel picks, so a
live server on the same host keeps its own; the viewer then joins it like any server.
What the page's controls need beyond the replayer's own API:

* a jump forward skips events (a Remove Entity, say) that a client would only miss, so
  after one the viewer has the replay announce a restart, as a jump back does, and every
  client fetches the world as it is at the new position;
* while paused nothing arrives, so the viewer draws the frozen instant (its frame time
  stops) and keeps silent entities instead of timing them out.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from dve.client.config import ClientConfig
from dve.client.sessions.replay_cli import ReplayOptions
from dve.client.sessions.replay_schedule import Replayer
from dve.client.sessions.replay_sources import ReplayError
from dve.client.viewer.http import ViewerCommandError, finite_number

#: A replay may stay paused for as long as the user likes: entities never time out.
REPLAY_ENTITY_TIMEOUT = 365 * 86400.0
SERVING_TIMEOUT_S = 10.0


def _number(command: dict[str, Any], key: str) -> float:
    number = finite_number(command.get(key))
    if number is None:
        raise ViewerCommandError(f'"{key}" must be a finite number')
    return number


class ReplayControl:
    """One replay and the page's controls over it."""

    def __init__(self, path: str, interface: str, out: Callable[[str], None]) -> None:
        self.replayer = Replayer(path, ReplayOptions(loop=True, interface=interface,
                                                     control_port=0, snapshot_port=0), out)
        self._task: asyncio.Task[Any] | None = None
        self._paused_at: float | None = None

    async def start(self) -> tuple[str, int]:
        """Run the replay; returns its control address once it answers Join."""
        self._task = asyncio.get_running_loop().create_task(self.replayer.run())
        waited = 0.0
        while self.replayer.server is None:
            if self._task.done():
                self._task.result()  # its failure (ports, files) is the viewer's
                raise ReplayError("the replay ended before it served anyone")
            if waited > SERVING_TIMEOUT_S:
                raise ReplayError(f"the replay did not serve within {SERVING_TIMEOUT_S:g} s")
            await asyncio.sleep(0.01)
            waited += 0.01
        return self.replayer.server.control.local_address

    def client_config(self, config: ClientConfig, control: tuple[str, int]) -> ClientConfig:
        """The viewer's client settings for joining this replay."""
        header = self.replayer.header
        return replace(config, server_host=control[0], control_port=control[1],
                       session_group=header.session_group, session_port=header.session_port,
                       entity_timeout=REPLAY_ENTITY_TIMEOUT)

    def failure(self) -> BaseException | None:
        if self._task is None or not self._task.done() or self._task.cancelled():
            return None
        return self._task.exception() or ReplayError("the replay stopped")

    async def stop(self) -> None:
        self.replayer.stop()
        if self._task is not None:
            with contextlib.suppress(asyncio.CancelledError, ReplayError):
                await asyncio.wait_for(self._task, 5.0)

    def play_state(self) -> tuple[float, float, bool, float]:
        r = self.replayer
        return (min(r.position, r.duration), r.duration, r.paused, r.speed)

    def frame_time(self, now: float, newest_update: float) -> float:
        """``now`` while playing; paused, the instant of the pause (or of a later snapshot)."""
        if self._paused_at is None:
            return now
        self._paused_at = max(self._paused_at, newest_update)
        return self._paused_at

    async def command(self, command: dict[str, Any], now: float) -> None:
        kind = command["type"]
        replayer = self.replayer
        if kind == "pause":
            if not replayer.paused:
                self._paused_at = now
            replayer.pause()
        elif kind == "resume":
            self._paused_at = None
            replayer.resume()
        elif kind == "seek":
            replayer.seek(_number(command, "seconds"))  # it tells clients to rejoin
        elif kind == "speed":
            try:
                replayer.set_speed(_number(command, "factor"))
            except ReplayError as exc:
                raise ViewerCommandError(str(exc)) from None
        else:
            raise ViewerCommandError(f"unknown command {kind!r}")
