"""The viewer's web side (aiohttp): the page, its static files, and one WebSocket per page.

Down the socket go the static world (JSON, once per world), the roster (JSON, when it
changes) and binary frames (:mod:`.viewer_frames`), each frame only after the page asked
for it with ``{"type": "next"}``: every page has a :class:`LatestFrameSlot`, so a slow one
drops frames instead of queueing them. Up come small JSON commands: ``next``, ``focus``
and, for a replay, ``pause``, ``resume``, ``seek`` and ``speed``; the viewer handles them.
Bad messages (too long, nested too deep, NaN or infinite numbers, or anything a command
raises) are answered with ``{"type": "error"}`` and counted, never fatal: the socket stays
up. Requests from other sites are refused with 403 first (:mod:`.viewer_origin`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
from collections import Counter
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from dve.client.rejects import Rejects
from dve.client.viewer.feed import FeedItem
from dve.client.viewer.origin import OriginPolicy, origin_middleware
from dve.client.viewer.slot import LatestFrameSlot, SlotClosed

MAX_COMMAND_BYTES = 4096
#: Commands are flat objects holding at most a list: deeper JSON is refused unparsed
#: (Python's parser recurses, and 4 KB of brackets would exceed its recursion limit).
MAX_COMMAND_DEPTH = 8
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_BRACKET = re.compile(r"[\[\]{}]")
PING_S = 10.0  # WebSocket heartbeat: a vanished page is noticed within two of these


class ViewerCommandError(ValueError):
    """A page command the viewer cannot carry out (unknown, malformed, not in this mode)."""


Commands = Callable[[dict[str, Any]], Awaitable[None]]


def static_folder() -> Path:
    """The page's files, shipped in the package (``dve.client/viewer_static``)."""
    return Path(str(resources.files("dve.client.viewer") / "static"))


class PageHub:
    """Every connected page's slot; :meth:`broadcast` offers one item to all of them."""

    def __init__(self) -> None:
        self.slots: set[LatestFrameSlot[FeedItem]] = set()
        self.rejects = Rejects()
        self.rejected: Counter[str] = self.rejects.counts
        self.pages_seen = 0
        self._dropped_by_gone = 0  # frames the pages that left had dropped

    def __len__(self) -> int:
        return len(self.slots)

    def attach(self) -> LatestFrameSlot[FeedItem]:
        slot: LatestFrameSlot[FeedItem] = LatestFrameSlot()
        self.slots.add(slot)
        self.pages_seen += 1
        return slot

    def detach(self, slot: LatestFrameSlot[FeedItem]) -> None:
        if slot in self.slots:
            self.slots.discard(slot)
            self._dropped_by_gone += slot.dropped
        slot.close()

    def wanted(self) -> bool:
        """Some page waits for a frame (none is built while every page is still drawing)."""
        return any(slot.ready for slot in self.slots)

    def broadcast(self, item: FeedItem) -> None:
        for slot in self.slots:
            slot.put(item)

    def dropped(self) -> int:
        """Frames dropped for slow pages, those gone included."""
        return self._dropped_by_gone + sum(slot.dropped for slot in self.slots)


async def _send_items(ws: web.WebSocketResponse, slot: LatestFrameSlot[FeedItem]) -> None:
    """World and roster when they are new to this page, then the frame."""
    world_sent = roster_sent = -1
    with contextlib.suppress(SlotClosed, ConnectionResetError):
        while not ws.closed:
            item = await slot.take()
            if item.world.version != world_sent and item.world.text:
                await ws.send_str(item.world.text)
                world_sent = item.world.version
            if item.roster.version != roster_sent and item.roster.text:
                await ws.send_str(item.roster.text)
                roster_sent = item.roster.version
            await ws.send_bytes(item.frame)


def _nesting(text: str) -> int:
    """How deep the brackets of JSON ``text`` nest (outside strings), without parsing it."""
    depth = deepest = 0
    for bracket in _BRACKET.findall(_JSON_STRING.sub('""', text)):
        depth += 1 if bracket in "[{" else -1
        deepest = max(deepest, depth)
    return deepest


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # 1e999 parses as infinity
        raise ValueError("a number too large for a float")
    return value


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")


def finite_number(value: Any) -> float | None:
    """``value`` as a float if it is a number with a finite float value, else None (JSON
    integers have no size limit: 10**400 is a valid one)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def parse_command(text: str) -> dict[str, Any]:
    """A page's command, or :class:`ViewerCommandError`: bounded size and nesting, finite
    numbers only (Python's JSON parser would accept NaN and Infinity)."""
    if len(text) > MAX_COMMAND_BYTES:
        raise ViewerCommandError(f"command of {len(text)} bytes (at most {MAX_COMMAND_BYTES})")
    if _nesting(text) > MAX_COMMAND_DEPTH:
        raise ViewerCommandError(f"command nested deeper than {MAX_COMMAND_DEPTH} levels")
    try:
        command = json.loads(text, parse_float=_finite, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise ViewerCommandError(f"not JSON: {exc.msg}") from None
    except ValueError as exc:
        raise ViewerCommandError(f"not usable JSON: {exc}") from None
    if not isinstance(command, dict) or not isinstance(command.get("type"), str):
        raise ViewerCommandError('a command is a JSON object with a string "type"')
    return command


async def _send_error(ws: web.WebSocketResponse, message: str) -> None:
    with contextlib.suppress(ConnectionResetError):
        await ws.send_str(json.dumps({"type": "error", "message": message}))


def viewer_app(hub: PageHub, commands: Commands, static: Path | None = None,
               origins: OriginPolicy | None = None) -> web.Application:
    """The page at ``/``, its files under ``/static/``, its socket at ``/ws``; only for
    requests that ``origins`` (default: loopback names only) permits."""
    folder = static or static_folder()

    async def index(_: web.Request) -> web.FileResponse:
        return web.FileResponse(folder / "index.html")

    async def page_socket(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=PING_S, max_msg_size=MAX_COMMAND_BYTES)
        await ws.prepare(request)
        slot = hub.attach()
        sender = asyncio.get_running_loop().create_task(_send_items(ws, slot))
        try:
            async for message in ws:
                if message.type != WSMsgType.TEXT:
                    hub.rejects.reject("not_text")
                    continue
                try:
                    command = parse_command(message.data)
                    if command["type"] == "next":
                        slot.ack()
                    else:
                        await commands(command)
                except ViewerCommandError as exc:
                    hub.rejects.reject("bad_command")
                    await _send_error(ws, str(exc))
                except Exception as exc:  # whatever one command raises: one counted reject
                    await _send_error(ws, hub.rejects.unexpected(exc, where="command"))
        finally:
            hub.detach(slot)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sender
        return ws

    def refused(reason: str, request: web.Request) -> None:
        hub.rejects.reject(reason, host=request.headers.get("Host", "")[:100],
                           origin=request.headers.get("Origin", "")[:100])

    app = web.Application(middlewares=[origin_middleware(origins or OriginPolicy(), refused)])
    app.router.add_get("/", index)
    app.router.add_get("/ws", page_socket)
    app.router.add_static("/static/", folder)
    return app
