"""``dve status``: ask a running server for its live summary over the control port.

A server with a shared secret answers only a StatusRequest that carries an AuthTrailer with
an empty session token and a valid mac, signed the way a Join is (counter 0).
"""

from __future__ import annotations

import asyncio
import secrets

from dve.protocol.auth import sign
from dve.protocol.codec import decode_datagram
from dve.protocol.errors import ProtocolError
from dve.protocol.extension import StatusReportPdu, StatusRequestPdu
from dve.protocol.transport import Address, UdpEndpoint, new_event_loop

ATTEMPTS = 3
#: Stats that are counts: printed by ``--json`` as integers.
_COUNTS = frozenset(("entities", "clients", "overruns", "rejects", "ticks", "event_sequence"))


class StatusUnavailable(RuntimeError):
    """No StatusReport came back."""


async def _query(server: Address, timeout: float, secret: bytes | None) -> dict[str, float]:
    nonce = secrets.randbits(32)
    request = StatusRequestPdu(nonce=nonce).encode()
    if secret is not None:
        request = sign(request, b"", 0, secret)
    async with await UdpEndpoint.open(0, "127.0.0.1" if server[0].startswith("127.")
                                      else "0.0.0.0") as endpoint:
        for _ in range(ATTEMPTS):
            await endpoint.send([request], server)
            try:
                deadline = asyncio.get_running_loop().time() + timeout / ATTEMPTS
                while (left := deadline - asyncio.get_running_loop().time()) > 0:
                    data, _ = await asyncio.wait_for(endpoint.recv(), left)
                    try:
                        pdus = decode_datagram(data)
                    except ProtocolError:
                        continue
                    for pdu in pdus:
                        if isinstance(pdu, StatusReportPdu) and pdu.nonce == nonce:
                            return dict(pdu.stats)
            except TimeoutError:
                continue
    raise StatusUnavailable(f"no answer from {server[0]}:{server[1]} within {timeout:.1f} s")


def query_status(server: Address, timeout: float = 3.0,
                 secret: bytes | None = None) -> dict[str, float]:
    """The server's stats map (StatusReport); ``secret`` signs the request. Counts come
    back as ints (the PDU carries every stat as a float)."""
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        stats = runner.run(_query(server, timeout, secret))
    return {name: int(value) if name in _COUNTS and float(value).is_integer() else value
            for name, value in stats.items()}


_ORDER = ("tick_hz", "tick_rate", "tick_p50_ms", "tick_p99_ms", "overruns", "entities",
          "clients", "pdus_in_per_s", "pdus_out_per_s", "bytes_in_per_s", "bytes_out_per_s",
          "rejects_per_s", "rejects", "event_sequence", "simulation_time")


def format_status(stats: dict[str, float]) -> list[str]:
    """One ``name  value`` line per stat, the known ones first."""
    names = [n for n in _ORDER if n in stats] + sorted(set(stats) - set(_ORDER))
    width = max(map(len, names), default=0)
    return [f"{name:<{width}}  {stats[name]:.6g}" for name in names]
