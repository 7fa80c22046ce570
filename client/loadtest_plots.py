"""The load test's PNG plots, from the per-second series: tick time, latency and bandwidth
over time (connected clients on a second axis), and tick/latency p99 against the number of
clients connected during the ramp."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def _column(series: Sequence[Mapping[str, Any]], key: str) -> list[float]:
    return [float("nan") if row.get(key) is None else float(row[key]) for row in series]


def write_plots(out: Path, series: Sequence[Mapping[str, Any]], tick_budget_ms: float,
                latency_target_ms: float) -> list[Path]:
    """tick.png, latency.png, bandwidth.png, ramp.png in ``out``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    t = _column(series, "t")
    clients = _column(series, "connected")
    panels = (
        ("tick.png", "server tick time (ms)", (("tick_p50_ms", "p50"), ("tick_p99_ms", "p99")),
         tick_budget_ms),
        ("latency.png", "intent -> Entity State latency (ms)",
         (("latency_p50_ms", "p50"), ("latency_p99_ms", "p99")), latency_target_ms),
        ("bandwidth.png", "bytes/s per client",
         (("down_bytes_per_s_per_client", "down"), ("up_bytes_per_s_per_client", "up")), None),
    )
    paths = []
    for name, label, lines, limit in panels:
        fig, ax = plt.subplots(figsize=(8, 4))
        for key, legend in lines:
            ax.plot(t, _column(series, key), label=legend)
        if limit is not None:
            ax.axhline(limit, color="red", linestyle="--", linewidth=1, label="target")
        ax.set_xlabel("time since start of ramp (s)")
        ax.set_ylabel(label)
        ax.legend(loc="upper left")
        twin = ax.twinx()
        twin.plot(t, clients, color="grey", alpha=0.4)
        twin.set_ylabel("clients connected", color="grey")
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        paths.append(out / name)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(clients, _column(series, "tick_p99_ms"), "o-", markersize=3, label="tick p99 (ms)")
    ax.plot(clients, _column(series, "latency_p99_ms"), "s-", markersize=3,
            label="latency p99 (ms)")
    ax.axhline(tick_budget_ms, color="red", linestyle="--", linewidth=1, label="tick budget")
    ax.set_xlabel("clients connected")
    ax.set_ylabel("ms")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "ramp.png", dpi=90)
    plt.close(fig)
    paths.append(out / "ramp.png")
    return paths
