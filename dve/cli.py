"""The ``dve`` command line: argument parsing that dispatches to the subsystems.

Exit codes: 0 success, 1 runtime failure (one-line message, no traceback), 2 usage error.
"""

from __future__ import annotations

import json
import sys
import time

import click

from dve import __version__
from dve.extras import MissingExtraError


class _Commands(click.Group):
    """The ``dve`` group; a command whose extra is not installed ends in one line, exit 1."""

    def invoke(self, ctx: click.Context) -> object:
        try:
            return super().invoke(ctx)
        except MissingExtraError as exc:
            click.echo(f"dve {ctx.invoked_subcommand}: {exc}", err=True)
            ctx.exit(1)


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="dve")
def cli() -> None:
    """dve: a distributed virtual environment speaking DIS 7 over UDP multicast."""


@cli.group()
def pdu() -> None:
    """Decode and craft DIS / dve PDUs (captures, raw files, hex, JSON)."""


@pdu.command("decode")
@click.argument("source", type=click.Path(allow_dash=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="One JSON object per PDU, every field.")
def pdu_decode(source: str, as_json: bool) -> None:
    """Print each PDU of SOURCE: a pcap/pcapng capture, a raw PDU file, or - for hex on stdin.

    Malformed datagrams are reported and counted, never fatal; a summary of counts per
    PDU type and per rejection reason ends the output. Exit 1 when SOURCE held datagrams
    and none of them decoded.
    """
    from dve.protocol import pdutool

    data = sys.stdin.buffer.read() if source == "-" else _read_file(source)
    summary = pdutool.DecodeSummary()
    try:
        datagrams = pdutool.read_datagrams(data, hex_text=source == "-", summary=summary)
    except pdutool.InputError as exc:
        raise click.ClickException(f"{source}: {exc}") from exc
    for datagram, offset, item in pdutool.decode_datagrams(datagrams, summary):
        if as_json:
            click.echo(json.dumps(pdutool.as_json_line(datagram, offset, item)))
        else:
            click.echo(pdutool.describe(datagram, offset, item))
    if as_json:
        click.echo(json.dumps(summary.as_json()))
    else:
        for line in summary.lines():
            click.echo(line)
    if datagrams and not summary.pdus:  # a script must see that nothing decoded
        raise click.ClickException(f"{source}: none of its {len(datagrams)} datagrams decoded")


@pdu.command("encode")
@click.option(
    "--json",
    "spec",
    required=True,
    type=click.Path(allow_dash=True, dir_okay=False),
    help="JSON spec: a PDU map, a list of maps, or `dve pdu decode --json` lines.",
)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, writable=True),
    help="Write the datagrams' raw bytes here (back to back).",
)
@click.option(
    "--pcap",
    "pcap_out",
    type=click.Path(dir_okay=False, writable=True),
    help="Write a pcap (Ethernet/IPv4/UDP) that Wireshark opens.",
)
@click.option(
    "--max-size",
    type=click.IntRange(12, 8192),
    default=1400,
    show_default=True,
    help="Largest datagram; PDUs are bundled up to this size.",
)
@click.option("--src", default="127.0.0.1:3000", show_default=True, help="pcap source ADDR:PORT.")
@click.option("--dst", default="239.255.0.1:3000", show_default=True, help="pcap destination.")
def pdu_encode(
    spec: str, output: str | None, pcap_out: str | None, max_size: int, src: str, dst: str
) -> None:
    """Write the datagrams for a JSON description of PDUs (the inverse of decode --json).

    Without -o or --pcap the datagrams are printed as hex, one per line.
    """
    from dve.protocol import pdutool
    from dve.protocol.jsonio import PduSpecError
    from dve.protocol.pcap import write_pcap

    text = sys.stdin.read() if spec == "-" else _read_file(spec).decode("utf-8", "replace")
    try:
        datagrams = pdutool.encode_spec(pdutool.parse_spec(text), max_size)
    except PduSpecError as exc:
        raise click.ClickException(f"{spec}: {exc}") from exc
    if output:
        _write_file(output, b"".join(datagrams))
    if pcap_out:
        start = time.time()
        packets = [(start + i * 1e-3, d) for i, d in enumerate(datagrams)]
        try:
            capture = write_pcap(packets, src=_endpoint(src), dst=_endpoint(dst))
        except ValueError as exc:
            raise click.ClickException(str(exc)) from exc
        _write_file(pcap_out, capture)
    if not output and not pcap_out:
        for datagram in datagrams:
            click.echo(datagram.hex())
    click.echo(f"{len(datagrams)} datagram(s), {sum(map(len, datagrams))} bytes", err=True)


def _endpoint(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise click.BadParameter(f"{text!r} is not ADDR:PORT")
    return host, int(port)


def _read_file(path: str) -> bytes:
    try:
        with open(path, "rb") as handle:
            return handle.read()
    except OSError as exc:
        raise click.ClickException(f"cannot read {path}: {exc.strerror}") from exc


def _write_file(path: str, data: bytes) -> None:
    try:
        with open(path, "wb") as handle:
            handle.write(data)
    except OSError as exc:
        raise click.ClickException(f"cannot write {path}: {exc.strerror}") from exc


def _add_subsystem_commands() -> None:
    """The server's and the clients' commands live in their own modules (dve/cli_*.py)."""
    from dve.cli_client import client_command, haptic_command, tracker_command
    from dve.cli_demo import demo_command
    from dve.cli_loadtest import loadtest_command
    from dve.cli_record import export_command, inspect_command, record_command, replay_command
    from dve.cli_server import server_command, status_command
    from dve.cli_view import view_command

    for command in (server_command, status_command, client_command, tracker_command,
                    haptic_command, demo_command, view_command, loadtest_command,
                    record_command, replay_command, inspect_command, export_command):
        cli.add_command(command)


_add_subsystem_commands()


def main() -> None:
    """Console-script entry point."""
    cli()
