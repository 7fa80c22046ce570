"""Collision detection for one step: broad phase, then the narrow-phase kernel of each
shape-pair type (the only loop is over pair *types* and mesh instances, never bodies).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from dve.sim import quat
from dve.sim.physics.broadphase import StaticGrid, auto_cell_size, self_pairs, shape_aabbs
from dve.sim.physics.contacts import Contacts
from dve.sim.physics.geometry import norm
from dve.sim.physics.narrow_box import box_box, box_closest, box_plane
from dve.sim.physics.narrow_mesh import box_triangle, round_triangle
from dve.sim.physics.narrow_round import core_segments, round_plane, round_round, round_vs_convex
from dve.sim.physics.shapes import BOX, CAPSULE, MESH, PLANE, SPHERE, bounding_radius
from dve.sim.physics.world import DYNAMIC, KINEMATIC, STATIC, World

S, C, B, P, M = SPHERE, CAPSULE, BOX, PLANE, MESH


@dataclass(frozen=True)
class CollisionConfig:
    """Knobs of contact generation."""

    margin: float = 0.02  # speculative distance: gaps up to this become contacts
    cell_size: float | None = None  # broad-phase grid edge; None picks one from body sizes


@dataclass
class Snapshot:
    """Per-step geometry of all bodies, computed once and shared by every kernel."""

    pos: np.ndarray
    rot: np.ndarray
    dims: np.ndarray
    shape: np.ndarray

    @staticmethod
    def of(world: World) -> Snapshot:
        """Spheres get the identity for ``rot``: no kernel reads a sphere's rotation (its
        core segment has no length), and 10,000 rotation matrices cost half a millisecond
        a step in a world of balls."""
        shape = world.shape_type.astype(np.int64)
        turned = shape != S
        if turned.all():
            rot = quat.to_matrix(world.orientation)
        else:
            rot = np.tile(np.eye(3), (len(shape), 1, 1))
            if turned.any():
                rot[turned] = quat.to_matrix(world.orientation[turned])
        return Snapshot(world.position.copy(), rot, world.shape_dims.copy(), shape)


#: Candidate pairs per moving body below which the world counts as sparse, and above
#: which as dense again (hysteresis, so the cell size and the static grid stay put).
_SPARSE_PAIRS, _DENSE_PAIRS = 0.25, 1.0


class CollisionCache:
    """State kept between steps by the detector (the static grid, the grid's coarseness)."""

    def __init__(self) -> None:
        self.static_grid: StaticGrid | None = None
        # Sparse worlds use cells twice the bodies' size: a box then overlaps 3.4 cells
        # instead of nearly 8, so the sort has a third of the entries (2.7x faster for
        # 10,000 scattered spheres); in a dense pile the bigger cells hold so many bodies
        # that their pairs cost twice as much, so it is chosen from last step's pair count.
        self.coarse = False

    def observe(self, pairs: int, movers: int) -> None:
        density = pairs / max(movers, 1)
        if density < _SPARSE_PAIRS:
            self.coarse = True
        elif density > _DENSE_PAIRS:
            self.coarse = False


def _on_device(backend: Any) -> bool:
    return backend is not None and backend.name == "opencl"


def _candidate_pairs(world: World, snap: Snapshot, dt: float, config: CollisionConfig,
                     cache: CollisionCache, backend: Any = None
                     ) -> tuple[np.ndarray, np.ndarray, list[tuple]]:
    """Broad phase: row pairs of finite/plane shapes, and per-mesh (row, mesh row, tri).

    Only bodies that can move this step (awake dynamic, kinematic) query the grids; sleeping
    dynamic bodies sit in the static grid with their margin-inflated boxes (as a mover would
    see them), so a pair of two sleepers, which no step needs, is never formed and a world
    where one island moves pays for that island's bodies only.
    """
    kind = world.kind
    finite = snap.shape <= B
    lo, hi = shape_aabbs(snap.shape, snap.dims, snap.pos, snap.rot)
    motion = world.linear_velocity * dt
    lo_m = lo + np.minimum(motion, 0.0) - config.margin
    hi_m = hi + np.maximum(motion, 0.0) + config.margin
    asleep = (kind == DYNAMIC) & ~world.awake
    movers = np.nonzero(finite & (kind != STATIC) & ~asleep)[0]
    statics = np.nonzero(finite & ((kind == STATIC) | asleep))[0]
    sleepers = asleep[statics][:, None]
    lo_s = np.where(sleepers, lo_m[statics], lo[statics])
    hi_s = np.where(sleepers, hi_m[statics], hi[statics])
    if movers.shape[0] == kind.shape[0]:  # everything moves: no gathers
        lo_mv, hi_mv = lo_m, hi_m
    else:
        lo_mv, hi_mv = lo_m[movers], hi_m[movers]
    cell = config.cell_size or auto_cell_size(lo_mv, hi_mv, 2.0 if cache.coarse else 1.0)

    grid_pairs = backend.self_pairs if _on_device(backend) else self_pairs
    i, j = grid_pairs(lo_mv, hi_mv, cell)
    cache.observe(i.shape[0], movers.shape[0])
    pa, pb = [movers[i]], [movers[j]]
    grid = cache.static_grid
    # (comparing the boxes also catches a sleeper moved or reshaped without waking it)
    if grid is None or grid.version != world.static_version or grid.cell != cell \
            or grid.rows.shape[0] != statics.shape[0] or not np.array_equal(grid.rows, statics) \
            or not np.array_equal(grid.lo, lo_s) or not np.array_equal(grid.hi, hi_s):
        grid = StaticGrid.build(world.static_version, cell, statics, lo_s, hi_s)
        cache.static_grid = grid
    if statics.shape[0] and movers.shape[0]:
        query = partial(backend.static_pairs, grid) if _on_device(backend) else grid.query
        i, j = query(lo_mv, hi_mv)
        pa.append(movers[i])
        pb.append(statics[j])
    planes = np.nonzero(snap.shape == P)[0]
    if planes.shape[0] and movers.shape[0]:
        centre = 0.5 * (lo_mv + hi_mv)
        half = 0.5 * (hi_mv - lo_mv)
        normal = snap.rot[planes, :, 2]
        reach = np.abs(normal) @ half.T  # (planes, movers)
        height = normal @ centre.T - np.einsum("pi,pi->p", normal, snap.pos[planes])[:, None]
        pi, mi = np.nonzero(height <= reach)
        pa.append(movers[mi])
        pb.append(planes[pi])
    mesh_pairs = []
    for row in np.nonzero(snap.shape == M)[0]:
        inst = world.meshes[world.mesh_index[row]]
        if inst is None or movers.shape[0] == 0:
            continue
        mlo, mhi = inst.tree.bounds
        near = movers[np.all((lo_mv <= mhi) & (hi_mv >= mlo), axis=1)]
        if near.shape[0]:
            qi, tri = inst.tree.query(lo_m[near], hi_m[near])
            mesh_pairs.append((near[qi], np.full(qi.shape[0], row), tri, inst))
    return np.concatenate(pa), np.concatenate(pb), mesh_pairs


def _filter(world: World, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairs worth a narrow-phase test: filters match and something can move."""
    g, m = world.group, world.mask
    ok = ((g[a] & m[b]) != 0) & ((g[b] & m[a]) != 0)
    kind, awake = world.kind, world.awake
    dyn_a, dyn_b = kind[a] == DYNAMIC, kind[b] == DYNAMIC
    active = (dyn_a & awake[a]) | (dyn_b & awake[b])
    active |= (dyn_a & (kind[b] == KINEMATIC)) | (dyn_b & (kind[a] == KINEMATIC))
    return ok & active


def _pair_margin(world: World, snap: Snapshot, a: np.ndarray, b: np.ndarray, dt: float,
                 base: float) -> np.ndarray:
    """Speculative distance per pair: base margin plus how far the pair can close in dt."""
    rows = np.concatenate((a, b))
    if rows.shape[0] < world.count:  # few pairs (a sparse world): only their bodies
        speed = _closing_speed(world, snap, rows)
        return base + dt * (speed[: a.shape[0]] + speed[a.shape[0]:])
    speed = _closing_speed(world, snap, slice(None))  # a pile: every body once
    return base + dt * (speed[a] + speed[b])


def _closing_speed(world: World, snap: Snapshot, rows: np.ndarray | slice) -> np.ndarray:
    """Fastest speed of any point of each body: linear plus angular times its reach."""
    radius = bounding_radius(snap.shape[rows], snap.dims[rows])
    radius = np.where(np.isfinite(radius), radius, 0.0)
    return (norm(world.linear_velocity[rows])
            + norm(world.angular_velocity[rows]) * radius)


def find_contacts(world: World, dt: float, config: CollisionConfig,
                  cache: CollisionCache, backend: Any = None) -> Contacts:
    """All contacts (including speculative ones within the margin) for this step."""
    snap = Snapshot.of(world)
    a, b, mesh_pairs = _candidate_pairs(world, snap, dt, config, cache, backend)
    # Canonical order: lower shape code first, then lower entity id (stable warm starting).
    ids = world.id
    swap = (snap.shape[a] > snap.shape[b]) | ((snap.shape[a] == snap.shape[b]) & (ids[a] > ids[b]))
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    keep = _filter(world, a, b)
    a, b = a[keep], b[keep]
    margin = _pair_margin(world, snap, a, b, dt, config.margin)
    ta, tb = snap.shape[a], snap.shape[b]
    seg_p, seg_q, radius = core_segments(snap.pos, snap.rot, snap.dims)
    parts: list[Contacts] = []

    sphere_sel = np.nonzero((ta == S) & (tb == S))[0]
    if backend is not None and backend.name == "opencl" and sphere_sel.shape[0]:
        x, y = a[sphere_sel], b[sphere_sel]
        depth, normal, point = backend.sphere_pairs(x, y, snap.pos, snap.dims[:, 0])
        keep = depth > -margin[sphere_sel]
        parts.append(Contacts(x[keep], y[keep], point[keep], normal[keep], depth[keep],
                              np.zeros(int(keep.sum()), dtype=np.int64)))
        sphere_sel = sphere_sel[:0]
    for sel, ends in ((sphere_sel, False), (np.nonzero((ta <= C) & (tb == C))[0], True)):
        if sel.shape[0]:
            x, y = a[sel], b[sel]
            parts.append(round_round(x, y, seg_p[x], seg_q[x], radius[x], seg_p[y], seg_q[y],
                                     radius[y], margin[sel], ends))
    sel = np.nonzero((ta <= C) & (tb == B))[0]
    if _on_device(backend) and sel.shape[0]:
        s = sel[ta[sel] == S]
        parts.append(backend.sphere_box(a[s], b[s], snap.pos, snap.rot, snap.dims, margin[s]))
        sel = sel[ta[sel] == C]
    if sel.shape[0]:
        x, y = a[sel], b[sel]
        parts.append(round_vs_convex(x, y, seg_p[x], seg_q[x], radius[x], margin[sel],
                                     box_closest(snap.pos[y], snap.rot[y], snap.dims[y]),
                                     ta[sel] == C))
    sel = np.nonzero((ta <= C) & (tb == P))[0]
    if sel.shape[0]:
        x, y = a[sel], b[sel]
        parts.append(round_plane(x, y, seg_p[x], seg_q[x], radius[x], snap.pos[y],
                                 snap.rot[y, :, 2], margin[sel]))
    sel = np.nonzero((ta == B) & (tb == B))[0]
    if _on_device(backend) and sel.shape[0]:
        parts.append(backend.box_box(a[sel], b[sel], snap.pos, snap.rot, snap.dims, margin[sel]))
    elif sel.shape[0]:
        x, y = a[sel], b[sel]
        parts.append(box_box(x, y, snap.pos[x], snap.rot[x], snap.dims[x], snap.pos[y],
                             snap.rot[y], snap.dims[y], margin[sel]))
    sel = np.nonzero((ta == B) & (tb == P))[0]
    if _on_device(backend) and sel.shape[0]:
        parts.append(backend.box_plane(a[sel], b[sel], snap.pos, snap.rot, snap.dims,
                                       margin[sel]))
    elif sel.shape[0]:
        x, y = a[sel], b[sel]
        parts.append(box_plane(x, y, snap.pos[x], snap.rot[x], snap.dims[x], snap.pos[y],
                               snap.rot[y, :, 2], margin[sel]))
    for x, y, tri, inst in mesh_pairs:
        keep = _filter(world, x, y)
        x, y, tri = x[keep], y[keep], tri[keep]
        mm = _pair_margin(world, snap, x, y, dt, config.margin)
        tx = snap.shape[x]
        r = tx <= C
        if np.any(r):
            parts.append(round_triangle(x[r], y[r], seg_p[x[r]], seg_q[x[r]], radius[x[r]],
                                        inst.triangles[tri[r]], inst.normals[tri[r]], tri[r],
                                        tx[r] == C, mm[r]))
        bx = tx == B
        if np.any(bx):
            xb = x[bx]
            parts.append(box_triangle(xb, y[bx], snap.pos[xb], snap.rot[xb], snap.dims[xb],
                                      inst.triangles[tri[bx]], inst.normals[tri[bx]], tri[bx],
                                      mm[bx]))
    return Contacts.concat(parts)
