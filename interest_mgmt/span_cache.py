"""Per-subscriber cell spans kept from tick to tick (a Verlet-style skin).

Spans are computed grown by ``skin`` metres and the view sector widened by ``turn`` radians,
so they still cover a subscriber's whole region of interest until it has moved more than the
skin or turned (or widened its view) more than the angular skin; only those subscribers are
recomputed. Everything is recomputed when the table grid or the radii change (both are kept as
the same objects while they do not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.awareness import ground_cone
from dve.interest_mgmt.cell_table import Spans, TableGrid


@dataclass
class _Anchored:
    grid: TableGrid
    sphere: np.ndarray  # the radii array the spans were computed for (identity is checked)
    anchor: np.ndarray  # (m, 2) where each subscriber's spans were computed
    heading: np.ndarray
    half: np.ndarray
    spans: Spans


class SpanCache:
    """Cell spans of a fixed list of subscribers."""

    def __init__(self, skin: float, turn: float) -> None:
        self.skin, self.turn = skin, turn
        self._held: _Anchored | None = None

    @property
    def grid(self) -> TableGrid | None:
        return self._held.grid if self._held is not None else None

    def spans(self, grid: TableGrid, xy: np.ndarray, sphere: np.ndarray, visual: np.ndarray,
              forward: np.ndarray, cone_cos: np.ndarray) -> Spans:
        """Spans of every subscriber at ground positions ``xy`` facing ``forward``."""
        heading, half = ground_cone(forward, cone_cos)
        held = self._held
        if held is None or held.grid is not grid or held.sphere is not sphere:
            return self._from_scratch(grid, xy, sphere, visual, heading, half)
        moved = np.hypot(xy[:, 0] - held.anchor[:, 0], xy[:, 1] - held.anchor[:, 1])
        turned = np.abs((heading - held.heading + np.pi) % (2 * np.pi) - np.pi)
        turned += np.maximum(half - held.half, 0.0)
        stale = np.flatnonzero((moved > self.skin) | (turned > self.turn))
        if len(stale) == 0:
            return held.spans
        fresh = grid.spans(xy[stale], sphere[stale], visual[stale], heading[stale],
                           half[stale] + self.turn, self.skin)
        if fresh.valid.shape[1] > held.spans.valid.shape[1]:  # rows must line up
            return self._from_scratch(grid, xy, sphere, visual, heading, half)
        fresh = fresh.widen(held.spans.valid.shape[1])
        held.spans.first_cell[stale] = fresh.first_cell
        held.spans.end_cell[stale] = fresh.end_cell
        held.spans.valid[stale] = fresh.valid
        held.anchor[stale], held.heading[stale], held.half[stale] = (
            xy[stale], heading[stale], half[stale])
        return held.spans

    def _from_scratch(self, grid: TableGrid, xy: np.ndarray, sphere: np.ndarray,
                      visual: np.ndarray, heading: np.ndarray, half: np.ndarray) -> Spans:
        fresh = grid.spans(xy, sphere, visual, heading, half + self.turn, self.skin)
        self._held = _Anchored(grid, sphere, xy.copy(), heading, half, fresh)
        return fresh
