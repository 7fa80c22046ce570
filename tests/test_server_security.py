"""Shared-secret HMAC, replays, wrong tokens, rate limits and a 100,000-datagram fuzzing flood
against the real server."""

from __future__ import annotations

import asyncio
import contextlib
import time
import urllib.request

import numpy as np
import pytest

from dve.protocol.codec import decode_datagram
from dve.protocol.extension import (
    HeartbeatPdu,
    JoinPdu,
    StatusReportPdu,
    StatusRequestPdu,
)
from dve.protocol.session.auth import sign
from dve.protocol.transport import UdpEndpoint

from test_server_support import CONTROL, TestClient, run_server

pytestmark = pytest.mark.netns
SECRET = b"correct horse battery"
FLOOD = 100_000


def _rejects(reason: str) -> float:
    text = urllib.request.urlopen("http://127.0.0.1:9300/metrics", timeout=5).read().decode()
    for line in text.splitlines():
        if line.startswith(f'dve_rejects_total{{reason="{reason}"}}'):
            return float(line.split()[-1])
    return 0.0


async def test_hmac_replay_token_and_rate_limits(netns) -> None:
    with run_server(netns, "--tick-hz", "30", "--secret", SECRET.decode(),
                    "--metrics-port", "9300", env={"DVE_RATE_PDUS": "50"}):
        async with TestClient.connect("ok", secret=SECRET) as good, \
                TestClient.connect("bad", secret=b"wrong secret!") as bad:
            welcome = await good.join()
            assert (await good.heartbeat(3)).sequence == 3
            with pytest.raises(TimeoutError):
                await bad.join(timeout=1.5)  # a Join with a forged mac gets no Welcome
            token = welcome.session_token
            beat = HeartbeatPdu(session_token=token, sequence=9, sent_time=0.0).encode()
            for datagram in (sign(beat, token, good.counter, SECRET),  # replayed counter
                             sign(beat, token, 99, b"not the secret"),  # forged
                             sign(beat, b"\x01" * 16, 100, SECRET),  # unknown token
                             beat):  # no trailer at all
                await good.send_raw(datagram)
                await asyncio.sleep(0.05)
            # a burst from one session (4000 PDUs, the limit is 50/s) is throttled; the session
            # survives
            flood = [sign(beat, token, good.counter + 1 + j, SECRET) for j in range(2000)]
            for i in range(0, 2000, 250):
                await good.control.send(flood[i:i + 250], CONTROL)
            good.counter += 2000
            for attempt in range(5):  # until the flood's backlog is through and the bucket refilled
                with contextlib.suppress(TimeoutError):
                    assert (await good.heartbeat(100 + attempt)).sequence == 100 + attempt
                    break
            else:
                raise AssertionError("the throttled session never recovered")
            counts = await asyncio.to_thread(
                lambda: {r: _rejects(r) for r in ("replay", "bad_mac", "unknown_token",
                                                  "missing_trailer", "rate_limited")})
    assert counts["replay"] >= 1 and counts["bad_mac"] >= 2 and counts["unknown_token"] == 1
    assert counts["missing_trailer"] == 1  # the bare Heartbeat
    assert counts["rate_limited"] > 1000


def _malformed(rng: np.random.Generator, n: int) -> list[bytes]:
    """Random bytes, truncated and bit-flipped valid PDUs, lying length fields, oversize."""
    valid = [JoinPdu(client_name="x", nonce=1).encode(),
             HeartbeatPdu(session_token=b"t" * 16, sequence=1, sent_time=0.0).encode(),
             StatusRequestPdu(nonce=3).encode()]
    out: list[bytes] = []
    for i in range(n):
        kind = i % 5
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(1, 200))))
        elif kind == 1:
            pdu = valid[i % 3]
            out.append(pdu[:int(rng.integers(1, len(pdu)))])
        elif kind == 2:
            pdu = bytearray(valid[i % 3])
            for _ in range(3):
                pdu[int(rng.integers(12, len(pdu)))] ^= 1 << int(rng.integers(0, 8))
            out.append(bytes(pdu))
        elif kind == 3:
            pdu = bytearray(valid[i % 3])
            pdu[8:10] = int(rng.integers(0, 65536)).to_bytes(2, "big")
            out.append(bytes(pdu))
        else:
            out.append(bytes([7, 1, 1, 1]) + rng.bytes(9000))
    return out


async def _status() -> dict[str, float]:
    async with await UdpEndpoint.open(0) as endpoint:
        for _ in range(20):
            await endpoint.send([StatusRequestPdu(nonce=77).encode()], CONTROL)
            try:
                data, _ = await asyncio.wait_for(endpoint.recv(), 0.5)
            except TimeoutError:
                continue
            (report,) = decode_datagram(data)
            assert isinstance(report, StatusReportPdu)
            return dict(report.stats)
    raise AssertionError("no StatusReport")


async def test_fuzzing_flood_does_not_stop_the_tick(netns) -> None:
    variants = _malformed(np.random.default_rng(6), 2000)
    with run_server(netns, "--tick-hz", "30") as server:
        idle, t_idle = await _status(), time.monotonic()
        await asyncio.sleep(2.0)
        before, t0 = await _status(), time.monotonic()
        idle_ticks_per_s = (before["ticks"] - idle["ticks"]) / (t0 - t_idle)
        # from 16 ports: the control inbox is fair between sources and hands one source
        # only its share per tick, so a single port's flood would mostly be shed unread
        async with contextlib.AsyncExitStack() as stack:
            flooders = [await stack.enter_async_context(await UdpEndpoint.open(0))
                        for _ in range(16)]
            for start in range(0, FLOOD, 1000):
                await flooders[start // 1000 % 16].send(
                    [variants[(start + i) % len(variants)] for i in range(1000)], CONTROL)
                await asyncio.sleep(0.02)
        after, t1 = await _status(), time.monotonic()
        ticks_per_s = (after["ticks"] - before["ticks"]) / (t1 - t0)
        async with TestClient.connect("after") as client:  # still serving sessions
            await client.join()
            assert (await client.heartbeat(1)).sequence == 1
        assert server.process.poll() is None
        code, _ = server.stop()
    assert code == 0
    # the same machine's rate without the flood is the yardstick (it is shared and noisy)
    assert ticks_per_s >= 0.8 * idle_ticks_per_s, (ticks_per_s, idle_ticks_per_s)
    # what the server read it rejected and counted; the rest the kernel or the bounded
    # queue dropped unread (the drops are counted too: dve_inbound_dropped)
    assert after["rejects"] - before["rejects"] >= 0.15 * FLOOD
