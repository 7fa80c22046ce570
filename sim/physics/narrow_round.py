"""Contacts of round shapes (spheres and capsules) with each other, boxes and planes.

A sphere is a capsule with a zero-length core segment, so one set of routines covers
sphere-sphere, sphere-capsule and capsule-capsule. Against a convex shape with a distance
function (box, triangle) the deepest point of the core segment is found by golden-section
search (the distance to a convex set is convex along a line) and tested together with the
segment end points, which gives two contacts for a capsule lying flat.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dve.sim.physics.contacts import Contacts, from_candidates
from dve.sim.physics.geometry import closest_segment_segment, dot, safe_normalize

UP = np.array([0.0, 0.0, 1.0])
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


def core_segments(pos: np.ndarray, rot: np.ndarray, dims: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """End points and radius of the core segments (spheres give p == q)."""
    half = rot[:, :, 2] * dims[:, 1:2]
    return pos - half, pos + half, dims[:, 0]


def _dedupe(points: np.ndarray, valid: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """Drop candidates closer than ``tol`` to an earlier valid candidate of the same pair."""
    k = points.shape[1]
    out = valid.copy()
    for i in range(1, k):
        near = np.linalg.norm(points[:, :i] - points[:, i:i + 1], axis=2) < tol[:, None]
        out[:, i] &= ~np.any(near & out[:, :i], axis=1)
    return out


def round_round(a: np.ndarray, b: np.ndarray, pa: np.ndarray, qa: np.ndarray,
                ra: np.ndarray, pb: np.ndarray, qb: np.ndarray, rb: np.ndarray,
                margin: np.ndarray, with_ends: bool = True) -> Contacts:
    """Sphere/capsule pairs: closest points of the core segments plus end-point contacts.

    ``with_ends=False`` skips the end-point candidates (sphere-sphere pairs need one point).
    """
    s, t = closest_segment_segment(pa, qa, pb, qb)
    ca0 = pa + (qa - pa) * s[:, None]
    cb0 = pb + (qb - pb) * t[:, None]
    if not with_ends:
        n, dist = safe_normalize(cb0 - ca0, np.broadcast_to(UP, ca0.shape))
        depth = ra + rb - dist
        keep = depth > -margin
        point = ca0 + n * (ra - 0.5 * depth)[:, None]
        return Contacts(a[keep], b[keep], point[keep], n[keep], depth[keep],
                        np.zeros(int(keep.sum()), dtype=np.int64))
    # End points of each segment against the other segment (parallel capsules rest on two).
    def _on(p: np.ndarray, q: np.ndarray, x: np.ndarray) -> np.ndarray:
        d = q - p
        den = dot(d, d)
        u = np.clip(dot(x - p, d) / np.where(den > 1e-12, den, 1.0), 0.0, 1.0)
        return p + d * u[:, None]

    ca = np.stack((ca0, pa, qa, _on(pa, qa, pb), _on(pa, qa, qb)), axis=1)
    cb = np.stack((cb0, _on(pb, qb, pa), _on(pb, qb, qa), pb, qb), axis=1)
    fallback = np.broadcast_to(UP, ca.shape)
    n, dist = safe_normalize(cb - ca, fallback)
    depth = ra[:, None] + rb[:, None] - dist
    point = ca + n * (ra[:, None] - 0.5 * depth)[..., None]
    valid = depth > -margin[:, None]
    valid[:, 1:] &= valid[:, :1]  # end-point contacts only beside a real closest contact
    valid = _dedupe(point, valid, 0.25 * np.minimum(ra, rb) + 1e-6)
    # Rows need one normal per contact; flatten manually since normals differ per candidate.
    rows, cols = np.nonzero(valid)
    return Contacts(a[rows], b[rows], point[rows, cols], n[rows, cols], depth[rows, cols],
                    cols.astype(np.int64))


ClosestFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def _segment_minimum(p: np.ndarray, q: np.ndarray, distance: Callable[[np.ndarray], np.ndarray],
                     iterations: int = 24) -> np.ndarray:
    """Parameter in [0, 1] of the point of segment pq with the smallest (convex) distance."""
    lo = np.zeros(p.shape[0])
    hi = np.ones(p.shape[0])
    d = q - p
    for _ in range(iterations):
        m1 = hi - _GOLDEN * (hi - lo)
        m2 = lo + _GOLDEN * (hi - lo)
        left = distance(p + d * m1[:, None]) <= distance(p + d * m2[:, None])
        hi = np.where(left, m2, hi)
        lo = np.where(left, lo, m1)
    return 0.5 * (lo + hi)


def round_vs_convex(a: np.ndarray, b: np.ndarray, p: np.ndarray, q: np.ndarray,
                    radius: np.ndarray, margin: np.ndarray, closest: ClosestFn,
                    capsule: np.ndarray, feature_base: np.ndarray | int = 0) -> Contacts:
    """Round shape ``a`` against convex ``b`` given by ``closest(points, rows)``.

    ``closest`` returns ``(normal, dist)`` for query points belonging to pair ``rows``:
    the outward unit normal of ``b`` at its closest point (pointing at the query point) and
    the signed distance. Capsules test three points of the core segment: both ends and the
    deepest point.
    """
    everyone = np.arange(p.shape[0])
    t_star = np.zeros(p.shape[0])
    sel = np.nonzero(capsule)[0]
    if sel.shape[0]:
        t_star[sel] = _segment_minimum(p[sel], q[sel], lambda x: closest(x, sel)[1])
    centers = np.stack([p + (q - p) * t[:, None]
                        for t in (t_star, np.zeros_like(t_star), np.ones_like(t_star))], axis=1)
    found = [closest(centers[:, k], everyone) for k in range(3)]
    n_out = np.stack([f[0] for f in found], axis=1)
    dist = np.stack([f[1] for f in found], axis=1)
    depth = radius[:, None] - dist
    point = centers - n_out * (0.5 * (radius[:, None] + dist))[..., None]
    valid = depth > -margin[:, None]
    valid[:, 1:] &= capsule[:, None]
    valid = _dedupe(point, valid, 0.25 * radius + 1e-6)
    rows, cols = np.nonzero(valid)
    base = np.broadcast_to(np.asarray(feature_base, dtype=np.int64), (a.shape[0],))
    return Contacts(a[rows], b[rows], point[rows, cols], -n_out[rows, cols], depth[rows, cols],
                    base[rows] * 4096 + cols)


def round_plane(a: np.ndarray, b: np.ndarray, p: np.ndarray, q: np.ndarray,
                radius: np.ndarray, plane_point: np.ndarray, plane_n: np.ndarray,
                margin: np.ndarray) -> Contacts:
    """Spheres and capsules against infinite planes: each end of the core segment."""
    centers = np.stack((p, q), axis=1)
    dist = dot(centers - plane_point[:, None], plane_n[:, None])
    depth = radius[:, None] - dist
    point = centers - plane_n[:, None] * (0.5 * (radius[:, None] + dist))[..., None]
    valid = depth > -margin[:, None]
    valid[:, 1] &= np.linalg.norm(q - p, axis=1) > 1e-9
    feature = np.broadcast_to(np.arange(2), valid.shape)
    return from_candidates(a, b, point, -plane_n, depth, valid, feature)
