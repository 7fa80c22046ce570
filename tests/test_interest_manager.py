"""InterestManager against the brute-force oracle: recall 1.0 on random scenes."""

from __future__ import annotations

import numpy as np
import pytest

from dve.interest_mgmt.awareness import AwarenessProfile
from dve.interest_mgmt.building import Building, building_from_world
from dve.interest_mgmt.errors import GridConfigError
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.manager import InterestConfig, InterestManager
from dve.sim.physics.worldfile import load_default_world

from interest_oracle import AwarenessOracle
from office_grid import grid_building


def _scene(rng: np.random.Generator, n: int, lo: np.ndarray, hi: np.ndarray):
    pos = rng.uniform(lo, hi, (n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    profile = AwarenessProfile(
        aura=rng.uniform(0.2, 3.0, (n, 4)).astype(np.float32),
        focus=rng.uniform(1.0, 30.0, (n, 4)).astype(np.float32),
        nimbus=rng.uniform(1.0, 40.0, (n, 4)).astype(np.float32),
        cone_cos=rng.uniform(-1.0, 0.9, n).astype(np.float32),
    )
    return pos, q, profile


def _pairs(csr, n: int) -> np.ndarray:
    return np.sort(csr.row_ids() * n + csr.indices)


def _check(building: Building | None, pos, q, profile, subs, cfg) -> tuple[float, float]:
    manager = InterestManager(cfg, building, subs)
    result = manager.update(pos, q, profile)
    truth, truth_aura = AwarenessOracle(building).compute(pos, q, profile, subs)
    got, want = _pairs(result.relevant, len(pos)), _pairs(truth, len(pos))
    recall = np.isin(want, got).mean() if len(want) else 1.0
    # where both agree on a pair, the levels agree on every medium that geometry lets through
    key_got = result.relevant.row_ids() * len(pos) + result.relevant.indices
    key_want = truth.row_ids() * len(pos) + truth.indices
    at = np.searchsorted(np.sort(key_got), key_want)
    order = np.argsort(key_got)
    matched = result.relevant.values[order][at]
    assert np.all(matched >= truth.values - 1e-6)
    matched_aura = result.aura[order][at]
    assert np.array_equal(matched_aura & truth_aura, truth_aura)
    return recall, np.isin(got, want).mean() if len(got) else 1.0


@pytest.mark.parametrize("seed", range(4))
def test_open_field_matches_oracle_exactly(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pos, q, profile = _scene(rng, 600, np.array([-100, -100, 0]), np.array([100, 100, 5]))
    subs = rng.choice(600, 150, replace=False)
    recall, precision = _check(None, pos, q, profile, subs, InterestConfig(grid=GridSpec(15.0)))
    assert recall == 1.0 and precision == 1.0  # outdoors nothing is approximated


@pytest.mark.parametrize("seed", range(3))
def test_building_recall_is_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    building = grid_building(5, 5, seed=seed)
    pos, q, profile = _scene(rng, 500, np.array([-5, -5, 0.5]), np.array([56, 56, 2.5]))
    subs = rng.choice(500, 120, replace=False)
    recall, precision = _check(building, pos, q, profile, subs,
                               InterestConfig(grid=GridSpec(15.0)))
    assert recall == 1.0 and 0.3 < precision <= 1.0


def test_default_world_yard_and_rooms() -> None:
    building = building_from_world(load_default_world())
    rng = np.random.default_rng(7)
    pos, q, profile = _scene(rng, 300, np.array([-20, -20, 0.5]), np.array([40, 10, 2.5]))
    recall, _ = _check(building, pos, q, profile, np.arange(0, 300, 3),
                       InterestConfig(grid=GridSpec(15.0)))
    assert recall == 1.0


def test_groups_indoors_follow_rooms_and_outdoors_the_grid() -> None:
    building = grid_building(3, 3, seed=1)
    cfg = InterestConfig(grid=GridSpec(15.0))
    manager = InterestManager(cfg, building, np.array([0, 1]))
    pos = np.array([[5.0, 5.0, 1.0], [-50.0, -50.0, 1.0]])
    profile = AwarenessProfile.uniform(2, (1,) * 4, (10,) * 4, (10,) * 4)
    result = manager.update(pos, np.tile([0.0, 0, 0, 1], (2, 1)), profile)
    grid_size = cfg.grid_pool.size
    indoor = result.changes.joins.row(0)
    assert (indoor >= grid_size).all() and grid_size + 0 in indoor  # its own room's group
    outdoor = result.changes.joins.row(1)
    assert len(outdoor) == 25 and (outdoor < grid_size).all()
    assert result.publish_group[0] == grid_size and result.publish_group[1] < grid_size
    assert manager.endpoint(int(result.publish_group[0])) == ("239.255.2.0", 3000)
    # walking outdoors: the room groups are left, grid groups joined
    pos[0] = [-20.0, 5.0, 1.0]
    changes = manager.update(pos, np.tile([0.0, 0, 0, 1], (2, 1)), profile).changes
    assert set(changes.leaves.row(0).tolist()) == set(indoor.tolist())
    assert len(changes.joins.row(0)) == 25


def test_focus_beyond_grid_reach_is_rejected() -> None:
    manager = InterestManager(InterestConfig(grid=GridSpec(5.0)), None, np.array([0]))
    profile = AwarenessProfile.uniform(2, (1,) * 4, (50,) * 4, (10,) * 4)
    with pytest.raises(GridConfigError):
        manager.update(np.zeros((2, 3)), np.tile([0.0, 0, 0, 1], (2, 1)), profile)
