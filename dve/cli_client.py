"""``dve client``, ``dve tracker``, ``dve haptic``: argument parsing only (``dve.client``
does the work).

dve/cli.py registers all three with the top-level group.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import click

from dve.client.multicast_probe import DEFAULT_WINDOW as PROBE_WINDOW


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


def session_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Where the server is and how to talk to it (shared by the client commands)."""
    for option in reversed((
        click.option("--server", "server_host", default="127.0.0.1", show_default=True,
                     help="The server's address (its control port answers Join)."),
        click.option("--control-port", type=click.IntRange(1, 65535), default=3001,
                     show_default=True),
        click.option("--group", "session_group", default="239.255.0.1", show_default=True,
                     help="Session multicast group."),
        click.option("--port", "session_port", type=click.IntRange(1, 65535), default=3000,
                     show_default=True, help="Session group port."),
        click.option("--iface", "interface", default="127.0.0.1", show_default=True,
                     help="Multicast interface address."),
        click.option("--multicast", type=click.Choice(["auto", "on", "off"]), default="auto",
                     show_default=True,
                     help="auto: multicast, falling back to the server's unicast relay when "
                          "groups cannot be joined or stay silent; on: multicast or fail; "
                          "off: relay only."),
        click.option("--relay", is_flag=True, help="Same as --multicast off."),
        click.option("--multicast-probe", type=click.FloatRange(min=0.0, min_open=True),
                     default=PROBE_WINDOW, show_default=True,
                     help="Seconds of silence on the joined groups that prove multicast "
                          "unavailable (auto)."),
        click.option("--secret", envvar="DVE_SECRET",
                     help="Shared secret for the AuthTrailer HMAC."),
        click.option("--join-timeout", type=click.FloatRange(min=0.1), default=3.0,
                     show_default=True, help="Seconds to wait for the server's Welcome."),
        click.option("--world", "world_file", type=click.Path(dir_okay=False, exists=True),
                     help="The server's world file (its rooms pick room groups; default: "
                          "the packaged world if the hash matches)."),
        click.option("--duration", type=click.FloatRange(min=0.0, min_open=True),
                     help="Run this many seconds, then leave (default: until Ctrl-C)."),
    )):
        command = option(command)
    return command


def _config(name: str, wants_avatar: bool, view_radius: float, kw: dict[str, Any]):
    from dve.client.config import ClientConfig

    secret = kw.pop("secret")
    multicast, relay = kw.pop("multicast"), kw.pop("relay")
    if relay and multicast != "auto":
        raise click.UsageError("--relay is --multicast off: give one of them")
    try:
        return ClientConfig(server_host=kw.pop("server_host"), control_port=kw.pop("control_port"),
                            session_group=kw.pop("session_group"),
                            session_port=kw.pop("session_port"), interface=kw.pop("interface"),
                            name=name, wants_avatar=wants_avatar,
                            multicast="off" if relay else multicast,
                            multicast_probe=kw.pop("multicast_probe"),
                            secret=secret.encode() if secret else None,
                            join_timeout=kw.pop("join_timeout"), view_radius=view_radius,
                            world=kw.pop("world_file"))
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc


def _run(work: Callable[[], Any]) -> Any:
    """Run a client main; its failures become one-line errors (exit 1)."""
    from dve.client.errors import ClientError
    from dve.client.logs import log_to_stderr
    from dve.protocol.transport import TransportError

    log_to_stderr()
    try:
        return work()
    except KeyboardInterrupt:
        return None
    except (ClientError, TransportError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


@click.command("client")
@session_options
@click.option("--name", default="client", show_default=True, help="Client and avatar name.")
@click.option("--avatar", is_flag=True, help="Spawn a controllable avatar (keyboard or --bot).")
@click.option("--bot", metavar="SPEC",
              help="Scripted avatar: wander | circle [R] | 'follow SITE:APP:ENTITY' | "
                   "'patrol FILE' (implies --avatar).")
@click.option("--quiet", is_flag=True, help="No live view: one stats line per --stats-interval.")
@click.option("--log", "log_path", type=click.Path(dir_okay=False, writable=True),
              help="Write what the client saw (JSON lines).")
@click.option("--stats-interval", type=click.FloatRange(min=0.05), default=1.0,
              show_default=True)
@click.option("--view-radius", type=click.FloatRange(min=1.0), default=50.0, show_default=True,
              help="Metres around the avatar/focus to receive (also the chat aura).")
@click.option("--focus", metavar="X,Y[,Z]", help="Where an observer looks (default: origin).")
@click.option("--say", multiple=True, help="Chat line to send after joining (repeatable).")
@click.option("--scale", type=click.FloatRange(min=0.01), default=2.0, show_default=True,
              help="Map scale: metres per character column.")
def client_command(name: str, avatar: bool, bot: str | None, quiet: bool, log_path: str | None,
                   stats_interval: float, view_radius: float, focus: str | None,
                   say: tuple[str, ...], scale: float, duration: float | None,
                   **session: Any) -> None:
    """Join a dve server as an observer or with an avatar, and show the world live.

    With an avatar and no --bot, arrows/WASD steer it and space stops. On a terminal q
    quits (a bot's client and an observer too); Ctrl-C ends it as --duration does.
    """
    from dve.client.console.bots import make_bot
    from dve.client.console.main import RunOptions, run_client
    from dve.client.errors import ClientError

    if bot is not None:
        try:
            make_bot(bot)
        except ClientError as exc:
            raise click.BadParameter(str(exc), param_hint="--bot") from exc
    wants_avatar = avatar or bot is not None
    if say and not wants_avatar:
        raise click.UsageError("--say needs an avatar to speak (--avatar or --bot)")
    config = _config(name, wants_avatar, view_radius, session)
    options = RunOptions(config=config, bot=bot, keyboard=wants_avatar and bot is None,
                         quiet=quiet or not sys.stdout.isatty(), log_path=log_path,
                         duration=duration, stats_interval=stats_interval, map_scale=scale,
                         say=list(say))
    focus_point = _vec(focus)
    summary = _run(lambda: run_client(options, out=click.echo, focus=focus_point))
    if summary is not None and options.quiet:
        click.echo("final " + " ".join(f"{k}={v:g}" for k, v in summary.items()))


@click.command("tracker")
@session_options
@click.option("--source", type=click.Choice(["synthetic", "bvh", "deepmimic", "udp", "stdin"]),
              default="synthetic", show_default=True,
              help="synthetic | bvh FILE | deepmimic CLIP | udp PORT | stdin.")
@click.argument("source_arg", required=False, metavar="[FILE|CLIP|PORT]")
@click.option("--name", default="tracker", show_default=True)
@click.option("--rate", type=click.FloatRange(min=1.0, max=1000.0), default=120.0,
              show_default=True, help="Device rate: TrackerState PDUs per second.")
@click.option("--joints", help="Tracked joints, comma-separated, in sensor order (head first; "
                               "default Head,LeftHand,RightHand or the clip's head and wrists).")
@click.option("--bvh-scale", type=click.FloatRange(min=0.0, min_open=True), default=0.01,
              show_default=True, help="Metres per BVH unit (mocap files are usually in cm).")
@click.option("--z-up", is_flag=True, help="The BVH file is Z-up already.")
@click.option("--sensors", type=click.IntRange(1, 64), default=3, show_default=True,
              help="Sensors of a udp/stdin device.")
@click.option("--no-kalman", is_flag=True, help="Publish raw samples (hold and loss still apply).")
@click.option("--latency", type=click.FloatRange(min=0.0, max=0.5), default=0.0,
              show_default=True, help="Seconds of prediction ahead (latency compensation).")
@click.option("--process-noise", type=click.FloatRange(min=0.0, min_open=True), default=10.0,
              show_default=True, help="Kalman white-acceleration density, m²/s³.")
@click.option("--measurement-noise", type=click.FloatRange(min=0.0, min_open=True),
              default=1e-6, show_default=True, help="Kalman position variance, m².")
@click.option("--hold", type=click.FloatRange(min=0.0), default=0.25, show_default=True,
              help="Seconds a silent sensor holds its pose before it is reported lost.")
@click.option("--quiet", is_flag=True, help="No status line every few seconds.")
def tracker_command(source: str, source_arg: str | None, name: str, rate: float,
                    joints: str | None, bvh_scale: float, z_up: bool, sensors: int,
                    no_kalman: bool, latency: float, process_noise: float,
                    measurement_noise: float, hold: float, quiet: bool,
                    duration: float | None, **session: Any) -> None:
    """Publish TrackerState (head and hands) that drives this client's avatar.

    Line protocol for udp/stdin, one report per line (VRPN layout, world coordinates):
    `T sensor x y z qx qy qz qw [time]`, `B button 0|1`, `A channel value`.
    """
    from dve.client.devices.tracker import FilterSettings
    from dve.client.devices.tracker_main import (
        SourceSpecError,
        TrackerOptions,
        check_source,
        run_tracker_app,
    )

    try:
        check_source(source, source_arg)
    except SourceSpecError as exc:
        raise click.UsageError(str(exc)) from exc
    options = TrackerOptions(
        config=_config(name, True, 50.0, session), source=source, argument=source_arg,
        joints=joints.split(",") if joints else None, bvh_scale=bvh_scale, y_up=not z_up,
        sensors=sensors, rate=rate, duration=duration, quiet=quiet,
        filters=FilterSettings(kalman=not no_kalman, latency=latency,
                               process_noise=process_noise,
                               measurement_noise=measurement_noise, hold=hold))
    _run(lambda: run_tracker_app(options, out=click.echo))


@click.command("haptic")
@session_options
@click.option("--name", default="haptic", show_default=True)
@click.option("--device", "device_name", default="touch", show_default=True,
              type=click.Choice(["touch", "omni", "desktop", "falcon", "omega"]),
              help="Device profile (CHAI3D's stiffness and peak force).")
@click.option("--driver", type=click.Choice(["virtual", "keyboard", "udp"]), default="virtual",
              show_default=True,
              help="virtual: scripted tool (--path); keyboard: arrows/WASD, R/F, space and "
                   "the mouse in this terminal; udp: a device bridge.")
@click.option("--udp-port", type=click.IntRange(1, 65535), default=3010, show_default=True,
              help="Port the UDP bridge sends `P x y z [qx qy qz qw] [buttons]` lines to.")
@click.option("--path", "tool_path", type=click.Choice(["push", "press", "circle"]),
              default="push", show_default=True,
              help="The virtual tool's stroke: push a crate to and fro, press down, circle.")
@click.option("--crate", help="The crate to push or press (default: the world's lightest).")
@click.option("--at", metavar="X,Y,Z",
              help="Where a press or circle stroke, or the keyboard's tool, starts "
                   "(default: above the crate).")
@click.option("--depth", type=click.FloatRange(min=0.0), default=0.05, show_default=True,
              help="How far the press stroke goes down, metres.")
@click.option("--rate", type=click.FloatRange(min=100.0, max=4000.0), default=1000.0,
              show_default=True, help="Servo rate, Hz.")
@click.option("--publish-rate", type=click.FloatRange(min=1.0, max=1000.0), default=100.0,
              show_default=True, help="HapticState PDUs per second.")
@click.option("--blend", type=click.FloatRange(0.0, 1.0), default=0.5, show_default=True,
              help="Weight of the server's ForceFeedback while it is fresh.")
@click.option("--realtime", is_flag=True,
              help="Run the servo thread at real-time priority (SCHED_FIFO; needs root or "
                   "CAP_SYS_NICE). Steadier 1 kHz, but it spins about 45 % of a core ahead "
                   "of every ordinary process: a server on the same machine slows down.")
@click.option("--quiet", is_flag=True, help="No status line every few seconds.")
def haptic_command(device_name: str, driver: str, udp_port: int, tool_path: str,
                   crate: str | None, at: str | None, depth: float, rate: float,
                   publish_rate: float, blend: float, realtime: bool, name: str, quiet: bool,
                   duration: float | None, **session: Any) -> None:
    """Render forces locally at 1 kHz and publish the tool as HapticState.

    With no options a virtual device pushes a crate of the local server's world to and fro
    (the default world's light cardboard box at the haptic station).
    """
    from dve.client.devices.haptic import HapticSettings
    from dve.client.devices.haptic_main import HapticOptions, UnknownCrate, run_haptic_app

    options = HapticOptions(
        config=_config(name, True, 50.0, session), driver=driver, udp_port=udp_port,
        path=tool_path, at=_vec(at), crate=crate, depth=depth, duration=duration, quiet=quiet,
        settings=HapticSettings(device=device_name, servo_rate=rate, publish_rate=publish_rate,
                                blend=blend, realtime=realtime))

    def work() -> dict[str, float]:
        try:
            return run_haptic_app(options, out=click.echo)
        except UnknownCrate as exc:
            raise click.BadParameter(str(exc), param_hint="--crate") from exc

    _run(work)
