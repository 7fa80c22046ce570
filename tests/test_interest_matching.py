"""Matching internals: candidate ranges never lose a perceivable entity, view-cone shadows,
per-eye wedges of sight never miss a clear line, incremental membership equals a full update."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.interest_mgmt.awareness import AwarenessProfile, Medium, ground_cone
from dve.interest_mgmt.budget import RateLod, UpdateScheduler
from dve.interest_mgmt.building import build_building
from dve.interest_mgmt.cell_table import build_cell_table, expand, fit_grid
from dve.interest_mgmt.csr import csr_from_sorted_rows
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.keysets import HysteresisMembership
from dve.interest_mgmt.manager import InterestConfig, InterestManager
from dve.interest_mgmt.pvs import compute_pvs
from dve.interest_mgmt.sightlines import RoomPortals, trace_wedges

from interest_oracle import AwarenessOracle, segments_clear
from office_grid import grid_building


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.5, 8.0), st.floats(1.0, 6.0), st.floats(0.0, 30.0),
       st.floats(0.0, 50.0), st.floats(0.0, np.pi), st.floats(0.0, 3.0), st.floats(0.0, 0.3))
def test_spans_cover_disc_and_sector_within_the_skin(
        seed: int, cell: float, aspect: float, sphere: float, visual: float, half_angle: float,
        skin: float, turn: float) -> None:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-60, 60, (3000, 2))
    outdoor = np.full(len(xy), -1)
    grid = fit_grid(xy, outdoor < 0, cell, cell * aspect)
    table = build_cell_table(xy, outdoor, 0, grid)
    m = 20
    anchor = rng.uniform(-70, 70, (m, 2))
    heading = rng.uniform(-np.pi, np.pi, m)
    spans = grid.spans(anchor, np.full(m, sphere), np.full(m, visual), heading,
                       np.full(m, half_angle + turn), skin)
    owner, first, count = table.resolve(spans)
    got = {(int(o), int(e)) for o, e in zip(np.repeat(owner, count),
                                              table.order[expand(first, count)], strict=True)}
    # the observer has since moved by up to the skin and turned by up to the angular skin
    step = rng.normal(size=(m, 2))
    centre = anchor + step / np.linalg.norm(step, axis=1)[:, None] * rng.uniform(0, skin, (m, 1))
    now = heading + rng.uniform(-turn, turn, m)
    rel = xy[None] - centre[:, None]
    dist = np.hypot(rel[..., 0], rel[..., 1])
    off = np.abs((np.arctan2(rel[..., 1], rel[..., 0]) - now[:, None] + np.pi)
                 % (2 * np.pi) - np.pi)
    want = (dist <= sphere) | ((dist <= visual) & (off <= half_angle))
    assert {(int(o), int(e)) for o, e in np.argwhere(want)} <= got
    assert len(got) < m * len(xy)  # and the spans are not simply everything


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**31), st.floats(-1.0, 1.0))
def test_ground_cone_holds_every_direction_of_the_cone(seed: int, cone_cos: float) -> None:
    rng = np.random.default_rng(seed)
    forward = rng.normal(size=(1, 3))
    forward /= np.linalg.norm(forward)
    heading, half = ground_cone(forward, np.array([cone_cos], np.float32))
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    inside = d @ forward[0] >= np.float32(cone_cos)
    off = np.abs((np.arctan2(d[:, 1], d[:, 0]) - heading[0] + np.pi) % (2 * np.pi) - np.pi)
    assert (off[inside] <= half[0] + 1e-9).all()
    if cone_cos > 0.9 and abs(forward[0, 2]) < 0.2:
        assert half[0] < np.pi / 2  # a narrow level cone casts a narrow shadow


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_wedges_never_miss_a_clear_line_of_sight(seed: int) -> None:
    building = grid_building(6, 6, seed=seed)
    rng = np.random.default_rng(seed)
    n_eyes = 150
    room = rng.integers(0, building.n_rooms, n_eyes)
    u = rng.uniform(0.02, 0.98, (n_eyes, 3))
    eye = building.room_lo[room] + u * (building.room_hi[room] - building.room_lo[room])
    eye[:, 2] = 1.5
    pvs = compute_pvs(building)
    wedges = trace_wedges(RoomPortals.of(building), pvs, np.arange(n_eyes), eye[:, :2], room)
    k = 200  # targets per eye
    target_room = rng.integers(0, building.n_rooms, (n_eyes, k)).ravel()
    v = rng.uniform(0.0, 1.0, (len(target_room), 3))
    target = building.room_lo[target_room] + v * (
        building.room_hi[target_room] - building.room_lo[target_room])
    target[:, 2] = 1.5
    rows = np.repeat(np.arange(n_eyes), k)
    other = target_room != room[rows]
    rows, target, target_room = rows[other], target[other], target_room[other]
    air_lo = np.concatenate([building.room_lo, building.portal_lo])
    air_hi = np.concatenate([building.room_hi, building.portal_hi])
    clear = np.concatenate([segments_clear(eye[rows[i:i + 2000]], target[i:i + 2000], air_lo,
                                           air_hi) for i in range(0, len(rows), 2000)])
    sees = wedges.sees(rows, target[:, :2], target_room)
    assert clear.sum() > 100
    assert sees[clear].all()
    # far tighter than the room-to-room PVS
    in_pvs = pvs[room[rows], target_room]
    assert sees.sum() < 0.7 * in_pvs.sum()


def test_incremental_membership_equals_full_update() -> None:
    rng = np.random.default_rng(3)
    n_sub, n_groups = 30, 50
    full, part = HysteresisMembership(n_sub, n_groups), HysteresisMembership(n_sub, n_groups)
    want_sets = [set() for _ in range(n_sub)]
    for _ in range(40):
        changed = np.sort(rng.choice(n_sub, rng.integers(0, 8), replace=False))
        for s in changed:
            want_sets[s] = set(rng.choice(n_groups, rng.integers(0, 6), replace=False).tolist())

        def keys(rows: np.ndarray, extra: int = 0) -> np.ndarray:
            out = [s * n_groups + g for s in rows for g in want_sets[s]]
            out += [s * n_groups + (s + extra) % n_groups for s in rows if extra]
            return np.unique(np.array(out, np.int64))

        a = full.update(keys(np.arange(n_sub)), keys(np.arange(n_sub), 7))
        b = part.update(keys(changed), keys(changed, 7), changed)
        assert np.array_equal(full.keys, part.keys)
        assert np.array_equal(a.joins.indices, b.joins.indices)
        assert np.array_equal(a.leaves.indices, b.leaves.indices)


def test_manager_groups_stay_those_of_a_fresh_recomputation_when_still() -> None:
    rng = np.random.default_rng(4)
    n = 200
    pos = rng.uniform(0, 200, (n, 3))
    q = np.tile([0.0, 0, 0, 1], (n, 1))
    profile = AwarenessProfile.uniform(n, (1,) * 4, (20,) * 4, (20,) * 4)
    manager = InterestManager(InterestConfig(grid=GridSpec(10.0)), None, np.arange(0, n, 2))
    first = manager.update(pos, q, profile).changes
    assert len(first.joins.indices) == 100 * 25
    again = manager.update(pos, q, profile).changes
    assert len(again.joins.indices) == len(again.leaves.indices) == 0


def test_full_rate_needs_sight_or_touch() -> None:
    sched = UpdateScheduler(3, RateLod(0.5, 4), np.full(3, 8))
    levels = np.zeros((2, 4), np.float32)
    levels[0, Medium.VISUAL] = 0.9  # seen up close
    levels[1, Medium.AUDIO] = 0.9  # loud, but out of sight
    rel = csr_from_sorted_rows(np.zeros(2, np.int64), np.array([1, 2]), 1, levels)
    sent = np.array([sched.schedule(t, rel) for t in range(8)])
    assert sent[:, 0].all() and sent[:, 1].sum() == 2


def test_building_pairs_seen_through_wedges_match_the_oracle() -> None:
    building = grid_building(5, 5, seed=9)
    rng = np.random.default_rng(9)
    n = 600
    room = rng.integers(0, building.n_rooms, n)
    pos = building.room_lo[room] + rng.uniform(0.05, 0.95, (n, 3)) * (
        building.room_hi[room] - building.room_lo[room])
    yaw = rng.uniform(0, 2 * np.pi, n)
    q = np.column_stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)])
    profile = AwarenessProfile.uniform(n, (1, 3, 5, 1.5), (40, 20, 25, 1.5), (40, 15, 25, 1),
                                       60.0)
    subs = np.arange(0, n, 3)
    got = InterestManager(InterestConfig(grid=GridSpec(20.0)), building, subs).update(
        pos, q, profile).relevant
    want, _ = AwarenessOracle(building).compute(pos, q, profile, subs)
    got_keys = got.row_ids() * n + got.indices
    want_keys = want.row_ids() * n + want.indices
    assert np.isin(want_keys, got_keys).all()
    assert np.isin(got_keys, want_keys).mean() > 0.97  # eye wedges: almost no false pairs


def test_planar_scene_levels_equal_the_oracle_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    n = 800
    pos = rng.uniform(0, 150, (n, 3))
    pos[:, 2] = 1.7  # everyone on the ground plane: the matcher skips z
    yaw = rng.uniform(0, 2 * np.pi, n)
    q = np.column_stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)])
    profile = AwarenessProfile.uniform(n, (1, 3, 5, 1.5), (40, 20, 25, 1.5), (40, 15, 25, 1),
                                       60.0)
    subs = np.arange(0, n, 4)
    manager = InterestManager(InterestConfig(grid=GridSpec(20.0)), None, subs)
    got = manager.update(pos, q, profile)
    want, want_aura = AwarenessOracle(None).compute(pos, q, profile, subs)
    assert np.array_equal(got.relevant.offsets, want.offsets)
    order = np.lexsort((got.relevant.indices, got.relevant.row_ids()))
    assert np.array_equal(got.relevant.indices[order], want.indices)
    assert np.array_equal(got.relevant.values[order], want.values)
    assert np.array_equal(got.aura[order], want_aura)
    tiny_chunks = InterestManager(InterestConfig(grid=GridSpec(20.0), match_chunk=64), None,
                                  subs).update(pos, q, profile)
    assert np.array_equal(tiny_chunks.relevant.indices, got.relevant.indices)
    assert np.array_equal(tiny_chunks.relevant.values, got.relevant.values)
    # entities that cross a cell border publish to their new cell's group
    pos[:, :2] += rng.uniform(-3, 3, (n, 2))
    moved = manager.update(pos, q, profile).publish_group
    assert np.array_equal(moved, manager.config.grid_pool.group_of_cells(
        manager.config.grid.cells_of(pos)))


def test_reused_spans_keep_recall_while_walking_and_turning() -> None:
    rng = np.random.default_rng(8)
    n = 600
    pos = rng.uniform(0, 150, (n, 3))
    pos[:, 2] = 1.7
    yaw = rng.uniform(0, 2 * np.pi, n)
    profile = AwarenessProfile.uniform(n, (1, 3, 5, 1.5), (40, 20, 25, 1.5), (40, 15, 25, 1),
                                       45.0)
    subs = np.arange(0, n, 3)
    manager = InterestManager(InterestConfig(grid=GridSpec(20.0)), None, subs)
    oracle = AwarenessOracle(None)
    for _ in range(12):
        pos[:, :2] += rng.normal(0, 0.4, (n, 2))  # some walk past the skin, most do not
        yaw += rng.normal(0, 0.05, n)
        q = np.column_stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)])
        got = manager.update(pos, q, profile).relevant
        want, _ = oracle.compute(pos, q, profile, subs)
        order = np.lexsort((got.indices, got.row_ids()))
        assert np.array_equal(got.offsets, want.offsets)
        assert np.array_equal(got.indices[order], want.indices)


def test_floor_hole_opens_the_room_above_and_its_pvs() -> None:
    # ground floor: lobby | office; upstairs: gallery above the lobby (floor hole), loft beside
    names = ["lobby", "office", "gallery", "loft"]
    lo = np.array([[0, 0, 0], [10.2, 0, 0], [0, 0, 3.2], [10.2, 0, 3.2]], float)
    hi = lo + np.array([10.0, 10.0, 3.0])
    portals = [
        ("door", "lobby", "office", np.array([10.1, 5.0, 1.1]), np.array([1.0, 0, 0]), 1.2, 2.2),
        ("hole", "lobby", "gallery", np.array([5.0, 5.0, 3.1]), np.array([0, 0, 1.0]), 4.0, 4.0),
        ("arch", "gallery", "loft", np.array([10.1, 5.0, 4.3]), np.array([1.0, 0, 0]), 1.2, 2.2),
    ]
    building = build_building(names, lo, hi, portals)
    rng = np.random.default_rng(11)
    n = 400
    room = rng.integers(0, 4, n)
    pos = lo[room] + rng.uniform(0.05, 0.95, (n, 3)) * (hi[room] - lo[room])
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    profile = AwarenessProfile.uniform(n, (1, 3, 5, 1.5), (30, 20, 25, 1.5), (30, 15, 25, 1))
    subs = np.flatnonzero(room == 0)[:60]  # eyes in the lobby, under the hole
    got = InterestManager(InterestConfig(grid=GridSpec(20.0)), building, subs).update(
        pos, q, profile).relevant
    want, _ = AwarenessOracle(building).compute(pos, q, profile, subs)
    got_keys, want_keys = got.row_ids() * n + got.indices, want.row_ids() * n + want.indices
    assert np.isin(want_keys, got_keys).all()
    order = np.argsort(got_keys)
    matched = got.values[order][np.searchsorted(got_keys[order], want_keys)]
    assert (matched >= want.values - 1e-6).all()  # vision through the hole is not cut
    seen_above = (room[want.indices] >= 2) & (want.values[:, Medium.VISUAL] > 0)
    assert seen_above.any()  # the oracle does see upstairs through the hole
