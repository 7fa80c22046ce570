"""The demo's terminal dashboard: the server's live stats (``dve status``), the processes,
and the top-down map of ``dve client`` (:func:`dve.client.view.map_cells`) over the world.

Without a terminal the same numbers come as one progress line per refresh.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from .demo_processes import ChildProcess
from .remote import Frame
from .view import map_cells

#: Metres per map column: the default world (28 m by 19 m) fits the 48 x 20 map.
MAP_SCALE = 0.75

_STATS = (("tick rate", "tick_rate", "{:.1f} Hz"), ("tick p50", "tick_p50_ms", "{:.2f} ms"),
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


def _header(state: DashboardState) -> Text:
    limit = f" of {state.duration:g}" if state.duration is not None else ""
    phase = (f"{state.elapsed:.0f} s{limit}" if state.running_since is not None
             else "starting, waiting for the clients")
    text = f"dve demo: {phase}; Ctrl-C stops everything"
    if state.viewer_url:
        text += f"; viewer {state.viewer_url}"
    return Text(text, style="bold")


def _stats_table(stats: dict[str, float]) -> Table:
    table = Table("server", "", title="dve status", expand=False)
    for label, key, form in _STATS:
        table.add_row(label, form.format(stats[key]) if key in stats else "…")
    return table


def _process_table(children: Sequence[ChildProcess]) -> Table:
    table = Table("process", "pid", "state", title="processes", expand=False)
    for child in children:
        style = "red" if child.failed else "green"
        table.add_row(child.name, str(child.pid or "-"), Text(child.outcome(), style=style))
    return table


def render_dashboard(state: DashboardState) -> Group:
    tables = Table.grid(padding=(0, 2))
    tables.add_row(_stats_table(state.stats), _process_table(state.children))
    parts: list[object] = [_header(state), tables]
    if state.frame is not None:
        centre = np.asarray(state.centre, float)
        parts.append(Panel(Text("\n".join(map_cells(state.frame, centre, MAP_SCALE, None))),
                           title=f"top-down, {MAP_SCALE:g} m per column, "
                                 f"{len(state.frame)} entities seen", expand=False))
    return Group(*parts)


def progress_line(state: DashboardState) -> str:
    """The dashboard's numbers on one line (no terminal: CI, a pipe)."""
    s = state.stats
    running = sum(c.running for c in state.children)
    seen = len(state.frame) if state.frame is not None else 0
    phase = f"t={state.elapsed:.0f}s" if state.running_since is not None else "starting"
    return (f"{phase} processes={running}/{len(state.children)} "
            f"tick_rate={s.get('tick_rate', 0):.1f}Hz "
            f"clients={s.get('clients', 0):.0f} entities={s.get('entities', 0):.0f} "
            f"seen={seen} tick_p99={s.get('tick_p99_ms', 0):.2f}ms "
            f"pdus_in/s={s.get('pdus_in_per_s', 0):.0f} "
            f"pdus_out/s={s.get('pdus_out_per_s', 0):.0f}")
