"""Live progress of a load test on the terminal (rich): one line of the figures that tell
whether it holds — clients connected, tick p99, latency p99, loss — refreshed each second."""

from __future__ import annotations

from types import TracebackType
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table


def _fmt(value: Any, unit: str = "") -> str:
    return "–" if value is None else f"{value:.1f}{unit}"


def progress_table(row: dict[str, Any]) -> Table:
    table = Table(box=None, show_edge=False, pad_edge=False)
    for name in ("t", "clients", "tick p50", "tick p99", "latency p99", "loss", "down/client"):
        table.add_column(name, justify="right")
    table.add_row(f"{row['t']:.0f} s",
                  f"{row['connected']:.0f}/{row['requested']}"
                  + (f" ({row['failed']:.0f} failed)" if row.get("failed") else ""),
                  _fmt(row.get("tick_p50_ms"), " ms"), _fmt(row.get("tick_p99_ms"), " ms"),
                  _fmt(row.get("latency_p99_ms"), " ms"), _fmt(row.get("loss_pct"), " %"),
                  _fmt((row.get("down_bytes_per_s_per_client") or 0) / 1e3, " kB/s"))
    return table


class LiveProgress:
    """``with LiveProgress() as show: run_loadtest(options, show)``; prints to stderr."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        self.live = Live(console=self.console, auto_refresh=False, transient=False)

    def __enter__(self) -> LiveProgress:
        self.live.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.live.stop()

    def __call__(self, row: dict[str, Any]) -> None:
        self.live.update(progress_table(row), refresh=True)
