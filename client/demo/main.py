"""``dve demo``: the whole system on one machine, from one command.

The server on the embedded default world, bot avatars, a tracker client on the synthetic
walker, a haptic client pushing a crate to and fro, a recorder and the browser viewer.
Each is its own ``python -m dve`` process started exactly as a user would start it, so the
demo runs the real commands, not a shortcut. The demo itself joins as an observer for the
dashboard's map and asks the server's control port for its live stats (what ``dve
status`` prints).

Nothing leaves the host: loopback multicast, TTL 0, and ports the kernel reports free, so a
demo never collides with a server already running on the default ports.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.demo.dashboard import DashboardState, progress_line, render_dashboard
from dve.client.demo.joins import JoinPhase, JoinWatch, log_size
from dve.client.demo.processes import ChildProcess, stop_children
from dve.client.errors import ClientError
from dve.client.status import StatusUnavailable, query_status
from dve.protocol.transport import free_port, new_event_loop

HOST = "127.0.0.1"
#: Behaviours the bots take in turn.
BOT_BEHAVIOURS = ("wander", "circle 4", "wander", "circle 7")
#: Where the observer looks from and how far: the default world's yard, building and ramp.
WORLD_CENTRE = (12.0, -0.5, 0.0)
VIEW_RADIUS = 30.0
#: Seconds the clients wait for the server's Welcome on a loaded machine.
JOIN_TIMEOUT_S = 30.0
#: Seconds the demo waits for every client to join: their own time-out plus the start of
#: eight Python processes on a loaded two-core machine.
CONNECT_TIMEOUT_S = JOIN_TIMEOUT_S + 30.0
#: Seconds of silence before the server drops a client (its default is 12). The demo starts
#: eight processes at once, which on a loaded two-core machine, in a fresh venv that still
#: compiles its bytecode, can starve a client's event loop for longer than that.
SESSION_TIMEOUT_S = 30.0
#: Seconds the server has to answer its first status query.
READY_TIMEOUT_S = 60.0
STATUS_TIMEOUT_S = 1.0


class DemoError(ClientError):
    """The demo could not start (the server never came up, the output folder is unusable)."""


@dataclass(frozen=True)
class DemoOptions:
    out: Path
    duration: float | None = None
    bots: int = 3
    http_port: int = 0  # the browser viewer's; 0 (the default) picks a free one
    refresh_s: float = 1.0
    live: bool = True  # a rich live dashboard (a terminal), else a progress line per refresh


@dataclass(frozen=True)
class DemoPorts:
    """The ports of this run, all free on the loopback interface."""

    multicast: int
    control: int
    snapshot: int
    metrics: int
    http: int

    @classmethod
    def pick(cls, http: int = 0) -> DemoPorts:
        """Free ports for the server; ``http`` is checked to be free (0: any free one)."""
        if http:
            try:
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
                    probe.bind((HOST, http))
            except OSError as exc:
                raise DemoError(f"the viewer's port {http} is in use ({exc.strerror}): "
                                "give --http-port N, or 0 for any free port") from exc
        return cls(multicast=free_port(), control=free_port(),
                   snapshot=free_port(socket.SOCK_STREAM), metrics=free_port(socket.SOCK_STREAM),
                   http=http or free_port(socket.SOCK_STREAM))

    @property
    def viewer_url(self) -> str:
        return f"http://{HOST}:{self.http}/"

    def session_flags(self) -> list[str]:
        """How a client command finds this server."""
        return ["--server", HOST, "--control-port", str(self.control), "--port",
                str(self.multicast), "--iface", HOST, "--join-timeout", f"{JOIN_TIMEOUT_S:g}"]


def plan_children(options: DemoOptions, ports: DemoPorts) -> tuple[ChildProcess,
                                                                   list[ChildProcess]]:
    """The server and the clients, with their command lines and log files."""
    logs = options.out / "logs"
    server = ChildProcess("server", [
        "server", "--iface", HOST, "--ttl", "0", "--port", str(ports.multicast),
        "--control-port", str(ports.control), "--snapshot-port", str(ports.snapshot),
        "--metrics-port", str(ports.metrics), "--snapshot-dir", str(options.out / "snapshots"),
        "--timeout", f"{SESSION_TIMEOUT_S:g}"], logs / "server.log", joins=False)
    session = ports.session_flags()
    clients = [ChildProcess(f"bot-{i + 1}", [
        "client", "--name", f"bot-{i + 1}", "--bot", BOT_BEHAVIOURS[i % len(BOT_BEHAVIOURS)],
        "--quiet", *session], logs / f"bot-{i + 1}.log")
        for i in range(options.bots)]
    clients.append(ChildProcess("tracker", ["tracker", "--source", "synthetic", "--name",
                                            "tracker", *session], logs / "tracker.log"))
    clients.append(ChildProcess("haptic", ["haptic", "--name", "haptic", "--path", "push",
                                           *session], logs / "haptic.log"))
    clients.append(ChildProcess("recorder", [
        "record", "-o", str(recording_path(options)), "--server", f"{HOST}:{ports.control}",
        "--port", str(ports.multicast), "--iface", HOST, "--join-timeout",
        f"{JOIN_TIMEOUT_S:g}"], logs / "recorder.log"))
    clients.append(ChildProcess("viewer", ["view", "--http-port", str(ports.http), *session],
                                logs / "viewer.log"))
    return server, clients


def recording_path(options: DemoOptions) -> Path:
    return options.out / "session.dvr"


@dataclass
class DemoSummary:
    """What the run showed: how many clients the server held, whether PDUs flowed."""

    out: Path
    elapsed: float = 0.0
    expected_clients: int = 0
    peak_clients: int = 0
    peak_entities: int = 0
    peak_pdus_out_per_s: float = 0.0
    peak_pdus_in_per_s: float = 0.0
    observed_pdus: int = 0
    children: list[ChildProcess] = field(default_factory=list)
    recording: Path | None = None
    #: The session group's port, which a replay of the recording sends to.
    session_port: int = 0
    #: How the user ran dve (``sys.argv[0]``: ``.venv/bin/dve``), for the next-step commands.
    program: str = "dve"
    #: The clients the server never admitted, by name.
    never_connected: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[ChildProcess]:
        return [c for c in self.children if c.failed]

    def note(self, stats: dict[str, float]) -> None:
        self.peak_clients = max(self.peak_clients, int(stats.get("clients", 0)))
        self.peak_entities = max(self.peak_entities, int(stats.get("entities", 0)))
        self.peak_pdus_out_per_s = max(self.peak_pdus_out_per_s,
                                       stats.get("pdus_out_per_s", 0.0))
        self.peak_pdus_in_per_s = max(self.peak_pdus_in_per_s, stats.get("pdus_in_per_s", 0.0))

    def lines(self) -> list[str]:
        flowing = self.peak_pdus_out_per_s > 0 and self.observed_pdus > 0
        out = [
            f"dve demo ran {self.elapsed:.1f} s; logs in {self.out / 'logs'}",
            f"clients connected: {self.peak_clients} of {self.expected_clients} "
            f"(the server's peak count; the dashboard's observer is one of them)",
            *([f"never connected: {', '.join(self.never_connected)}"]
              if self.never_connected else []),
            f"PDUs flowing: {'yes' if flowing else 'no'}, server out {self.peak_pdus_out_per_s:.0f}"
            f"/s, in {self.peak_pdus_in_per_s:.0f}/s at peak; the observer received "
            f"{self.observed_pdus} PDUs about {self.peak_entities} entities",
        ]
        if self.recording is not None and self.recording.exists():
            size = self.recording.stat().st_size
            out += [f"recording: {self.recording} ({size / 1024:.0f} KiB)",
                    f"replay it: {self.program} replay {self.recording}  (watch with "
                    f"{self.program} client --port {self.session_port}), or in the "
                    f"browser: {self.program} view --replay {self.recording}"]
        for child in self.children:
            out.append(f"  {child.name:<10} {child.outcome()}")
        return out


class Demo:
    """One run: start the children, watch, stop everything whatever happens."""

    def __init__(self, options: DemoOptions, show: Callable[[str], None],
                 environ: dict[str, str], program: str = "dve") -> None:
        self.options = options
        self.show = show
        self.environ = {**environ, "PYTHONUNBUFFERED": "1"}
        self.ports = DemoPorts.pick(options.http_port)
        self.server, self.clients = plan_children(options, self.ports)
        self.summary = DemoSummary(options.out, children=[self.server, *self.clients],
                                   expected_clients=sum(c.joins for c in self.clients) + 1,
                                   recording=recording_path(options),
                                   session_port=self.ports.multicast, program=program)
        self.state = DashboardState(options.duration, viewer_url=self.ports.viewer_url,
                                    centre=WORLD_CENTRE)
        self._stop = asyncio.Event()
        self._server_log_start = 0

    def run(self) -> DemoSummary:
        started = time.monotonic()
        try:
            with asyncio.Runner(loop_factory=new_event_loop) as runner:
                runner.run(self._main())
        finally:
            self.summary.elapsed = time.monotonic() - started
            # while stopping, SIGTERM behaves like a second Ctrl-C: skip to killing
            previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
            try:
                stop_children(self.clients)
                stop_children([self.server])
            finally:
                signal.signal(signal.SIGTERM, previous)
        return self.summary

    async def _main(self) -> None:
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, self._stop.set)
        self._server_log_start = log_size(self.server.log_path)
        self.server.start(self.environ)
        self.show(f"server starting (log {self.server.log_path})")
        await self._wait_ready()
        if self._stop.is_set():
            return
        observer = Client(ClientConfig(server_host=HOST, control_port=self.ports.control,
                                       session_port=self.ports.multicast, interface=HOST,
                                       name="demo-dashboard", view_radius=VIEW_RADIUS,
                                       join_timeout=JOIN_TIMEOUT_S))
        observer.set_focus(WORLD_CENTRE)
        try:
            # The observer joins before the other clients start, so that its late join
            # does not compete with seven starting processes for the CPU.
            if not await self._until_stopped(observer.start()):
                return
            for child in self.clients:
                child.start(self.environ)
            self.show(f"started {', '.join(c.name for c in self.clients)}; "
                      f"the viewer is at {self.ports.viewer_url}")
            await self._watch(observer)
        finally:
            self.summary.observed_pdus = observer.stats.pdus_total
            await observer.close()

    async def _until_stopped(self, work) -> bool:
        """Run ``work`` unless a stop signal comes first; True if it finished."""
        task = asyncio.ensure_future(work)
        stopping = asyncio.ensure_future(self._stop.wait())
        await asyncio.wait([task, stopping], return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
        if not task.done():
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            return False
        task.result()
        return True

    async def _wait_ready(self) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not self._stop.is_set():
            if not self.server.running:
                raise DemoError(f"the server exited ({self.server.outcome()}): "
                                f"{self.server.log_tail()}")
            if time.monotonic() > deadline:
                raise DemoError(f"the server did not answer within {READY_TIMEOUT_S:g} s "
                                f"(log {self.server.log_path})")
            if await self._status() is not None:
                return

    async def _status(self) -> dict[str, float] | None:
        try:
            return await asyncio.to_thread(query_status, (HOST, self.ports.control),
                                           STATUS_TIMEOUT_S)
        except (StatusUnavailable, OSError):
            return None

    async def _watch(self, observer: Client) -> None:
        """Refresh until the duration is over, a signal comes or the server ends.

        The duration counts from the moment every client is connected, so a slow start
        does not eat into the run; a client that never joins ends the run (the summary
        names it, the exit code is 1).
        """
        from rich.live import Live

        started = time.monotonic()
        joins = JoinWatch(self.server.log_path, self.clients, CONNECT_TIMEOUT_S, started,
                          self._server_log_start)
        live = Live(auto_refresh=False) if self.options.live else None
        if live is not None:
            live.start()
        try:
            while not self._stop.is_set() and self.server.running:
                now = time.monotonic()
                if self.state.running_since is None:
                    phase = joins.check(now)
                    if phase is JoinPhase.FAILED:
                        self.show(f"never connected after {now - started:.1f} s: "
                                  f"{', '.join(joins.missing)}; stopping")
                        return
                    if phase is JoinPhase.CONNECTED:
                        self.state.running_since = now
                        self.show(f"all {len(joins.clients)} clients connected after "
                                  f"{now - started:.1f} s")
                if self.state.running_since is not None:
                    self.state.elapsed = now - self.state.running_since
                    if (self.options.duration is not None
                            and self.state.elapsed >= self.options.duration):
                        return
                stats = await self._status()
                self.state.now = time.monotonic()
                if stats is not None:
                    self.state.stats, self.state.stats_at = stats, self.state.now
                    self.summary.note(stats)
                self.state.children, self.state.joined = self.summary.children, joins.joined
                self.state.frame = observer.frame()
                if live is not None:
                    live.update(render_dashboard(self.state), refresh=True)
                else:
                    self.show(progress_line(self.state))
                await _wait(self._stop, self.options.refresh_s)
        finally:
            self.summary.never_connected = joins.missing
            if live is not None:
                live.stop()


async def _wait(event: asyncio.Event, seconds: float) -> None:
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(event.wait(), seconds)


def run_demo(options: DemoOptions, show: Callable[[str], None], environ: dict[str, str],
             program: str = "dve") -> DemoSummary:
    """Run the demo to its end (``duration``, Ctrl-C or SIGTERM); children are always stopped."""
    try:
        options.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DemoError(f"cannot create {options.out}: {exc.strerror}") from exc
    return Demo(options, show, environ, program).run()
