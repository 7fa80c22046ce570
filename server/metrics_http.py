"""The /metrics endpoint on the server's own event loop (aiohttp's low-level server).

prometheus-client's ``start_http_server`` runs a threading HTTP server: one thread per
connection, and a connection that never sends a request keeps its thread for good, so
idle connections alone could exhaust the process. Here a connection is a protocol object
on the loop, with bounds on everything a peer controls:

- at most ``MAX_CONNECTIONS`` at once: a new one closes the oldest (counted), so idle
  peers cannot lock a scraper out;
- each lives at most ``CONNECTION_LIFETIME_S`` (a slow or idle peer is cut off) and
  answers one request (``Connection: close``);
- the text is rendered at most once per ``RENDER_INTERVAL_S`` (a scrape flood costs
  the tick loop almost nothing).
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Awaitable, Callable

from aiohttp import web
from aiohttp.web_protocol import RequestHandler
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest

MAX_CONNECTIONS = 32
CONNECTION_LIFETIME_S = 5.0
RENDER_INTERVAL_S = 0.25
SHUTDOWN_WAIT_S = 0.5


class _BoundedServer(web.Server):
    """aiohttp's server with a connection limit and a deadline per connection."""

    def __init__(self, handler: Callable[[web.BaseRequest], Awaitable[web.StreamResponse]],
                 on_refused: Callable[[], None]) -> None:
        super().__init__(handler, keepalive_timeout=CONNECTION_LIFETIME_S, access_log=None)
        self._on_refused = on_refused

    def connection_made(self, handler: RequestHandler, transport: asyncio.Transport) -> None:
        super().connection_made(handler, transport)
        connections = self.connections
        if len(connections) > MAX_CONNECTIONS:
            # the oldest goes, not the newest: idle peers cannot lock a scraper out
            self._on_refused()
            connections[0].force_close()
        asyncio.get_running_loop().call_later(CONNECTION_LIFETIME_S, transport.close)


class MetricsEndpoint:
    """Serves ``registry`` as Prometheus text at ``/metrics``."""

    def __init__(self, registry: CollectorRegistry, on_refused: Callable[[], None]) -> None:
        self.registry = registry
        self._server = _BoundedServer(self._handle, on_refused)
        self._listener: asyncio.Server | None = None
        self._rendered = (float("-inf"), b"")

    async def _handle(self, request: web.BaseRequest) -> web.StreamResponse:
        if request.method != "GET" or request.path != "/metrics":
            response = web.Response(status=404, text="only GET /metrics\n")
        else:
            now = time.monotonic()
            at, body = self._rendered
            if now - at >= RENDER_INTERVAL_S:
                body = generate_latest(self.registry)
                self._rendered = (now, body)
            response = web.Response(body=body, headers={"Content-Type": CONTENT_TYPE_LATEST})
        response.force_close()
        return response

    async def start(self, host: str, port: int, sock: socket.socket | None = None) -> None:
        """Listen on ``host:port``, or on ``sock`` (a listening socket bound already)."""
        loop = asyncio.get_running_loop()
        if sock is not None:
            self._listener = await loop.create_server(self._server, sock=sock)
        else:
            self._listener = await loop.create_server(self._server, host, port)

    async def stop(self) -> None:
        if self._listener is not None:
            self._listener.close()
        await self._server.shutdown(SHUTDOWN_WAIT_S)
