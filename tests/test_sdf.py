"""Signed distance grids against trimesh's exact signed distance (trimesh: positive inside)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.sim.haptics.sdf import SdfError, SignedDistanceGrid, build_signed_distance_grid
from dve.sim.physics.geometry import box_signed_distance
from dve.sim.physics.mesh import TriangleMesh

SPACING = 0.05


@pytest.fixture(scope="module")
def torus() -> tuple[trimesh.Trimesh, SignedDistanceGrid]:
    mesh = trimesh.creation.torus(1.0, 0.35, major_sections=48, minor_sections=24)
    return mesh, build_signed_distance_grid(mesh, SPACING)


@pytest.fixture(scope="module")
def sphere() -> tuple[trimesh.Trimesh, SignedDistanceGrid]:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    return mesh, build_signed_distance_grid(mesh, SPACING)


def _exact(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return -trimesh.proximity.signed_distance(mesh, points)


@pytest.mark.parametrize("which", ["torus", "sphere"])
def test_interpolated_values_match_trimesh_within_a_voxel(which: str,
                                                          request: pytest.FixtureRequest) -> None:
    mesh, grid = request.getfixturevalue(which)
    points = np.random.default_rng(3).uniform(grid.origin, grid.upper, (1500, 3))
    phi, _ = grid.sample(points)
    err = np.abs(phi - _exact(mesh, points))
    assert err.max() <= grid.spacing
    assert np.median(err) <= 0.1 * grid.spacing


def test_nodes_near_the_surface_are_exact(torus: tuple[trimesh.Trimesh,
                                                       SignedDistanceGrid]) -> None:
    mesh, grid = torus
    nodes = grid.origin + grid.spacing * np.indices(grid.shape).reshape(3, -1).T
    values = grid.values.reshape(-1)
    near = np.flatnonzero(np.abs(values) < grid.spacing)
    pick = np.random.default_rng(0).choice(near, 800, replace=False)
    np.testing.assert_allclose(values[pick], _exact(mesh, nodes[pick]), atol=1e-9)


def test_sign_inside_the_tube_and_in_the_hole(torus: tuple[trimesh.Trimesh,
                                                           SignedDistanceGrid]) -> None:
    _, grid = torus
    phi, _ = grid.sample(np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(phi, [-0.35, -0.35, 0.65], atol=0.02)


def test_gradient_points_outward_with_unit_length(sphere: tuple[trimesh.Trimesh,
                                                                SignedDistanceGrid]) -> None:
    _, grid = sphere
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    points = dirs * rng.uniform(0.6, 1.05, (300, 1))  # inside the grid box
    _, grad = grid.sample(points)
    unit = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    assert np.min(np.einsum("ij,ij->i", unit, dirs)) > 0.99
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=0.1)


def test_rays_through_shared_edges_and_vertices_count_once() -> None:
    # Box corners and edges sit exactly on grid columns: the degenerate case of ray parity.
    half = np.array([0.4, 0.3, 0.2])
    grid = build_signed_distance_grid(trimesh.creation.box(2 * half), 0.05, padding=0.1)
    nodes = grid.origin + grid.spacing * np.indices(grid.shape).reshape(3, -1).T
    expected = box_signed_distance(nodes, half)
    off_surface = np.abs(expected) > 1e-9
    assert np.array_equal(np.sign(grid.values.reshape(-1))[off_surface],
                          np.sign(expected)[off_surface])
    np.testing.assert_allclose(grid.values.reshape(-1), expected, atol=0.02 * grid.spacing)


def test_accepts_the_sim_mesh_type() -> None:
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    mesh = TriangleMesh(np.asarray(box.vertices), np.asarray(box.faces), name="cube")
    grid = build_signed_distance_grid(mesh, 0.1)
    assert grid.sample(np.zeros((1, 3)))[0][0] == pytest.approx(-0.5)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.6, 1.6), min_size=3, max_size=3))
def test_scalar_path_equals_batch_path(point: list[float]) -> None:
    grid = _small_grid()
    phi, grad = grid.sample(np.array([point]))
    one = grid.sample_one(*point)
    np.testing.assert_allclose(one, [phi[0], *grad[0]], atol=1e-12)
    assert grid.potential_one(*point) == pytest.approx(phi[0], abs=1e-12)


def test_outside_the_grid_is_a_lower_bound_of_the_distance(
        sphere: tuple[trimesh.Trimesh, SignedDistanceGrid]) -> None:
    mesh, grid = sphere
    points = np.array([[3.0, 0.0, 0.0], [2.0, 2.0, 2.0], [0.0, -1.5, 4.0]])
    phi, grad = grid.sample(points)
    exact = _exact(mesh, points)
    assert np.all(phi > 0.0) and np.all(phi <= exact + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0)


@pytest.mark.parametrize(("spacing", "padding"), [(0.0, None), (-1.0, None), (0.1, 0.1)])
def test_bad_parameters_raise(spacing: float, padding: float | None) -> None:
    with pytest.raises(SdfError):
        build_signed_distance_grid(trimesh.creation.box((1, 1, 1)), spacing, padding)


def test_grid_needs_two_nodes_per_axis() -> None:
    with pytest.raises(SdfError):
        SignedDistanceGrid(np.zeros(3), 0.1, np.zeros((1, 4, 4)))


_SMALL: list[SignedDistanceGrid] = []


def _small_grid() -> SignedDistanceGrid:
    if not _SMALL:
        _SMALL.append(build_signed_distance_grid(trimesh.creation.icosphere(2), 0.1))
    return _SMALL[0]
