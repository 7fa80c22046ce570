"""Backend selection and the OpenCL kernels against the numpy reference (PoCL in CI).

Tolerances (OpenCL double precision against numpy, both IEEE binary64):

* broad phase (movers among themselves and against the static grid): identical pairs in
  identical order (integer work plus correctly rounded ``floor(x / cell)``);
* sphere-box, box-plane and box-box contacts: the same contact rows and feature codes,
  points, normals and depths within ``ATOL_CONTACT`` = 1e-10 m. The one allowed
  difference is a manifold reduction tie: when two clipped points span exactly the same
  area (in real arithmetic), round-off picks either, so such a pair may keep the other
  point; the test then checks that the kept manifold has the same size, deepest point and
  area (1e-9 m^2), and that ties are rare (at most 1 % of random box pairs);
* whole steps: positions, orientations and velocities within ``ATOL_STEP`` = 1e-9 after
  20 steps (round-off in the solver's sums grows a little per step).

The PoCL CPU device ships with the package (pocl-binary-distribution), so these tests run
wherever its LLVM knows the host CPU; ``auto`` must still pick numpy there because PoCL is
not a GPU. Where PoCL cannot build kernels for the host (PoCL 3.0's LLVM 14 takes a
newer CPU, AMD family 1Ah say, for ``generic`` and then refuses that name) the kernel
tests skip with the device's own error, and the product falls back to numpy.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.sim import BodyKind, StepConfig, World, quat, step
from dve.sim.errors import BackendError
from dve.sim.opencl import backend as opencl_backend
from dve.sim.opencl.backend import OpenCLBackend
from dve.sim.physics import backend as backend_module
from dve.sim.physics import shapes
from dve.sim.physics.backend import NumpyBackend, _opencl_devices, select_backend
from dve.sim.physics.broadphase import StaticGrid, self_pairs
from dve.sim.physics.contacts import Contacts
from dve.sim.physics.narrow_box import box_box, box_closest, box_plane
from dve.sim.physics.narrow_round import round_vs_convex
from dve.sim.physics.shapes import ShapeType
from dve.sim.physics.sleep import SleepConfig
from dve.sim.physics.solver import SolverConfig

ATOL_CONTACT = 1e-10
ATOL_STEP = 1e-9


def opencl_or_skip() -> OpenCLBackend:
    """The OpenCL backend, or a skip naming why this host's OpenCL device cannot run it."""
    try:
        backend = select_backend("opencl")
    except BackendError as exc:
        lines = str(exc).splitlines()
        why = next((line for line in lines if line.startswith("error:")), lines[0])
        pytest.skip(f"no usable OpenCL device here: {why[:300]}")
    assert isinstance(backend, OpenCLBackend)
    return backend


@pytest.fixture(scope="module")
def device() -> OpenCLBackend:
    return opencl_or_skip()


def test_backend_selection() -> None:
    assert isinstance(select_backend("numpy"), NumpyBackend)
    if not _opencl_devices(gpu_only=True):
        assert isinstance(select_backend("auto"), NumpyBackend)  # CPU OpenCL is not chosen
    with pytest.raises(BackendError):
        select_backend("cuda")


def test_without_any_opencl_platform(monkeypatch: pytest.MonkeyPatch) -> None:
    import pyopencl as cl

    def no_platform() -> list:
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(cl, "get_platforms", no_platform)
    assert isinstance(select_backend("auto"), NumpyBackend)
    with pytest.raises(BackendError, match="no OpenCL device"):
        select_backend("opencl")


def test_kernel_build_failure(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(opencl_backend, "kernel_source", lambda name: "this is not OpenCL C")
    monkeypatch.setattr(backend_module, "_opencl_devices",
                        lambda gpu_only: _opencl_devices(gpu_only=False))
    with pytest.raises(BackendError, match="cannot run the kernels"):
        select_backend("opencl")
    assert isinstance(select_backend("auto"), NumpyBackend)


# -- broad phase --------------------------------------------------------------------------

def _boxes(rng: np.random.Generator, n: int, spread: float, size: tuple[float, float]
           ) -> tuple[np.ndarray, np.ndarray]:
    centre = rng.uniform(-spread, spread, (n, 3))
    half = rng.uniform(*size, (n, 3))
    return centre - half, centre + half


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 80),
       cell=st.sampled_from([0.25, 0.5, 1.0, 1.7]))
def test_grid_pairs_equal_numpy(device: OpenCLBackend, seed: int, n: int, cell: float) -> None:
    lo, hi = _boxes(np.random.default_rng(seed), n, 3.0, (0.05, 0.8))
    ref_i, ref_j = self_pairs(lo, hi, cell)
    got_i, got_j = device.self_pairs(lo, hi, cell)
    assert np.array_equal(ref_i, got_i) and np.array_equal(ref_j, got_j)


def test_grid_pairs_large_scene(device: OpenCLBackend) -> None:
    """Over 65,536 cell entries: the device prefix sum recurses twice."""
    lo, hi = _boxes(np.random.default_rng(7), 2500, 4.0, (0.1, 0.5))
    ref_i, ref_j = self_pairs(lo, hi, 0.2)
    got_i, got_j = device.self_pairs(lo, hi, 0.2)
    entries = np.prod(np.floor(hi / 0.2) - np.floor(lo / 0.2) + 1, axis=1).sum()
    assert entries > device.group_size**2 and ref_i.shape[0] > 5000
    assert np.array_equal(ref_i, got_i) and np.array_equal(ref_j, got_j)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), movers=st.integers(0, 60), cell=st.sampled_from([0.5, 1.0]))
def test_static_grid_pairs_equal_numpy(device: OpenCLBackend, seed: int, movers: int,
                                       cell: float) -> None:
    rng = np.random.default_rng(seed)
    lo_s, hi_s = _boxes(rng, 30, 3.0, (0.05, 1.0))
    lo_s[0], hi_s[0] = (-40.0, -40.0, -1.0), (40.0, 40.0, -0.5)  # too big for the grid
    grid = StaticGrid.build(1, cell, np.arange(30), lo_s, hi_s)
    assert grid.large.shape[0] == 1
    lo, hi = _boxes(rng, movers, 3.0, (0.05, 0.8))
    ref_i, ref_j = grid.query(lo, hi)
    got_i, got_j = device.static_pairs(grid, lo, hi)
    assert np.array_equal(ref_i, got_i) and np.array_equal(ref_j, got_j)


# -- box contacts -------------------------------------------------------------------------

def _poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random rotations, with the first third axis-aligned on a coarse lattice (stacks,
    coincident faces, parallel edges)."""
    q = rng.normal(size=(n, 4))
    rot = quat.to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    pos = rng.uniform(-1.5, 1.5, (n, 3))
    k = n // 3
    rot[:k] = np.eye(3)
    pos[:k] = np.round(pos[:k], 1)
    return pos, rot


def _assert_same(ref: Contacts, got: Contacts) -> None:
    assert len(ref) == len(got)
    for name in ("a", "b", "feature"):
        assert np.array_equal(getattr(ref, name), getattr(got, name)), name
    for name in ("point", "normal", "depth"):
        assert np.allclose(getattr(ref, name), getattr(got, name), rtol=0, atol=ATOL_CONTACT)


def _hull_area(points: np.ndarray, normal: np.ndarray) -> float:
    """Area of the convex polygon through ``points`` (at most four) seen along ``normal``."""
    centre = points.mean(axis=0)
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    x, y = (points - centre) @ u, (points - centre) @ v
    order = np.argsort(np.arctan2(y, x))
    x, y = x[order], y[order]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _assert_same_manifolds(ref: Contacts, got: Contacts) -> int:
    """Compare pair by pair; returns how many pairs differ by a reduction tie."""
    ref_pair = ref.a * 1_000_000 + ref.b
    got_pair = got.a * 1_000_000 + got.b
    assert np.array_equal(np.unique(ref_pair), np.unique(got_pair))
    ties = 0
    for pair in np.unique(ref_pair):  # a loop in a test, over a few thousand pairs
        r, g = ref.select(ref_pair == pair), got.select(got_pair == pair)
        assert len(r) == len(g)
        assert np.allclose(r.normal, g.normal, rtol=0, atol=ATOL_CONTACT)
        if np.array_equal(r.feature, g.feature):
            assert np.allclose(r.point, g.point, rtol=0, atol=ATOL_CONTACT)
            assert np.allclose(r.depth, g.depth, rtol=0, atol=ATOL_CONTACT)
            continue
        ties += 1
        assert r.depth.max() == pytest.approx(g.depth.max(), abs=ATOL_CONTACT)
        assert _hull_area(r.point, r.normal[0]) == pytest.approx(
            _hull_area(g.point, g.normal[0]), abs=1e-9)
    return ties


@pytest.mark.parametrize("seed", [0, 1])
def test_box_box_matches_numpy(device: OpenCLBackend, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 300
    pos, rot = _poses(rng, n)
    half = rng.uniform(0.2, 1.0, (n, 3))
    half[: n // 3] = np.round(half[: n // 3], 1)
    a, b = rng.integers(0, n, 3000), rng.integers(0, n, 3000)
    a, b = a[a != b], b[a != b]
    margin = rng.uniform(0.0, 0.05, a.shape[0])
    ref = box_box(a, b, pos[a], rot[a], half[a], pos[b], rot[b], half[b], margin)
    got = device.box_box(a, b, pos, rot, half, margin)
    assert len(ref) > 2000
    edge = ref.feature < 64  # edge-edge contacts carry the bare axis number
    assert 0 < int(edge.sum()) < len(ref)
    ties = _assert_same_manifolds(ref, got)
    assert ties <= 0.01 * len(np.unique(ref.a * 1_000_000 + ref.b))


def test_box_stack_manifolds(device: OpenCLBackend) -> None:
    """Resting boxes: four-point face manifolds, identical to the reference."""
    n = 10
    pos = np.c_[np.zeros(n), np.linspace(0.0, 0.02, n), 0.499 * np.arange(n)]
    rot = quat.to_matrix(quat.from_axis_angle(np.tile([0.0, 0.0, 1.0], (n, 1)),
                                              np.linspace(0.0, 0.3, n)))
    half = np.full((n, 3), 0.25)
    a, b = np.arange(n - 1), np.arange(1, n)
    margin = np.full(n - 1, 0.02)
    ref = box_box(a, b, pos[a], rot[a], half[a], pos[b], rot[b], half[b], margin)
    got = device.box_box(a, b, pos, rot, half, margin)
    assert len(ref) == 4 * (n - 1)
    _assert_same(ref, got)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_box_plane_matches_numpy(device: OpenCLBackend, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 40
    pos, rot = _poses(rng, n)
    half = rng.uniform(0.05, 0.6, (n, 3))
    a, b = rng.integers(0, n // 2, 50), rng.integers(n // 2, n, 50)
    margin = rng.uniform(0.0, 0.1, 50)
    ref = box_plane(a, b, pos[a], rot[a], half[a], pos[b], rot[b, :, 2], margin)
    _assert_same(ref, device.box_plane(a, b, pos, rot, half, margin))


def test_sunken_box_keeps_four_corners(device: OpenCLBackend) -> None:
    """A flat box pushed through a plane has eight corners below it; four are kept."""
    pos = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.0]])
    rot = np.stack((quat.to_matrix(quat.from_axis_angle(np.array([0.0, 0, 1]), 0.3)),
                    np.eye(3)))
    half = np.array([[0.5, 0.3, 0.01], [0.0, 0.0, 0.0]])
    a, b, margin = np.array([0]), np.array([1]), np.array([0.1])
    ref = box_plane(a, b, pos[a], rot[a], half[a], pos[b], rot[b, :, 2], margin)
    got = device.box_plane(a, b, pos, rot, half, margin)
    assert len(got) == 4
    _assert_same(ref, got)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_sphere_box_matches_numpy(device: OpenCLBackend, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 40
    pos, rot = _poses(rng, n)
    dims = rng.uniform(0.1, 0.9, (n, 3))
    sphere = np.arange(n) % 2 == 0
    dims[sphere, 1:] = 0.0
    a, b = rng.choice(np.nonzero(sphere)[0], 60), rng.choice(np.nonzero(~sphere)[0], 60)
    margin = rng.uniform(0.0, 0.1, 60)
    ref = round_vs_convex(a, b, pos[a], pos[a], dims[a, 0], margin,
                          box_closest(pos[b], rot[b], dims[b]), np.zeros(60, dtype=bool))
    _assert_same(ref, device.sphere_box(a, b, pos, rot, dims, margin))


def test_sphere_inside_box(device: OpenCLBackend) -> None:
    """Centres inside the box take the face of least penetration."""
    pos = np.array([[0.1, 0.05, -0.2], [0.0, 0.0, 0.0]])
    rot = np.stack((np.eye(3), quat.to_matrix(quat.from_axis_angle(np.array([1.0, 1, 0]),
                                                                   0.4))))
    dims = np.array([[0.2, 0.0, 0.0], [0.5, 0.4, 0.6]])
    a, b, margin = np.array([0]), np.array([1]), np.array([0.01])
    ref = round_vs_convex(a, b, pos[a], pos[a], dims[a, 0], margin,
                          box_closest(pos[b], rot[b], dims[b]), np.zeros(1, dtype=bool))
    got = device.sphere_box(a, b, pos, rot, dims, margin)
    assert len(got) == 1 and got.depth[0] > dims[0, 0]
    _assert_same(ref, got)


# -- whole steps --------------------------------------------------------------------------

def _pile() -> World:
    """Balls and boxes falling on a ground plate and a plane: every kernel takes part once
    ``collision.find_contacts`` routes sphere-box, box-box, box-plane and grid pairs to the
    backend (sphere-sphere contacts, the solver and integration always do)."""
    rng = np.random.default_rng(4)
    w = World()
    w.add_body(shapes.plane(), kind=BodyKind.STATIC)
    w.add_body(shapes.box((1.0, 1.0, 0.1)), (0.0, 0.0, -0.05), kind=BodyKind.STATIC)
    n = 30
    pos = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(0.3, 3, n)]
    w.add_bodies(np.full(n, ShapeType.SPHERE), np.tile([0.2, 0, 0], (n, 1)), pos,
                 restitution=0.3)
    for k in range(4):
        w.add_body(shapes.box((0.25, 0.25, 0.25)), (0.5, 0.01 * k, 0.25 + 0.5 * k))
    for k in range(6):
        w.add_body(shapes.box((0.3, 0.2, 0.15)), (*rng.uniform(-1.5, 1.5, 2), 3.2 + 0.4 * k),
                   angular_velocity=rng.normal(size=3))
    return w


def test_opencl_steps_match_numpy() -> None:
    opencl_or_skip()
    states = {}
    for name in ("numpy", "opencl"):
        w = _pile()
        cfg = StepConfig(backend=name, sleep=SleepConfig(enabled=False),
                         solver=SolverConfig(substeps=2, iterations=2))
        for _ in range(20):
            step(w, 1 / 60, cfg)
        states[name] = (w.position.copy(), w.orientation.copy(), w.linear_velocity.copy(),
                        w.angular_velocity.copy())
    for ref, got in zip(states["numpy"], states["opencl"], strict=True):
        assert np.allclose(ref, got, rtol=0, atol=ATOL_STEP)
