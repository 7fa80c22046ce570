"""The ``dve server`` and ``dve status`` commands: argument parsing only (see dve.server)."""

from __future__ import annotations

import json
import sys

import click


@click.command("server")
@click.option("--config", "config_file", type=click.Path(dir_okay=False),
              help="TOML settings file (keys as in dve.server.config.ServerSettings).")
@click.option("--world", type=click.Path(dir_okay=False), help="World file (default: embedded).")
@click.option("--tick-hz", type=float, help="Tick rate (default 60).")
@click.option("--exercise", type=int, help="DIS exercise id.")
@click.option("--iface", help="Interface address for multicast and the server's ports.")
@click.option("--ttl", type=int, help="Multicast TTL (0 keeps traffic on the host).")
@click.option("--group-base", help="Session multicast group.")
@click.option("--port", type=int, help="Multicast UDP port.")
@click.option("--control-port", type=int, help="Unicast control port (UDP).")
@click.option("--snapshot-port", type=int, help="Late-join snapshot port (TCP).")
@click.option("--metrics-port", type=int, help="Prometheus port (0 = off).")
@click.option("--timeout", type=float, help="Seconds of silence before a client is dropped.")
@click.option("--max-clients", type=int, help="Joins beyond this many clients are refused.")
@click.option("--pending-timeout", type=float,
              help="Seconds a welcomed client may stay silent before it is dropped (3).")
@click.option("--max-pending", type=int,
              help="Welcomed-but-silent clients kept; a new Join ends the oldest (256).")
@click.option("--heartbeat-interval", type=float, help="Heartbeat period told to clients.")
@click.option("--recovery-window", type=int, help="Event PDUs kept for Nack recovery.")
@click.option("--dr-heartbeat", type=float, help="Seconds between updates of an idle entity.")
@click.option("--dr-adaptive/--no-dr-adaptive", default=None,
              help="Shadow-model choice of dead-reckoning algorithm per entity.")
@click.option("--physics-backend", type=click.Choice(["numpy", "opencl", "auto"]),
              help="Physics on numpy (default: the reference, bit-reproducible), OpenCL "
                   "(numpy with a warning where no device can run it) or auto (the faster "
                   "of the two on a few steps of the world, timed at start-up).")
@click.option("--secret", help="Shared secret: client datagrams must carry a valid HMAC.")
@click.option("--snapshot-dir", type=click.Path(file_okay=False), help="Disk snapshots here.")
@click.option("--snapshot-interval", type=float, help="Seconds between disk snapshots.")
@click.option("--restore", is_flag=True, default=None, help="Start from the newest snapshot.")
@click.option("--pidfile", type=click.Path(dir_okay=False), help="Write the process id here.")
@click.option("--log-json", is_flag=True, default=None, help="One JSON object per log line.")
@click.option("--log-level", type=click.Choice(["debug", "info", "warning", "error"]))
def server_command(config_file: str | None, **options: object) -> None:
    """Run the authoritative server in the foreground (SIGTERM/SIGINT stop it, SIGHUP reloads).

    Exit codes: 0 clean shutdown, 1 runtime failure, 2 configuration error.
    """
    from dve.server.start import run

    flags = {name: value for name, value in options.items() if value is not None}
    sys.exit(run(config_file, flags))


@click.command("status")
@click.option("--server", "address", default="127.0.0.1:3001", show_default=True,
              help="The server's control port ADDR:PORT.")
@click.option("--timeout", type=float, default=3.0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print the stats as one JSON object.")
@click.option("--secret", envvar="DVE_SECRET",
              help="The server's shared secret (it answers only signed requests).")
def status_command(address: str, timeout: float, as_json: bool, secret: str | None) -> None:
    """Print a running server's live summary (tick rate and times, entities, clients, rates)."""
    from dve.client.status import StatusUnavailable, format_status, query_status

    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise click.BadParameter(f"{address!r} is not ADDR:PORT", param_hint="--server")
    try:
        stats = query_status((host, int(port)), timeout, secret.encode() if secret else None)
    except (StatusUnavailable, OSError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    if as_json:
        click.echo(json.dumps(stats))
        return
    for line in format_status(stats):
        click.echo(line)
