"""BSP point location against brute force; PVS never misses a line of sight."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.interest_mgmt.bsp import OUTSIDE, build_room_bsp, locate_brute_force
from dve.interest_mgmt.building import building_from_world
from dve.interest_mgmt.errors import GeometryError
from dve.interest_mgmt.pvs import compute_pvs, hop_reach, separable
from dve.sim.physics.worldfile import load_default_world

from interest_oracle import segments_clear
from office_grid import grid_building


@st.composite
def room_sets(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint boxes: a random grid of slots on integer coordinates, some slots left empty."""
    nx, ny, nz = draw(st.integers(1, 5)), draw(st.integers(1, 5)), draw(st.integers(1, 2))
    keep = draw(st.lists(st.booleans(), min_size=nx * ny * nz, max_size=nx * ny * nz))
    shrink = draw(st.lists(st.integers(0, 2), min_size=nx * ny * nz, max_size=nx * ny * nz))
    ijk = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"),
                   -1).reshape(-1, 3)
    lo = ijk * 4.0
    hi = lo + 4.0 - np.array(shrink)[:, None] * np.array([1.0, 0.5, 0.0])
    mask = np.array(keep)
    if not mask.any():
        mask[0] = True
    return lo[mask], hi[mask]


@settings(max_examples=60, deadline=None)
@given(room_sets(), st.integers(0, 2**31))
def test_bsp_locates_like_brute_force(rooms: tuple[np.ndarray, np.ndarray], seed: int) -> None:
    lo, hi = rooms
    tree = build_room_bsp(lo, hi)
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2, 24, (400, 3))
    pts[:100] = np.round(pts[:100] * 2) / 2  # exactly on faces, too
    assert np.array_equal(tree.locate(pts), locate_brute_force(pts, lo, hi))


def test_bsp_depth_is_logarithmic_in_rooms() -> None:
    building = grid_building(16, 16, seed=3)
    assert building.bsp.depth <= 4 * int(np.ceil(np.log2(256))) + 6
    assert building.locate(np.array([[1e6, 0.0, 1.0]]))[0] == OUTSIDE


def test_overlapping_rooms_are_rejected() -> None:
    with pytest.raises(GeometryError):
        build_room_bsp(np.array([[0.0, 0, 0], [1, 1, 0]]), np.array([[2.0, 2, 2], [3, 3, 2]]))


def test_separable_decides_stabbing_lines() -> None:
    # two aligned doors: a line passes; a door pair offset sideways far beyond their width: none
    assert separable(np.array([[0.0, 1.0], [5.0, 1.0]]), np.array([[0.0, -1.0], [5.0, -1.0]]))
    assert not separable(np.array([[0.0, 1.0], [1.0, 11.0], [2.0, 1.0]]),
                         np.array([[0.0, -1.0], [1.0, 9.0], [2.0, -1.0]]))


def test_default_world_pvs() -> None:
    building = building_from_world(load_default_world())
    pvs = compute_pvs(building)
    names = building.room_names
    yard, study = names.index("yard"), names.index("study")
    assert not pvs[yard, study] and not pvs[study, yard]  # two bends away
    assert pvs.diagonal().all() and np.array_equal(pvs, pvs.T)
    assert hop_reach(building, 1)[yard].sum() == 2


def _points_in_rooms(building, rooms: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    u = rng.uniform(0.0, 1.0, (len(rooms), 3))
    return building.room_lo[rooms] + u * (building.room_hi[rooms] - building.room_lo[rooms])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pvs_is_conservative_against_sampled_lines_of_sight(seed: int) -> None:
    building = grid_building(6, 6, seed=seed)
    pvs = compute_pvs(building)
    rng = np.random.default_rng(seed)
    n = 40_000
    # start near a doorway so that many segments pass through doors
    door = rng.integers(0, len(building.portal_lo), n)
    centre = 0.5 * (building.portal_lo[door] + building.portal_hi[door])
    p = centre + rng.normal(0.0, 2.0, (n, 3)) * np.array([1, 1, 0.3])
    q = _points_in_rooms(building, rng.integers(0, building.n_rooms, n), rng)
    rp = building.locate(p)
    ok = rp >= 0
    p, q, rp = p[ok], q[ok], rp[ok]
    air_lo = np.concatenate([building.room_lo, building.portal_lo])
    air_hi = np.concatenate([building.room_hi, building.portal_hi])
    clear = np.concatenate([segments_clear(p[i:i + 2000], q[i:i + 2000], air_lo, air_hi)
                            for i in range(0, len(p), 2000)])
    rq = building.locate(q)
    crossing = clear & (rp != rq)
    assert crossing.sum() > 200  # the sample really looks through doors
    assert pvs[rp[clear], rq[clear]].all()
    # and rooms not in the PVS exist (the PVS is not just everything)
    assert pvs.sum() < 0.5 * pvs.size


def test_segments_clear_blocks_walls_and_passes_doors() -> None:
    building = building_from_world(load_default_world())
    air_lo = np.concatenate([building.room_lo, building.portal_lo])
    air_hi = np.concatenate([building.room_hi, building.portal_hi])
    p = np.array([[3.0, 4.0, 1.0], [3.0, 4.0, 1.0], [1.0, 1.0, 1.0]])
    q = np.array([[9.0, 4.0, 1.0], [9.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    assert segments_clear(p, q, air_lo, air_hi).tolist() == [True, False, True]
