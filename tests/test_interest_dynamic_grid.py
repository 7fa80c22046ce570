"""Dynamic grid: crowded cells split with hysteresis; subscribers still get every nearby group."""

from __future__ import annotations

import numpy as np
import pytest

from dve.interest_mgmt.awareness import AwarenessProfile
from dve.interest_mgmt.dynamic_grid import CellSplits, SplitPolicy
from dve.interest_mgmt.errors import GridConfigError
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.groups import GroupPool
from dve.interest_mgmt.manager import InterestConfig, InterestManager


def _crowd(n: int, centre: float, spread: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(centre - spread, centre + spread, (n, 2))


def test_split_levels_follow_counts_with_hysteresis() -> None:
    grid = GridSpec(10.0)
    splits = CellSplits(grid, SplitPolicy(split_at=10, max_level=2))
    cells = np.zeros((50, 2), np.int64)  # 50 entities in cell (0, 0)
    splits.update(cells)
    assert splits.levels.tolist() == [1]  # one level per tick
    splits.update(cells)
    assert splits.levels.tolist() == [2]  # 50 > 10 · 4
    splits.update(cells[:30])  # 30 is not below 10 · 4 / 2 = 20: stays split at level 2
    assert splits.levels.tolist() == [2]
    splits.update(cells[:15])  # below 20: one level down
    assert splits.levels.tolist() == [1]
    splits.update(cells[:6])  # below 10 / 2 = 5? no: 6 stays at level 1
    assert splits.levels.tolist() == [1]
    splits.update(cells[:4])
    assert len(splits.keys) == 0 and len(splits.touched) == 1  # merged; touched this tick


def test_every_publisher_within_radius_is_in_a_joined_group() -> None:
    grid = GridSpec(10.0)
    pool = GroupPool()
    splits = CellSplits(grid, SplitPolicy(split_at=8, max_level=3))
    xy = np.concatenate([_crowd(600, 25.0, 4.0), _crowd(300, 25.0, 30.0, 1)])
    units = grid.to_cell_units(xy)
    for _ in range(3):
        splits.update(np.floor(units).astype(np.int64))
    assert splits.levels.max() == 3
    offset = pool.size + 256
    publish = splits.leaf_groups(units, pool, offset)
    subs = units[::7]
    owner, groups = splits.region_groups(subs, 2.0, pool, offset)
    joined = set(zip(owner.tolist(), groups.tolist(), strict=True))
    dist = np.linalg.norm(units[None] - subs[:, None], axis=-1)
    for s, e in np.argwhere(dist <= 2.0):
        assert (int(s), int(publish[e])) in joined
    # and a split cell is not joined whole: fewer groups than its sub-cells
    assert len(joined) < len(subs) * (25 + 64)


def test_manager_crowd_uses_sub_cell_groups() -> None:
    n = 400
    pos = np.column_stack([_crowd(n, 100.0, 6.0), np.full(n, 1.7)])
    q = np.tile([0.0, 0, 0, 1], (n, 1))
    profile = AwarenessProfile.uniform(n, (1,) * 4, (20,) * 4, (20,) * 4)
    cfg = InterestConfig(grid=GridSpec(10.0), splits=SplitPolicy(split_at=16, max_level=2))
    manager = InterestManager(cfg, None, np.arange(0, n, 10))
    for _ in range(3):
        result = manager.update(pos, q, profile)
    split_groups = result.publish_group >= cfg.grid_pool.size + cfg.room_pool.size
    assert split_groups.mean() > 0.9
    address, port = manager.endpoint(int(result.publish_group[split_groups][0]))
    assert address.startswith("239.255.3.") and port == 3000
    static = InterestManager(InterestConfig(grid=GridSpec(10.0), splits=None), None,
                             np.arange(0, n, 10))
    assert len(np.unique(static.update(pos, q, profile).publish_group)) < len(
        np.unique(result.publish_group))


def test_bad_policies_are_rejected() -> None:
    with pytest.raises(GridConfigError):
        SplitPolicy(split_at=0)
    with pytest.raises(GridConfigError):
        CellSplits(GridSpec(1.0, dims=3), SplitPolicy())


def test_sparse_and_dense_worlds_split_alike() -> None:
    grid = GridSpec(10.0)
    near = np.concatenate([np.zeros((45, 2), np.int64), np.ones((3, 2), np.int64)])
    far = near + np.array([50_000, -70_000])  # a bounding box far too big for a dense count
    dense, sparse = (CellSplits(grid, SplitPolicy(split_at=10)) for _ in range(2))
    for _ in range(2):
        dense.update(near)
        sparse.update(np.concatenate([near, far]))
    assert dense.levels.tolist() == [2]
    assert sorted(sparse.levels.tolist()) == [2, 2]
    assert grid.cells_of_keys(sparse.keys).tolist() == sorted(
        [[0, 0], [50_000, -70_000]], key=lambda c: grid.keys(np.array(c)))
