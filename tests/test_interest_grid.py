"""Grid cells, group mapping and join/leave hysteresis."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.interest_mgmt.errors import GridConfigError, GroupPoolError
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.grid_groups import GridGroups
from dve.interest_mgmt.groups import GroupPool


def test_cells_floor_positions_and_keys_are_unique() -> None:
    grid = GridSpec(10.0)
    cells = grid.cells_of(np.array([[0.0, 0.0, 5.0], [9.99, -0.01, 0.0], [-10.0, 25.0, 0.0]]))
    assert cells.tolist() == [[0, 0], [0, -1], [-1, 2]]
    assert len(np.unique(grid.keys(cells))) == 3


def test_radius_two_is_the_five_by_five_neighbourhood() -> None:
    grid = GridSpec(10.0)
    cells, valid = grid.region(grid.to_cell_units(np.array([[15.0, 25.0, 0.0]])), 2)
    got = {tuple(c) for c in cells[0][valid[0]]}
    assert got == {(i, j) for i in range(-1, 4) for j in range(0, 5)}


@settings(max_examples=60, deadline=None)
@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(0.0, 4.0))
def test_region_covers_every_point_within_radius(x: float, y: float, radius: float) -> None:
    grid = GridSpec(7.0)
    units = grid.to_cell_units(np.array([[x, y, 0.0]]))
    cells, valid = grid.region(units, radius)
    rng = np.random.default_rng(0)
    pts = units[0] + rng.uniform(-radius, radius, (200, 2))
    inside = {tuple(c) for c in cells[0][valid[0]]}
    assert {tuple(c) for c in np.floor(pts).astype(int)} <= inside


def test_group_pool_must_stay_in_local_scope() -> None:
    with pytest.raises(GroupPoolError):
        GroupPool("239.1.0.0/24")
    with pytest.raises(GroupPoolError):
        GroupPool("224.0.0.0/24")
    assert GroupPool("239.255.1.0/24").endpoint(5) == ("239.255.1.5", 3000)
    assert GroupPool("239.255.1.0/30", n_ports=2).endpoint(5) == ("239.255.1.1", 3001)


def test_tiled_mapping_is_stable_and_neighbours_differ() -> None:
    pool = GroupPool("239.255.1.0/24")
    block = np.stack(np.meshgrid(np.arange(16), np.arange(16), indexing="ij"), -1).reshape(-1, 2)
    groups = pool.group_of_cells(block)
    assert len(np.unique(groups)) == 256  # a 16×16 window uses every group once
    assert np.array_equal(pool.group_of_cells(block + 16), groups)  # several cells per group
    assert pool.group_of_cells(np.array([[3, 4]]))[0] == 3 + 16 * 4  # documented formula


def test_hashed_mapping_stays_in_pool_and_is_deterministic() -> None:
    pool = GroupPool("239.255.1.0/28", mapping="hashed")
    cells = np.random.default_rng(1).integers(-1000, 1000, (500, 3))
    g = pool.group_of_cells(cells)
    assert g.min() >= 0 and g.max() < 16
    assert np.array_equal(g, GroupPool("239.255.1.0/28", mapping="hashed").group_of_cells(cells))
    assert len(np.unique(g)) == 16


def test_join_leave_with_hysteresis_on_a_border() -> None:
    pool = GroupPool("239.255.1.0/24")
    groups = GridGroups(GridSpec(10.0), pool, n_subscribers=1, radius_cells=2, margin_cells=0.5)
    first = groups.update(np.array([[55.0, 5.0, 0.0]]))
    assert len(first.joins.row(0)) == 25 and len(first.leaves.row(0)) == 0
    # step over the border at x = 60 and back again, repeatedly: nothing is left
    for x in (60.5, 59.5, 60.5, 59.5):
        changes = groups.update(np.array([[x, 5.0, 0.0]]))
        assert len(changes.leaves.row(0)) == 0
    assert len(groups.membership.groups_of(0)) == 30  # 25 wanted + 5 kept within the margin
    far = groups.update(np.array([[66.0, 5.0, 0.0]]))  # past r + margin of the old column
    left_cells = {(3, j) for j in range(-2, 3)}
    expected = set(pool.group_of_cells(np.array(sorted(left_cells))).tolist())
    assert set(far.leaves.row(0).tolist()) == expected


def test_inactive_subscribers_leave_everything() -> None:
    groups = GridGroups(GridSpec(10.0), GroupPool(), n_subscribers=2)
    groups.update(np.zeros((2, 3)))
    changes = groups.update(np.zeros((2, 3)), active=np.array([True, False]))
    assert len(changes.leaves.row(1)) == 25 and len(changes.leaves.row(0)) == 0


def test_bad_grid_config_is_rejected() -> None:
    with pytest.raises(GridConfigError):
        GridSpec(0.0)
    with pytest.raises(GridConfigError):
        GridSpec(1.0, dims=4)
