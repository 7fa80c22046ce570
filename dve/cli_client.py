"""``dve client``: argument parsing only; the work is in :mod:`dve.client.runner`."""

from __future__ import annotations

import sys

import click


def _vec(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise click.BadParameter(f"{text!r} is not X,Y[,Z]") from None
    if len(values) not in (2, 3):
        raise click.BadParameter(f"{text!r} is not X,Y[,Z]")
    return (values[0], values[1], values[2] if len(values) == 3 else 0.0)


@click.command("client")
@click.option("--server", "server_host", default="127.0.0.1", show_default=True,
              help="The server's address (its control port answers Join).")
@click.option("--control-port", type=click.IntRange(1, 65535), default=3001, show_default=True)
@click.option("--group", "session_group", default="239.255.0.1", show_default=True,
              help="Session multicast group.")
@click.option("--port", "session_port", type=click.IntRange(1, 65535), default=3000,
              show_default=True, help="Session group port.")
@click.option("--iface", "interface", default="127.0.0.1", show_default=True,
              help="Multicast interface address.")
@click.option("--name", default="client", show_default=True, help="Client and avatar name.")
@click.option("--avatar", is_flag=True, help="Spawn a controllable avatar (keyboard or --bot).")
@click.option("--bot", metavar="SPEC",
              help="Scripted avatar: wander | circle [R] | 'follow SITE:APP:ENTITY' | "
                   "'patrol FILE' (implies --avatar).")
@click.option("--quiet", is_flag=True, help="No live view: one stats line per --stats-interval.")
@click.option("--log", "log_path", type=click.Path(dir_okay=False, writable=True),
              help="Write what the client saw (JSON lines).")
@click.option("--duration", type=click.FloatRange(min=0.0, min_open=True),
              help="Run this many seconds, then leave (default: until Ctrl-C or q).")
@click.option("--stats-interval", type=click.FloatRange(min=0.05), default=1.0,
              show_default=True)
@click.option("--view-radius", type=click.FloatRange(min=1.0), default=50.0, show_default=True,
              help="Metres around the avatar/focus to receive (also the chat aura).")
@click.option("--focus", metavar="X,Y[,Z]", help="Where an observer looks (default: origin).")
@click.option("--relay", is_flag=True, help="No multicast: ask the server to relay by unicast.")
@click.option("--secret", envvar="DVE_SECRET", help="Shared secret for the AuthTrailer HMAC.")
@click.option("--join-timeout", type=click.FloatRange(min=0.1), default=3.0, show_default=True)
@click.option("--say", multiple=True, help="Chat line to send after joining (repeatable).")
@click.option("--scale", type=click.FloatRange(min=0.01), default=2.0, show_default=True,
              help="Map scale: metres per character column.")
def client_command(server_host: str, control_port: int, session_group: str, session_port: int,
                   interface: str, name: str, avatar: bool, bot: str | None, quiet: bool,
                   log_path: str | None, duration: float | None, stats_interval: float,
                   view_radius: float, focus: str | None, relay: bool, secret: str | None,
                   join_timeout: float, say: tuple[str, ...], scale: float) -> None:
    """Join a dve server as an observer or with an avatar, and show the world live."""
    from dve.client.bots import BotSpecError, make_bot
    from dve.client.config import ClientConfig
    from dve.client.errors import ClientError
    from dve.client.runner import RunOptions, run_client
    from dve.protocol.transport import TransportError

    if bot is not None:
        try:
            make_bot(bot)
        except ClientError as exc:
            raise click.BadParameter(str(exc), param_hint="--bot") from exc
    wants_avatar = avatar or bot is not None
    if say and not wants_avatar:
        raise click.UsageError("--say needs an avatar to speak (--avatar or --bot)")
    try:
        config = ClientConfig(server_host=server_host, control_port=control_port,
                              session_group=session_group, session_port=session_port,
                              interface=interface, name=name, wants_avatar=wants_avatar,
                              multicast=not relay,
                              secret=secret.encode() if secret else None,
                              join_timeout=join_timeout, view_radius=view_radius)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    options = RunOptions(config=config, bot=bot, keyboard=wants_avatar and bot is None,
                         quiet=quiet or not sys.stdout.isatty(), log_path=log_path,
                         duration=duration, stats_interval=stats_interval, map_scale=scale,
                         say=list(say))
    focus_point = _vec(focus)
    try:
        summary = run_client(options, out=click.echo, focus=focus_point)
    except KeyboardInterrupt:
        return
    except (ClientError, BotSpecError, TransportError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    if options.quiet:
        click.echo("final " + " ".join(f"{k}={v:g}" for k, v in summary.items()))
