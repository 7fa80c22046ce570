"""The /metrics endpoint runs on the server's event loop (issue #24, item 14): idle and
slow connections cost no thread, are bounded in number and time, and never lock a scraper
out."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
import urllib.request

import pytest

from dve.server.metrics_http import CONNECTION_LIFETIME_S, MAX_CONNECTIONS

from test_server_support import run_server

pytestmark = pytest.mark.netns
METRICS = ("127.0.0.1", 9300)
IDLE_CONNECTIONS = 200


def _threads(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


def _scrape() -> str:
    url = f"http://{METRICS[0]}:{METRICS[1]}/metrics"
    return urllib.request.urlopen(url, timeout=3).read().decode()


Connection = tuple[asyncio.StreamReader, asyncio.StreamWriter]


async def _open(n: int, first_bytes: bytes = b"") -> list[Connection]:
    connections = []
    for _ in range(n):
        reader, writer = await asyncio.open_connection(*METRICS)
        if first_bytes:
            writer.write(first_bytes)
        connections.append((reader, writer))
    return connections


async def _closed_by_server(connection: Connection, timeout: float) -> bool:
    """Whether the server closed this connection (EOF or reset) within ``timeout``."""
    reader, _ = connection
    try:
        await asyncio.wait_for(reader.read(), timeout)
    except TimeoutError:
        return False
    except ConnectionError:
        return True
    return reader.at_eof()


async def test_idle_and_slow_connections_cost_no_threads_and_time_out(netns) -> None:
    with run_server(netns, "--tick-hz", "30", "--metrics-port", str(METRICS[1])) as server:
        pid = server.process.pid
        assert "dve_tick_seconds" in await asyncio.to_thread(_scrape)
        threads = _threads(pid)
        idle = await _open(IDLE_CONNECTIONS)
        slow = await _open(10, b"GET /metrics HTTP/1.1\r\nHost: x\r\n")  # never finished
        await asyncio.sleep(0.5)
        assert _threads(pid) <= threads  # a prometheus-client server would have 210 more
        started = time.monotonic()
        text = await asyncio.to_thread(_scrape)  # a scraper still gets in at once
        assert "dve_rejects_total" in text and time.monotonic() - started < 2.0
        evicted = sum(float(line.split()[-1]) for line in text.splitlines()
                      if 'reason="metrics_connection_evicted"' in line)
        assert evicted >= IDLE_CONNECTIONS + 10 - MAX_CONNECTIONS
        # whatever survived the eviction is closed once its lifetime is up
        survivors = (idle + slow)[-MAX_CONNECTIONS // 2:]
        closed = await asyncio.gather(*(_closed_by_server(w, CONNECTION_LIFETIME_S + 3.0)
                                        for w in survivors))
        assert all(closed)
        for _, writer in idle + slow:
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()
        assert server.process.poll() is None
        code, took = server.stop()
    assert code == 0 and took < 3.0
