"""``dve record``, ``dve replay``, ``dve inspect``, ``dve export``: argument parsing only
(dve.client.sessions.record, .replayer and .inspect_session do the work).

dve/cli.py registers all four with the top-level group.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import click


def _size(text: str | None) -> int | None:
    """Bytes, with an optional k/M/G suffix (powers of 1024)."""
    if text is None:
        return None
    scale = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30}.get(text[-1:].lower(), 1)
    number = text[:-1] if scale > 1 else text
    try:
        value = int(float(number) * scale)
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a size (e.g. 500M)") from None
    if value <= 4096:
        raise click.BadParameter(f"{text!r}: a session file needs more than 4 KiB")
    return value


def _numbers(text: str, count: int, kind: type, what: str) -> tuple[Any, ...]:
    try:
        values = tuple(kind(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r} is not {what}") from None
    if len(values) != count:
        raise click.BadParameter(f"{text!r} is not {what}")
    return values


def _host_port(text: str, default_port: int) -> tuple[str, int]:
    host, _, port = text.partition(":")
    if not host or (port and not port.isdigit()):
        raise click.BadParameter(f"{text!r} is not HOST[:PORT]")
    return host, int(port) if port else default_port


def _echo_err(line: str) -> None:
    click.echo(line, err=True)


def _runtime(work):
    """Expected failures become one-line errors (exit 1)."""
    from dve.client.errors import ClientError
    from dve.client.sessions.inspect import InspectError
    from dve.protocol.session_file import SessionFileError
    from dve.protocol.transport import TransportError

    try:
        return work()
    except KeyboardInterrupt:
        return None
    except (ClientError, InspectError, SessionFileError, TransportError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


@click.command("record")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="The session file to write (SESSION.dvr).")
@click.option("--server", default="127.0.0.1:3001", show_default=True, metavar="HOST[:PORT]",
              help="The server's control port (its Welcome names the groups to join).")
@click.option("--group", "session_group", default="239.255.0.1", show_default=True,
              help="Session multicast group.")
@click.option("--port", "session_port", type=click.IntRange(1, 65535), default=3000,
              show_default=True, help="Session group port.")
@click.option("--iface", "interface", default="127.0.0.1", show_default=True,
              help="Multicast interface address.")
@click.option("--secret", envvar="DVE_SECRET", help="Shared secret for the AuthTrailer HMAC.")
@click.option("--join-timeout", type=click.FloatRange(min=0.1), default=5.0, show_default=True)
@click.option("--cells", metavar="I,J[;I,J...]",
              help="Record only these grid cells' groups (plus session and room groups).")
@click.option("--region", metavar="XMIN,YMIN,XMAX,YMAX",
              help="Record only the grid cells this rectangle (metres) covers.")
@click.option("--duration", type=click.FloatRange(min=0.0, min_open=True),
              help="Stop after this many seconds (default: until Ctrl-C / SIGTERM).")
@click.option("--max-size", metavar="BYTES", help="Stop before the file grows past this (500M).")
@click.option("--rotate-size", metavar="BYTES",
              help="Start a new file (SESSION-001.dvr, -002, ...) at this size.")
@click.option("--rotate-seconds", type=click.FloatRange(min=1.0),
              help="Start a new file every this many seconds.")
@click.option("--repair", "repair_file", type=click.Path(exists=True, dir_okay=False,
                                                         path_type=Path),
              help="Do not record: rewrite FILE's index (after a crash) and exit.")
def record_command(output: Path | None, server: str, session_group: str, session_port: int,
                   interface: str, secret: str | None, join_timeout: float, cells: str | None,
                   region: str | None, duration: float | None, max_size: str | None,
                   rotate_size: str | None, rotate_seconds: float | None,
                   repair_file: Path | None) -> None:
    """Record every PDU of a running session to a .dvr file (with the start snapshot)."""
    from dve.client.config import ClientConfig
    from dve.client.sessions.record import RecordOptions, repair, run_record

    if repair_file is not None:
        records, warnings = _runtime(lambda: repair(repair_file))
        for warning in warnings:
            click.echo(f"repaired: {warning}", err=True)
        click.echo(f"{repair_file}: {records} records indexed")
        return
    if output is None:
        raise click.UsageError("record needs -o SESSION.dvr (or --repair FILE)")
    host, control_port = _host_port(server, 3001)
    picked = tuple(_numbers(c, 2, int, "I,J") for c in cells.split(";")) if cells else ()
    try:
        config = ClientConfig(server_host=host, control_port=control_port,
                              session_group=session_group, session_port=session_port,
                              interface=interface, name="recorder", wants_avatar=False,
                              secret=secret.encode() if secret else None,
                              join_timeout=join_timeout)
        options = RecordOptions(
            output=output, config=config, cells=picked,
            region=_numbers(region, 4, float, "XMIN,YMIN,XMAX,YMAX") if region else None,
            duration=duration, max_size=_size(max_size), rotate_size=_size(rotate_size),
            rotate_seconds=rotate_seconds)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    stats = _runtime(lambda: run_record(options, out=_echo_err))
    if stats is not None:
        files = ", ".join(str(p) for p in stats.files)
        click.echo(f"recorded {stats.records} datagrams from {stats.groups} groups in "
                   f"{stats.seconds:.1f} s to {files} (kernel drops {stats.kernel_drops}"
                   f"{'; stopped: ' + stats.stopped if stats.stopped else ''})")


@click.command("replay")
@click.argument("source", type=click.Path(exists=True, dir_okay=False))
@click.option("--speed", default="1", show_default=True, metavar="FACTOR|max",
              help="0.1 .. 1000, or max (as fast as possible).")
@click.option("--from", "start", metavar="TIME",
              help="Start here: seconds, HH:MM:SS (UTC) or an ISO date-time.")
@click.option("--to", "to", multiple=True, metavar="TIME|ADDR:PORT",
              help="End time (like --from), or A.B.C.D:PORT to send every datagram there "
                   "by unicast instead of to its multicast group (may be given twice).")
@click.option("--until", metavar="TIME", help="End time (same as --to TIME).")
@click.option("--loop", is_flag=True, help="Start again at --from after the end.")
@click.option("--hold", is_flag=True,
              help="At the end, stay paused (serving late joiners) until a seek or q.")
@click.option("--exercise", type=click.IntRange(0, 255), help="Rewrite the exercise id.")
@click.option("--port", "capture_port", type=click.IntRange(1, 65535),
              help="For pcap/pcapng input: the UDP port that carries DIS (default 3000).")
@click.option("--iface", "interface", default="127.0.0.1", show_default=True)
@click.option("--keep-timestamps", is_flag=True, help="Leave the DIS timestamps as recorded.")
@click.option("--no-serve", is_flag=True,
              help="Do not answer Join or serve snapshots (another server holds the ports).")
@click.option("--control-port", type=click.IntRange(1, 65535), default=3001, show_default=True)
@click.option("--snapshot-port", type=click.IntRange(0, 65535), default=3002, show_default=True)
@click.option("--quiet", is_flag=True, help="No progress bar or keyboard control.")
@click.option("--realtime", is_flag=True,
              help="Run with SCHED_FIFO priority (root): sub-ms timing on a busy machine.")
def replay_command(source: str, speed: str, start: str | None, to: tuple[str, ...],
                   until: str | None, loop: bool, hold: bool, exercise: int | None,
                   capture_port: int | None, interface: str, keep_timestamps: bool,
                   no_serve: bool, control_port: int, snapshot_port: int, quiet: bool,
                   realtime: bool) -> None:
    """Re-emit a recorded session or a DIS capture with its original timing.

    Keys (on a terminal): space pauses/resumes, arrows seek 10 s, + and - change speed,
    q quits. Clients joining the replay get the world as it is at the replay position.
    """
    from dve.client.sessions.replay import run_replay
    from dve.client.sessions.replay_cli import (
        ReplayOptions,
        is_destination,
        parse_speed,
        parse_time,
    )
    from dve.client.sessions.replay_sources import ReplayError, open_source

    destinations = [t for t in to if is_destination(t)]
    ends = [t for t in to if not is_destination(t)] + ([until] if until else [])
    if len(destinations) > 1 or len(ends) > 1:
        raise click.UsageError("give at most one end time and one ADDR:PORT destination")
    head = _runtime(lambda: open_source(source, capture_port).header)  # a bad file: exit 1
    try:
        destination = _host_port(destinations[0], 3000) if destinations else None
        interactive = not quiet and sys.stdout.isatty()
        options = ReplayOptions(
            speed=parse_speed(speed), start=parse_time(start, head.start_time) if start else 0.0,
            end=parse_time(ends[0], head.start_time) if ends else None, loop=loop,
            hold_at_end=hold,
            exercise=exercise, destination=destination, port=capture_port,
            interface=interface, rewrite_timestamps=not keep_timestamps, serve=not no_serve,
            control_port=control_port, snapshot_port=snapshot_port, keyboard=interactive,
            progress=interactive)
    except ReplayError as exc:
        raise click.UsageError(str(exc)) from exc
    stats = _runtime(lambda: run_replay(source, options, out=_echo_err, realtime=realtime))
    if stats is not None:
        speed_text = "max" if options.speed == math.inf else f"{options.speed:g}x"
        click.echo(f"replayed {stats.records} datagrams, {stats.pdus} PDUs in "
                   f"{stats.wall_seconds:.2f} s at {speed_text} ({stats.pdus_per_second:,.0f} "
                   f"PDUs/s; {stats.late_joins} late joins, {stats.damaged_chunks} damaged "
                   f"chunks skipped, {stats.loops} loops)")
        for name, count in sorted(stats.leniency.counts.items()):
            click.echo(f"warning: {count} {name} (read leniently, sent as recorded)")


@click.command("inspect")
@click.argument("session", type=click.Path(exists=True, dir_okay=False))
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False),
              help="Draw PDU rate, entity count and a map of the tracks (PNG).")
@click.option("--port", "capture_port", type=click.IntRange(1, 65535),
              help="For pcap/pcapng input: the UDP port that carries DIS.")
def inspect_command(session: str, plot_path: str | None, capture_port: int | None) -> None:
    """Summarise a session: duration, PDUs by type, entities, bytes/s, gaps, damage."""
    from dve.client.sessions.inspect import plot, summarise

    summary = _runtime(lambda: summarise(session, capture_port, tracks=plot_path is not None))
    for line in summary.lines():
        click.echo(line)
    if plot_path:
        _runtime(lambda: plot(summary, plot_path))
        click.echo(f"plot written to {plot_path}")


@click.command("export")
@click.argument("session", type=click.Path(exists=True, dir_okay=False))
@click.option("--pcap", "pcap_path", type=click.Path(dir_okay=False),
              help="A pcap with one PDU per UDP datagram to port 3000 (tshark shows each).")
@click.option("--jsonl", "jsonl_path", type=click.Path(dir_okay=False),
              help="One JSON object per PDU (time, source, group, every field).")
@click.option("--port", "capture_port", type=click.IntRange(1, 65535),
              help="For pcap/pcapng input: the UDP port that carries DIS.")
def export_command(session: str, pcap_path: str | None, jsonl_path: str | None,
                   capture_port: int | None) -> None:
    """Write a session's PDUs as pcap or JSON lines."""
    from dve.client.sessions.inspect import export_jsonl, export_pcap

    if not pcap_path and not jsonl_path:
        raise click.UsageError("export needs --pcap OUT and/or --jsonl OUT")

    told: set[str] = set()

    def warn(line: str) -> None:  # once, when both --pcap and --jsonl read the file
        if line not in told:
            told.add(line)
            click.echo(f"warning: {line}", err=True)

    if pcap_path:
        count = _runtime(lambda: export_pcap(session, pcap_path, capture_port, warn))
        click.echo(f"{count} PDUs written to {pcap_path}")
    if jsonl_path:
        count = _runtime(lambda: export_jsonl(session, jsonl_path, capture_port, warn))
        click.echo(f"{count} PDUs written to {jsonl_path}")
