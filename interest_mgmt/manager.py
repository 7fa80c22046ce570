"""One interest-management pipeline: grid outdoors, cells and portals indoors, awareness levels.

Per tick, :meth:`InterestManager.update` takes the entity state (struct of arrays) and returns
per-subscriber relevant entities with awareness levels (CSR), group joins and leaves, and the
group every entity publishes to. Matching is grid-hashed, with no per-entity or per-subscriber
Python loop, in O(N log N + candidates):

* entities are counting-sorted into a fine cell table (outdoors) and per-room slots (indoors),
  see :mod:`.cell_table`;
* an outdoor subscriber covers its all-around disc and its view sector with one run of cells
  per cell row (spans cached until it moves or turns past a skin); an indoor one covers the
  rooms it may hear and the rooms its own wedges of sight reach (:mod:`.sightlines`);
* a cheap exact-arithmetic cut (:mod:`.candidates`) drops far pairs, then the per-medium
  levels and aura bits (:func:`.awareness.awareness_levels`) decide, bit-identical to the
  oracle; indoors, vision also needs the target's direction inside one of the wedges.

Group ids: ``[0, grid_pool.size)`` are grid groups, ``grid_pool.size + g`` is room group ``g`` of
``room_pool`` (room ``i`` uses ``i mod room_pool.size``), and from ``grid_pool.size +
room_pool.size`` on come the sub-cell groups of the dynamic grid (:mod:`.dynamic_grid`).
Membership is recomputed only for subscribers whose cell range, room or nearby splits changed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dve.interest_mgmt.awareness import (
    AwarenessProfile,
    Medium,
    apply_gates,
    awareness_levels,
    forward_vectors,
    gate_radii,
)
from dve.interest_mgmt.building import Building
from dve.interest_mgmt.candidates import near_pairs, sorted_columns
from dve.interest_mgmt.cell_table import CellTable, Spans, build_cell_table, expand, fit_grid
from dve.interest_mgmt.csr import Csr, csr_from_sorted_rows, expand_ranges
from dve.interest_mgmt.dynamic_grid import CellSplits, SplitPolicy
from dve.interest_mgmt.errors import GridConfigError, ShapeMismatchError
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.grid_groups import region_group_keys
from dve.interest_mgmt.groups import GroupPool
from dve.interest_mgmt.keysets import HysteresisMembership, MembershipChanges
from dve.interest_mgmt.pvs import compute_pvs, hop_reach
from dve.interest_mgmt.sightlines import RoomPortals, Wedges, trace_wedges
from dve.interest_mgmt.span_cache import SpanCache
from dve.protocol.extension import DEFAULT_ROOM_POOL

_SEE, _HEAR = np.uint8(1), np.uint8(2)


@dataclass(frozen=True)
class InterestConfig:
    """Grid, group pools and hysteresis; ``audio_hops`` = doorways sound passes indoors."""

    grid: GridSpec = field(default_factory=lambda: GridSpec(25.0))
    grid_pool: GroupPool = field(default_factory=GroupPool)
    room_pool: GroupPool = field(default_factory=lambda: GroupPool(DEFAULT_ROOM_POOL))
    radius_cells: int = 2
    margin_cells: float = 0.5
    room_margin: float = 1.0
    audio_hops: int = 1
    splits: SplitPolicy | None = field(default_factory=SplitPolicy)  # None: a static grid
    match_cell: float | None = None  # matching cell width (m); None = widest focus / 16
    match_row_aspect: float = 4.0  # matching row height / cell width
    match_chunk: int = 1 << 14  # candidates per chunk (working arrays stay in cache)
    span_skin: float = 1.0  # m a subscriber may move before its cell spans are recomputed
    span_turn: float = 0.1  # rad it may turn (or widen its view) before that


@dataclass(frozen=True)
class Visibility:
    """Room-to-room facts: ``pvs`` (potentially visible from somewhere in the room), ``hear``
    (audible: within ``audio_hops`` doorways) and per room the rooms whose multicast groups a
    subscriber there joins (PVS ∪ hear: what it may need anywhere in its room)."""

    pvs: np.ndarray  # (r, r) bool
    hear: np.ndarray  # (r, r) bool
    receive: Csr

    @classmethod
    def of(cls, building: Building | None, audio_hops: int) -> Visibility:
        if building is None:
            empty = np.zeros((0, 0), bool)
            return cls(empty, empty, csr_from_sorted_rows(np.zeros(0, np.int64),
                                                          np.zeros(0, np.int64), 0))
        pvs, hear = compute_pvs(building), hop_reach(building, audio_hops)
        rows, cols = np.nonzero(pvs | hear)
        return cls(pvs, hear, csr_from_sorted_rows(rows, cols, building.n_rooms))


@dataclass(frozen=True)
class TickResult:
    """What one tick of interest management decides."""

    relevant: Csr  # rows = subscribers; indices = entities; values = levels (k, 4) float32
    aura: np.ndarray  # (k,) uint8 aura-overlap bits per medium, aligned with relevant.indices
    changes: MembershipChanges  # global group ids to join / leave per subscriber
    publish_group: np.ndarray  # (n,) global group id each entity sends to
    rooms: np.ndarray  # (n,) room of each entity, -1 outdoors


class InterestManager:
    """Stateful (hysteresis) interest management for a fixed list of subscriber entities."""

    def __init__(self, config: InterestConfig, building: Building | None,
                 subscribers: np.ndarray) -> None:
        self.config = config
        self.building = building
        self.subscribers = np.asarray(subscribers, np.int64)
        self.n_rooms = building.n_rooms if building is not None else 0
        self.visibility = Visibility.of(building, config.audio_hops)
        self.portals = RoomPortals.of(building) if building is not None else None
        self._split_offset = config.grid_pool.size + config.room_pool.size
        self.splits = (CellSplits(config.grid, config.splits) if config.splits is not None
                       else None)
        self.membership = HysteresisMembership(
            len(self.subscribers), self._split_offset
            + (config.splits.pool.size if config.splits is not None else 0))
        self._signature: np.ndarray | None = None  # per subscriber: what its groups depend on
        self._radii: tuple[AwarenessProfile, tuple[np.ndarray, ...]] | None = None
        self._publish: tuple[tuple[np.ndarray, np.ndarray], np.ndarray] | None = None
        self._order: np.ndarray | None = None  # last tick's cell-table order (a sort hint)
        self._located: tuple[np.ndarray, np.ndarray] | None = None  # positions, their rooms
        self._nothing: tuple[AwarenessProfile, tuple[Csr, np.ndarray]] | None = None
        self._span_cache = SpanCache(config.span_skin, config.span_turn)

    def endpoint(self, group: int) -> tuple[str, int]:
        """(address, port) of a global group id."""
        size = self.config.grid_pool.size
        if group < size:
            return self.config.grid_pool.endpoint(group)
        if group < self._split_offset or self.config.splits is None:
            return self.config.room_pool.endpoint(group - size)
        return self.config.splits.pool.endpoint(group - self._split_offset)

    def locate(self, positions: np.ndarray) -> np.ndarray:
        if self.building is None:
            return np.full(len(positions), -1, np.int64)
        return self.building.locate(positions)

    def update(self, positions: np.ndarray, orientations: np.ndarray,
               profile: AwarenessProfile) -> TickResult:
        positions = np.asarray(positions, np.float64)
        if positions.shape != (profile.n, 3) or len(orientations) != profile.n:
            raise ShapeMismatchError(f"positions {positions.shape}, orientations "
                                     f"{np.shape(orientations)}, profile of {profile.n} entities")
        radii = self._subscriber_radii(profile)
        rooms = self._rooms(positions)
        publish = self._publish_groups(positions, rooms)
        relevant, aura = self._match(positions, orientations, profile, rooms, radii)
        changes = self._groups(positions[self.subscribers], rooms[self.subscribers])
        return TickResult(relevant, aura, changes, publish, rooms)

    def _rooms(self, positions: np.ndarray) -> np.ndarray:
        """The room of every entity, located again only where its position changed since the
        last update: the room is a function of the position, and in a world where little
        moves most rows are where they were (whichever entity a row now holds)."""
        last = self._located
        if last is None or len(last[0]) != len(positions):
            rooms = self.locate(positions)
        else:
            rooms = last[1].copy()
            moved = np.flatnonzero((positions != last[0]).any(axis=1))
            if moved.shape[0]:
                rooms[moved] = self.locate(positions[moved])
        self._located = (positions.copy(), rooms.copy())
        return rooms

    def _subscriber_radii(self, profile: AwarenessProfile) -> tuple[np.ndarray, ...]:
        """Gate radii and view cones of the subscribers; kept while the profile is the same
        object (profiles are values), and checked against the grid's reach once."""
        if self._radii is not None and self._radii[0] is profile:
            return self._radii[1]
        reach = self.config.radius_cells * self.config.grid.cell_size
        if len(self.subscribers) and profile.focus[self.subscribers].max() > reach:
            raise GridConfigError(f"a subscriber's focus exceeds the grid's reach of {reach} m; "
                                  "use larger cells or a larger radius")
        sphere, visual = gate_radii(profile, self.subscribers)
        cone_cos = profile.cone_cos[self.subscribers]
        radii = (sphere, visual, cone_cos, cone_cos.astype(np.float64))
        self._radii = (profile, radii)
        return radii

    def _publish_groups(self, positions: np.ndarray, rooms: np.ndarray) -> np.ndarray:
        """Group of every entity's cell, sub-cell or room; recomputed only where that may have
        changed (everywhere outdoors while some cell is split)."""
        grid = self.config.grid
        units = grid.to_cell_units(positions)
        cells = np.floor(units).astype(np.int64)
        outdoor = rooms < 0
        if self.splits is not None:
            self.splits.update(cells if outdoor.all() else cells[outdoor])
        where = (cells, rooms)
        if self._publish is not None and len(self._publish[1]) == len(rooms):
            (last_cells, last_rooms), publish = self._publish
            if self.splits is not None and len(self.splits.touched):
                moved = np.arange(len(rooms))
            else:
                changed = rooms != last_rooms
                for axis in range(cells.shape[1]):
                    changed |= cells[:, axis] != last_cells[:, axis]
                moved = np.flatnonzero(changed)
            publish = publish.copy()
        else:
            moved, publish = np.arange(len(rooms)), np.zeros(len(rooms), np.int64)
        publish[moved] = self._group_of(units[moved], cells[moved], rooms[moved])
        self._publish = (where, publish)
        return publish

    def _group_of(self, units: np.ndarray, cells: np.ndarray, rooms: np.ndarray) -> np.ndarray:
        """The group of a cell (or its current sub-cell) outdoors, of the room indoors."""
        if self.splits is not None:
            outside = self.splits.leaf_groups(units, self.config.grid_pool, self._split_offset)
        else:
            outside = self.config.grid_pool.group_of_cells(cells)
        return np.where(rooms >= 0, self.config.grid_pool.size
                        + rooms % self.config.room_pool.size, outside)

    def groups_at(self, positions: np.ndarray) -> np.ndarray:
        """The group entities at ``positions`` publish to now, from the cells split at the
        last :meth:`update`, touching no state: for a few entities published ahead of the
        tick's full pass (a client's avatar answering its intent)."""
        positions = np.asarray(positions, np.float64).reshape(-1, 3)
        units = self.config.grid.to_cell_units(positions)
        return self._group_of(units, np.floor(units).astype(np.int64), self.locate(positions))

    def _ranges(self, positions: np.ndarray, rooms: np.ndarray, table: CellTable,
                sphere: np.ndarray, visual: np.ndarray, forward: np.ndarray,
                cone_cos: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Wedges | None]:
        """Candidate ranges grouped by ascending subscriber row: discs and view sectors
        outdoors, rooms seen or heard indoors (and the indoor subscribers' wedges of sight)."""
        sub_room = rooms[self.subscribers]
        out_rows = np.flatnonzero(sub_room < 0)
        spans = self._span_cache.spans(table.grid, positions[self.subscribers, :2], sphere,
                                       visual, forward, cone_cos)
        owner, first, count = table.resolve(Spans(spans.first_cell[out_rows],
                                                  spans.end_cell[out_rows], spans.valid[out_rows]))
        owner = out_rows[owner]
        in_rows = np.flatnonzero(sub_room >= 0)
        if len(in_rows) == 0 or self.portals is None:
            return owner, first, count, None
        # rooms an indoor subscriber may see (its own wedges of sight) or hear, and its own
        wedges = trace_wedges(self.portals, self.visibility.pvs, in_rows,
                              positions[self.subscribers[in_rows], :2], sub_room[in_rows])
        seen_rows, seen_rooms = wedges.rooms()
        hear = self.visibility.hear
        heard_at, heard_owner = np.nonzero(hear[sub_room[in_rows]])
        keys = np.unique(np.concatenate([
            seen_rows * self.n_rooms + seen_rooms,
            in_rows[heard_at] * self.n_rooms + heard_owner,
            in_rows * self.n_rooms + sub_room[in_rows]]))
        in_first, in_count = table.room_ranges(keys % self.n_rooms)
        owner = np.concatenate([owner, keys // self.n_rooms])
        order = np.argsort(owner, kind="stable")
        return (owner[order], np.concatenate([first, in_first])[order],
                np.concatenate([count, in_count])[order], wedges)

    def _match(self, positions: np.ndarray, orientations: np.ndarray, profile: AwarenessProfile,
               rooms: np.ndarray, radii: tuple[np.ndarray, ...]) -> tuple[Csr, np.ndarray]:
        subs = self.subscribers
        if not len(subs):  # nobody perceives: no cell table of the whole world to build
            return self._nothing_relevant(profile)
        cell = self.config.match_cell or max(float(profile.focus.max()), 1e-3) / 16
        grid = fit_grid(positions[:, :2], rooms < 0, cell, cell * self.config.match_row_aspect,
                        self._span_cache.grid)
        table = build_cell_table(positions[:, :2], rooms, self.n_rooms, grid, self._order)
        self._order = table.order
        sphere, visual, cone_cos, _ = radii
        forward = forward_vectors(np.asarray(orientations)[subs])
        owner, first, count, wedges = self._ranges(positions, rooms, table, sphere, visual,
                                                   forward, cone_cos)
        self_at = table.position_of(subs)
        columns = sorted_columns(positions, table.order)
        observer_pos = positions[subs]
        # candidates in chunks small enough for their working arrays to stay in cache
        ends = np.cumsum(count)
        cuts = np.searchsorted(ends, np.arange(self.config.match_chunk, int(ends[-1]) if len(
            ends) else 0, self.config.match_chunk), side="right")
        parts = [self._match_chunk(positions, rooms, profile, table, columns, observer_pos,
                                   forward, radii, self_at, wedges, owner[a:b], first[a:b],
                                   count[a:b])
                 for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(count)], strict=True)]
        row, ent, level, aura = (np.concatenate(c) for c in zip(*parts, strict=True))
        return csr_from_sorted_rows(row, ent, len(subs), level), aura

    def _nothing_relevant(self, profile: AwarenessProfile) -> tuple[Csr, np.ndarray]:
        """The empty match of a manager without subscribers, built once per profile: a
        server nobody has joined runs it every tick, and its arrays (of length 0) cannot
        be changed in place."""
        if self._nothing is None or self._nothing[0] is not profile:
            none = np.zeros(0, np.int64)
            level, aura = awareness_levels(np.zeros(0, np.float32), np.zeros(0), profile,
                                           none, none)
            self._nothing = (profile, (csr_from_sorted_rows(none, none, 0, level), aura))
        return self._nothing[1]

    def _match_chunk(self, positions: np.ndarray, rooms: np.ndarray, profile: AwarenessProfile,
                     table: CellTable, columns: list[np.ndarray], observer_pos: np.ndarray,
                     forward: np.ndarray, radii: tuple[np.ndarray, ...],
                     self_at: np.ndarray, wedges: Wedges | None, owner: np.ndarray,
                     first: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, ...]:
        """(row, entity, levels, aura bits) of the perceived pairs among some ranges."""
        subs = self.subscribers
        sphere, visual, _, cone64 = radii
        flat = expand(first, count)
        row = np.repeat(owner, count)
        near = near_pairs(columns, flat, row, observer_pos, forward, cone64, sphere, visual,
                          self_at)
        row, ent = row[near.hit], table.order[flat[near.hit]]
        observer = subs[row]
        level, aura = awareness_levels(np.sqrt(near.d2).astype(np.float32), near.along,
                                       profile, observer, ent)
        if wedges is not None:
            indoor = np.flatnonzero(rooms[observer] >= 0)
            level_in, aura_in = level[indoor], aura[indoor]
            apply_gates(level_in, aura_in, self._indoor_gate(
                positions, rooms, row[indoor], ent[indoor], level_in, wedges))
            level[indoor], aura[indoor] = level_in, aura_in
        perceived = (level > 0).view(np.uint32).ravel() | aura
        if perceived.all():
            return row, ent, level, aura
        keep = np.flatnonzero(perceived)
        return row[keep], ent[keep], np.take(level, keep, axis=0), aura[keep]

    def _indoor_gate(self, positions: np.ndarray, rooms: np.ndarray, row: np.ndarray,
                     ent: np.ndarray, level: np.ndarray, wedges: Wedges) -> np.ndarray:
        """Gate bits of indoor pairs: seen in the same room or through a wedge; heard by hops."""
        room_of, room_at = rooms[self.subscribers[row]], rooms[ent]
        see = room_of == room_at
        test = np.flatnonzero(~see & (level[:, Medium.VISUAL] > 0))
        see[test] = wedges.sees(row[test], positions[ent[test], :2], room_at[test])
        return see * _SEE | self.visibility.hear[room_of, room_at] * _HEAR

    def _groups(self, sub_pos: np.ndarray, sub_room: np.ndarray) -> MembershipChanges:
        """Grid groups outdoors, receive-set room groups indoors; both with hysteresis.

        Room hysteresis samples the corners of a square of half-width ``room_margin`` around
        the subscriber: the rooms (or the outdoors) found there are kept, not yet left.
        Wanted and kept groups depend only on a few integers per subscriber (its cell range at
        the join and the leave radius, its room and the sampled rooms), so only subscribers
        whose integers changed since the last tick are recomputed.
        """
        if not len(sub_pos):  # no subscriber: no group to join or leave, ever
            return self.membership.unchanged()
        cfg = self.config
        units = cfg.grid.to_cell_units(sub_pos)
        r, big = cfg.radius_cells, cfg.radius_cells + cfg.margin_cells
        parts = [np.floor(units - r), np.floor(units + r), np.floor(units - big),
                 np.floor(units + big), sub_room[:, None]]
        if self.building is not None:
            m = cfg.room_margin
            corners = np.array([[m, m, 0], [m, -m, 0], [-m, m, 0], [-m, -m, 0]])
            sample = self.locate((sub_pos[:, None, :] + corners[None]).reshape(-1, 3))
            parts.append(sample.reshape(len(sub_pos), len(corners)))
        signature = np.concatenate(parts, axis=1).astype(np.int64)
        if self._signature is None:
            rows = np.arange(len(sub_pos))
        else:
            changed = (signature != self._signature).any(axis=1)
            if self.splits is not None and len(self.splits.touched):
                # near a split (or just merged) cell the groups follow the exact position
                cells, valid = cfg.grid.region(units, big)
                touched = np.isin(cfg.grid.keys(cells), self.splits.touched) & valid
                changed |= touched.any(axis=1)
            rows = np.flatnonzero(changed)
        self._signature = signature
        if len(rows) == 0:
            return self.membership.unchanged()
        room = sub_room[rows]
        sample_room = signature[rows, -(1 + 4 * (self.building is not None)):]
        outdoor = room < 0
        near_outdoors = (sample_room < 0).any(axis=1)
        want = [self._grid_keys(units[rows[outdoor]], rows[outdoor], r),
                self._room_keys(rows[~outdoor], room[~outdoor])]
        flat_rooms = sample_room.ravel()
        flat_rows = np.repeat(rows, sample_room.shape[1])
        inside = flat_rooms >= 0
        keep = [self._grid_keys(units[rows[near_outdoors]], rows[near_outdoors], big),
                self._room_keys(flat_rows[inside], flat_rooms[inside])]
        return self.membership.update(np.unique(np.concatenate(want)),
                                      np.unique(np.concatenate(keep)), rows)

    def _grid_keys(self, units: np.ndarray, rows: np.ndarray, radius: float) -> np.ndarray:
        if self.splits is None or len(self.splits.keys) == 0:  # no cell split: plain grid
            return region_group_keys(self.config.grid, self.config.grid_pool, self.membership,
                                     units, rows, radius)
        owner, groups = self.splits.region_groups(units, radius, self.config.grid_pool,
                                                  self._split_offset)
        return self.membership.encode(rows[owner], groups)

    def _room_keys(self, rows: np.ndarray, rooms: np.ndarray) -> np.ndarray:
        receive = self.visibility.receive
        pos, owner = expand_ranges(receive.offsets[rooms], np.diff(receive.offsets)[rooms])
        groups = self.config.grid_pool.size + receive.indices[pos] % self.config.room_pool.size
        return self.membership.encode(rows[owner], groups)

