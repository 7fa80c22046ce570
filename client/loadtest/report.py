"""The load test's figures: from raw samples to the summary, the targets, the knee, the files.

Pure functions over plain data (what the workers and the server watch produced), so the
arithmetic is tested without sockets. Where each figure comes from:

- tick p50/p99: the server's Prometheus tick histogram over the measured window,
  interpolated within its buckets (exact at the bucket bounds, which include 16.7, 25, 33
  and 50 ms, so "p99 within a 30 or 60 Hz budget" is decided exactly); ``tick_max_ms`` is
  the upper bound of the highest bucket hit; ``status_tick_p99_ms`` the StatusReport's p99
  over the server's last 600 ticks, start-up included (a cross-check);
- ``server_cpu_ms_per_tick``: the server process's CPU time (user + system) over the window
  per simulated tick (1/H s of simulated time, so a late tick's catch-up steps count as the
  ticks they stand for): what a tick costs, blind to the time the process waited for a core
  on a shared machine (the tick times above include that wait);
- tick rate: simulation steps per wall second over the window (simulated time x H, catch-up
  steps included: what the fixed-rate tick promises); ``publish_rate`` counts the ticks
  that published; overruns: the server's counter over the window;
- latency: intent -> own Entity State at the client's socket (see :mod:`.loadtest_latency`),
  measured window; the client backlog is how long those states then waited in the bot
  process's own queue (the load generator's share, not the server's);
- loss: datagrams the bots' sockets dropped plus event sequence gaps, over all datagrams;
- bytes/s: per bot over the time it was joined; join time: Join sent -> joined with the
  snapshot applied and the memberships made;
- DR error: the probes' shown positions against the server's snapshot (truth).
"""

from __future__ import annotations

import json
import math
import operator
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dve.client.loadtest.markdown import markdown

#: Default targets of the report's table (the issue's figure: 30 Hz, loopback).
LATENCY_TARGET_MS = 50.0
LOSS_TARGET_PCT = 0.1
TICK_RATE_TOLERANCE_PCT = 5.0
_OPS: dict[str, Callable[[float, float], bool]] = {
    "<=": operator.le, ">=": operator.ge, "<": operator.lt, ">": operator.gt, "==": operator.eq}
_REQUIREMENT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==|<|>)\s*([-+0-9.eE]+)\s*$")


class RequirementError(ValueError):
    """A ``--require`` that is not ``NAME OP NUMBER`` or names no figure of the report."""


@dataclass(frozen=True)
class Requirement:
    """``name op value``, e.g. ``tick_p99_ms<=16.7``."""

    name: str
    op: str
    value: float

    @classmethod
    def parse(cls, text: str) -> Requirement:
        match = _REQUIREMENT.match(text)
        if match is None:
            raise RequirementError(f"{text!r} is not NAME<=NUMBER (or >=, <, >, ==)")
        try:
            value = float(match.group(3))
        except ValueError as exc:
            raise RequirementError(f"{text!r}: {match.group(3)!r} is not a number") from exc
        return cls(match.group(1), match.group(2), value)

    def __str__(self) -> str:
        return f"{self.name}{self.op}{self.value:g}"

    def holds(self, summary: Mapping[str, Any]) -> bool:
        if self.name not in summary:
            known = ", ".join(sorted(k for k, v in summary.items() if _is_number(v)))
            raise RequirementError(f"--require {self}: no figure {self.name!r} (known: {known})")
        value = summary[self.name]
        return _is_number(value) and _OPS[self.op](float(value), self.value)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def failed_requirements(requirements: Sequence[Requirement], summary: Mapping[str, Any]
                        ) -> list[str]:
    """One phrase per requirement that does not hold (``name = value, wanted op target``)."""
    return [f"{r.name} = {summary.get(r.name)!s:.8}, wanted {r.op} {r.value:g}"
            for r in requirements if not r.holds(summary)]


def default_targets(tick_hz: float) -> list[Requirement]:
    """The report table's targets: tick within the budget, the issue's latency and loss,
    and the tick rate within 5 % of the requested one."""
    return [Requirement("tick_p99_ms", "<=", round(1000.0 / tick_hz, 1)),
            Requirement("latency_p99_ms", "<=", LATENCY_TARGET_MS),
            Requirement("loss_pct", "<=", LOSS_TARGET_PCT),
            Requirement("tick_rate_error_pct", "<=", TICK_RATE_TOLERANCE_PCT)]


# ---------------------------------------------------------------------- statistics
def percentile(values: Sequence[float] | np.ndarray, q: float) -> float | None:
    values = np.asarray(values, float)
    return float(np.percentile(values, q)) if values.size else None


def histogram_quantile(q: float, before: Mapping[float, float], after: Mapping[float, float]
                       ) -> float | None:
    """The ``q`` quantile (0..1) of the observations between two readings of a cumulative
    Prometheus histogram (``le`` -> count), linear within the bucket (histogram_quantile)."""
    bounds = sorted(after)
    counts = np.array([after[b] - before.get(b, 0.0) for b in bounds])
    total = counts[-1] if len(counts) else 0.0
    if total <= 0:
        return None
    rank = q * total
    index = int(np.searchsorted(counts, rank, side="left"))
    upper = bounds[index]
    lower = bounds[index - 1] if index else 0.0
    below = counts[index - 1] if index else 0.0
    if math.isinf(upper):
        return lower
    inside = counts[index] - below
    return lower + (upper - lower) * ((rank - below) / inside if inside > 0 else 1.0)


def highest_bucket(before: Mapping[float, float], after: Mapping[float, float]) -> float | None:
    """Upper bound of the highest bucket that gained observations (inf: beyond the last):
    the first bound whose cumulative count already holds them all."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    if not counts or counts[-1] <= 0:
        return None
    return next(b for b, c in zip(bounds, counts, strict=True) if c >= counts[-1])


# ---------------------------------------------------------------------- the summary
@dataclass
class Window:
    """The measured part of the run, in seconds since the start of the ramp."""

    start: float
    end: float


def _server_window(samples: Sequence[Mapping[str, Any]], window: Window
                   ) -> tuple[Mapping[str, Any] | None, Mapping[str, Any] | None]:
    inside = [s for s in samples if s.get("status") and window.start <= s["t"] <= window.end]
    if len(inside) < 2:
        inside = [s for s in samples if s.get("status")]
    if len(inside) < 2:
        return None, None
    return inside[0], inside[-1]


def server_figures(samples: Sequence[Mapping[str, Any]], window: Window, tick_hz: float
                   ) -> dict[str, float | None]:
    """Tick figures, rates, CPU and memory of the server over the window."""
    first, last = _server_window(samples, window)
    out: dict[str, float | None] = dict.fromkeys((
        "tick_p50_ms", "tick_p99_ms", "tick_max_ms", "status_tick_p99_ms", "tick_rate",
        "tick_rate_error_pct", "publish_rate", "overruns", "overrun_pct",
        "server_pdus_out_per_s",
        "server_bytes_out_per_s", "server_pdus_in_per_s", "server_rejects",
        "lag_dropped_s",
        "server_cpu_pct", "server_cpu_ms_per_tick", "server_rss_mb"))
    if first is None or last is None:
        return out
    a, b = first["status"], last["status"]
    span = last["status_at"] - first["status_at"]  # when the reports arrived: less jitter
    ticks = b["ticks"] - a["ticks"]
    simulated = b["simulation_time"] - a["simulation_time"]
    out.update(status_tick_p99_ms=b["tick_p99_ms"],
               tick_rate=simulated * tick_hz / span if span > 0 else None,
               publish_rate=ticks / span if span > 0 else None,
               overruns=b["overruns"] - a["overruns"],
               overrun_pct=100.0 * (b["overruns"] - a["overruns"]) / ticks if ticks else None,
               server_rejects=b["rejects"] - a["rejects"])
    if out["tick_rate"] is not None:
        out["tick_rate_error_pct"] = 100.0 * abs(out["tick_rate"] - tick_hz) / tick_hz
    steady = [s["status"] for s in samples
              if s.get("status") and first["t"] <= s["t"] <= last["t"]]
    for key in ("pdus_out_per_s", "bytes_out_per_s", "pdus_in_per_s"):
        out[f"server_{key}"] = float(np.mean([s.get(key, 0.0) for s in steady]))
    ma, mb = first.get("metrics"), last.get("metrics")
    if ma and mb and mb.get("tick_buckets"):
        for q in (50, 99):
            value = histogram_quantile(q / 100, ma["tick_buckets"], mb["tick_buckets"])
            out[f"tick_p{q}_ms"] = None if value is None else value * 1e3
        top = highest_bucket(ma["tick_buckets"], mb["tick_buckets"])
        lag = "dve_tick_lag_dropped_seconds_total"
        out["lag_dropped_s"] = mb.get(lag, 0.0) - ma.get(lag, 0.0)
        out["tick_max_ms"] = None if top is None or math.isinf(top) else top * 1e3
    cpu = [s["cpu_percent"] for s in samples
           if s.get("cpu_percent") is not None and first["t"] <= s["t"] <= last["t"]]
    rss = [s["rss_mb"] for s in samples if s.get("rss_mb") is not None]
    out["server_cpu_pct"] = float(np.mean(cpu)) if cpu else None
    steps = simulated * tick_hz  # catch-up steps included: the work of 1/H s each
    if first.get("cpu_seconds") is not None and last.get("cpu_seconds") is not None and steps:
        out["server_cpu_ms_per_tick"] = 1e3 * (last["cpu_seconds"] - first["cpu_seconds"]) / steps
    out["server_rss_mb"] = max(rss) if rss else None
    return out


def client_figures(records: Sequence[Mapping[str, Any]], window_latencies: Sequence[float]
                   ) -> dict[str, float | None]:
    """Join, latency, loss and bandwidth of the bots (``records``: the workers' finals)."""
    joined = [r for r in records if r.get("joined")]
    out: dict[str, float | None] = {"clients_requested": float(len(records)),
                                    "clients_joined": float(len(joined)),
                                    "join_failures": float(len(records) - len(joined))}
    joins = [r["join_s"] for r in joined]
    out.update(join_p50_s=percentile(joins, 50), join_p99_s=percentile(joins, 99),
               join_max_s=max(joins) if joins else None)
    latencies = list(window_latencies) or [x for r in joined for x in r["latencies_ms"]]
    out.update(latency_p50_ms=percentile(latencies, 50), latency_p99_ms=percentile(latencies, 99),
               latency_samples=float(len(latencies)),
               intents_unanswered=float(sum(r["unanswered"] for r in joined)))
    backlogs = [x for r in joined for x in r.get("backlogs_ms", ())]
    out.update(client_backlog_p50_ms=percentile(backlogs, 50),
               client_backlog_p99_ms=percentile(backlogs, 99))
    lost = np.array([r["socket_drops"] + r["queue_drops"] + r["event_gaps"] for r in joined], float)
    seen = np.array([r["rx_datagrams"] for r in joined], float)
    per_client = 100.0 * lost / np.maximum(seen + lost, 1.0)
    out.update(loss_pct=float(100.0 * lost.sum() / max(seen.sum() + lost.sum(), 1.0))
               if joined else None,
               loss_pct_client_max=float(per_client.max()) if joined else None,
               event_gaps=float(sum(r["event_gaps"] for r in joined)),
               socket_drops=float(sum(r["socket_drops"] + r["queue_drops"] for r in joined)))
    active = np.array([max(r["active_s"], 1e-3) for r in joined])
    down = np.array([r["rx_bytes"] for r in joined]) / active if joined else np.zeros(0)
    up = np.array([r["tx_bytes"] for r in joined]) / active if joined else np.zeros(0)
    out.update(down_bytes_per_s_per_client=float(down.mean()) if joined else None,
               down_bytes_per_s_client_max=float(down.max()) if joined else None,
               up_bytes_per_s_per_client=float(up.mean()) if joined else None,
               up_bytes_per_s_client_max=float(up.max()) if joined else None)
    haptic = [r for r in joined if r.get("haptic")]
    out["force_feedback"] = float(sum(r["force_feedback"] for r in haptic))
    return out


def dr_figures(samples: Sequence[Mapping[str, float]]) -> dict[str, float | None]:
    """The probes' dead-reckoning error against the truth (mean of means, worst p95/max)."""
    if not samples:
        return dict.fromkeys(("dr_error_mean_m", "dr_error_p95_m", "dr_error_max_m",
                              "dr_avatar_error_p95_m", "dr_samples"))
    return {"dr_error_mean_m": float(np.mean([s["all_error_mean"] for s in samples])),
            "dr_error_p95_m": float(max(s["all_error_p95"] for s in samples)),
            "dr_error_max_m": float(max(s["all_error_max"] for s in samples)),
            "dr_avatar_error_p95_m": float(max(s["avatar_error_p95"] for s in samples)),
            "dr_samples": float(len(samples))}


def worker_figures(usage: Sequence[Mapping[str, float]]) -> dict[str, float | None]:
    """CPU (sum over workers, mean over time) and peak memory (sum) of the worker processes."""
    if not usage:
        return {"workers_cpu_pct": None, "workers_rss_mb": None}
    return {"workers_cpu_pct": float(np.mean([u["cpu_percent"] for u in usage])),
            "workers_rss_mb": float(max(u["rss_mb"] for u in usage))}


def known_figures() -> frozenset[str]:
    """Every figure name a report's summary has (what ``--require`` may name)."""
    names = {"tick_hz", "entities", "knee_clients"}
    for figures in (server_figures([], Window(0.0, 0.0), 30.0), client_figures([], []),
                    dr_figures([]), worker_figures([])):
        names.update(figures)
    return frozenset(names)


def check_names(requirements: Sequence[Requirement]) -> None:
    """Refuse, before any run, a requirement on a figure the report does not have."""
    known = known_figures()
    for r in requirements:
        if r.name not in known:
            raise RequirementError(f"--require {r}: no figure {r.name!r} "
                                   f"(known: {', '.join(sorted(known))})")


# ---------------------------------------------------------------------- the knee
def held(summary: Mapping[str, Any], budget_ms: float, loss_limit_pct: float = LOSS_TARGET_PCT,
         latency_limit_ms: float | None = None) -> bool:
    """Did this step hold: every client joined, tick p99 within the budget, loss within the
    limit (and latency p99 within its limit, when one is given)?"""
    def ok(name: str, limit: float) -> bool:
        value = summary.get(name)
        return _is_number(value) and float(value) <= limit

    return (summary.get("join_failures") == 0 and ok("tick_p99_ms", budget_ms)
            and ok("loss_pct", loss_limit_pct)
            and (latency_limit_ms is None or ok("latency_p99_ms", latency_limit_ms)))


def knee(steps: Sequence[tuple[int, bool]]) -> int | None:
    """The largest client count that held below every count that did not (None: none
    held): the steps may come in any order (a search refined by bisection)."""
    failed = min((clients for clients, ok in steps if not ok), default=math.inf)
    return max((clients for clients, ok in steps if ok and clients < failed), default=None)


def next_step(clients: int, step: int, factor: float) -> int:
    """The next client count of the knee search: at least ``step`` more, or ``factor`` x."""
    return max(clients + step, math.ceil(clients * factor))


# ---------------------------------------------------------------------- files
def target_rows(requirements: Sequence[Requirement], summary: Mapping[str, Any]
                ) -> list[dict[str, Any]]:
    return [{"name": r.name, "op": r.op, "value": r.value,
             "ok": r.name in summary and r.holds(summary)} for r in requirements]


def write_files(out: Path, report: Mapping[str, Any]) -> list[Path]:
    """report.json and report.md (:mod:`.loadtest_markdown`) in ``out``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "report.json", out / "report.md"]
    paths[0].write_text(json.dumps(report, indent=2, default=_json_default))
    paths[1].write_text(markdown(report))
    return paths


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON")
