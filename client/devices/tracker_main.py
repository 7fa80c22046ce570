"""``dve tracker``'s main: pick the source, join with an avatar, publish until done.

Line sources are fed by the event loop: stdin lines as they come, or UDP datagrams of
lines on a local port (a VRPN-to-UDP bridge, say).
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from collections.abc import Callable
from dataclasses import dataclass, field

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.devices.bvh_motion import load_bvh
from dve.client.devices.deepmimic import DEFAULT_JOINTS, load_deepmimic
from dve.client.devices.status_lines import StatusLines, joined_line
from dve.client.devices.tracker import FilterSettings, Source, run_tracker
from dve.client.devices.tracker_sources import BvhSource, LineSource, SyntheticSource
from dve.client.errors import ClientError
from dve.client.stopping import stop_on_signals
from dve.protocol.transport import TransportError, UdpEndpoint, new_event_loop

SOURCES = ("synthetic", "bvh", "deepmimic", "udp", "stdin")
BVH_JOINTS = ["Head", "LeftHand", "RightHand"]


class SourceSpecError(ClientError):
    """A ``--source`` that needs an argument it was not given, or names no source."""


@dataclass(frozen=True)
class TrackerOptions:
    config: ClientConfig
    source: str
    argument: str | None = None
    joints: list[str] | None = None
    bvh_scale: float = 0.01
    y_up: bool = True
    sensors: int = 3
    rate: float = 120.0
    duration: float | None = None
    filters: FilterSettings = field(default_factory=FilterSettings)
    quiet: bool = False  # no status line every few seconds


def check_source(kind: str, argument: str | None) -> None:
    """Raise :class:`SourceSpecError` for a source spec that cannot work (a usage error,
    found before joining)."""
    if kind not in SOURCES:
        raise SourceSpecError(f"unknown source {kind!r}: one of {', '.join(SOURCES)}")
    if kind in ("bvh", "deepmimic", "udp") and not argument:
        what = {"bvh": "FILE", "deepmimic": "CLIP", "udp": "PORT"}[kind]
        raise SourceSpecError(f"--source {kind} needs {what}")
    if kind == "udp":
        _port(argument)


def make_source(options: TrackerOptions) -> Source:
    """The source object; line sources come back unfed (the caller attaches a reader)."""
    kind, argument = options.source, options.argument
    check_source(kind, argument)
    if kind == "synthetic":
        return SyntheticSource()
    if kind == "bvh":
        motion = load_bvh(argument, scale=options.bvh_scale, y_up=options.y_up)
        return BvhSource.of(motion, options.joints or BVH_JOINTS)
    if kind == "deepmimic":
        return BvhSource.of(load_deepmimic(argument), options.joints or DEFAULT_JOINTS)
    return LineSource(sensors=options.sensors)


async def feed_udp(source: LineSource, port: int, host: str, clock: Callable[[], float]
                   ) -> None:
    """Feed the datagrams of lines arriving on ``host:port`` into ``source`` until cancelled."""
    async with await UdpEndpoint.open(port, host) as endpoint:
        while True:
            try:
                data, _ = await endpoint.recv()
            except TransportError:
                if endpoint.closed:
                    return
                continue
            source.feed(data.decode("utf-8", "replace"), clock())


async def feed_stdin(source: LineSource, clock: Callable[[], float]) -> None:
    """Feed stdin's lines into ``source`` until end of input."""
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    while line := await reader.readline():
        source.feed(line.decode("utf-8", "replace"), clock())


async def _main(options: TrackerOptions, out: Callable[[str], None]) -> dict[str, float]:
    source = make_source(options)
    async with Client(options.config) as client:
        out(joined_line(client, f"tracker, {options.source} source at {options.rate:g} Hz"))
        status = StatusLines(out, client.clock, options.quiet)
        published = [0]

        def on_publish(now: float, pdu: object) -> None:
            published[0] += 1
            status.tick(lambda: f"tracker: {published[0]} TrackerState PDUs published")

        feeder = None
        if isinstance(source, LineSource):
            if options.source == "udp":
                port = _port(options.argument)
                feeder = asyncio.create_task(feed_udp(source, port, options.config.interface,
                                                       client.clock))
            else:
                feeder = asyncio.create_task(feed_stdin(source, client.clock))
        try:
            with stop_on_signals() as stop:
                stats = await run_tracker(client, source, rate=options.rate,
                                          duration=options.duration, settings=options.filters,
                                          anchor=not isinstance(source, LineSource),
                                          on_publish=on_publish, stop=stop)
        finally:
            if feeder is not None:
                feeder.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await feeder
        summary = {"published": float(stats.published), "rate_hz": stats.rate(),
                   "lost_reports": float(stats.lost_reports)}
        if isinstance(source, LineSource):
            summary["rejected_lines"] = float(source.rejected)
        out(" ".join(f"{k}={v:g}" for k, v in summary.items()))
        return summary


def _port(text: str | None) -> int:
    if text is None or not text.isdigit() or not 1 <= int(text) <= 65535:
        raise SourceSpecError(f"UDP port {text!r} is not 1..65535")
    return int(text)


def run_tracker_app(options: TrackerOptions, out: Callable[[str], None] = print
                    ) -> dict[str, float]:
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(_main(options, out))
