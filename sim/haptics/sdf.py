"""Signed distance fields on a voxel grid (seed §4.5.5: implicit volumetric representation).

The haptic loop needs the potential of a point in O(1): a box around the object is cut into
cubic voxels, the signed distance to the surface (negative inside) is stored at the voxel
corners and trilinearly interpolated. Gradients are stored per corner by central differences
and interpolated the same way, which gives the seed's smooth force direction.

The build is vectorized: exact point-triangle distances only in a narrow band around the
surface, the rest by closest-feature propagation (every far node takes the closest surface
point of its nearest band node), and the sign by ray parity along the grid's z columns with a
symbolic perturbation so rays through shared edges and vertices count exactly once.
"""

from __future__ import annotations

import itertools
import math
from array import array
from typing import Protocol

import numpy as np

from dve.extras import require
from dve.sim.errors import SimError
from dve.sim.physics.geometry import closest_point_triangle

#: scipy is the [haptics] extra: only the haptic client and the viewer voxelize meshes.
ndimage = require("scipy.ndimage", "haptics")

#: Pairs (grid node, triangle) handled per chunk of the band computation; bounds memory.
_CHUNK_PAIRS = 400_000


class SdfError(SimError, ValueError):
    """A signed distance grid was asked for with impossible parameters."""


class HasTriangles(Protocol):
    """Anything with indexed triangles: ``trimesh.Trimesh`` or
    ``dve.sim.physics.mesh.TriangleMesh``."""

    vertices: np.ndarray
    faces: np.ndarray


class SignedDistanceGrid:
    """Potential and gradient on a regular grid, sampled in the grid's (body) frame.

    Outside the grid the potential is the distance to the grid box plus ``margin`` (the
    padding between grid box and surface), a lower bound of the true distance, so sphere
    tracing stays conservative everywhere.
    """

    def __init__(self, origin: np.ndarray, spacing: float, values: np.ndarray,
                 margin: float = 0.0) -> None:
        values = np.asarray(values, dtype=float)
        if values.ndim != 3 or min(values.shape) < 2:
            raise SdfError(f"grid needs at least 2 nodes per axis, got shape {values.shape}")
        if not (math.isfinite(spacing) and spacing > 0.0):
            raise SdfError(f"grid spacing must be positive, got {spacing!r}")
        self.origin = np.asarray(origin, dtype=float).reshape(3)
        self.spacing = float(spacing)
        self.values = values
        self.gradients = np.stack(np.gradient(values, self.spacing), axis=-1)
        self.margin = float(margin)
        self.shape = values.shape
        self.upper = self.origin + self.spacing * (np.array(self.shape) - 1)
        # Scalar path: one flat array of (phi, gx, gy, gz) per node, indexed without numpy.
        packed = np.concatenate((values[..., None], self.gradients), axis=-1)
        self._packed = array("d", packed.ravel().tobytes())
        ny, nz = self.shape[1], self.shape[2]
        self._strides = (4 * ny * nz, 4 * nz, 4)
        self._bounds = (*self.origin.tolist(), *self.upper.tolist())
        self._packed_nodes = packed.reshape(-1, 4)
        self._node_strides = np.array([ny * nz, nz, 1])
        self._corner_offsets = np.array([a * ny * nz + b * nz + c for a in (0, 1)
                                         for b in (0, 1) for c in (0, 1)])
        self._last_cell_array = np.array(self.shape) - 2
        self._last_cell = tuple(int(n) - 2 for n in self.shape)
        self._inv_spacing = 1.0 / self.spacing
        self.bounding_radius = float(np.linalg.norm(np.maximum(np.abs(self.origin),
                                                               np.abs(self.upper))))

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Potentials ``(N,)`` and gradients ``(N, 3)`` of many points at once."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        clamped = np.clip(p, self.origin, self.upper)
        outside = p - clamped
        out_dist = np.linalg.norm(outside, axis=1)
        f = (clamped - self.origin) / self.spacing
        i = np.minimum(f.astype(np.int64), self._last_cell_array)
        t = f - i
        # One gather of the 8 corners' (phi, gx, gy, gz), weights as an outer product.
        corners = self._packed_nodes[(i @ self._node_strides)[:, None] + self._corner_offsets]
        wx = np.stack((1.0 - t[:, 0], t[:, 0]), axis=1)
        wy = np.stack((1.0 - t[:, 1], t[:, 1]), axis=1)
        wz = np.stack((1.0 - t[:, 2], t[:, 2]), axis=1)
        w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)
        mixed = np.einsum("nc,nck->nk", w, corners)
        phi, grad = mixed[:, 0], mixed[:, 1:]
        far = out_dist > 0.0
        phi = np.where(far, out_dist + self.margin, phi)
        grad = np.where(far[:, None], outside / np.where(far, out_dist, 1.0)[:, None], grad)
        return phi, grad

    def _outside_one(self, x: float, y: float, z: float) -> tuple[float, float, float, float]:
        """Lower-bound potential and outward direction of a point outside the grid box."""
        x0, y0, z0, x1, y1, z1 = self._bounds
        dx = x - min(max(x, x0), x1)
        dy = y - min(max(y, y0), y1)
        dz = z - min(max(z, z0), z1)
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        return d + self.margin, dx / d, dy / d, dz / d

    def _cell_one(self, x: float, y: float, z: float) -> tuple[int, ...] | None:
        """Flat offsets of the 8 corners of the cell holding a point plus its fractions."""
        x0, y0, z0, x1, y1, z1 = self._bounds
        if not (x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1):
            return None
        inv = self._inv_spacing
        fx, fy, fz = (x - x0) * inv, (y - y0) * inv, (z - z0) * inv
        ix, iy, iz = int(fx), int(fy), int(fz)
        lx, ly, lz = self._last_cell  # a point on the upper face belongs to the last cell
        if ix > lx:
            ix = lx
        if iy > ly:
            iy = ly
        if iz > lz:
            iz = lz
        sx, sy, sz = self._strides
        return ix * sx + iy * sy + iz * sz, fx - ix, fy - iy, fz - iz  # type: ignore[return-value]

    def potential_one(self, x: float, y: float, z: float) -> float:
        """Trilinear potential of one point with plain floats."""
        cell = self._cell_one(x, y, z)
        if cell is None:
            return self._outside_one(x, y, z)[0]
        b, tx, ty, tz = cell
        sx, sy, sz = self._strides
        v = self._packed
        ux, uy, uz = 1.0 - tx, 1.0 - ty, 1.0 - tz
        c = b + sx
        return (ux * (uy * (uz * v[b] + tz * v[b + sz])
                      + ty * (uz * v[b + sy] + tz * v[b + sy + sz]))
                + tx * (uy * (uz * v[c] + tz * v[c + sz])
                        + ty * (uz * v[c + sy] + tz * v[c + sy + sz])))

    def sample_one(self, x: float, y: float, z: float) -> tuple[float, float, float, float]:
        """``(phi, gx, gy, gz)`` of one point with plain floats (no numpy call overhead)."""
        cell = self._cell_one(x, y, z)
        if cell is None:
            return self._outside_one(x, y, z)
        b, tx, ty, tz = cell
        sx, sy, sz = self._strides
        v = self._packed
        ux, uy, uz = 1.0 - tx, 1.0 - ty, 1.0 - tz
        w0, w1, w2, w3 = ux * uy * uz, ux * uy * tz, ux * ty * uz, ux * ty * tz
        w4, w5, w6, w7 = tx * uy * uz, tx * uy * tz, tx * ty * uz, tx * ty * tz
        b1, b2 = b + sz, b + sy
        b3, b4 = b2 + sz, b + sx
        b5, b6 = b4 + sz, b4 + sy
        b7 = b6 + sz
        return (
            w0 * v[b] + w1 * v[b1] + w2 * v[b2] + w3 * v[b3]
            + w4 * v[b4] + w5 * v[b5] + w6 * v[b6] + w7 * v[b7],
            w0 * v[b + 1] + w1 * v[b1 + 1] + w2 * v[b2 + 1] + w3 * v[b3 + 1]
            + w4 * v[b4 + 1] + w5 * v[b5 + 1] + w6 * v[b6 + 1] + w7 * v[b7 + 1],
            w0 * v[b + 2] + w1 * v[b1 + 2] + w2 * v[b2 + 2] + w3 * v[b3 + 2]
            + w4 * v[b4 + 2] + w5 * v[b5 + 2] + w6 * v[b6 + 2] + w7 * v[b7 + 2],
            w0 * v[b + 3] + w1 * v[b1 + 3] + w2 * v[b2 + 3] + w3 * v[b3 + 3]
            + w4 * v[b4 + 3] + w5 * v[b5 + 3] + w6 * v[b6 + 3] + w7 * v[b7 + 3],
        )


def _node_ranges(lo: np.ndarray, hi: np.ndarray, origin: np.ndarray, spacing: float,
                 shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and one-past-last node index per axis of the grid nodes inside boxes [lo, hi]."""
    first = np.clip(np.ceil((lo - origin) / spacing), 0, shape).astype(np.int64)
    last = np.clip(np.floor((hi - origin) / spacing) + 1, 0, shape).astype(np.int64)
    return first, np.maximum(last, first)


def _expand_boxes(first: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (box index, node index triple) pairs of integer boxes, without a per-box loop."""
    extent = stop - first
    counts = np.prod(extent, axis=1)
    owner = np.repeat(np.arange(first.shape[0]), counts)
    local = np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    ext = extent[owner]
    k = local % ext[:, 2]
    j = (local // ext[:, 2]) % ext[:, 1]
    i = local // (ext[:, 2] * ext[:, 1])
    return owner, first[owner] + np.stack((i, j, k), axis=1)


def _band_distances(tri: np.ndarray, origin: np.ndarray, spacing: float, shape: np.ndarray,
                    band: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact unsigned distance and closest surface point for nodes near any triangle."""
    n_nodes = int(np.prod(shape))
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    best = np.full(n_nodes, np.inf)
    closest = np.zeros((n_nodes, 3))
    first, stop = _node_ranges(tri.min(axis=1) - band, tri.max(axis=1) + band, origin,
                               spacing, shape)
    counts = np.prod(stop - first, axis=1)
    bounds = np.searchsorted(np.cumsum(counts), np.arange(0, counts.sum(), _CHUNK_PAIRS),
                             side="right")
    edges = [*np.unique(bounds).tolist(), tri.shape[0]]
    for start, end in itertools.pairwise(edges):
        owner, ijk = _expand_boxes(first[start:end], stop[start:end])
        owner += start
        p = origin + spacing * ijk
        near_plane = np.abs(np.einsum("ij,ij->i", p - tri[owner, 0], normals[owner])) <= band
        owner, ijk, p = owner[near_plane], ijk[near_plane], p[near_plane]
        t = tri[owner]
        cp = closest_point_triangle(p, t[:, 0], t[:, 1], t[:, 2])
        d = np.linalg.norm(p - cp, axis=1)
        node = np.ravel_multi_index(ijk.T, tuple(shape))
        order = np.lexsort((d, node))
        node, d, cp = node[order], d[order], cp[order]
        keep = np.ones(node.shape[0], dtype=bool)
        keep[1:] = node[1:] != node[:-1]
        node, d, cp = node[keep], d[keep], cp[keep]
        better = d < best[node]
        best[node[better]] = d[better]
        closest[node[better]] = cp[better]
    return best, closest


def _refine_from_neighbours(distance: np.ndarray, source: np.ndarray, closest: np.ndarray,
                            grid_pts: np.ndarray, passes: int = 2) -> np.ndarray:
    """Let every node try the closest surface points its six neighbours propagated.

    The nearest band node is not always the one whose surface point is nearest (near medial
    axes); a couple of neighbour sweeps remove most of that error cheaply.
    """
    for _ in range(passes):
        for axis in range(3):
            for shift in (-1, 1):
                cand_src = np.roll(source, shift, axis=axis)
                cand = np.linalg.norm(grid_pts - closest[cand_src], axis=-1)
                better = cand < distance
                distance = np.where(better, cand, distance)
                source = np.where(better, cand_src, source)
    return distance


def _edge_sign(u: np.ndarray, v: np.ndarray, iu: np.ndarray, iv: np.ndarray,
               px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Side (+1/-1) of points relative to directed 2D edges u->v, never 0.

    The edge is evaluated in a canonical direction (lower vertex index first) so the two
    triangles sharing it get bit-identical values; points exactly on the line are resolved by
    shifting the ray infinitesimally along (1, tau), tau -> 0+ (symbolic perturbation).
    """
    swap = iu > iv
    a = np.where(swap[:, None], v, u)
    b = np.where(swap[:, None], u, v)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    e = dx * (py - a[:, 1]) - dy * (px - a[:, 0])
    tie = np.where(dy != 0.0, -np.sign(dy), np.sign(dx))
    s = np.where(e != 0.0, np.sign(e), tie)
    return np.where(swap, -s, s)


def _inside_by_ray_parity(tri: np.ndarray, idx: np.ndarray, origin: np.ndarray,
                          spacing: float, shape: np.ndarray) -> np.ndarray:
    """Inside mask of all nodes: parity of surface crossings below each node on its z column."""
    xy = tri[:, :, :2]
    area = ((xy[:, 1, 0] - xy[:, 0, 0]) * (xy[:, 2, 1] - xy[:, 0, 1])
            - (xy[:, 1, 1] - xy[:, 0, 1]) * (xy[:, 2, 0] - xy[:, 0, 0]))
    keep = area != 0.0  # vertical triangles: a generic vertical ray never hits them
    tri, idx, xy = tri[keep], idx[keep], xy[keep]
    first2, stop2 = _node_ranges(xy.min(axis=1), xy.max(axis=1), origin[:2], spacing,
                                 shape[:2])
    column = np.zeros((xy.shape[0], 1), dtype=np.int64)
    first = np.concatenate((first2, column), axis=1)
    stop = np.concatenate((stop2, column + 1), axis=1)
    toggles = np.zeros((shape[0], shape[1], shape[2] + 1), dtype=np.int32)
    owner, ij = _expand_boxes(first, stop)
    px = origin[0] + spacing * ij[:, 0]
    py = origin[1] + spacing * ij[:, 1]
    t, ti = tri[owner], idx[owner]
    hit = np.ones(owner.shape[0], dtype=bool)
    weights = []
    for k in range(3):
        u, v, w = t[:, (k + 1) % 3], t[:, (k + 2) % 3], t[:, k]
        iu, iv = ti[:, (k + 1) % 3], ti[:, (k + 2) % 3]
        side_p = _edge_sign(u, v, iu, iv, px, py)
        side_w = _edge_sign(u, v, iu, iv, w[:, 0], w[:, 1])
        hit &= side_p == side_w
        weights.append(np.abs((v[:, 0] - u[:, 0]) * (py - u[:, 1])
                              - (v[:, 1] - u[:, 1]) * (px - u[:, 0])))
    lam = np.stack(weights, axis=1)[hit]
    lam /= np.maximum(lam.sum(axis=1, keepdims=True), 1e-300)
    z = np.einsum("ik,ik->i", lam, t[hit][:, :, 2])
    above = np.clip(np.floor((z - origin[2]) / spacing).astype(np.int64) + 1, 0, shape[2])
    np.add.at(toggles, (ij[hit, 0], ij[hit, 1], above), 1)
    return (np.cumsum(toggles, axis=2)[:, :, : shape[2]] % 2) == 1


def build_signed_distance_grid(mesh: HasTriangles, spacing: float,
                               padding: float | None = None) -> SignedDistanceGrid:
    """Signed distance grid of a closed triangle mesh (negative inside), in the mesh frame.

    ``padding`` (default three voxels) is free space between mesh bounds and the grid box.
    """
    if not (math.isfinite(spacing) and spacing > 0.0):
        raise SdfError(f"grid spacing must be positive, got {spacing!r}")
    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[0] == 0:
        raise SdfError("mesh has no triangles")
    pad = 3.0 * spacing if padding is None else float(padding)
    if pad < 2.0 * spacing:
        raise SdfError(f"padding must be at least two voxels ({2 * spacing}), got {pad}")
    tri = vertices[faces]
    origin = tri.min(axis=(0, 1)) - pad
    shape = np.ceil((tri.max(axis=(0, 1)) + pad - origin) / spacing).astype(np.int64) + 1
    band = 1.75 * spacing  # > sqrt(3) voxels: every corner of a cut cell is exact
    best, closest = _band_distances(tri, origin, spacing, shape, band)
    in_band = (best <= band).reshape(tuple(shape))
    if not in_band.any():
        raise SdfError("no grid node lies near the surface; spacing too coarse?")
    nearest = ndimage.distance_transform_edt(~in_band, return_distances=False,
                                             return_indices=True)
    source = np.ravel_multi_index(tuple(nearest), tuple(shape))
    grid_pts = origin + spacing * np.indices(tuple(shape)).transpose(1, 2, 3, 0)
    distance = np.minimum(best.reshape(tuple(shape)),
                          np.linalg.norm(grid_pts - closest[source], axis=-1))
    distance = _refine_from_neighbours(distance, source, closest, grid_pts)
    inside = _inside_by_ray_parity(tri, faces, origin, spacing, shape)
    return SignedDistanceGrid(origin, spacing, np.where(inside, -distance, distance),
                              margin=pad)
