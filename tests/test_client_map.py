"""The client's terminal map fills the terminal's width and says what its letters mean
(the same map and legend in ``dve demo``'s dashboard)."""

from __future__ import annotations

import numpy as np
from rich.console import Console

from dve.client.console.view import map_cells, map_columns, map_legend, render
from dve.client.demo.dashboard import DashboardState, render_dashboard
from dve.client.remote import Frame, RemoteEntities, entity_key
from dve.protocol.batch import EntityStateBatch

ME = entity_key((1, 1, 1))
SUMMARY = {k: 0.0 for k in ("entities", "pdus_per_s", "bytes_per_s", "update_age_mean",
                            "update_age_max", "join_latency", "rtt", "groups", "nacks",
                            "resyncs", "dropped", "rejoins")}


def frame_of(entities: list[tuple[bytes, tuple[float, float, float]]]) -> Frame:
    batch = EntityStateBatch.zeros(len(entities))
    batch.entity_id[:] = [(1, 1, i + 1) for i in range(len(entities))]
    batch.location[:] = [p for _, p in entities]
    batch.marking[:] = [m for m, _ in entities]
    remote = RemoteEntities()
    remote.apply_states(0.0, batch)
    return remote.frame(0.0)


WORLD = frame_of([(b"me", (0, 0, 0)), (b"crate-01", (3, 0, 0)), (b"crate-02", (5, 1, 0)),
                  (b"ball-1", (-4, 0, 0)), (b"bot-2", (-6, 2, 0)), (b"wall-south-", (0, -6, 0)),
                  (b"far-away", (70, 0, 0))])


def test_the_map_uses_the_terminal_width() -> None:
    console = Console(width=160, record=True)
    columns = map_columns(console.width)
    console.print(render(WORLD, np.zeros(3), 1.0, ME, SUMMARY, [], columns))
    map_rows = [line for line in console.export_text().splitlines() if "·" in line]
    assert map_rows and all(len(line.rstrip()) == 160 for line in map_rows)
    assert all(len(row) == columns for row in map_cells(WORLD, np.zeros(3), 1.0, ME, columns))
    assert "f" in "".join(map_cells(WORLD, np.zeros(3), 1.0, ME, columns))  # 70 m out: seen
    assert "f" not in "".join(map_cells(WORLD, np.zeros(3), 1.0, ME))  # not on 48 columns
    assert map_columns(10) == 16  # a narrow terminal still gets a map


def test_the_legend_names_the_letters_on_the_map() -> None:
    legend = map_legend(WORLD, np.zeros(3), 1.0, ME)
    assert legend == "@ you  · empty  b ball, bot  c crate  w wall"
    assert "f far" in map_legend(WORLD, np.zeros(3), 1.0, ME, columns=map_columns(160))
    assert map_legend(WORLD, np.zeros(3), 1.0, None).startswith("· empty  b ball")


def test_the_demo_map_has_the_legend_too() -> None:
    state = DashboardState(None, None, frame=WORLD)
    console = Console(width=120, record=True)
    console.print(render_dashboard(state))
    assert "· empty  b ball, bot  c crate  m me  w wall" in console.export_text()
