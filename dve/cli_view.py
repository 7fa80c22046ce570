"""``dve view``: argument parsing only (``dve.client.viewer.main`` does the work).

dve/cli.py registers it with the top-level group.
"""

from __future__ import annotations

from typing import Any

import click

from dve.cli_client import _config, _run, _vec, session_options


def _origin_names(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]
                  ) -> tuple[str, ...]:
    """Refuse a malformed ``--allow-origin`` as the usage error it is (exit 2)."""
    from dve.client.viewer.origin import AllowedName, AllowedNameError

    for value in values:
        try:
            AllowedName.parse(value)
        except AllowedNameError as exc:
            raise click.BadParameter(str(exc), ctx, param) from None
    return values


@click.command("view")
@session_options
@click.option("--name", default="viewer", show_default=True, help="Client name.")
@click.option("--http-port", type=click.IntRange(0, 65535), default=8080, show_default=True,
              help="Port of the page on 127.0.0.1 (0 picks a free one).")
@click.option("--frame-rate", type=click.FloatRange(1.0, 240.0), default=60.0,
              show_default=True, help="Frames per second offered to each page.")
@click.option("--view-radius", type=click.FloatRange(min=1.0), default=50.0, show_default=True,
              help="Metres around the focus to receive.")
@click.option("--focus", metavar="X,Y[,Z]",
              help="Where to look first (default: the middle of the world's bodies).")
@click.option("--replay", "replay", type=click.Path(exists=True, dir_okay=False),
              metavar="SESSION.dvr",
              help="Show a recording (.dvr or pcap) instead of a live server: the page gets "
                   "a timeline, play/pause and speed (the --server options are ignored).")
@click.option("--allow-origin", "allow_origins", multiple=True, metavar="NAME[:PORT]",
              callback=_origin_names,
              help="A host name pages may use besides 127.0.0.1, localhost and [::1] (an "
                   "SSH tunnel's or a proxy's; any port unless given). Requests whose Host "
                   "or Origin names anything else get 403. Repeatable.")
def view_command(name: str, http_port: int, frame_rate: float, view_radius: float,
                 focus: str | None, replay: str | None, allow_origins: tuple[str, ...],
                 duration: float | None, **session: Any) -> None:
    """Show the world in a browser: join as an observer and serve a 3D page on localhost.

    Open the printed address; drag to orbit, right-drag to pan, scroll to zoom, click an
    entity in the list to follow it. The page's camera moves the viewer's interest.
    With --replay the viewer replays the recording itself (on ports the kernel picks).
    """
    from dve.client.viewer.main import ViewerOptions, run_viewer

    options = ViewerOptions(config=_config(name, False, view_radius, session),
                            http_port=http_port, frame_rate=frame_rate, focus=_vec(focus),
                            duration=duration, replay=replay, allow_origins=allow_origins)
    summary = _run(lambda: run_viewer(options, out=click.echo))
    if summary is not None:
        click.echo("final " + " ".join(f"{k}={v:g}" for k, v in summary.items()))
