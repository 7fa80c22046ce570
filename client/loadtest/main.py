"""``dve loadtest``: how far one server goes.

Starts a server with a generated world of M entities (or targets a running one), spreads N
bot clients over P worker processes (:mod:`.loadtest_worker`, each many :class:`LoadBot`
on one uvloop loop with real sockets, Join and multicast memberships), ramps them up
evenly, runs for the duration and stops by itself. Faults (loss, delay) go through netem
inside a private namespace, else through a user-space relay (:mod:`.loadtest_faults`).
Once a second it reads the server (:mod:`.loadtest_server`) and the workers' totals, shows
them live, and at the end writes the report (:mod:`.loadtest_report`, :mod:`.loadtest_plots`).
``find_knee`` repeats the run with more clients until one does not hold.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from dve.client.loadtest.faults import LossyRelay, apply_netem, clear_netem
from dve.client.loadtest.markdown import terminal_rows
from dve.client.loadtest.plots import write_plots
from dve.client.loadtest.report import (
    LATENCY_TARGET_MS,
    LOSS_TARGET_PCT,
    Requirement,
    Window,
    client_figures,
    default_targets,
    dr_figures,
    failed_requirements,
    held,
    histogram_quantile,
    knee,
    next_step,
    percentile,
    server_figures,
    target_rows,
    worker_figures,
    write_files,
)
from dve.client.loadtest.sampling import Sampling, plan_sampling
from dve.client.loadtest.server import ServerAddress, ServerWatch, spawn_server, wait_until_answers
from dve.client.loadtest.worker import WorkerPlan
from dve.client.loadtest.world import write_world
from dve.client.world import file_hash
from dve.extras import require
from dve.protocol.transport import new_event_loop

psutil = require("psutil", "loadtest")

READY_TIMEOUT_S = 60.0
#: Past the planned end, how long workers get to report and leave before they are killed.
FINISH_GRACE_S = 30.0
SAMPLE_S = 1.0
#: Sessions the spawned server admits beyond the bots (status tools, a probe or two).
SPARE_SESSIONS = 16


class LoadTestError(RuntimeError):
    """The load test could not run (server, workers, faults); the message says why."""


@dataclass(frozen=True)
class LoadTestOptions:
    """Everything ``dve loadtest`` was asked for."""

    clients: int
    entities: int = 1000
    duration: float = 10.0
    ramp: float = 5.0
    tick_hz: float = 30.0
    behaviour: str = "wander"
    trackers: int = 0
    haptics: int = 0
    processes: int = 1
    loss_pct: float = 0.0
    delay_ms: float = 0.0
    server: ServerAddress | None = None  # None: spawn one
    out: Path = Path("loadtest-report")
    frame_hz: float = 10.0
    prop_kind: str = "static"
    server_args: tuple[str, ...] = ()
    physics_backend: str = "numpy"  # the spawned server's --physics-backend
    requirements: tuple[Requirement, ...] = ()
    profile_server: bool = False  # run the spawned server under pyinstrument
    quiet: bool = False
    seed: int = 6

    def __post_init__(self) -> None:
        problems = [text for ok, text in (
            (self.clients >= 1, "--clients must be at least 1"),
            (self.duration > 0, "--duration must be positive"),
            (self.ramp >= 0, "--ramp must not be negative"),
            (self.processes >= 1, "--processes must be at least 1"),
            (0 <= self.trackers <= self.clients, "--trackers must be 0..clients"),
            (0 <= self.haptics <= self.clients, "--haptics must be 0..clients"),
            (0 <= self.loss_pct <= 100, "--loss must be 0..100 %"),
            (self.delay_ms >= 0, "--delay must not be negative"),
            (self.frame_hz > 0, "--frame-hz must be positive"),
            (self.physics_backend in ("numpy", "opencl", "auto"),
             "--physics-backend must be numpy, opencl or auto"),
            (self.server is None or self.physics_backend == "numpy",
             "--physics-backend applies to a spawned server, not --server"),
        ) if not ok]
        if problems:
            raise ValueError("; ".join(problems))


def plan_workers(options: LoadTestOptions, host: str, control_port: int, session_group: str,
                 session_port: int, world_hash: str | None = None) -> list[WorkerPlan]:
    """Bots dealt round-robin over the processes, joins spread evenly over the ramp; the
    first ``trackers`` bots track hands, the last ``haptics`` bots hold a haptic tool."""
    n, p = options.clients, min(options.processes, options.clients)
    sampling = sampling_of(options)
    offsets = [options.ramp * i / n for i in range(n)]
    trackers = list(range(options.trackers))
    haptics = list(range(n - options.haptics, n))
    return [WorkerPlan(worker=w, clients=list(range(w, n, p)), start_offsets=offsets[w::p],
                       stop_offset=options.ramp + options.duration, behaviour=options.behaviour,
                       trackers=[i for i in trackers if i % p == w],
                       haptics=[i for i in haptics if i % p == w], frame_hz=options.frame_hz,
                       server_host=host, control_port=control_port, session_group=session_group,
                       session_port=session_port, seed=options.seed, world_hash=world_hash,
                       intent_hz=sampling.intent_hz, dr_sample_s=sampling.dr_interval_s)
            for w in range(p)]


def sampling_of(options: LoadTestOptions) -> Sampling:
    """The intent rate and DR interval that give this run enough samples."""
    return plan_sampling(options.clients, options.duration, options.ramp, options.processes,
                         options.frame_hz, options.entities, options.behaviour)


@dataclass
class _Run:
    """What one run collects while it goes."""

    started: float = 0.0
    latest: dict[int, dict[str, Any]] = field(default_factory=dict)
    finals: dict[int, list[dict[str, Any]]] = field(default_factory=dict)
    latencies: list[tuple[float, float]] = field(default_factory=list)  # (t, ms)
    dr: list[dict[str, float]] = field(default_factory=list)
    server: list[dict[str, Any]] = field(default_factory=list)
    usage: list[dict[str, float]] = field(default_factory=list)
    series: list[dict[str, Any]] = field(default_factory=list)

    def totals(self) -> dict[str, float]:
        keys = ("connected", "failed", "rx_bytes", "tx_bytes", "rx_datagrams", "lost")
        return {k: float(sum(t.get(k, 0) for t in self.latest.values())) for k in keys}


class LoadTest:
    """One run of ``dve loadtest`` (use :func:`run_loadtest`)."""

    def __init__(self, options: LoadTestOptions,
                 show: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.options = options
        self.show = show
        self.run = _Run()
        self.faults = {"method": "none", "loss_pct": options.loss_pct,
                       "delay_ms": options.delay_ms}
        self.world_hash: str | None = None  # of the generated world, when we spawn

    # ---------------------------------------------------------------- set-up
    @contextlib.asynccontextmanager
    async def _server(self) -> AsyncIterator[tuple[ServerAddress, int | None]]:
        o = self.options
        if o.server is not None:
            await asyncio.to_thread(wait_until_answers, o.server, 10.0)
            yield o.server, None
            return
        world = await asyncio.to_thread(write_world, o.out, o.entities, o.prop_kind, o.seed)
        self.world_hash = file_hash(world)
        profile = o.out / "server-profile.txt" if o.profile_server else None
        with spawn_server(world, o.tick_hz, o.clients + SPARE_SESSIONS, o.out / "server.log",
                          o.server_args, profile, o.physics_backend) as spawned:
            yield spawned.address, spawned.process.pid

    @contextlib.asynccontextmanager
    async def _faults(self, address: ServerAddress) -> AsyncIterator[tuple[int, int]]:
        """(control port, session group port) the bots use, with the faults in place."""
        o = self.options
        if not (o.loss_pct or o.delay_ms):
            yield address.control_port, address.multicast_port
            return
        why_not = await asyncio.to_thread(apply_netem, o.loss_pct, o.delay_ms)
        if why_not is None:
            self.faults["method"] = "netem"
            try:
                yield address.control_port, address.multicast_port
            finally:
                await asyncio.to_thread(clear_netem)
            return
        self.faults["method"] = f"relay (no netem: {why_not})"
        relay = LossyRelay((address.host, address.control_port), address.session_group,
                           address.multicast_port, o.loss_pct, o.delay_ms, o.seed)
        async with relay.running(address.host):
            yield relay.front_port, relay.mirror_port
            self.faults.update(relay_dropped=relay.dropped, relay_passed=relay.passed)

    # ---------------------------------------------------------------- workers
    async def _start_workers(self, plans: list[WorkerPlan]) -> list[asyncio.subprocess.Process]:
        folder = self.options.out / "workers"
        folder.mkdir(parents=True, exist_ok=True)
        processes = []
        for plan in plans:
            path = folder / f"plan-{plan.worker}.json"
            plan.write(path)
            with open(folder / f"worker-{plan.worker}.log", "w") as log:
                processes.append(await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "dve.client.loadtest.worker", str(path),
                    stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=log,
                    limit=64 << 20))
        try:
            for worker, process in enumerate(processes):
                line = await asyncio.wait_for(process.stdout.readline(), READY_TIMEOUT_S)
                if json.loads(line or b"{}").get("type") != "ready":
                    raise LoadTestError(f"worker {worker} did not start: see "
                                        f"{folder / f'worker-{worker}.log'}")
        except (TimeoutError, json.JSONDecodeError) as exc:
            for process in processes:
                process.kill()
            raise LoadTestError(f"workers did not start within {READY_TIMEOUT_S:.0f} s") from exc
        for process in processes:
            process.stdin.write(b"go\n")
            await process.stdin.drain()
        return processes

    async def _read_worker(self, process: asyncio.subprocess.Process) -> None:
        while line := await process.stdout.readline():
            message = json.loads(line)
            t = time.monotonic() - self.run.started
            if message["type"] == "tick":
                self.run.latest[message["worker"]] = message
                self.run.latencies += [(t, x) for x in message["latencies_ms"]]
                self.run.dr += message.get("dr") or []
            elif message["type"] == "final":
                self.run.finals[message["worker"]] = message["clients"]

    # ---------------------------------------------------------------- sampling
    def _usage(self, processes: list[psutil.Process]) -> dict[str, float]:
        cpu = rss = 0.0
        for process in processes:
            with contextlib.suppress(psutil.Error):
                cpu += process.cpu_percent(None)
                rss += process.memory_info().rss / 2**20
        return {"cpu_percent": cpu, "rss_mb": rss}

    def _tick_times(self, sample: dict[str, Any]) -> tuple[float | None, float | None]:
        """This second's tick p50/p99 (ms) from the histogram's change since the last
        sample; the StatusReport's (its last 600 ticks) when the metrics did not answer."""
        earlier = next((s["metrics"] for s in reversed(self.run.server[:-1])
                        if s.get("metrics")), None)
        now = sample.get("metrics")
        if earlier and now and now.get("tick_buckets"):
            a, b = earlier["tick_buckets"], now["tick_buckets"]
            p50, p99 = (histogram_quantile(q, a, b) for q in (0.5, 0.99))
            return (None if p50 is None else p50 * 1e3), (None if p99 is None else p99 * 1e3)
        status = sample.get("status") or {}
        return status.get("tick_p50_ms"), status.get("tick_p99_ms")

    def _series_row(self, t: float, sample: dict[str, Any], before: dict[str, float]
                    ) -> dict[str, Any]:
        totals = self.run.totals()
        connected = max(totals["connected"], 1.0)
        recent = [x for when, x in self.run.latencies if t - SAMPLE_S < when <= t]
        lost = totals["lost"] - before.get("lost", 0.0)
        seen = totals["rx_datagrams"] - before.get("rx_datagrams", 0.0)
        status = sample.get("status") or {}
        p50, p99 = self._tick_times(sample)
        return {"t": round(t, 2), "connected": totals["connected"],
                "tick_p50_ms": p50, "tick_p99_ms": p99, "tick_rate": status.get("tick_rate"),
                "latency_p50_ms": percentile(recent, 50), "latency_p99_ms": percentile(recent, 99),
                "down_bytes_per_s_per_client":
                    (totals["rx_bytes"] - before.get("rx_bytes", 0.0)) / connected / SAMPLE_S,
                "up_bytes_per_s_per_client":
                    (totals["tx_bytes"] - before.get("tx_bytes", 0.0)) / connected / SAMPLE_S,
                "loss_pct": 100.0 * lost / max(seen + lost, 1.0)}

    async def _watch(self, watch: ServerWatch, workers: list[asyncio.subprocess.Process],
                     end: float) -> None:
        handles = []
        for process in workers:
            with contextlib.suppress(psutil.Error):
                handles.append(psutil.Process(process.pid))
                handles[-1].cpu_percent(None)
        before: dict[str, float] = {}
        while any(p.returncode is None for p in workers) and time.monotonic() < end:
            await asyncio.sleep(SAMPLE_S)
            t = time.monotonic() - self.run.started
            sample = asdict(await watch.sample(t))
            self.run.server.append(sample)
            self.run.usage.append(self._usage(handles))
            row = self._series_row(t, sample, before)
            self.run.series.append(row)
            before = self.run.totals()
            if self.show is not None:
                self.show({**row, "requested": self.options.clients,
                           "failed": before["failed"]})

    # ---------------------------------------------------------------- the run
    async def execute(self) -> dict[str, Any]:
        o = self.options
        o.out.mkdir(parents=True, exist_ok=True)
        async with self._server() as (address, pid), self._faults(address) as (control, port):
            plans = plan_workers(o, address.host, control, address.session_group, port,
                                 self.world_hash)
            workers = await self._start_workers(plans)
            self.run.started = time.monotonic()
            readers = [asyncio.create_task(self._read_worker(p)) for p in workers]
            planned_end = self.run.started + o.ramp + o.duration
            try:
                await self._watch(ServerWatch(address, pid), workers,
                                  planned_end + FINISH_GRACE_S)
                await asyncio.wait_for(asyncio.gather(*readers), FINISH_GRACE_S)
            except TimeoutError:
                pass
            finally:
                for process in workers:
                    if process.returncode is None:
                        process.kill()
                    await process.wait()
        return self._report()

    def _report(self) -> dict[str, Any]:
        o = self.options
        records = [r for w in sorted(self.run.finals) for r in self.run.finals[w]]
        missing = o.clients - len(records)
        if missing:
            raise LoadTestError(f"{missing} of {o.clients} clients never reported (a worker "
                                f"died: see {o.out / 'workers'})")
        window = Window(o.ramp, o.ramp + o.duration)
        in_window = [x for t, x in self.run.latencies if window.start <= t <= window.end]
        summary: dict[str, Any] = {"tick_hz": o.tick_hz, "entities": float(o.entities)}
        summary.update(server_figures(self.run.server, window, o.tick_hz))
        summary.update(client_figures(records, in_window))
        summary.update(dr_figures(self.run.dr))
        summary.update(worker_figures(self.run.usage))
        targets = [*default_targets(o.tick_hz), *o.requirements]
        config = {k: (str(v) if isinstance(v, Path | ServerAddress) else v)
                  for k, v in asdict(o).items() if k != "requirements"}
        config["requirements"] = [str(r) for r in o.requirements]
        config["sampling"] = asdict(sampling_of(o))
        return {"config": config, "faults": self.faults, "summary": summary,
                "targets": target_rows(targets, summary), "series": self.run.series,
                "clients": records}


def _finish(options: LoadTestOptions, report: dict[str, Any]) -> dict[str, Any]:
    """The plots, then report.json and report.md, which name (and embed) them."""
    plots = write_plots(options.out, report, 1000.0 / options.tick_hz, LATENCY_TARGET_MS)
    report["plots"] = [path.name for path in plots]
    write_files(options.out, report)
    return report


def run_loadtest(options: LoadTestOptions,
                 show: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """One run; writes report.json, report.md and the plots into ``options.out``."""
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        report = runner.run(LoadTest(options, show).execute())
    return _finish(options, report)


def find_knee(options: LoadTestOptions, step: int | None = None, factor: float = 1.5,
              max_clients: int = 5000, latency_limit_ms: float | None = None,
              join_rate: float | None = None,
              show: Callable[[dict[str, Any]], None] | None = None,
              on_step: Callable[[int, bool, dict[str, Any]], None] | None = None,
              holds: Callable[[dict[str, Any]], bool] | None = None,
              refine: int = 0) -> dict[str, Any]:
    """Run with ``options.clients``, then more (``next_step``), until a step does not hold
    (tick p99 over the budget, loss over 0.1 %, a failed join, or latency over its limit;
    or ``holds(summary)`` false, when given), then ``refine`` bisection steps between the
    last count that held and the first that did not; the report in ``options.out`` is the
    knee's step, with the knee added. With ``join_rate`` (joins per second) a step's ramp
    grows with its clients."""
    budget = 1000.0 / options.tick_hz
    holds = holds or (lambda s: held(s, budget, LOSS_TARGET_PCT, latency_limit_ms))
    step = step or options.clients
    clients, steps, reports = options.clients, [], {}
    refining = 0
    while True:
        ramp = max(options.ramp, clients / join_rate) if join_rate else options.ramp
        run = replace(options, clients=clients, ramp=ramp, out=options.out / f"step-{clients}")
        try:
            report = run_loadtest(run, show)
        except LoadTestError as exc:  # e.g. the load generator itself gave out: not held
            report = {"summary": {"error": str(exc), "clients_joined": 0.0,
                                  "join_failures": float(clients)}}
        ok = "error" not in report["summary"] and holds(report["summary"])
        steps.append({"clients": clients, "held": ok,
                      **{k: report["summary"].get(k) for k in (
                          "tick_p99_ms", "latency_p99_ms", "loss_pct", "join_failures",
                          "server_cpu_pct", "server_cpu_ms_per_tick", "workers_cpu_pct")}})
        reports[clients] = report
        if on_step is not None:
            on_step(clients, ok, report)
        results = [(s["clients"], s["held"]) for s in steps]
        if refining or not ok or clients >= max_clients:
            low = knee(results)
            high = min((c for c, held_ in results if not held_), default=None)
            if (high is None or low is None or refining >= refine
                    or high - low <= max(1, step // 2)):
                break
            refining += 1
            clients = (low + high) // 2
            continue
        clients = min(next_step(clients, step, factor), max_clients)
    best = knee([(s["clients"], s["held"]) for s in steps])
    chosen = reports[best] if best is not None else reports[steps[0]["clients"]]
    final = {**chosen, "knee": {"clients": best, "budget_ms": budget,
                                "loss_limit_pct": LOSS_TARGET_PCT,
                                "latency_limit_ms": latency_limit_ms, "steps": steps}}
    summary = {**final["summary"], "knee_clients": float(best or 0)}
    final["summary"] = summary
    final["targets"] = target_rows(
        [*default_targets(options.tick_hz), *options.requirements], summary)
    return _finish(replace(options, clients=best or steps[0]["clients"]), final)


def check_requirements(report: dict[str, Any], requirements: tuple[Requirement, ...]
                       ) -> list[str]:
    """The ``--require`` thresholds that failed (empty: all held)."""
    return failed_requirements(requirements, report["summary"])


def summary_table(report: dict[str, Any]) -> list[tuple[str, str]]:
    """(figure, value) pairs for the end-of-run table on the terminal: units, every missed
    target marked MISSED, the targets' verdict and the sample warnings last."""
    return terminal_rows(report)
