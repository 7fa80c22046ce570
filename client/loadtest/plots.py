"""The load test's PNG plots, from the per-second series: tick time, latency and bandwidth
over time (connected clients on a second axis), and ``ramp.png``, tick/latency p99
against the number of clients, only when that number varied: the knee search's steps, or
the seconds of a ramp. Every plot's title names the run and every line is in the legend.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dve.client.loadtest.markdown import describe_run
from dve.extras import require

#: Imported here, not in write_plots, so a missing extra stops the run before it starts.
matplotlib = require("matplotlib", "loadtest")

#: A ramp plot needs this many different client counts (a ramp of a second or less
#: gives one or two: a line through them says nothing).
MIN_RAMP_POINTS = 3
_PANELS = (
    ("tick.png", "server tick time", "tick time (ms)",
     (("tick_p50_ms", "tick p50"), ("tick_p99_ms", "tick p99")), "tick budget"),
    ("latency.png", "intent -> Entity State latency", "latency (ms)",
     (("latency_p50_ms", "latency p50"), ("latency_p99_ms", "latency p99")), "latency target"),
    ("bandwidth.png", "bytes per second per bot", "bytes/s per bot",
     (("down_bytes_per_s_per_client", "down (received)"),
      ("up_bytes_per_s_per_client", "up (sent)")), None),
)


def _column(series: Sequence[Mapping[str, Any]], key: str) -> list[float]:
    return [float("nan") if row.get(key) is None else float(row[key]) for row in series]


def client_count_varied(series: Sequence[Mapping[str, Any]]) -> bool:
    """Did the run see at least :data:`MIN_RAMP_POINTS` different client counts?"""
    return len({row["connected"] for row in series if row.get("connected")}) >= MIN_RAMP_POINTS


def _knee_steps(report: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    steps = (report.get("knee") or {}).get("steps") or []
    return sorted(steps, key=lambda s: s["clients"]) if len(steps) > 1 else []


def write_plots(out: Path, report: Mapping[str, Any], tick_budget_ms: float,
                latency_target_ms: float) -> list[Path]:
    """tick.png, latency.png, bandwidth.png, and ramp.png when the client count varied
    (a ramp.png of an earlier run in ``out`` is removed otherwise); returns their paths."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    series, run = report["series"], describe_run(report["config"])
    t = _column(series, "t")
    limits = {"tick budget": tick_budget_ms, "latency target": latency_target_ms}
    paths = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        paths.append(out / name)

    for name, title, label, lines, limit in _PANELS:
        fig, ax = plt.subplots(figsize=(8, 4.4))
        for key, legend in lines:
            ax.plot(t, _column(series, key), label=legend)
        if limit is not None:
            ax.axhline(limits[limit], color="red", linestyle="--", linewidth=1, label=limit)
        ax.set_xlabel("time since the start of the ramp (s)")
        ax.set_ylabel(label)
        ax.set_title(f"{title}\n{run}", fontsize=10)
        twin = ax.twinx()
        twin.plot(t, _column(series, "connected"), color="grey", alpha=0.5,
                  label="clients connected")
        twin.set_ylabel("clients connected", color="grey")
        handles = [h for a in (ax, twin) for h in a.get_legend_handles_labels()[0]]
        ax.legend(handles=handles, loc="upper left", fontsize=8)
        save(fig, name)

    steps = _knee_steps(report)
    if steps or client_count_varied(series):
        fig, ax = plt.subplots(figsize=(8, 4.4))
        if steps:
            clients = [s["clients"] for s in steps]
            tick, latency = _column(steps, "tick_p99_ms"), _column(steps, "latency_p99_ms")
            failed = [s for s in steps if not s["held"]]
            title = f"tick and latency p99 per knee step (knee: {report['knee']['clients']})"
            line = "-"  # the steps in order of their client counts
        else:
            clients = _column(series, "connected")
            tick, latency = _column(series, "tick_p99_ms"), _column(series, "latency_p99_ms")
            failed = []
            title = "tick and latency p99 against the clients connected, second by second"
            line = ""  # seconds, not an order of client counts: points only
        ax.plot(clients, tick, "o" + line, markersize=3, label="tick p99")
        ax.plot(clients, latency, "s" + line, markersize=3, label="latency p99")
        if failed:
            ax.plot([s["clients"] for s in failed], _column(failed, "tick_p99_ms"), "x",
                    color="red", markersize=9, label="step not held")
        for limit, style in (("tick budget", "--"), ("latency target", ":")):
            ax.axhline(limits[limit], color="red", linestyle=style, linewidth=1, label=limit)
        ax.set_xlabel("clients connected")
        ax.set_ylabel("ms")
        ax.set_title(f"{title}\n{run}", fontsize=10)
        ax.legend(loc="upper left", fontsize=8)
        save(fig, "ramp.png")
    else:
        (out / "ramp.png").unlink(missing_ok=True)
    return paths
