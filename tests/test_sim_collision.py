"""Broad and narrow phase against brute-force and analytic references."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.sim import World, quat, sphere, step
from dve.sim.physics.broadphase import self_pairs
from dve.sim.physics.collision import CollisionCache
from dve.sim.physics.geometry import box_signed_distance, cross, norm
from dve.sim.physics.narrow_box import box_box, box_closest, box_plane
from dve.sim.physics.narrow_mesh import box_triangle, round_triangle
from dve.sim.physics.narrow_round import round_round, round_vs_convex

coord = st.floats(-1.5, 1.5, allow_nan=False)
unit = st.floats(-1.0, 1.0, allow_nan=False)
size = st.floats(0.1, 1.0, allow_nan=False)
ONE = np.array([0])
TWO = np.array([1])
Z = np.zeros(1)


def _quat(x: float, y: float, z: float, w: float) -> np.ndarray:
    q = np.array([x, y, z, w + 1e-3])
    return q / np.linalg.norm(q)


quats = st.builds(_quat, unit, unit, unit, unit)
points = st.builds(lambda x, y, z: np.array([x, y, z]), coord, coord, coord)


def test_grid_pairs_match_brute_force() -> None:
    rng = np.random.default_rng(2)
    lo = rng.uniform(-5, 5, (400, 3))
    hi = lo + rng.uniform(0.05, 1.2, (400, 3))
    i, j = self_pairs(lo, hi, 1.0)
    got = {(min(a, b), max(a, b)) for a, b in zip(i.tolist(), j.tolist(), strict=True)}
    assert len(got) == i.shape[0]  # each pair reported once
    over = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    brute = {(a, b) for a, b in zip(*np.nonzero(np.triu(over, 1)), strict=True)}
    assert got == brute


@settings(max_examples=60, deadline=None)
@given(points, size, points, size)
def test_sphere_sphere_depth_is_analytic(p, ra, q, rb) -> None:
    c = round_round(ONE, TWO, p[None], p[None], np.array([ra]), q[None], q[None],
                    np.array([rb]), np.array([10.0]))
    d = np.linalg.norm(q - p)
    assert len(c) == 1
    assert c.depth[0] == np.float64(ra + rb - d) or abs(c.depth[0] - (ra + rb - d)) < 1e-12
    if d > 1e-9:
        assert np.allclose(c.normal[0], (q - p) / d)


def _segment_distance_brute(p1, q1, p2, q2) -> float:
    s = np.linspace(0, 1, 801)
    a = p1 + (q1 - p1) * s[:, None]
    b = p2 + (q2 - p2) * s[:, None]
    return float(np.min(np.linalg.norm(a[:, None] - b[None], axis=2)))


@settings(max_examples=40, deadline=None)
@given(points, quats, points, quats, size, size)
def test_capsule_capsule_depth_matches_sampling(pa, qa, pb, qb, ra, rb) -> None:
    da = quat.rotate(qa, np.array([0, 0, 0.6]))
    db = quat.rotate(qb, np.array([0, 0, 0.4]))
    c = round_round(ONE, TWO, (pa - da)[None], (pa + da)[None], np.array([ra]),
                    (pb - db)[None], (pb + db)[None], np.array([rb]), np.array([10.0]))
    ref = ra + rb - _segment_distance_brute(pa - da, pa + da, pb - db, pb + db)
    assert abs(c.depth.max() - ref) < 2e-3


@settings(max_examples=60, deadline=None)
@given(points, size, points, quats, size, size, size)
def test_sphere_box_matches_signed_distance(c, r, pb, qb, hx, hy, hz) -> None:
    half = np.array([[hx, hy, hz]])
    rot = quat.to_matrix(qb)[None]
    closest = box_closest(pb[None], rot, half)
    con = round_vs_convex(ONE, TWO, c[None], c[None], np.array([r]), np.array([10.0]),
                          closest, np.array([False]))
    local = rot[0].T @ (c - pb)
    # Brute force: distance from the centre to a dense sample of the box surface.
    g = np.linspace(-1, 1, 41)
    u, v = np.meshgrid(g, g)
    faces = []
    for axis in range(3):
        for sgn in (-1, 1):
            pts = np.zeros((u.size, 3))
            others = [k for k in range(3) if k != axis]
            pts[:, axis] = sgn
            pts[:, others[0]] = u.ravel()
            pts[:, others[1]] = v.ravel()
            faces.append(pts * half)
    surf = np.concatenate(faces)
    dist = np.min(np.linalg.norm(surf - local, axis=1))
    inside = box_signed_distance(local[None], half)[0] < 0
    ref = r + dist if inside else r - dist
    assert len(con) == 1
    assert abs(con.depth[0] - ref) < 0.03 * max(hx, hy, hz)


def _inside_box(points: np.ndarray, pos, rot, half, tol=0.0) -> np.ndarray:
    local = (points - pos) @ rot
    return np.all(np.abs(local) <= half + tol, axis=-1)


@settings(max_examples=80, deadline=None)
@given(points, quats, size, size, size, quats, size, size, size)
def test_box_box_contacts_agree_with_sampling(pb, qa, ax, ay, az, qb, bx, by, bz) -> None:
    pa = np.zeros(3)
    ha, hb = np.array([ax, ay, az]), np.array([bx, by, bz])
    ra_, rb_ = quat.to_matrix(qa), quat.to_matrix(qb)
    con = box_box(ONE, TWO, pa[None], ra_[None], ha[None], pb[None], rb_[None], hb[None],
                  np.array([0.0]))
    g = np.linspace(-1, 1, 9)
    grid = np.stack(np.meshgrid(g, g, g), axis=-1).reshape(-1, 3)
    samples_a = pa + (grid * ha) @ ra_.T
    samples_b = pb + (grid * hb) @ rb_.T
    deep_a = _inside_box(samples_a, pb, rb_, hb - 0.02)
    deep_b = _inside_box(samples_b, pa, ra_, ha - 0.02)
    any_inside = (_inside_box(samples_a, pb, rb_, hb).any()
                  or _inside_box(samples_b, pa, ra_, ha).any())
    if deep_a.any() or deep_b.any():
        assert len(con) >= 1  # clearly overlapping boxes must touch
    if len(con) == 0:
        assert not (deep_a.any() or deep_b.any())
    else:
        assert len(con) <= 4
        # Every contact point lies (almost) inside both boxes, by at most its depth.
        for point, depth in zip(con.point, con.depth, strict=True):
            slack = 0.5 * depth + 1e-6 + 1e-3
            assert _inside_box(point[None], pa, ra_, ha, slack)[0]
            assert _inside_box(point[None], pb, rb_, hb, slack)[0]
        assert np.all(con.depth >= -1e-9)
        assert any_inside or con.depth.max() < 0.05


def test_box_resting_on_box_gives_four_point_manifold() -> None:
    r = np.eye(3)[None]
    con = box_box(ONE, TWO, np.zeros((1, 3)), r, np.array([[1.0, 1.0, 0.5]]),
                  np.array([[0.2, 0.1, 0.99]]), r, np.array([[0.5, 0.5, 0.5]]), np.array([0.02]))
    assert len(con) == 4
    assert np.allclose(con.normal, [0, 0, 1])
    assert np.allclose(con.depth, 0.01)


def test_rotated_box_on_box_edge_crossings_clip_to_octagon_reduced_to_four() -> None:
    r = np.eye(3)[None]
    q = quat.from_axis_angle(np.array([0, 0, 1.0]), np.pi / 4)
    con = box_box(ONE, TWO, np.zeros((1, 3)), r, np.array([[0.5, 0.5, 0.5]]),
                  np.array([[0, 0, 0.99]]), quat.to_matrix(q)[None],
                  np.array([[0.5, 0.5, 0.5]]), np.array([0.02]))
    assert len(con) == 4 and np.allclose(con.depth, 0.01)
    assert np.all(np.abs(con.point[:, :2]) <= 0.5 + 1e-3)  # octagon points (clip slack 1e-3)


def test_box_plane_depth_is_deepest_corner() -> None:
    q = quat.from_axis_angle(np.array([1.0, 0.3, 0]), 0.4)
    rot = quat.to_matrix(q)[None]
    half = np.array([[0.3, 0.5, 0.2]])
    pos = np.array([[0, 0, 0.3]])
    con = box_plane(ONE, TWO, pos, rot, half, np.zeros((1, 3)), np.array([[0, 0, 1.0]]),
                    np.array([0.0]))
    corners = pos + np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                              for sz in (-1, 1)]) * half @ rot[0].T
    assert con.depth.max() == np.float64(-corners[:, 2].min()) or abs(
        con.depth.max() + corners[:, 2].min()) < 1e-12
    assert np.allclose(con.normal, [0, 0, -1])


def _tri_distance_brute(p: np.ndarray, tri: np.ndarray) -> float:
    u, v = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    keep = u + v <= 1
    pts = tri[0] + np.outer(u[keep], tri[1] - tri[0]) + np.outer(v[keep], tri[2] - tri[0])
    return float(np.min(np.linalg.norm(pts - p, axis=1)))


@settings(max_examples=50, deadline=None)
@given(points, points, points, points, size)
def test_sphere_triangle_matches_sampling(a, b, c, p, r) -> None:
    tri = np.stack((a, b, c))
    n = np.cross(b - a, c - a)
    if np.linalg.norm(n) < 1e-2:
        return
    n /= np.linalg.norm(n)
    if np.dot(p - a, n) < 0:  # meshes are one-sided: put the sphere in front
        p = p - 2 * np.dot(p - a, n) * n
    con = round_triangle(ONE, TWO, p[None], p[None], np.array([r]), tri[None], n[None],
                         np.array([0]), np.array([False]), np.array([10.0]))
    assert len(con) == 1
    assert abs(con.depth[0] - (r - _tri_distance_brute(p, tri))) < 0.02


def test_box_on_triangle_face_gives_four_points() -> None:
    tri = np.array([[[-5.0, -5, 0], [5, -5, 0], [0, 5, 0]]])
    con = box_triangle(ONE, TWO, np.array([[0.0, 0, 0.49]]), np.eye(3)[None],
                       np.array([[0.5, 0.5, 0.5]]), tri, np.array([[0, 0, 1.0]]), np.array([7]),
                       np.array([0.02]))
    assert len(con) == 4
    assert np.allclose(con.depth, 0.01) and np.allclose(con.normal, [0, 0, -1])
    # Behind a one-sided triangle nothing collides.
    con = box_triangle(ONE, TWO, np.array([[0.0, 0, -0.49]]), np.eye(3)[None],
                       np.array([[0.5, 0.5, 0.5]]), tri, np.array([[0, 0, 1.0]]), np.array([7]),
                       np.array([0.02]))
    assert len(con) == 0


def test_capsule_lying_on_box_gets_two_contacts() -> None:
    q = quat.from_axis_angle(np.array([0, 1.0, 0]), np.pi / 2)  # axis along x
    d = quat.rotate(q, np.array([0, 0, 0.5]))
    c = np.array([0, 0, 1.19])
    closest = box_closest(np.zeros((1, 3)), np.eye(3)[None], np.array([[2.0, 2.0, 1.0]]))
    con = round_vs_convex(ONE, TWO, (c - d)[None], (c + d)[None], np.array([0.2]),
                          np.array([0.02]), closest, np.array([True]))
    assert len(con) >= 2
    assert np.allclose(con.depth, 0.01) and np.allclose(con.normal, [0, 0, -1])


def _spheres(spacing: float, side: int) -> World:
    """``side`` x ``side`` spheres of radius 0.5 on a grid, zero gravity."""
    world = World(capacity=side * side, gravity=(0.0, 0.0, 0.0))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)
    position = np.column_stack((grid * spacing, np.ones(side * side)))
    n = side * side
    world.add_bodies(np.full(n, sphere(0.5).type), np.tile(sphere(0.5).dims, (n, 1)),
                     position)
    return world


def test_grid_coarseness_follows_how_crowded_the_world_is() -> None:
    sparse, dense = _spheres(10.0, 20), _spheres(1.0, 20)  # far apart / touching
    for world in (sparse, dense):
        for _ in range(3):
            step(world, 1 / 60)
    assert sparse.contact_cache.collision.coarse
    assert not dense.contact_cache.collision.coarse
    cache = CollisionCache()
    cache.observe(pairs=10, movers=100)  # 0.1 a body: sparse
    assert cache.coarse
    cache.observe(pairs=50, movers=100)  # in the hysteresis band: unchanged
    assert cache.coarse
    cache.observe(pairs=200, movers=100)
    assert not cache.coarse


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=6, max_size=6), st.integers(1, 4))
def test_fast_cross_and_norm_match_numpy(values: list[float], rows: int) -> None:
    a = np.tile(np.array(values[:3]), (rows, 1))
    b = np.array(values[3:]) * np.arange(1, rows + 1)[:, None]
    assert np.allclose(cross(a, b), np.cross(a, b), rtol=1e-12, atol=1e-3)
    assert np.allclose(cross(a[:, None, :], b[None]), np.cross(a[:, None, :], b[None]),
                       rtol=1e-12, atol=1e-3)  # broadcasting, as the solver uses it
    assert np.allclose(norm(a), np.linalg.norm(a, axis=-1), rtol=1e-12)
    assert cross(a.astype(np.float32), b.astype(np.float32)).dtype == np.float32
