"""What the client shows: a rich top-down map with an entity table, or one stats line.

The map is a character grid centred on the focus, as wide as the terminal; each cell holds
the first letter of the entity marking there (``@`` for this client's own avatar, ``·`` for
empty ground), and a legend under it says which names each letter stands for.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np
from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from dve.client.chat import ChatLine
from dve.client.remote import Frame, key_to_id

MAP_COLUMNS = 48
MAP_ROWS = 20
TABLE_ROWS = 12
#: The map panel's border and padding, in columns.
PANEL_FRAME = 4
#: Names the legend lists per letter before it writes "…".
LEGEND_NAMES = 3
_STEM = re.compile(r"[-_ 0-9]")


def stats_line(summary: dict[str, float]) -> str:
    """The ``--quiet`` line: the numbers an operator watches."""
    return (
        f"entities={summary['entities']:.0f} pdus/s={summary['pdus_per_s']:.1f} "
        f"bytes/s={summary['bytes_per_s']:.0f} age_mean={summary['update_age_mean']:.3f}s "
        f"age_max={summary['update_age_max']:.3f}s join={summary['join_latency'] * 1e3:.1f}ms "
        f"rtt={summary['rtt'] * 1e3:.1f}ms groups={summary['groups']:.0f} "
        f"nacks={summary['nacks']:.0f} resyncs={summary['resyncs']:.0f} "
        f"dropped={summary['dropped']:.0f} rejoins={summary['rejoins']:.0f}"
        + (" relay" if summary.get("relay") else "")
    )


def marking_text(marking: bytes) -> str:
    return marking.decode("ascii", "replace").rstrip("\x00")


def map_columns(width: int) -> int:
    """Map columns that fill a panel ``width`` characters wide (at least a narrow map)."""
    return max(16, width - PANEL_FRAME)


def _placed(frame: Frame, centre: np.ndarray, scale: float, me: int | None, columns: int,
            rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each entity's map row, column and letter, and whether it falls on the map."""
    col = np.floor((frame.position[:, 0] - centre[0]) / scale + columns / 2).astype(int)
    row = np.floor(rows / 2 - (frame.position[:, 1] - centre[1]) / (2 * scale)).astype(int)
    inside = (col >= 0) & (col < columns) & (row >= 0) & (row < rows)
    letters = np.array([(marking_text(m)[:1] or "•") for m in frame.marking], dtype="<U1")
    if me is not None:
        letters[frame.keys == me] = "@"
    return row, col, letters, inside


def map_cells(frame: Frame, centre: np.ndarray, scale: float, me: int | None,
              columns: int = MAP_COLUMNS, rows: int = MAP_ROWS) -> list[str]:
    """The map as text lines; ``scale`` is metres per character column (rows are 2x)."""
    grid = np.full((rows, columns), "·", dtype="<U1")
    if len(frame):
        row, col, letters, inside = _placed(frame, centre, scale, me, columns, rows)
        grid[row[inside], col[inside]] = letters[inside]
    return ["".join(line) for line in grid]


def map_legend(frame: Frame, centre: np.ndarray, scale: float, me: int | None,
               columns: int = MAP_COLUMNS, rows: int = MAP_ROWS) -> str:
    """What the map's letters stand for: ``@ you  · empty  c crate  w wall  b ball, bot``
    (each name cut at its first digit or dash, as many entities share a stem)."""
    names: dict[str, list[str]] = {}
    if len(frame):
        _, _, letters, inside = _placed(frame, centre, scale, me, columns, rows)
        for letter, marking in zip(letters[inside], frame.marking[inside], strict=True):
            if letter == "@":
                continue
            text = marking_text(marking)
            stem = _STEM.split(text, maxsplit=1)[0] or text or "(unnamed)"
            known = names.setdefault(str(letter), [])
            if stem not in known:
                known.append(stem)
    parts = (["@ you"] if me is not None else []) + ["· empty"]
    for letter in sorted(names):
        shown = sorted(names[letter])
        more = ", …" if len(shown) > LEGEND_NAMES else ""
        parts.append(f"{letter} {', '.join(shown[:LEGEND_NAMES])}{more}")
    return "  ".join(parts)


def map_text(frame: Frame, centre: np.ndarray, scale: float, me: int | None,
             columns: int = MAP_COLUMNS, rows: int = MAP_ROWS) -> Text:
    """The map with its legend under it, for a panel."""
    lines = map_cells(frame, centre, scale, me, columns, rows)
    legend = map_legend(frame, centre, scale, me, columns, rows)
    return Text("\n".join(lines)) + Text("\n" + legend, style="dim")


def render(frame: Frame, centre: np.ndarray, scale: float, me: int | None,
           summary: dict[str, float], chat: Iterable[ChatLine],
           columns: int = MAP_COLUMNS) -> Group:
    """The live view: map (``columns`` wide) with its legend, nearest entities, chat, stats."""
    world_map = Panel(map_text(frame, centre, scale, me, columns),
                      title=f"top-down, {scale:g} m per column, centre "
                            f"({centre[0]:.1f}, {centre[1]:.1f})")
    table = Table("entity", "marking", "x", "y", "z", "age s", "owner", expand=False)
    if len(frame):
        distance = np.linalg.norm(frame.position[:, :2] - centre[:2], axis=1)
        for row in np.argsort(distance)[:TABLE_ROWS]:
            ident = key_to_id(int(frame.keys[row]))
            x, y, z = frame.position[row]
            owner = "server" if frame.owner[row] < 0 else ":".join(
                map(str, key_to_id(int(frame.owner[row]))[:2]))
            table.add_row(":".join(map(str, ident)), marking_text(frame.marking[row]),
                          f"{x:.1f}", f"{y:.1f}", f"{z:.1f}", f"{frame.age[row]:.2f}", owner)
    lines = [f"[{line.name or ':'.join(map(str, line.speaker))}] {line.text}" for line in chat]
    talk = Panel(Text("\n".join(lines[-5:]) or "(no chat)"), title="chat")
    return Group(world_map, table, talk, Text(stats_line(summary)))
