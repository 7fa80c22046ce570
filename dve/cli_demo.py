"""``dve demo``: argument parsing only (``dve.client.demo.main`` runs it)."""

from __future__ import annotations

import os
import shlex
import sys
import time
from pathlib import Path

import click


@click.command("demo")
@click.option("--duration", type=click.FloatRange(min=0.0, min_open=True),
              help="Stop after this many seconds (default: until Ctrl-C).")
@click.option("--bots", type=click.IntRange(0, 32), default=3, show_default=True,
              help="Bot avatars (wandering and circling).")
@click.option("--http-port", type=click.IntRange(0, 65535), default=0,
              help="The browser viewer's port on 127.0.0.1 (default: a free one, printed "
                   "at the start).")
@click.option("--out", type=click.Path(file_okay=False), metavar="DIR",
              help="Logs, snapshots and the recording (default: ./dve-demo-DATE-TIME).")
def demo_command(duration: float | None, bots: int, http_port: int, out: str | None) -> None:
    """Run the server, bots, a tracker, a haptic client, a recorder and the browser viewer
    on this machine, with a live dashboard. Nothing leaves the host (loopback multicast,
    TTL 0, free ports).

    Exit codes: 0 when every client connected and every process ran and stopped cleanly,
    1 when one never connected or failed.
    """
    from dve.client.demo.main import DemoError, DemoOptions, run_demo
    from dve.client.errors import ClientError

    folder = Path(out) if out else Path(f"dve-demo-{time.strftime('%Y%m%d-%H%M%S')}")
    options = DemoOptions(out=folder, duration=duration, bots=bots, http_port=http_port,
                          live=sys.stdout.isatty())
    try:
        summary = run_demo(options, click.echo, dict(os.environ), invoked_as())
    except DemoError as exc:
        raise click.ClickException(str(exc)) from exc
    except ClientError as exc:
        raise click.ClickException(f"the dashboard's observer failed: {exc}") from exc
    for line in summary.lines():
        click.echo(line)
    problems = []
    if summary.never_connected:
        problems.append(f"never connected: {', '.join(summary.never_connected)}")
    if summary.failed:
        names = ", ".join(f"{c.name} ({c.outcome()})" for c in summary.failed)
        problems.append(f"{len(summary.failed)} process(es) failed: {names}")
    if problems:
        raise click.ClickException(f"{'; '.join(problems)}; see {folder / 'logs'}")


def invoked_as() -> str:
    """The command as the user typed it (``.venv/bin/dve``, ``python -m dve``), so the
    summary's next steps can be pasted as they are."""
    program = sys.argv[0] if sys.argv and sys.argv[0] else "dve"
    if Path(program).name == "__main__.py":
        return f"{shlex.quote(sys.executable)} -m dve"
    return shlex.quote(program)
