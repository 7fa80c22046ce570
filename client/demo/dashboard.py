"""The demo's terminal dashboard: the server's live stats (``dve status``), the processes,
and the top-down map of ``dve client`` with its legend (:func:`dve.client.console.view.map_text`)
over the world.

Without a terminal the same numbers come as one progress line per refresh.
"""

from __future__ import annotations

from collections.abc import Sequence, Set
from dataclasses import dataclass, field

import numpy as np
from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from dve.client.console.view import map_text
from dve.client.demo.processes import ChildProcess
from dve.client.remote import Frame

#: Metres per map column: the default world (28 m by 19 m) fits the 48 x 20 map.
MAP_SCALE = 0.75

#: Tick rate against its target: at least this share is green, at least the next yellow.
RATE_GOOD, RATE_POOR = 0.9, 0.5

_STATS = (("tick p50", "tick_p50_ms", "{:.2f} ms"),
          ("tick p99", "tick_p99_ms", "{:.2f} ms"), ("entities", "entities", "{:.0f}"),
          ("clients", "clients", "{:.0f}"), ("PDUs in", "pdus_in_per_s", "{:.0f}/s"),
          ("PDUs out", "pdus_out_per_s", "{:.0f}/s"),
          ("bytes out", "bytes_out_per_s", "{:.0f}/s"), ("rejects", "rejects", "{:.0f}"))


@dataclass
class DashboardState:
    """What the dashboard shows; the demo updates it once per refresh."""

    duration: float | None
    viewer_url: str | None
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    elapsed: float = 0.0
    #: When every client was connected (None while the demo is still starting).
    running_since: float | None = None
    stats: dict[str, float] = field(default_factory=dict)
    frame: Frame | None = None
    children: Sequence[ChildProcess] = ()
    #: The clock of the latest refresh, and of the latest status answer (None: none yet).
    now: float = 0.0
    stats_at: float | None = None
    #: The clients the server admitted so far, by name.
    joined: Set[str] = frozenset()

    @property
    def stale_s(self) -> float | None:
        """Seconds since the shown stats were fresh, when the latest query got no answer."""
        if self.stats_at is None or self.stats_at >= self.now:
            return None
        return self.now - self.stats_at


def _header(state: DashboardState) -> Text:
    limit = f" of {state.duration:g}" if state.duration is not None else ""
    phase = (f"{state.elapsed:.0f} s{limit}" if state.running_since is not None
             else "starting, waiting for the clients")
    text = f"dve demo: {phase}; Ctrl-C stops everything"
    if state.viewer_url:
        text += f"; viewer {state.viewer_url}"
    return Text(text, style="bold")


def rate_style(rate: float, target: float) -> str:
    """Green at or near the target tick rate, yellow when behind, red when far behind."""
    share = rate / target if target > 0 else 1.0
    return "green" if share >= RATE_GOOD else "yellow" if share >= RATE_POOR else "red"


def _tick_rate(stats: dict[str, float], dim: str) -> Text:
    if "tick_rate" not in stats:
        return Text("…")
    rate = stats["tick_rate"]
    if "tick_hz" not in stats:
        return Text(f"{rate:.1f} Hz", style=dim)
    target = stats["tick_hz"]
    return Text(f"{rate:.1f} of {target:g} Hz", style=f"{rate_style(rate, target)}{dim}")


def _stats_table(state: DashboardState) -> Table:
    """The server's figures; dimmed, with their age, when the server stopped answering."""
    stale = state.stale_s
    title = "dve status" if stale is None else f"dve status: stale, {stale:.0f} s old"
    dim = "" if stale is None else " dim"
    table = Table("server", "", title=title, expand=False,
                  title_style="bold red" if stale is not None else None)
    stats = state.stats
    table.add_row("tick rate", _tick_rate(stats, dim))
    for label, key, form in _STATS:
        table.add_row(label, Text(form.format(stats[key]), style=dim.strip())
                      if key in stats else "…")
    return table


def _process_table(children: Sequence[ChildProcess], joined: Set[str]) -> Table:
    table = Table("process", "pid", "state", title="processes", expand=False)
    for child in children:
        outcome, style = child.outcome(), "red" if child.failed else "green"
        if child.joins and child.running and child.name not in joined:
            outcome, style = "running, not connected yet", "yellow"
        table.add_row(child.name, str(child.pid or "-"), Text(outcome, style=style))
    return table


def render_dashboard(state: DashboardState) -> Group:
    tables = Table.grid(padding=(0, 2))
    tables.add_row(_stats_table(state), _process_table(state.children, state.joined))
    parts: list[object] = [_header(state), tables]
    if state.frame is not None:
        centre = np.asarray(state.centre, float)
        parts.append(Panel(map_text(state.frame, centre, MAP_SCALE, None),
                           title=f"top-down, {MAP_SCALE:g} m per column, "
                                 f"{len(state.frame)} entities seen", expand=False))
    return Group(*parts)


def progress_line(state: DashboardState) -> str:
    """The dashboard's numbers on one line (no terminal: CI, a pipe)."""
    s = state.stats
    running = sum(c.running for c in state.children)
    seen = len(state.frame) if state.frame is not None else 0
    phase = f"t={state.elapsed:.0f}s" if state.running_since is not None else "starting"
    stale = "" if state.stale_s is None else f" stale={state.stale_s:.0f}s"
    return (f"{phase}{stale} processes={running}/{len(state.children)} "
            f"tick_rate={s.get('tick_rate', 0):.1f}/{s.get('tick_hz', 0):g}Hz "
            f"clients={s.get('clients', 0):.0f} entities={s.get('entities', 0):.0f} "
            f"seen={seen} tick_p99={s.get('tick_p99_ms', 0):.2f}ms "
            f"pdus_in/s={s.get('pdus_in_per_s', 0):.0f} "
            f"pdus_out/s={s.get('pdus_out_per_s', 0):.0f}")
