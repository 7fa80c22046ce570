"""``dve loadtest``: argument parsing only (``dve.client.loadtest.main`` does the work).

Exit codes: 0 when the run finished and every ``--require`` held, 1 when a requirement
failed or the run could not be made (one-line message), 2 on bad arguments.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import click


@click.command("loadtest")
@click.option("--clients", type=click.IntRange(min=1), default=20, show_default=True,
              help="Bot clients (each an avatar); with --find-knee the first step.")
@click.option("--entities", type=click.IntRange(min=1), default=1000, show_default=True,
              help="Entities of the spawned server's world (ground plane + props).")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=10.0,
              show_default=True, help="Seconds measured after the ramp.")
@click.option("--ramp", type=click.FloatRange(min=0), default=5.0, show_default=True,
              help="Seconds over which the clients join, evenly spread.")
@click.option("--tick-hz", type=click.FloatRange(min=0, min_open=True), default=30.0,
              show_default=True, help="The spawned server's tick rate (the budget is 1/H).")
@click.option("--behaviour", type=click.Choice(["wander", "crowd", "patrol"]), default="wander",
              show_default=True, help="How the avatars walk.")
@click.option("--trackers", type=click.IntRange(min=0), default=0,
              help="Clients that also send TrackerState (both hands) every frame.")
@click.option("--haptics", type=click.IntRange(min=0), default=0,
              help="Clients that also send HapticState (a tool) every frame.")
@click.option("--processes", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes the clients are spread over.")
@click.option("--frame-hz", type=click.FloatRange(min=0, min_open=True), default=10.0,
              show_default=True, help="Frames per second of every bot (steer, send).")
@click.option("--loss", "loss_pct", type=click.FloatRange(0, 100), default=0.0,
              help="Packet loss in % (netem in a private namespace, else a relay).")
@click.option("--delay", "delay_ms", type=click.FloatRange(min=0), default=0.0,
              help="One-way delay in ms (netem in a private namespace, else a relay).")
@click.option("--server", "server", metavar="HOST:PORT",
              help="Target this running server's control port instead of spawning one.")
@click.option("--spawn-server", is_flag=True, help="Spawn a server (the default).")
@click.option("--metrics-port", type=click.IntRange(0, 65535), default=9300, show_default=True,
              help="With --server: its Prometheus port (0 = none).")
@click.option("--multicast-port", type=click.IntRange(1, 65535), default=3000,
              show_default=True, help="With --server: its session group port.")
@click.option("--props", "prop_kind", type=click.Choice(["static", "dynamic"]),
              default="static", show_default=True, help="Kind of the generated world's props.")
@click.option("--physics-backend", type=click.Choice(["numpy", "opencl", "auto"]),
              default="numpy", show_default=True,
              help="The spawned server's physics backend (see dve server --help).")
@click.option("--server-arg", "server_args", multiple=True,
              help="Extra argument for the spawned `dve server` (repeat; e.g. "
                   "--server-arg=--no-dr-adaptive).")
@click.option("--profile-server", is_flag=True,
              help="Run the spawned server under pyinstrument (server-profile.txt in --out; "
                   "pyinstrument comes with the [bench] extra).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              default=Path("loadtest-report"), show_default=True,
              help="Folder for report.json, report.md and the plots.")
@click.option("--find-knee", is_flag=True,
              help="Step the clients up until tick p99 > budget or loss > 0.1 %.")
@click.option("--knee-step", type=click.IntRange(min=1),
              help="Clients added per knee step at least (default: --clients).")
@click.option("--knee-max", type=click.IntRange(min=1), default=5000, show_default=True)
@click.option("--knee-latency-ms", type=click.FloatRange(min=0, min_open=True),
              help="Also stop the knee search when latency p99 exceeds this.")
@click.option("--join-rate", type=click.FloatRange(min=0, min_open=True),
              help="With --find-knee: joins per second; a step's ramp is at least N/RATE.")
@click.option("--require", "requires", multiple=True, metavar="NAME<=NUMBER",
              help="Fail (exit 1) unless this figure holds, e.g. 'tick_p99_ms<=16.7'.")
@click.option("--quiet", is_flag=True, help="No live progress.")
@click.option("--seed", type=int, default=6, show_default=True)
def loadtest_command(server: str | None, spawn_server: bool, metrics_port: int,
                     multicast_port: int, find_knee: bool, knee_step: int | None,
                     knee_max: int, knee_latency_ms: float | None, join_rate: float | None,
                     requires: tuple[str, ...],
                     server_args: tuple[str, ...], **options: object) -> None:
    """Load-test one server: N bot clients over P processes, ramped up, measured, stopped.

    Writes report.json, report.md (a table against the targets) and PNG plots to --out.
    """
    from dve.client.loadtest.main import (
        LoadTestError,
        LoadTestOptions,
        check_requirements,
        run_loadtest,
        summary_table,
    )
    from dve.client.loadtest.main import find_knee as knee_search
    from dve.client.loadtest.progress import LiveProgress
    from dve.client.loadtest.report import Requirement, RequirementError, check_names
    from dve.client.loadtest.server import ServerAddress, ServerStartError

    if server and spawn_server:
        raise click.UsageError("--server and --spawn-server exclude each other")
    try:
        requirements = tuple(Requirement.parse(r) for r in requires)
        check_names(requirements)
        address = None
        if server:
            parsed = ServerAddress.parse(server, metrics_port)
            address = ServerAddress(parsed.host, parsed.control_port,
                                    multicast_port=multicast_port, metrics_port=metrics_port)
        run = LoadTestOptions(server=address, requirements=requirements,
                              server_args=server_args, **options)  # type: ignore[arg-type]
    except (RequirementError, ValueError) as exc:
        raise click.UsageError(str(exc)) from exc
    try:
        with LiveProgress() if not run.quiet else contextlib.nullcontext() as show:
            if find_knee:
                report = knee_search(run, knee_step, max_clients=knee_max,
                                     latency_limit_ms=knee_latency_ms, join_rate=join_rate,
                                     show=show)
            else:
                report = run_loadtest(run, show)
        failed = check_requirements(report, requirements)
    except (LoadTestError, ServerStartError, RequirementError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    for name, value in summary_table(report):
        click.echo(f"{name:<30} {value}")
    if "knee" in report:
        click.echo(f"knee: {report['knee']['clients']} clients held")
    click.echo(f"report: {run.out / 'report.md'}")
    if failed:
        raise click.ClickException("requirement failed: " + "; ".join(failed))

